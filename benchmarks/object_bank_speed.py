"""A KITTI-sized object bank, embedding included, on this machine.

Writes a KITTI layout of 7,481 training frames (1242x375 PNG, crops of six bundled photos)
whose ``label_2`` files hold about 40,000 boxes (Cars, Pedestrians, Cyclists, 16-200 px, plus
one DontCare line per frame), then times the command a user runs, in a fresh process:

    datasetequity analyze KITTI3D --dataset kitti --split-file all.txt --unit object --out RUN --no-report

with the shipped defaults (progress bar on stderr, summary on stdout) (EfficientNet-Lite0, ONNX Runtime, the default estimator, the
within-class likelihoods). Reports the wall time, the stage times the run records, the boxes
embedded per second, and a second run of the same command (which must embed nothing).

    python benchmarks/object_bank_speed.py [--frames 7481] [--boxes-per-frame 5.35] [--keep DIR]

Writes benchmarks/results/object_bank_speed.md and .json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, markdown_table, write_results  # noqa: E402

SIZES = [(1242, 375), (1241, 376), (1226, 370)]
CLASSES = (("Car", 0.75), ("Pedestrian", 0.17), ("Cyclist", 0.08))


def _write_frames(args) -> int:
    """Frames ``ids`` of the layout under ``root`` (one worker's share); returns the boxes written."""
    root, ids, mean_boxes, seed = args
    from PIL import Image
    from run import _photos

    photos = _photos()
    rng = np.random.default_rng(seed)
    boxes = 0
    for frame in ids:
        photo = photos[int(rng.integers(len(photos)))]
        h, w = photo.shape[:2]
        width, height = SIZES[int(frame) % 3]
        ch = int(h * rng.uniform(0.3, 0.6))
        cw = min(w, int(ch * width / height))
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        image = Image.fromarray((photo[top:top + ch, left:left + cw] * 255).astype(np.uint8)).resize((width, height))
        image.save(root / "training" / "image_2" / f"{frame}.png", compress_level=1)
        lines = []
        for _ in range(int(rng.poisson(mean_boxes - 1)) + 1):
            name = CLASSES[int(rng.choice(3, p=[p for _, p in CLASSES]))][0]
            bw = float(rng.uniform(16, 200))
            bh = float(min(height - 1, bw * rng.uniform(0.6, 2.5)))
            x1, y1 = float(rng.uniform(0, width - bw)), float(rng.uniform(0, height - bh))
            lines.append(f"{name} {rng.uniform(0, 0.8):.2f} {int(rng.integers(0, 3))} -1.58 {x1:.2f} {y1:.2f} {x1 + bw:.2f} "
                         f"{y1 + bh:.2f} 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59")
        boxes += len(lines)
        lines.insert(int(rng.integers(0, len(lines) + 1)), "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10")
        (root / "training" / "label_2" / f"{frame}.txt").write_text("\n".join(lines) + "\n")
    return boxes


def write_kitti(root: Path, frames: int, mean_boxes: float) -> tuple[Path, int]:
    kitti = root / "KITTI3D"
    for sub in ("image_2", "label_2"):
        (kitti / "training" / sub).mkdir(parents=True, exist_ok=True)
    ids = [f"{k:06d}" for k in range(frames)]
    (kitti / "all.txt").write_text("\n".join(ids) + "\n")
    workers = os.cpu_count() or 1
    chunks = [(kitti, ids[w::workers], mean_boxes, w) for w in range(workers)]
    with ProcessPoolExecutor(workers) as pool:
        boxes = sum(pool.map(_write_frames, chunks))
    return kitti, boxes


def run_analyze(kitti: Path, out: Path) -> tuple[float, dict]:
    command = [sys.executable, "-c", "import sys; from datasetequity.cli import main; sys.exit(main(sys.argv[1:]))",
               "analyze", str(kitti), "--dataset", "kitti", "--split-file", str(kitti / "all.txt"), "--unit", "object",
               "--out", str(out), "--no-report"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"analyze failed ({done.returncode}): {done.stderr[-3000:]}")
    meta = json.loads((out / "bank.json").read_text())
    # The summary's "time per stage  ingest 1.2s, embed ..." line: the stage times the run recorded.
    line = next((l for l in done.stdout.splitlines() if l.startswith("time per stage")), "")
    meta["timings"] = {part.split()[0]: float(part.split()[1].rstrip("s")) for part in line[len("time per stage"):].split(",") if part.strip()}
    return seconds, meta


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=7481)
    parser.add_argument("--boxes-per-frame", type=float, default=5.35)
    parser.add_argument("--keep", type=Path, default=None, help="build the layout here and keep it")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        start = time.perf_counter()
        kitti, boxes = write_kitti(root, args.frames, args.boxes_per_frame)
        build = time.perf_counter() - start
        print(f"wrote {args.frames} frames, {boxes} boxes in {build:.0f} s", flush=True)
        out = root / "run"
        seconds, meta = run_analyze(kitti, out)
        again, _ = run_analyze(kitti, out)
        import pandas as pd

        bank = pd.read_parquet(out / "bank.parquet", columns=["sample_id", "class"])
        errors = pd.read_csv(out / "errors.csv") if (out / "errors.csv").exists() else pd.DataFrame()
        timings = meta.get("timings") or {}
    counts = bank["class"].value_counts().to_dict()
    payload = {"machine": machine(), "frames": args.frames, "boxes": boxes, "bank_rows": len(bank), "refused": len(errors),
               "classes": counts, "seconds": seconds, "rerun_seconds": again, "layout_seconds": build, "timings": timings,
               "objects_record": meta.get("objects"), "parameters": meta.get("parameters")}
    verdict = (f"{boxes:,} boxes in {args.frames:,} frames: the object bank took **{seconds / 60:.1f} min** "
               f"({len(bank) / seconds:.0f} boxes/s, embedding included; target 15 min); {len(bank):,} rows, "
               f"{len(errors)} boxes refused with their reason (under the minimum size); the same command again: {again:.0f} s.")
    rows = [[name, f"{value:.1f}"] for name, value in timings.items()] if timings else [["(not recorded)", "-"]]
    markdown = (
        "# A KITTI-sized object bank on this machine\n\n"
        f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}, {payload['machine']['cpu_count']} cores.\n\n"
        f"{verdict}\n\nClasses: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()) + ".\n\n"
        "Stage times the run recorded (s):\n\n" + markdown_table(["stage", "seconds"], rows)
    )
    json_path, md_path = write_results("object_bank_speed", payload, markdown)
    print(verdict)
    print(f"wrote {md_path} and {json_path}")


if __name__ == "__main__":
    main()
