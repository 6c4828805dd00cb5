"""End-to-end embedding throughput: the default command's path against the ceiling of these cores.

Folders of 1280x720 JPEGs (BDD100K-like) and 1242x375 PNGs (KITTI-like) made from the bundled
real photos. Same model (EfficientNet-Lite0), same images, same 2 cores:
  authors' loop     one image at a time: PIL full decode, PIL resize, batch 1, eager NCHW, no workers
  previous default  embed_items with runtime torch and 2 DataLoader decode workers, batch 8: what
                    `datasetequity embed` ran before ONNX Runtime and the pipelined engine
  default           embed_items with EmbedConfig()'s defaults: ONNX Runtime, one decode+inference
                    pipeline thread per core (engines/local.py), batch 8; writing the sharded store
  (batch 4 and 16)  the default path at other batch sizes, to choose the default by measurement
The roofline is a large fp32 matmul in the same run; achieved GFLOP/s = images/s x the model's
FLOPs per image (counted with torch.utils.flop_counter). Medians of --repeats runs.
Ceiling: what any pipeline could reach on these cores with this model and the runtime that ran,
if decoding and inference used every core with no overhead: cores / (one-thread seconds to
decode and preprocess an image our way + one-thread seconds to infer it at batch 8), both
measured here, in the same run. Target (the embedding-throughput issue): default >= 0.8 x ceiling.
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


def decode_seconds(paths, backend) -> float:
    """One thread: median seconds to decode and preprocess one image the way our workers do."""
    from datasetequity.image_decode import decode_image

    times = []
    for path in paths:
        start = time.perf_counter()
        backend.preprocess(decode_image(path, draft_size=backend.preprocess.draft_size))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def one_thread_inference_seconds(backend, batch_size: int = 8, batches: int = 6) -> float:
    """Seconds per image of inference alone on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # eager PyTorch's threads; ONNX Runtime gets threads=1 per call
    try:
        x = torch.randn(batch_size, 3, 224, 224).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            backend.embed(x, threads=1)
            start = time.perf_counter()
            for _ in range(batches):
                backend.embed(x, threads=1)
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


def ours(paths, config) -> float:
    """images/s of embed_items with ``config`` (read + decode + resize + infer + store)."""
    from datasetequity.engines import embed_items
    from datasetequity.image_decode import DEFAULT_MAX_PIXELS
    from datasetequity.store import EmbeddingStore

    backend = config.create_backend()
    backend.embed(np.zeros((1, 3, 224, 224), np.float32))  # model load and ONNX session outside the timing
    items = [(str(p), (p, None), f"fp{i}") for i, p in enumerate(paths)]
    with tempfile.TemporaryDirectory() as tmp:
        store = EmbeddingStore(tmp, backend.model_id, backend.dim)
        start = time.perf_counter()
        embed_items(items, backend, store, config, max_pixels=DEFAULT_MAX_PIXELS, progress=False)
        return len(paths) / (time.perf_counter() - start)


LABELS = {"jpeg": "1280x720 JPEG", "png": "1242x375 PNG"}
BATCHES = (4, 16)


def measure_kind(kind: str, folder: Path, args, flops: float) -> dict:
    from datasetequity.embed_config import EmbedConfig
    from datasetequity.embedding import EfficientNetLite0

    paths = make_folder(folder, kind, args.images)
    default, eager = EfficientNetLite0(), EfficientNetLite0(runtime="torch")
    eager.network  # built outside inference mode: the authors' loop changes its memory format
    configs = {"previous": EmbedConfig(runtime="torch", workers=2), "default": EmbedConfig()}
    configs.update({f"batch {b}": EmbedConfig(batch_size=b) for b in BATCHES})
    ours(paths[:16], configs["default"])  # warm-up: the export, the page cache
    decode_s = decode_seconds(paths, default)
    infer_1t = {"torch": one_thread_inference_seconds(eager), default.runtime: one_thread_inference_seconds(default)}
    cores = torch.get_num_threads()
    ceilings = {runtime: cores / (decode_s + seconds) for runtime, seconds in infer_1t.items()}
    runs = {"authors": [], **{name: [] for name in configs}, "roofline": []}
    for _ in range(args.repeats):  # side by side: every variant once per round
        runs["roofline"].append(roofline_gflops())
        runs["authors"].append(authors_loop(paths, eager))
        for name, config in configs.items():
            runs[name].append(ours(paths, config))
    med = {k: float(np.median(v)) for k, v in runs.items()}
    ceiling = ceilings[default.runtime]
    return {"images": LABELS[kind], "runtime": default.runtime, **med, "decode_ms_one_thread": 1000 * decode_s,
            "inference_ms_one_thread": {r: 1000 * v for r, v in infer_1t.items()}, "ceiling_img_s": ceilings,
            "fraction_of_ceiling": med["default"] / ceiling, "previous_fraction_of_ceiling": med["previous"] / ceiling,
            "speedup_over_previous": med["default"] / med["previous"], "speedup_over_authors": med["default"] / med["authors"],
            "achieved_gflops": med["default"] * flops / 1e9, "roofline_fraction": med["default"] * flops / 1e9 / med["roofline"],
            "runs": runs}


def render(payload: dict) -> str:
    args, rows = payload["settings"], payload["results"]
    md = ("# Embedding throughput (EfficientNet-Lite0, 2 cores)\n\n"
          f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}. {args['images']} images per folder, "
          f"medians of {args['repeats']} runs, every variant once per round; the model costs "
          f"{payload['model_gflops_per_image']:.3f} GFLOP per 224x224 image (torch flop counter). *Default*: what "
          "`datasetequity embed` runs with no options (ONNX Runtime, one decode+inference pipeline thread per core, batch 8); "
          "*previous default*: eager PyTorch with 2 DataLoader decode workers. Ceiling: cores / (decode + inference) with "
          "one-thread costs measured in the same run, for the runtime that ran. Target: default >= 0.8 x ceiling.\n\n")
    md += markdown_table(
        ["images", "authors' loop (img/s)", "previous default (img/s)", "default (img/s)", "ceiling (img/s)", "default / ceiling",
         "previous / ceiling", "target >= 0.8", "default / previous"],
        [[r["images"], r["authors"], r["previous"], r["default"], r["ceiling_img_s"][r["runtime"]], r["fraction_of_ceiling"],
          r["previous_fraction_of_ceiling"], "met" if r["fraction_of_ceiling"] >= 0.8 else "missed", r["speedup_over_previous"]]
         for r in rows])
    md += ("\n## One-thread costs and the batch size\n\n"
           + markdown_table(["images", "decode + preprocess ms", "torch inference ms", "ONNX inference ms", "ceiling img/s (torch)",
                             "ceiling img/s (ONNX)"] + [f"default at batch {b} (img/s)" for b in BATCHES]
                            + ["achieved GFLOP/s", "matmul roofline GFLOP/s", "fraction of roofline"],
                            [[r["images"], r["decode_ms_one_thread"], r["inference_ms_one_thread"]["torch"],
                              r["inference_ms_one_thread"].get("onnx", float("nan")), r["ceiling_img_s"]["torch"],
                              r["ceiling_img_s"].get("onnx", float("nan"))] + [r[f"batch {b}"] for b in BATCHES]
                             + [r["achieved_gflops"], r["roofline"], r["roofline_fraction"]] for r in rows]))
    return md


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(2)
    from datasetequity.embedding import EfficientNetLite0

    flops = model_flops(EfficientNetLite0(runtime="torch"))
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure_kind(kind, Path(tmp) / kind, args, flops) for kind in ("jpeg", "png")]
    payload = {"machine": machine(), "model_gflops_per_image": flops / 1e9, "settings": vars(args), "results": rows}
    md = render(payload)
    write_results("embedding_throughput", payload, md)
    print(md)


if __name__ == "__main__":
    main()
