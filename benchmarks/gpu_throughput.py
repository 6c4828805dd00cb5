"""Embedding on a CUDA GPU: half precision against float32, and whether decoding keeps the device busy.

Per backend (EfficientNet-Lite0; ResNet-101 at 224 px and at the authors' 384-px preset, random
weights: they cost what ImageNet's do; the optional extras that import):
  fp32 / fp16   inference alone, images/s at batch --batch-size on the device, and the lowest
                per-image cosine of fp16 (float16 autocast) against fp32 on real photos (the
                bundled ones, cropped), the check the default makes on a probe batch (>= 0.999)
For EfficientNet-Lite0 and the authors' ResNet-101, end to end on a folder of 1280x720 JPEGs
(read, decode, resize, embed, store), medians of --repeats runs:
  previous default  fp32, 4 DataLoader decode workers (what `--device cuda` ran before)
  default           `EmbedConfig(device="cuda")`: fp16 where the check passes, pinned batches,
                    non-blocking copies, one decode worker per core but one
  decode ceiling    the folder decoded and preprocessed by the same workers with no inference:
                    no embedding path can beat it; default / min(decode ceiling, fp16 inference)
                    says how busy the pipeline keeps the device's side
Run on a machine with CUDA: python benchmarks/gpu_throughput.py [--images 2000] [--repeats 3]
Writes benchmarks/results/gpu_throughput.{md,json}. Without CUDA it measures nothing and writes
nothing, unless --dry-run (a few images on the CPU, printed, nothing written: checks the script).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402
from embedding_throughput import make_folder  # noqa: E402

BACKENDS = {  # name: (model, options, optional extra's module)
    "EfficientNet-Lite0": ("efficientnet-lite0", {}, None),
    "ResNet-101 (224 px)": ("resnet101", {"checkpoint": "random"}, None),
    "ResNet-101 (authors, 384 px)": ("resnet101", {"checkpoint": "random", "preset": "authors"}, None),
    "CLIP ViT-B/32": ("clip-vit-b32", {"checkpoint": "random"}, "open_clip"),
    "timm resnet50": ("timm:resnet50", {"checkpoint": "random"}, "timm"),
}
END_TO_END = ("EfficientNet-Lite0", "ResNet-101 (authors, 384 px)")


def photo_batch(preprocess, count: int) -> np.ndarray:
    from PIL import Image
    from sklearn.datasets import load_sample_image

    photos = [load_sample_image("china.jpg"), load_sample_image("flower.jpg")]
    rng = np.random.default_rng(0)
    images = []
    for k in range(count):
        photo = photos[k % 2]
        h, w = photo.shape[:2]
        top, left = rng.integers(0, h // 3), rng.integers(0, w // 3)
        images.append(preprocess(Image.fromarray(photo[top : top + 2 * h // 3, left : left + 2 * w // 3])))
    return np.stack(images)


def synchronize(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def inference_rate(backend, batch: np.ndarray, rounds: int) -> float:
    """images/s of ``backend.embed`` on a batch already in (pinned, where CUDA) host memory."""
    import torch

    tensor = torch.from_numpy(batch)
    if backend.device.startswith("cuda"):
        tensor = tensor.pin_memory()
    backend.embed(tensor)  # warm-up: kernels chosen, the half-precision check made
    synchronize(backend.device)
    start = time.perf_counter()
    for _ in range(rounds):
        backend.embed(tensor)
    synchronize(backend.device)
    return rounds * len(batch) / (time.perf_counter() - start)


def measure_inference(label: str, device: str, args) -> dict:
    from datasetequity.embedding import create_embedding
    from datasetequity.embedding.agreement import MIN_HALF_COSINE, cosines

    model, options, _ = BACKENDS[label]
    full = create_embedding(model, device=device, runtime="torch", precision="fp32", **options)
    half = create_embedding(model, device=device, runtime="torch", precision="fp16", **options)
    half._network = full.network  # one network: the comparison is of arithmetic, not of weights
    photos = photo_batch(full.preprocess, args.batch_size)
    cosine = float(cosines(full.embed(photos), half.embed(photos)).min())
    chosen = create_embedding(model, device=device, **options).precision  # what "auto" picks here
    return {"backend": label, "fp32_img_s": inference_rate(full, photos, args.rounds),
            "fp16_img_s": inference_rate(half, photos, args.rounds), "fp16_min_cosine": cosine,
            "fp16_allowed": cosine >= MIN_HALF_COSINE, "auto_precision": chosen}


def embed_rate(paths, config) -> float:
    from datasetequity.engines import embed_items
    from datasetequity.image_decode import DEFAULT_MAX_PIXELS
    from datasetequity.store import EmbeddingStore

    backend = config.create_backend()
    backend.embed(np.zeros((1, 3, backend.preprocess.size, backend.preprocess.size), np.float32))
    items = [(str(p), (p, None), f"gpu{i}") for i, p in enumerate(paths)]
    with tempfile.TemporaryDirectory() as tmp:
        store = EmbeddingStore(tmp, backend.model_id, backend.resolve_dim())
        start = time.perf_counter()
        embed_items(items, backend, store, config, max_pixels=DEFAULT_MAX_PIXELS, progress=False)
        synchronize(config.device)
        return len(paths) / (time.perf_counter() - start)


def _count(batch) -> int:
    return len(batch)


def decode_rate(paths, backend, workers: int, batch_size: int) -> float:
    """images/s of decoding and preprocessing alone, by the default's DataLoader workers."""
    from torch.utils.data import DataLoader

    from datasetequity.engines.decoding import DecodeItems
    from datasetequity.image_decode import DEFAULT_MAX_PIXELS

    items = [(str(p), (p, None), f"gpu{i}") for i, p in enumerate(paths)]
    loader = DataLoader(DecodeItems(items, backend.preprocess, DEFAULT_MAX_PIXELS, run_length=batch_size), batch_size=batch_size,
                        num_workers=workers, collate_fn=_count, prefetch_factor=4 if workers else None)
    start = time.perf_counter()
    decoded = sum(loader)
    return decoded / (time.perf_counter() - start)


def measure_end_to_end(label: str, device: str, paths, inference: dict, args) -> dict:
    from datasetequity.embed_config import EmbedConfig
    from datasetequity.engines.local import loader_workers

    model, options, _ = BACKENDS[label]
    model_options = {k: v for k, v in options.items() if k == "preset"}
    configs = {"previous": EmbedConfig(model=model, device=device, precision="fp32", workers=4, **model_options),
               "default": EmbedConfig(model=model, device=device, **model_options)}
    default = configs["default"]
    workers = loader_workers(len(paths), default.resolved_batch_size(), device)
    backend = default.create_backend()
    runs: dict[str, list] = {"previous": [], "default": [], "decode": []}
    embed_rate(paths[: 4 * default.resolved_batch_size()], default)  # warm-up
    for _ in range(args.repeats):  # side by side: each once per round
        runs["decode"].append(decode_rate(paths, backend, workers, default.resolved_batch_size()))
        for name, config in configs.items():
            runs[name].append(embed_rate(paths, config))
    med = {k: float(np.median(v)) for k, v in runs.items()}
    bound = min(med["decode"], inference[f"{backend.precision}_img_s"])
    return {"backend": label, "precision": backend.precision, "workers": workers, **med, "bound_img_s": bound,
            "default_over_bound": med["default"] / bound, "default_over_previous": med["default"] / med["previous"],
            "runs": runs}


def render(payload: dict) -> str:
    info = payload["settings"]
    md = (f"# Embedding on a GPU ({payload['gpu']})\n\n"
          f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}, {payload['machine']['cpu_count']} CPUs. "
          f"Inference: batch {info['batch_size']}, {info['rounds']} rounds after a warm-up; fp16 is float16 autocast, its "
          "cosine against fp32 is per real photo (the default's check needs >= 0.999). End to end: "
          f"{info['images']} 1280x720 JPEGs, medians of {info['repeats']} runs, side by side.\n\n")
    md += markdown_table(["backend", "fp32 img/s", "fp16 img/s", "fp16 / fp32", "fp16 min cosine", "auto picks"],
                         [[r["backend"], r["fp32_img_s"], r["fp16_img_s"], r["fp16_img_s"] / r["fp32_img_s"],
                           f"{r['fp16_min_cosine']:.6f}", r["auto_precision"]] for r in payload["inference"]])
    md += "\n## End to end\n\n" + markdown_table(
        ["backend", "precision", "decode workers", "previous default img/s", "default img/s", "default / previous",
         "decode ceiling img/s", "default / min(decode, inference)"],
        [[r["backend"], r["precision"], r["workers"], r["previous"], r["default"], r["default_over_previous"], r["decode"],
          r["default_over_bound"]] for r in payload["end_to_end"]])
    return md


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--dry-run", action="store_true", help="a few images on the CPU, printed, nothing written")
    args = parser.parse_args()
    import torch

    if args.dry_run:
        device, args.images, args.repeats, args.batch_size, args.rounds = "cpu", 24, 1, 4, 1
    elif torch.cuda.is_available():
        device = "cuda"
    else:
        sys.exit("gpu_throughput: this torch sees no CUDA device; nothing measured, nothing written "
                 "(--dry-run checks the script on the CPU)")
    labels = [label for label, (_, _, extra) in BACKENDS.items() if extra is None or importlib.util.find_spec(extra)]
    if args.dry_run:
        labels = labels[:1]
    inference = [measure_inference(label, device, args) for label in labels]
    with tempfile.TemporaryDirectory() as tmp:
        paths = make_folder(Path(tmp) / "jpeg", "jpeg", args.images)
        end_to_end = [measure_end_to_end(label, device, paths, next(r for r in inference if r["backend"] == label), args)
                      for label in END_TO_END if label in labels]
    payload = {"machine": machine(), "gpu": torch.cuda.get_device_name() if device == "cuda" else "CPU dry run",
               "settings": vars(args), "inference": inference, "end_to_end": end_to_end}
    markdown = render(payload)
    if args.dry_run:
        print(markdown)
        return
    for path in write_results("gpu_throughput", payload, markdown):
        print("wrote", path)


if __name__ == "__main__":
    main()
