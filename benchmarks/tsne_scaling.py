"""Cost of a bank (PCA, projection, DBSCAN, likelihood) versus N for every projection method.

Data: planted clusters in 1280-d (30 Gaussian clusters, Zipf sizes, the shape of real
embeddings' heavy-tailed appearance groups). Each (method, N, run) is a fresh subprocess so
that its peak RSS (ru_maxrss) is its own; wall time covers DatasetEquity.fit (PCA, t-SNE,
DBSCAN with the default automatic eps, likelihoods), not the data generation.
Quality: ARI of the cluster ids (noise as singletons) against the planted labels, and the
mean absolute error of the likelihoods against the planted ones (|C| / max |C|). Every method
runs with ``likelihood="cluster"``: the t-SNE makes the cluster likelihood, and its landmark
count (5,000) and Barnes-Hut angle (0.5) are that setting's.

Methods that would run past --budget at an N are not run; their row says so and gives
the N log N extrapolation from the largest N they ran at.

Run: python benchmarks/tsne_scaling.py            (about an hour on 2 cores)
     python benchmarks/tsne_scaling.py --quick    (10k and 20k only, one run)
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from datasetequity.projection import DEFAULT_MAX_SAMPLES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import likelihood_errors, machine, markdown_table, write_results  # noqa: E402

SIZES = (10_000, 20_000, 50_000, 100_000, 200_000)
DIM, N_CLUSTERS = 1280, 30
# name -> DatasetEquity settings
METHODS = {
    "tsne3d, openTSNE BH, landmarks (default)": {"projection": "tsne3d", "tsne_backend": "opentsne"},
    "tsne3d, openTSNE BH, all points": {"projection": "tsne3d", "tsne_backend": "opentsne", "tsne_max_samples": 0},
    # the authors' embeddings went into PCA as they were (as in bank_speed.py): no normalisation
    "tsne3d, scikit-learn (the authors')": {"projection": "tsne3d", "tsne_backend": "sklearn", "tsne_max_samples": 0,
                                            "normalize_embeddings": False},
    "tsne2d, openTSNE FFT, all points": {"projection": "tsne2d", "tsne_backend": "opentsne", "tsne_max_samples": 0},
    "pca (3 components)": {"projection": "pca"},
}
CORE_METHODS = list(METHODS)
# --landmarks sweep: the default method with fewer t-SNE landmarks (run only when asked)
LANDMARK_COUNTS = (2_500, 10_000)  # the default is 5,000
for _count in LANDMARK_COUNTS:
    METHODS[f"tsne3d, openTSNE BH, {_count:,} landmarks"] = {
        "projection": "tsne3d", "tsne_backend": "opentsne", "tsne_max_samples": _count}
RARE_CLUSTERS = 10  # the rarest planted clusters, whose likelihood the method exists to get right


DEFAULT, ALL_POINTS = "tsne3d, openTSNE BH, landmarks (default)", "tsne3d, openTSNE BH, all points"
SKLEARN = "tsne3d, scikit-learn (the authors')"


def planted(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points in 30 Gaussian clusters with Zipf(1.1) sizes in 1280-d, float32."""
    rng = np.random.default_rng(seed)
    share = 1.0 / np.arange(1, N_CLUSTERS + 1) ** 1.1
    labels = rng.choice(N_CLUSTERS, size=n, p=share / share.sum())
    centres = rng.standard_normal((N_CLUSTERS, DIM), dtype=np.float32) * 0.35
    points = rng.standard_normal((n, DIM), dtype=np.float32)
    points += centres[labels]
    return points, labels


def one_run(method: str, n: int, seed: int) -> dict:
    """Run in a child process: build the bank, report time, RSS and quality."""
    from sklearn.metrics import adjusted_rand_score

    from datasetequity import DatasetEquity

    points, labels = planted(n, seed)
    start = time.perf_counter()
    # The projection's job here is the paper's cluster likelihood: ask for it (the shipped default
    # likelihood never reads the t-SNE, and would take 1,000 picture landmarks instead of 5,000).
    model = DatasetEquity(seed=seed, likelihood="cluster", **METHODS[method]).fit(points)
    seconds = time.perf_counter() - start
    mae, rare_mae, _ = likelihood_errors(model.likelihoods_["cluster"], labels, RARE_CLUSTERS)
    return {
        "method": method, "n": n, "seed": seed, "seconds": seconds,
        "timings": {k: round(v, 2) for k, v in model.timings_.items()},
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        "ari": float(adjusted_rand_score(labels, model.cluster_id_)),
        "likelihood_mae": mae,
        "rare_likelihood_mae": rare_mae,
        "n_clusters": int(model.n_clusters_), "eps": model.eps_,
        "params": {k: v for k, v in model.params_.items() if isinstance(v, (int, float, str))},
    }


def child(method: str, n: int, seed: int, timeout: float) -> dict:
    command = [sys.executable, __file__, "--child", json.dumps([method, n, seed])]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"method": method, "n": n, "seed": seed, "error": f"over the {timeout:.0f} s budget"}
    if done.returncode != 0:
        return {"method": method, "n": n, "seed": seed, "error": done.stderr.strip().splitlines()[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def extrapolate(seconds: float, n_from: int, n_to: int) -> float:
    return seconds * (n_to * math.log(n_to)) / (n_from * math.log(n_from))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10k and 20k only, one run each")
    parser.add_argument("--runs", type=int, default=3, help="runs at N <= --repeat-below (default 3)")
    parser.add_argument("--repeat-below", type=int, default=10_000, help="repeat runs only up to this N (default 10000)")
    parser.add_argument("--budget", type=float, default=900.0, help="skip a run predicted longer than this (s)")
    parser.add_argument("--methods", nargs="*", default=CORE_METHODS, help="subset of the method names")
    parser.add_argument("--once", nargs="*", default=[], help="methods to run once at every N (the slow references)")
    parser.add_argument("--landmarks", action="store_true",
                        help=f"also run the default with {', '.join(f'{c:,}' for c in LANDMARK_COUNTS)} landmarks")
    parser.add_argument("--sizes", type=int, nargs="*", default=None, help="run only these N (default: all)")
    parser.add_argument("--merge", action="store_true",
                        help="replace the runs of these methods and sizes in the existing results file, keep the others")
    parser.add_argument("--note", action="append", default=[],
                        help="a sentence to keep with the results (e.g. that the machine was shared); repeatable")
    parser.add_argument("--rewrite", action="store_true", help="rewrite the Markdown from the JSON without running")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        method, n, seed = json.loads(args.child)
        print(json.dumps(one_run(method, n, seed)))
        return
    results = Path(__file__).resolve().parent / "results" / "tsne_scaling.json"
    if args.rewrite:
        stored = json.loads(results.read_text())
        args.notes = stored.get("notes", []) + args.note
        write(stored["runs"], args)
        return
    args.notes = (json.loads(results.read_text()).get("notes", []) if args.merge else []) + args.note
    sizes = args.sizes or (SIZES[:2] if args.quick else SIZES)
    if args.landmarks:
        args.methods = args.methods + [m for m in METHODS if m not in CORE_METHODS and m not in args.methods]
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown method {unknown[0]!r}; known: {', '.join(METHODS)}")
    runs: list[dict] = []
    largest: dict[str, tuple[int, float]] = {}
    kept: list[dict] = []
    if args.merge:
        previous = json.loads(results.read_text())["runs"]
        kept = [r for r in previous if not (r["n"] in sizes and r["method"] in args.methods)]
    for n in sizes:
        for method in args.methods:
            count = METHODS[method].get("tsne_max_samples")
            if method not in CORE_METHODS and count >= n:
                continue  # as many landmarks as points: the all-points run
            if method == ALL_POINTS and n <= DEFAULT_MAX_SAMPLES:
                same = [dict(r, method=ALL_POINTS, same_as_default=True) for r in runs if r["n"] == n and r["method"] == DEFAULT]
                if same:  # at this N the default embeds every point: the same computation
                    runs.extend(same)
                    largest[method] = largest[DEFAULT]
                    continue
            if method in largest:
                predicted = extrapolate(largest[method][1], largest[method][0], n)
                if predicted > args.budget:
                    runs.append({"method": method, "n": n, "skipped": f"not run: about {predicted:.0f} s by N log N from "
                                                                     f"{largest[method][0]:,} points"})
                    print(runs[-1], flush=True)
                    continue
            repeats = 1 if args.quick or n > args.repeat_below or method in args.once else args.runs
            done = [dict(child(method, n, seed, args.budget * 1.5), **({"rerun": True} if args.merge else {}))
                    for seed in range(repeats)]
            for d in done:
                print({k: d.get(k) for k in ("method", "n", "seed", "seconds", "peak_rss_gb", "ari", "error")}, flush=True)
            ok = [d for d in done if "error" not in d]
            runs.extend(done)
            if ok:
                largest[method] = (n, statistics.median(d["seconds"] for d in ok))
            else:
                largest[method] = (n, float("inf"))
        write(kept + runs, args)  # after every size, so that a stopped run keeps what it measured


def write(runs: list[dict], args) -> None:
    rows = []
    # Methods no longer runnable as they were measured (older defaults) follow the current ones.
    archived = sorted({r["method"] for r in runs if r["method"] not in METHODS})
    for method in [m for m in METHODS if any(r["method"] == m for r in runs)] + archived:
        for n in sorted({r["n"] for r in runs}):
            mine = [r for r in runs if r["method"] == method and r["n"] == n]
            ok = [r for r in mine if "seconds" in r]
            rare = [r["rare_likelihood_mae"] for r in ok if "rare_likelihood_mae" in r]
            if ok:
                rows.append([method, f"{n:,}", len(ok), round(statistics.median(r["seconds"] for r in ok), 1),
                             round(max(r["peak_rss_gb"] for r in ok), 2), round(statistics.median(r["ari"] for r in ok), 3),
                             round(statistics.median(r["likelihood_mae"] for r in ok), 3),
                             round(statistics.median(rare), 3) if rare else "not recorded"])
            elif mine:
                rows.append([method, f"{n:,}", 0, mine[0].get("skipped") or mine[0].get("error"), "", "", "", ""])

    def median_of(method, n, key="seconds"):
        ok = [r[key] for r in runs if r["method"] == method and r["n"] == n and "seconds" in r]
        return statistics.median(ok) if ok else None

    ours = [DEFAULT, ALL_POINTS] + [m for m in METHODS if m not in CORE_METHODS and any(r["method"] == m for r in runs)]
    ratios = []
    for n in sorted({r["n"] for r in runs}):
        base, base_ari = median_of(SKLEARN, n), median_of(SKLEARN, n, "ari")
        if not base:
            continue
        cells = []
        for method in ours:
            seconds, ari = median_of(method, n), median_of(method, n, "ari")
            cells.append(f"{base / seconds:.1f}x, ARI {ari - base_ari:+.3f}" if seconds else "")
        ratios.append([f"{n:,}", f"{base:.1f} s, ARI {base_ari:.3f}"] + cells)
    speedups = [[f"{n:,}", f"{median_of(ALL_POINTS, n) / median_of(DEFAULT, n):.1f}x"]
                for n in sorted({r["n"] for r in runs}) if median_of(ALL_POINTS, n) and median_of(DEFAULT, n)]
    reruns = sorted({r["n"] for r in runs if r.get("rerun")})
    md = (
        "# Bank cost versus N, by projection method\n\n"
        f"`benchmarks/tsne_scaling.py`: planted clusters ({N_CLUSTERS} Gaussian clusters, Zipf sizes, {DIM}-d float32),"
        " DatasetEquity.fit (PCA to 50, projection, DBSCAN with automatic eps, likelihoods), each run a fresh process."
        " Medians over the runs counted in the runs column (seeds 0, 1, ...; the slow methods ran once at"
        " large N). ARI: cluster ids (noise as singletons) vs planted labels. Likelihood MAE:"
        f" mean |L - planted L|; rare: the same over the samples of the {RARE_CLUSTERS} smallest planted clusters"
        f" (the samples the method exists to up-weight). Up to {DEFAULT_MAX_SAMPLES:,} points the default embeds"
        " every point, so its runs are also the all-points rows there.\n\n"
        + markdown_table(["method", "N", "runs", "seconds", "peak RSS GB", "ARI", "likelihood MAE", "rare MAE"], rows)
        + ("\nRows in [brackets] were measured with earlier defaults and are kept for comparison: dof 1 is openTSNE's"
           " Cauchy kernel (now dof 2, scikit-learn's choice in 3-D); 'DBSCAN on placed points too' is landmark t-SNE"
           " before clustering moved to the landmarks alone (the others now take their nearest landmarks' majority"
           " label).\n" if archived else "")
        + "\n## Against scikit-learn 3-D t-SNE + DBSCAN (the authors' method)\n\n"
        "Speed-up (scikit-learn seconds / ours) and ARI difference (ours - scikit-learn), medians, same N.\n\n"
        + markdown_table(["N", "scikit-learn"] + ours, ratios)
        + "\n## Landmarks (the default) vs openTSNE BH on all points\n\n"
        + markdown_table(["N", "speed-up"], speedups)
        + (f"\nRows at N = {', '.join(f'{n:,}' for n in reruns)} were rerun on their own with --merge (see the json)."
           if reruns else "")
        + "".join(f"\n{note}\n" for note in args.notes)
        + f"\nMachine: {machine()['cpu_count']} cores; versions in tsne_scaling.json.\n"
    )
    write_results("tsne_scaling", {"machine": machine(), "notes": args.notes, "runs": runs}, md)
    print(md)


if __name__ == "__main__":
    main()
