"""Two embed runs at once on one machine: does each slow in proportion, or collapse?

A shared machine runs more than one job. This runs the default command a user types,
``datasetequity embed FOLDER --out DIR``, on a folder of 1280x720 JPEGs (BDD100K-like, made from
the bundled photos as in embedding_throughput.py): once alone, then two at once into separate
output folders, each a fresh process (model load and all). The target (the embedding-throughput
issue): each of the two finishes within 2.5x the time one takes alone; 2x is what sharing the
cores fairly costs. Medians of --repeats rounds; the alone and together runs alternate within a
round so drift hits both.

    python benchmarks/embed_contention.py [--images 300] [--repeats 3]

Writes benchmarks/results/embed_contention.md and .json.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402
from embedding_throughput import make_folder  # noqa: E402

TARGET = 2.5


RUNTIME: list[str] = []  # --runtime onnx adds its flag to every embed command


def _command(folder: Path, out: Path) -> list[str]:
    """The console script beside this Python (the venv's), as a user runs it."""
    script = Path(sys.executable).parent / "datasetequity"
    if not script.is_file():
        found = shutil.which("datasetequity")
        if found is None:
            raise SystemExit("datasetequity is not installed in this environment (pip install -e .)")
        script = Path(found)
    return [str(script), "embed", str(folder), "--out", str(out), "--quiet", *RUNTIME]


def _run_together(folder: Path, outs: list[Path], env: dict | None = None) -> list[float]:
    """Wall seconds of each of len(outs) embed processes started at the same moment."""
    for out in outs:
        shutil.rmtree(out, ignore_errors=True)
    started = time.perf_counter()
    processes = [subprocess.Popen(_command(folder, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
                 for out in outs]
    finished = [0.0] * len(outs)
    pending = set(range(len(outs)))
    while pending:
        for i in list(pending):
            if processes[i].poll() is not None:
                finished[i] = time.perf_counter() - started
                pending.discard(i)
        time.sleep(0.02)
    for process in processes:
        if process.returncode != 0:
            raise RuntimeError(f"embed failed ({process.returncode}): {process.stderr.read()[-2000:]}")
    return finished


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-spinning", dest="spinning", action="store_false",
                        help="leave out the same runs with OMP_WAIT_POLICY=ACTIVE (threads that spin while they wait)")
    parser.add_argument("--runtime", choices=("torch", "onnx"), default=None, help="embed's --runtime (default: embed's own)")
    parser.add_argument("--name", default="embed_contention", help="results file name (default: %(default)s)")
    args = parser.parse_args()
    if args.runtime:
        RUNTIME.extend(["--runtime", args.runtime])
    work = Path(tempfile.mkdtemp(prefix="contention-"))
    try:
        folder = work / "images"
        make_folder(folder, "jpeg", args.images)
        _run_together(folder, [work / "warm"])  # first run pays the page cache and bytecode; not counted
        shipped = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        spinning = {**shipped, "OMP_WAIT_POLICY": "ACTIVE"}
        alone, together, spin_alone, spin_together = [], [], [], []
        for _ in range(args.repeats):
            alone += _run_together(folder, [work / "alone"], shipped)
            together.append(_run_together(folder, [work / "a", work / "b"], shipped))
            if args.spinning:
                spin_alone += _run_together(folder, [work / "alone"], spinning)
                spin_together.append(_run_together(folder, [work / "a", work / "b"], spinning))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    alone_s = float(np.median(alone))
    slower = [max(pair) for pair in together]
    ratio = float(np.median(slower)) / alone_s
    rows = [["one embed alone", f"{alone_s:.1f}", f"{args.images / alone_s:.1f}", "1.00", "-"],
            ["two at once: the slower of the two", f"{np.median(slower):.1f}", f"{args.images / np.median(slower):.1f}", f"{ratio:.2f}",
             "met" if ratio <= TARGET else f"missed by {ratio - TARGET:.2f}"],
            ["two at once: the faster of the two", f"{np.median([min(p) for p in together]):.1f}", "-",
             f"{np.median([min(p) for p in together]) / alone_s:.2f}", "-"]]
    if spin_alone:
        spin_s, spin_slower = float(np.median(spin_alone)), float(np.median([max(p) for p in spin_together]))
        rows += [["OMP_WAIT_POLICY=ACTIVE: one alone", f"{spin_s:.1f}", f"{args.images / spin_s:.1f}", f"{spin_s / alone_s:.2f}", "-"],
                 ["OMP_WAIT_POLICY=ACTIVE: two at once, the slower", f"{spin_slower:.1f}", f"{args.images / spin_slower:.1f}",
                  f"{spin_slower / spin_s:.2f} (of its own alone)", "met" if spin_slower / spin_s <= TARGET else "missed"]]
    info = machine()
    command = "python benchmarks/embed_contention.py " + " ".join(sys.argv[1:])
    text = "\n".join([
        "# Two embed runs at once", "",
        f"Command: `{command.strip()}` on {info['date']}, {info['cpu_count']} cores ({os.cpu_count()} seen by Python); "
        f"datasetequity {info['versions']['datasetequity']}, torch {info['versions'].get('torch', '-')}.", "",
        f"`datasetequity embed FOLDER --out DIR --quiet{' --runtime ' + args.runtime if args.runtime else ''}` on {args.images} JPEGs of 1280x720, each run a fresh process (import, model "
        f"load, decode, inference, store), medians of {args.repeats} rounds. Target: each of two runs at once within {TARGET}x of one "
        f"alone (2x is a fair share of the cores). The shipped runs leave OMP_WAIT_POLICY unset, so datasetequity sets it to "
        f"PASSIVE (waiting OpenMP threads sleep); the ACTIVE rows make them spin, as torch's threads did before.", "",
        markdown_table(["run", "wall s", "images/s", "× alone", f"target ≤ {TARGET}×"], rows), "",
        "Every round (alone s; together s): " + "; ".join(f"{a:.1f}; {t[0]:.1f}, {t[1]:.1f}" for a, t in zip(alone, together)),
        *([""] + ["ACTIVE rounds: " + "; ".join(f"{a:.1f}; {t[0]:.1f}, {t[1]:.1f}" for a, t in zip(spin_alone, spin_together))]
          if spin_alone else []), ""])
    write_results(args.name, {"runtime": args.runtime, "machine": info, "images": args.images, "repeats": args.repeats, "alone_s": alone,
                                       "together_s": together, "ratio": ratio, "target": TARGET,
                                       "active_alone_s": spin_alone, "active_together_s": spin_together}, text)
    print(text)


if __name__ == "__main__":
    main()
