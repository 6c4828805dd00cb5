"""Nearest-neighbour libraries for the density likelihoods: speed and recall, side by side.

Every sample's k nearest neighbours (all-kNN, the query set is the data itself) in a
50-dimensional space like the pipeline's PCA output: planted Gaussian clusters with
Pareto-distributed sizes. Recall@k is measured against the exact neighbours (faiss's flat
index, brute force). Each library runs in a fresh process, single-threaded settings left at
the library's defaults for 2 cores, medians of --repeats runs.

    python benchmarks/knn_backends.py [--sizes 20000 100000] [--k 30] [--repeats 3]

Writes benchmarks/results/knn_backends.md and .json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_results  # noqa: E402

METHODS = ("sklearn", "faiss-flat", "faiss-hnsw", "hnswlib", "pynndescent")


def planted(n: int, dims: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sizes = np.maximum(5, (rng.pareto(1.2, 40) + 1) * 50).astype(int)
    sizes = np.round(sizes / sizes.sum() * n).astype(int)
    sizes[0] += n - sizes.sum()
    centres = rng.normal(scale=6.0, size=(len(sizes), dims))
    scales = rng.uniform(0.5, 2.0, size=len(sizes))
    return np.vstack([c + s * rng.normal(size=(m, dims)) for c, s, m in zip(centres, scales, sizes)]).astype(np.float32)


def run(method: str, X: np.ndarray, k: int) -> np.ndarray:
    if method == "sklearn":
        from sklearn.neighbors import NearestNeighbors

        return NearestNeighbors(n_neighbors=k + 1, n_jobs=-1).fit(X).kneighbors(X)[1]
    if method.startswith("faiss"):
        import faiss

        index = faiss.IndexFlatL2(X.shape[1]) if method == "faiss-flat" else faiss.IndexHNSWFlat(X.shape[1], 32)
        if method == "faiss-hnsw":
            index.hnsw.efConstruction = 80
            index.hnsw.efSearch = max(64, 2 * k)
        index.add(X)
        return index.search(X, k + 1)[1]
    if method == "hnswlib":
        import hnswlib

        index = hnswlib.Index(space="l2", dim=X.shape[1])
        index.init_index(max_elements=len(X), M=16, ef_construction=100, random_seed=0)
        index.add_items(X)
        index.set_ef(max(64, 2 * k))
        return index.knn_query(X, k=k + 1)[0]
    if method == "pynndescent":
        import pynndescent

        return pynndescent.NNDescent(X, n_neighbors=k + 1, random_state=0, n_jobs=-1).neighbor_graph[0]
    raise ValueError(method)


def child(method: str, n: int, k: int) -> None:
    X = planted(n)
    start = time.perf_counter()
    neighbours = run(method, X, k)
    seconds = time.perf_counter() - start
    np.save(f"/tmp/knn-{method}-{n}.npy", neighbours[:, 1:].astype(np.int64))
    print(json.dumps({"seconds": seconds}))


def recall(found: np.ndarray, exact: np.ndarray) -> float:
    hits = sum(len(set(a) & set(b)) for a, b in zip(found.tolist(), exact.tolist()))
    return hits / exact.size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[20000, 100000])
    parser.add_argument("--k", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), int(args.child[2]))
        return
    rows = []
    for n in args.sizes:
        times: dict[str, list[float]] = {m: [] for m in METHODS}
        for _ in range(args.repeats):
            for method in METHODS:  # side by side: every method once per round
                out = subprocess.run([sys.executable, __file__, "--child", method, str(n), str(args.k)],
                                     capture_output=True, text=True, check=True)
                times[method].append(json.loads(out.stdout.strip().splitlines()[-1])["seconds"])
        exact = np.load(f"/tmp/knn-faiss-flat-{n}.npy")
        for method in METHODS:
            found = np.load(f"/tmp/knn-{method}-{n}.npy")
            median = float(np.median(times[method]))
            rows.append({"n": n, "k": args.k, "method": method, "seconds_median": median, "seconds": times[method],
                         "recall": recall(found, exact)})
            print(rows[-1], flush=True)
    lines = [
        "# Nearest-neighbour libraries for the density likelihoods",
        "",
        f"Command: `python benchmarks/knn_backends.py --sizes {' '.join(map(str, args.sizes))} --k {args.k} --repeats {args.repeats}`. "
        "All-kNN of planted Gaussian clusters (Pareto sizes) in 50 dimensions, each run a fresh process, every method once per "
        "round (side by side), medians of the rounds. Recall@k against faiss's exact flat index.",
        "",
        "| N | k | method | seconds (median) | recall@k | speed vs scikit-learn |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        base = next(r["seconds_median"] for r in rows if r["n"] == row["n"] and r["method"] == "sklearn")
        lines.append(f"| {row['n']:,} | {row['k']} | {row['method']} | {row['seconds_median']:.2f} | {row['recall']:.4f} | "
                     f"{base / row['seconds_median']:.1f}x |")
    write_results("knn_backends", {"machine": machine(), "rows": rows}, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
