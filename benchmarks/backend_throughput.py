"""What each embedding backend costs on this machine: images per second and peak memory.

Every backend embeds the same preprocessed real photos (scikit-learn's and scikit-image's
bundled ones, cycled) in batches of 8, inference only (decoding is the same for all and is
measured in embedding_throughput.md), each in a fresh process so that peak RSS is its own;
every backend once per round, side by side, medians of --repeats rounds; every backend on both
runtimes, eager PyTorch and ONNX Runtime (the graph exported before the timing), with its cosine
to eager PyTorch per image. Weights are random, saved to a local checkpoint and loaded through the
backend's own code (what it costs does not depend on the values). Run it with the second environment's Python (.ci/vision-env), where
every backend imports:

    .venv-vision/bin/python benchmarks/backend_throughput.py [--images 32] [--repeats 3]

Writes benchmarks/results/backend_throughput.md and .json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_results  # noqa: E402

BACKENDS = [
    ("efficientnet-lite0", {}),
    ("resnet101", {"preset": "imagenet"}),
    ("resnet101", {"preset": "authors"}),
    ("clip-vit-b32", {}),
    ("timm:resnet50", {}),
    ("dinov2-small", {}),
]


def _checkpoint(model: str, folder: Path) -> str | None:
    import torch

    torch.manual_seed(0)
    if model == "efficientnet-lite0":
        return None  # the bundled weights
    path = folder / f"{model.replace(':', '_')}.pth"
    if model == "resnet101":
        from datasetequity.embedding.resnet import _build_network

        torch.save(_build_network().state_dict(), path)
    elif model.startswith("clip"):
        import open_clip

        torch.save(open_clip.create_model("ViT-B-32", pretrained=None).state_dict(), path)
    else:
        import timm

        name = "vit_small_patch14_dinov2.lvd142m" if model == "dinov2-small" else model.split(":")[1]
        torch.save(timm.create_model(name, pretrained=False, num_classes=0).state_dict(), path)
    return str(path)


def child(model: str, options: dict, images: int, runtime: str) -> None:
    import resource

    import numpy as np
    import torch
    from PIL import Image
    from skimage import data
    from sklearn.datasets import load_sample_image

    from datasetequity.embed_config import EmbedConfig

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = _checkpoint(model, Path(tmp))
        backend = EmbedConfig(model=model, checkpoint=checkpoint, runtime=runtime, **options).create_backend()
        photos = [load_sample_image("china.jpg"), load_sample_image("flower.jpg"), data.astronaut(), data.coffee()]
        batch = np.stack([backend.preprocess(Image.fromarray(np.asarray(photos[k % 4])[..., :3])) for k in range(images)])
        first = backend.embed(batch[:8])  # build (and export) and warm up
        start = time.perf_counter()
        for begin in range(0, images, 8):
            backend.embed(batch[begin:begin + 8])
        seconds = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        cosine = 1.0
        if runtime == "onnx":
            from datasetequity.embedding.agreement import cosines

            eager = EmbedConfig(model=model, checkpoint=checkpoint, runtime="torch", **options).create_backend()
            cosine = float(cosines(eager.embed(batch[:8]), first).min())
    print(json.dumps({"images_per_second": images / seconds, "peak_rss_mb": peak, "input": backend.preprocess.size,
                      "dim": backend.resolve_dim(), "min_cosine_to_torch": cosine}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", default=None, help="comma-separated backends to run (default: all; the default install "
                        "runs efficientnet-lite0,resnet101)")
    parser.add_argument("--name", default="backend_throughput", help="results file name (default: %(default)s)")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], json.loads(args.child[1]), int(args.child[2]), args.child[3])
        return
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.repeats):
        for model, options in [b for b in BACKENDS if not args.only or b[0] in args.only.split(",")]:  # side by side: every
            # backend and runtime once per round
            label = model + (f" --preset {options['preset']}" if "preset" in options else "")
            for runtime in RUNTIMES:
                done = subprocess.run([sys.executable, __file__, "--child", model, json.dumps(options), str(args.images), runtime],
                                      capture_output=True, text=True)
                if done.returncode != 0:
                    raise SystemExit(f"{label} ({runtime}) failed: {done.stderr[-2000:]}")
                runs.setdefault((label, runtime), []).append(json.loads(done.stdout.strip().splitlines()[-1]))
                print(label, runtime, runs[label, runtime][-1], flush=True)
    write_results(args.name, {"machine": machine(), "rows": summarise(runs)}, render(summarise(runs), args))


RUNTIMES = ("torch", "onnx")


def summarise(runs: dict) -> list[dict]:
    import numpy as np

    def median(results, key):
        return float(np.median([r[key] for r in results]))

    base = median(runs["efficientnet-lite0", "torch"], "images_per_second")
    rows = []
    for (label, runtime), results in runs.items():
        speed = median(results, "images_per_second")
        eager = median(runs[label, "torch"], "images_per_second")
        rows.append({"backend": label, "runtime": runtime, "input": results[0]["input"], "dim": results[0]["dim"],
                     "images_per_second": speed, "vs_eager": speed / eager, "vs_default_eager": speed / base,
                     "min_cosine_to_torch": min(r["min_cosine_to_torch"] for r in results),
                     "peak_rss_mb": median(results, "peak_rss_mb"), "runs": results})
    return rows


def render(rows: list[dict], args) -> str:
    lines = ["# Embedding backends: speed and memory (inference only, 2 threads)", "",
             f"Command: `{' '.join([Path(sys.executable).name, *sys.argv])}`. {args.images} preprocessed real photos per run in "
             f"batches of 8, each backend and runtime in a fresh process, every one once per round, medians of {args.repeats} "
             "rounds; random weights loaded from a local checkpoint through each backend's own code. *onnx*: ONNX Runtime on "
             "the graph exported (and checked) before the timing; its cosine to eager PyTorch is the lowest per image over the "
             "rounds.", "",
             "| backend | runtime | input px | dim | images/s | onnx / torch | vs efficientnet-lite0 (torch) | min cosine to torch | "
             "peak RSS MB |", "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['backend']} | {row['runtime']} | {row['input']} | {row['dim']} | {row['images_per_second']:.1f} | "
                     f"{row['vs_eager']:.2f}x | {row['vs_default_eager']:.2f}x | {row['min_cosine_to_torch']:.6f} | "
                     f"{row['peak_rss_mb']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
