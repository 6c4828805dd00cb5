"""HDBSCAN on 3-D points: fast_hdbscan (as cluster_points calls it) against scikit-learn.

3-D Gaussian blobs (the shape of t-SNE output), the pipeline's defaults (min_samples 5,
min_cluster_size 5). Medians of 3 runs each, measured alternately in one process; ARI of
fast_hdbscan's labels against scikit-learn's.
Run: python benchmarks/hdbscan_speed.py   (about 3 minutes on 2 cores)
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

from sklearn.datasets import make_blobs
from sklearn.metrics import adjusted_rand_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402

from datasetequity.clustering import cluster_points  # noqa: E402

SIZES, RUNS = (20_000, 50_000), 3


def main() -> None:
    rows, raw = [], []
    cluster_points(make_blobs(500, n_features=3, random_state=0)[0], method="hdbscan", hdbscan_backend="fast_hdbscan")  # JIT
    for n in SIZES:
        points, _ = make_blobs(n, centers=30, n_features=3, cluster_std=1.5, random_state=0)
        seconds = {"sklearn": [], "fast_hdbscan": []}
        labels = {}
        for _ in range(RUNS):
            for backend in seconds:
                start = time.perf_counter()
                labels[backend] = cluster_points(points, method="hdbscan", hdbscan_backend=backend).labels
                seconds[backend].append(time.perf_counter() - start)
        ari = float(adjusted_rand_score(labels["sklearn"], labels["fast_hdbscan"]))
        slow, fast = statistics.median(seconds["sklearn"]), statistics.median(seconds["fast_hdbscan"])
        rows.append([f"{n:,}", round(slow, 2), round(fast, 2), f"{slow / fast:.1f}x", round(ari, 5)])
        raw.append({"n": n, "seconds": seconds, "ari": ari})
        print(rows[-1], flush=True)
    md = ("# HDBSCAN on 3-D points: scikit-learn vs fast_hdbscan\n\n"
          f"`benchmarks/hdbscan_speed.py`: 3-D blobs (30 centres), min_samples 5, medians of {RUNS} runs, alternating.\n\n"
          + markdown_table(["N", "scikit-learn s", "fast_hdbscan s", "speed-up", "ARI (same clusters = 1)"], rows)
          + f"\nMachine: {machine()['cpu_count']} cores; versions in hdbscan_speed.json.\n")
    write_results("hdbscan_speed", {"machine": machine(), "runs": raw}, md)
    print(md)


if __name__ == "__main__":
    main()
