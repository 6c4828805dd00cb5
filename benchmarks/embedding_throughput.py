"""End-to-end embedding throughput: our pipeline against the authors' loop style, with a roofline.

Folders of 1280x720 JPEGs (BDD100K-like) and 1242x375 PNGs (KITTI-like) made from the bundled
real photos. Same model (EfficientNet-Lite0), same images, same 2 threads:
  authors' loop   one image at a time: PIL full decode, PIL resize, batch 1, eager NCHW, no workers
  datasetequity   embed_items: DCT-domain JPEG downscaling, DataLoader workers, batch 8 (the CPU default), channels_last,
                  writing the sharded store (read + decode + resize + infer + store)
  + ONNX Runtime  the same, with --runtime onnx (when onnxruntime is installed)
The roofline is a large fp32 matmul in the same run; achieved GFLOP/s = images/s x the model's
FLOPs per image (counted with torch.utils.flop_counter). Medians of --repeats runs.
Ceiling: what any pipeline could reach on these cores with this model and runtime, if decoding
and inference used every core with no overhead: cores / (one-thread seconds to decode and
preprocess an image our way + one-thread seconds to infer it at batch 8), both measured here.
Run: python benchmarks/embedding_throughput.py [--images 96] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402


def make_folder(root: Path, kind: str, count: int) -> list[Path]:
    from PIL import Image
    from sklearn.datasets import load_sample_image

    photos = [load_sample_image("china.jpg"), load_sample_image("flower.jpg")]
    rng = np.random.default_rng(0)
    size, suffix = ((1280, 720), "jpg") if kind == "jpeg" else ((1242, 375), "png")
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(count):
        photo = photos[k % 2]
        h, w = photo.shape[:2]
        top, left = rng.integers(0, h // 4), rng.integers(0, w // 4)
        crop = Image.fromarray(photo[top : top + 3 * h // 4, left : left + 3 * w // 4]).resize(size, Image.BICUBIC)
        path = root / f"{k:05d}.{suffix}"
        crop.save(path, quality=90) if suffix == "jpg" else crop.save(path)
        paths.append(path)
    return paths


def roofline_gflops(repeats: int = 5) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - start)
    return 2 * 2048**3 / float(np.median(times)) / 1e9


def model_flops(backend) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, 3, 224, 224)
    with FlopCounterMode(display=False) as counter:
        backend.embed(x)
    return float(counter.get_total_flops())


def batch_inference(backend, batch_size: int) -> float:
    """Inference alone (no decoding), channels_last, images/s at this batch size."""
    x = torch.randn(batch_size, 3, 224, 224).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        backend.network.features(x)
        n = max(2, 64 // batch_size)
        start = time.perf_counter()
        for _ in range(n):
            backend.network.features(x)
    return n * batch_size / (time.perf_counter() - start)


def decode_seconds(paths, backend) -> float:
    """One thread: median seconds to decode and preprocess one image the way our workers do."""
    from datasetequity.image_decode import decode_image

    times = []
    for path in paths:
        start = time.perf_counter()
        backend.preprocess(decode_image(path, draft_size=backend.preprocess.draft_size))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def one_thread_inference_seconds(make_backend, batch_size: int = 8, batches: int = 6) -> float:
    """Seconds per image of inference alone with one thread (a fresh backend, so ONNX Runtime gets 1 thread)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        backend = make_backend()
        x = torch.randn(batch_size, 3, 224, 224).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            backend.embed(x)
            start = time.perf_counter()
            for _ in range(batches):
                backend.embed(x)
        return (time.perf_counter() - start) / (batches * batch_size)
    finally:
        torch.set_num_threads(threads)


def authors_loop(paths, backend) -> float:
    from PIL import Image

    network = backend.network.to(memory_format=torch.contiguous_format)
    start = time.perf_counter()
    with torch.inference_mode():
        for path in paths:
            image = Image.open(path).convert("RGB").resize((224, 224), Image.BILINEAR)
            x = torch.from_numpy(np.asarray(image, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
            network.features((x - 0.5) / 0.5)
    elapsed = time.perf_counter() - start
    backend.network.to(memory_format=torch.channels_last)
    return len(paths) / elapsed


def ours(paths, backend, workers: int, batch_size: int) -> float:
    from datasetequity.embed_config import EmbedConfig
    from datasetequity.image_decode import DEFAULT_MAX_PIXELS
    from datasetequity.engines import embed_items
    from datasetequity.store import EmbeddingStore

    items = [(str(p), (p, None), f"fp{i}") for i, p in enumerate(paths)]
    config = EmbedConfig(batch_size=batch_size, workers=workers)
    with tempfile.TemporaryDirectory() as tmp:
        store = EmbeddingStore(tmp, backend.model_id, backend.dim)
        start = time.perf_counter()
        embed_items(items, backend, store, config, max_pixels=DEFAULT_MAX_PIXELS, progress=False)
        return len(paths) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(2)
    from datasetequity.embedding import EfficientNetLite0

    backend = EfficientNetLite0()
    backend.network
    try:
        onnx_backend = EfficientNetLite0(runtime="onnx")
        onnx_backend.embed(np.zeros((1, 3, 224, 224), np.float32))
    except ImportError:
        onnx_backend = None
    flops = model_flops(backend)
    rows, payload_rows, ceiling_rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("jpeg", "png"):
            paths = make_folder(Path(tmp) / kind, kind, args.images)
            ours(paths[:8], backend, 0, 8)  # warm-up
            batch_rates = {bs: batch_inference(backend, bs) for bs in (1, 4, 8, 32)}
            decode_s = decode_seconds(paths, backend)
            infer_1t = {"torch": one_thread_inference_seconds(EfficientNetLite0)}
            if onnx_backend is not None:
                infer_1t["onnx"] = one_thread_inference_seconds(lambda: EfficientNetLite0(runtime="onnx"))
            cores = torch.get_num_threads()
            ceilings = {runtime: cores / (decode_s + seconds) for runtime, seconds in infer_1t.items()}
            runs = {"authors": [], "ours": [], "onnx": [], "roofline": []}
            for _ in range(args.repeats):
                runs["roofline"].append(roofline_gflops())
                runs["authors"].append(authors_loop(paths, backend))
                runs["ours"].append(ours(paths, backend, args.workers, 8))
                if onnx_backend is not None:
                    runs["onnx"].append(ours(paths, onnx_backend, args.workers, 8))
            med = {k: float(np.median(v)) if v else float("nan") for k, v in runs.items()}
            best = max(med["ours"], med["onnx"] if runs["onnx"] else 0.0)
            achieved = best * flops / 1e9
            label = "1280x720 JPEG" if kind == "jpeg" else "1242x375 PNG"
            rows.append([label, med["authors"], med["ours"], med["ours"] / med["authors"], med["onnx"], med["onnx"] / med["authors"],
                         achieved, med["roofline"], achieved / med["roofline"]])
            ceiling_rows.append([label, 1000 * decode_s] + [1000 * infer_1t.get(r, float("nan")) for r in ("torch", "onnx")]
                                + [ceilings.get(r, float("nan")) for r in ("torch", "onnx")]
                                + [max(ceilings.values()) / med["authors"], 4 * med["authors"],
                                   cores * flops / min(infer_1t.values()) / 1e9 / med["roofline"]])
            payload_rows.append({"images": label, **med, "inference_only_img_s_by_batch": batch_rates,
                                 "decode_ms_one_thread": 1000 * decode_s,
                                 "inference_ms_one_thread": {r: 1000 * v for r, v in infer_1t.items()},
                                 "ceiling_img_s": ceilings, "ceiling_speedup": max(ceilings.values()) / med["authors"], "speedup": med["ours"] / med["authors"],
                                 "speedup_onnx": med["onnx"] / med["authors"], "achieved_gflops": achieved,
                                 "roofline_fraction": achieved / med["roofline"], "runs": runs})
    payload = {"machine": machine(), "model_gflops_per_image": flops / 1e9, "settings": vars(args), "results": payload_rows}
    md = (
        "# Embedding throughput (EfficientNet-Lite0, 2 threads)\n\n"
        f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}. {args.images} images per folder, "
        f"medians of {args.repeats} runs; the model costs {flops / 1e9:.3f} GFLOP per 224x224 image (torch flop counter).\n\n"
        + markdown_table(["images", "authors' loop (img/s)", "datasetequity (img/s)", "speed-up", "+ ONNX Runtime (img/s)", "speed-up",
                          "achieved GFLOP/s (best)", "matmul roofline GFLOP/s", "fraction of roofline"], rows)
    )
    md += "\nInference alone (no decoding), channels_last, images/s by batch size: " + "; ".join(
        f"{r['images']}: " + ", ".join(f"batch {bs} {v:.1f}" for bs, v in r["inference_only_img_s_by_batch"].items()) for r in payload_rows) + ".\n"
    md += ("\n## Ceiling on these cores\n\nOne-thread costs per image; ceiling = cores / (decode + inference), the rate"
           " of a pipeline that kept every core busy with no overhead. The last column: the fastest runtime's inference"
           " alone (no decoding), one thread per core, as a fraction of the matmul roofline.\n\n"
           + markdown_table(["images", "decode + preprocess ms", "torch inference ms", "ONNX inference ms", "ceiling img/s (torch)",
                             "ceiling img/s (ONNX)", "best ceiling / authors' loop", "4x the authors' loop (img/s)",
                             "inference alone on every core, fraction of roofline"], ceiling_rows))
    write_results("embedding_throughput", payload, md)
    print(md)


if __name__ == "__main__":
    main()
