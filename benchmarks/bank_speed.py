"""Speed, memory and quality of the default bank build, side by side with the authors' stack.

Data:
- planted: 1280-d float32 points in 30 Gaussian clusters whose sizes follow a Pareto law (the
  heavy tail of real appearance groups); rare = the samples of the 10 smallest clusters;
- photos: EfficientNet-Lite0 embeddings of 32x32 crops of six real photos (scikit-learn's and the
  equity benchmark's), 3% darkened to night (rare).
Methods, each in a fresh process (its peak RSS is its own), wall time of DatasetEquity.fit:
- default: ``DatasetEquity(clusters="fit")``, what ``analyze`` fits at its defaults (the report
  draws the t-SNE and the clusters; a plain ``DatasetEquity().fit`` skips them, as no report does);
- no report: the default with ``clusters="skip"``, what ``analyze --no-report`` fits (the default
  likelihood reads neither the t-SNE nor the clusters, so neither runs; no ARI);
- theta 0.5: the default with the picture's t-SNE at Barnes-Hut's usual angle (the previous
  default; the shipped 0.8 is coarser and faster);
- scikit-learn: the authors' stack, PCA 50 -> scikit-learn 3-D t-SNE (PCA init) of every point ->
  DBSCAN, the paper's cluster likelihood;
- every point: openTSNE 3-D of every point -> DBSCAN (the paper's pipeline without landmarks).
Quality: AUROC of (1 - L) for the rare samples, each method's own ``likelihood`` column; ARI of
the cluster ids (noise as singletons) against the planted clusters.
Large N (default only): 200,000 x 1280 in memory, 1,000,000 x 1280 memory-mapped from a .npy.

    python benchmarks/bank_speed.py [--runs 3] [--sizes 5000 50000] [--large 200000 1000000]

Writes benchmarks/results/bank_speed.md and .json.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402

DIM, N_CLUSTERS, RARE_CLUSTERS = 1280, 30, 10
METHODS = {
    "default": {"clusters": "fit"},  # what analyze fits by default: the report draws the t-SNE and the clusters
    # the authors' embeddings went into PCA as they were: no normalisation
    "scikit-learn 3-D t-SNE + DBSCAN (the authors' stack)": {
        "likelihood": "cluster", "tsne_backend": "sklearn", "tsne_max_samples": 0, "normalize_embeddings": False},
    "openTSNE 3-D t-SNE of every point + DBSCAN": {"likelihood": "cluster", "tsne_max_samples": 0, "normalize_embeddings": False},
    # the default before the picture's t-SNE took a coarser Barnes-Hut angle
    "default with Barnes-Hut theta 0.5 (the previous default)": {"tsne_theta": 0.5, "clusters": "fit"},
    # what analyze --no-report fits: the default likelihood reads neither the t-SNE nor the clusters
    "default without a report (clusters skip: no t-SNE, no clustering)": {"clusters": "skip"},
}
DEFAULT, SKLEARN, ALL_POINTS, THETA_HALF, NO_REPORT = list(METHODS)
SHORT = {"default": DEFAULT, "sklearn": SKLEARN, "every-point": ALL_POINTS, "theta-0.5": THETA_HALF, "no-report": NO_REPORT}
CACHE = Path(tempfile.gettempdir()) / "datasetequity-bench"


def pareto_labels(n: int, rng) -> np.ndarray:
    """Cluster labels with Pareto(1.2) sizes, the smallest cluster at least 10 samples."""
    share = np.sort(rng.pareto(1.2, N_CLUSTERS) + 1)[::-1]
    sizes = np.maximum(10, np.floor(n * share / share.sum())).astype(int)
    sizes[0] += n - sizes.sum()
    return rng.permutation(np.repeat(np.arange(N_CLUSTERS), sizes))


def planted(n: int, seed: int, out=None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` planted points (into ``out`` when given, e.g. a memory map, in chunks) and labels."""
    rng = np.random.default_rng(seed)
    labels = pareto_labels(n, rng)
    centres = rng.standard_normal((N_CLUSTERS, DIM), dtype=np.float32) * 0.35
    points = np.empty((n, DIM), np.float32) if out is None else out
    for start in range(0, n, 65536):
        block = rng.standard_normal((min(65536, n - start), DIM), dtype=np.float32)
        block += centres[labels[start:start + 65536]]
        points[start:start + 65536] = block
    return points, labels


def photos(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings of about ``n`` photo crops (cached under the temp folder) and the night mask."""
    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"photos-{n}-{seed}.npz"
    if not path.exists():
        sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
        from run import efficientnet_embeddings, photo_task

        task = photo_task(seed, 0.03, per_class=int(np.ceil(n / 0.6 / 6)))
        np.savez(path, embeddings=efficientnet_embeddings(task["images"]), rare=task["rare_train"])
    stored = np.load(path)
    return stored["embeddings"], stored["rare"]


def dataset(kind: str, n: int, seed: int):
    """(embeddings, rare mask, planted labels or None)."""
    if kind == "photos":
        embeddings, rare = photos(n, seed)
        return embeddings, rare, None
    if kind == "planted-mmap":
        path = CACHE / f"planted-{n}-{seed}.npy"
        labels_path = path.with_suffix(".labels.npy")
        if not labels_path.exists():
            CACHE.mkdir(exist_ok=True)
            out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, DIM))
            _, labels = planted(n, seed, out=out)
            out.flush()
            del out
            np.save(labels_path, labels)
        labels = np.load(labels_path)
        embeddings = np.load(path, mmap_mode="r")
    else:
        embeddings, labels = planted(n, seed)
    sizes = np.bincount(labels)
    return embeddings, np.isin(labels, np.argsort(sizes)[:RARE_CLUSTERS]), labels


def one_run(kind: str, method: str, n: int, seed: int) -> dict:
    """In a child process: build the bank, report time, peak RSS and quality."""
    from sklearn.metrics import adjusted_rand_score, roc_auc_score

    from datasetequity import DatasetEquity

    embeddings, rare, labels = dataset(kind, n, seed)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    start = time.perf_counter()
    model = DatasetEquity(seed=seed, **METHODS[method]).fit(embeddings)
    seconds = time.perf_counter() - start
    return {
        "kind": kind, "method": method, "n": int(len(rare)), "seed": seed, "seconds": seconds,
        "timings": {k: round(v, 2) for k, v in model.timings_.items()},
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "rss_before_fit_gb": rss_before,
        "auroc": float(roc_auc_score(rare, 1 - model.likelihood_)),
        "auroc_per_estimator": {k: float(roc_auc_score(rare, 1 - v)) for k, v in model.likelihoods_.items()},
        "ari": None if labels is None or getattr(model, "labels_", None) is None else float(adjusted_rand_score(labels, model.cluster_id_)),
        "likelihood": model.likelihood,
    }


def child(kind: str, method: str, n: int, seed: int, timeout: float) -> dict:
    command = [sys.executable, __file__, "--child", json.dumps([kind, method, n, seed])]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"kind": kind, "method": method, "n": n, "seed": seed, "error": f"over the {timeout:.0f} s budget", "budget_s": timeout}
    if done.returncode != 0:
        return {"kind": kind, "method": method, "n": n, "seed": seed, "error": (done.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def _median(runs, key):
    values = [r[key] for r in runs if r.get(key) is not None]
    return statistics.median(values) if values else None


KIND_ORDER = {"planted": 0, "planted-mmap": 1, "photos": 2}


def _order(run: dict) -> tuple:
    return KIND_ORDER.get(run["kind"], 9), run["n"], list(METHODS).index(run["method"]) if run["method"] in METHODS else 9, run.get("seed", 0)


# Why a missed target is missed: diagnoses of the measured runs (docs/performance.md has more).
WHY_MISSED = {
    "auroc planted": "the default's likelihood (multiscale_groups) grades a group by the size of its component in the mutual "
                     "10-nearest-neighbour graph, and small planted clusters that are each other's nearest neighbours join "
                     "one component (seed 0: four clusters of 19-22 samples in one of 80; seed 1: the 10-sample clusters, "
                     "22 of the 30, in one of 279, since a cluster of at most 10 samples cannot be a component of its own in that "
                     "graph), so they rank with mid-sized clusters; every-point t-SNE + DBSCAN separates them. Scored by each "
                     "sample's own planted-cluster size the same term would reach 1.000, 0.988 and 0.999 (2026-12-15, scratch; "
                     "on seed 1 'rare' is 10 of those 22 equal clusters, so no size-based likelihood reaches 1)",
    "auroc photos": "on some seeds the night crops form no mutual-neighbour group of their own (the `groups` column in the "
                    "per-run table), which leaves the multiscale term; every-point t-SNE + DBSCAN isolates them",
    "speed": "the default at 5,000 is mostly the t-SNE of 1,000 landmarks that draws the report's picture; on a slow or busy "
             "machine compare with the no-report row (no t-SNE, no clustering, the same likelihood) and with the notes' earlier "
             "runs (2026-12-18's neighbourhood stage lost 4 s to page faults before its distances went to smaller blocks)",
    "ari planted": "the default's cluster ids come from the t-SNE of 1,000 landmarks (each other sample takes the majority "
                   "label of its 5 nearest landmarks), so a few samples at cluster edges land in a neighbouring cluster",
}


def _target_rows(groups: dict) -> list[list]:
    """Each speed, memory and quality target of the issue: what was measured, met or missed, and why."""
    def runs_of(kind, n, method):
        return [r for r in groups.get((kind, n, method), []) if "seconds" in r]

    rows = []
    for kind in ("planted", "photos"):
        n = 5000
        mine, theirs = runs_of(kind, n, DEFAULT), runs_of(kind, n, SKLEARN)
        if mine and theirs:
            ratio = _median(theirs, "seconds") / _median(mine, "seconds")
            rows.append([f">= 5x scikit-learn's stack at 5,000 ({kind})", f"{ratio:.1f}x",
                         "met" if ratio >= 5 else f"missed by {5 - ratio:.1f}x", "" if ratio >= 5 else WHY_MISSED["speed"]])
    mine, theirs, stopped = runs_of("planted", 50_000, DEFAULT), runs_of("planted", 50_000, SKLEARN), groups.get(("planted", 50_000, SKLEARN), [])
    if mine and theirs:
        ratio = _median(theirs, "seconds") / _median(mine, "seconds")
        rows.append([">= 20x scikit-learn's stack at 50,000 (planted)", f"{ratio:.0f}x", "met" if ratio >= 20 else f"missed by {20 - ratio:.1f}x", ""])
    elif mine and stopped:  # the stack ran out of its budget: the ratio is at least budget / ours
        bound = stopped[0].get("budget_s", 3600.0) / _median(mine, "seconds")  # runs before budget_s was kept had 3600 s
        rows.append([">= 20x scikit-learn's stack at 50,000 (planted)",
                     f"> {bound:.0f}x (scikit-learn: {stopped[0].get('error')}, the default {_median(mine, 'seconds'):.1f} s)",
                     "met" if bound >= 20 else "unknown", ""])
    for kind, n, seconds, gb in (("planted", 200_000, 300, 4), ("planted-mmap", 1_000_000, 1200, 12)):
        mine = runs_of(kind, n, DEFAULT)
        if mine:
            took, peak = _median(mine, "seconds"), max(r["peak_rss_gb"] for r in mine)
            ok = took <= seconds and peak <= gb
            rows.append([f"{n:,} x {DIM} <= {seconds // 60} min and <= {gb} GB" + (" (memory-mapped)" if kind.endswith("mmap") else ""),
                         f"{took:.0f} s, {peak:.2f} GB", "met" if ok else "missed", ""])
    for kind, metric in (("planted", "auroc"), ("photos", "auroc"), ("planted", "ari")):
        mine, every = runs_of(kind, 5000, DEFAULT), runs_of(kind, 5000, ALL_POINTS)
        if not (mine and every) or _median(mine, metric) is None:
            continue
        ours, theirs = _median(mine, metric), _median(every, metric)
        missed = round(ours, 3) < round(theirs, 3)
        rows.append([f"{metric.upper()} no worse than every-point t-SNE at 5,000 ({kind})", f"{ours:.3f} against {theirs:.3f}",
                     f"missed by {theirs - ours:.3f}" if missed else "met", WHY_MISSED[f"{metric} {kind}"] if missed else ""])
    return rows


def write(runs: list[dict], notes: list[str], commands: list[str], machine_info: dict | None = None) -> None:
    runs = sorted(runs, key=_order)
    groups: dict[tuple, list] = {}
    for r in runs:
        groups.setdefault((r["kind"], r["n"], r["method"]), []).append(r)
    rows = []
    for (kind, n, method), mine in groups.items():
        ok = [r for r in mine if "seconds" in r]
        if not ok:
            rows.append([kind, f"{n:,}", method, 0, mine[0].get("error"), "", "", "", "", ""])
            continue
        base = [r for r in groups.get((kind, n, SKLEARN), []) if "seconds" in r]
        ratio = f"{_median(base, 'seconds') / _median(ok, 'seconds'):.1f}x" if base and method != SKLEARN else ""
        ari = _median(ok, "ari")
        rows.append([kind, f"{n:,}", method, len(ok), round(_median(ok, "seconds"), 1), ratio,
                     round(max(r["peak_rss_gb"] for r in ok), 2), ok[0]["likelihood"], round(_median(ok, "auroc"), 3),
                     "-" if ari is None else round(ari, 3)])
    md = ["# Speed of the default bank build\n",
          "Commands (the file merges their runs): " + "; ".join(f"`{c}`" for c in commands) + ". Each run a fresh process; seconds: wall time of `DatasetEquity.fit` "
          "(PCA, projection, clustering, every likelihood), median over the runs column (seeds 0, 1, ...); "
          "'vs scikit-learn': the authors' stack's median seconds over this row's, measured side by side in this run. "
          "Peak RSS: the process's maximum resident set, data included (a memory map counts the pages it read). "
          "AUROC: of (1 - L) for the rare samples, L the method's own `likelihood` column; ARI: cluster ids (noise as "
          "singletons) against the planted clusters.\n",
          *[f"- {note}\n" for note in notes], "\n",
          markdown_table(["data", "N", "method", "runs", "seconds", "vs scikit-learn", "peak RSS GB", "likelihood", "AUROC",
                          "ARI"], rows)]
    md += ["\n## Targets\n\n", "The issue's targets for the default bank build, from the rows above (medians; peak RSS: the "
           "largest run).\n\n", markdown_table(["target", "measured", "result", "why it is missed"], _target_rows(groups))]
    detail = [[r["kind"], f"{r['n']:,}", r["method"], r["seed"], json.dumps(r.get("timings")),
               json.dumps({k: round(v, 3) for k, v in (r.get("auroc_per_estimator") or {}).items()})]
              for r in runs if "seconds" in r]
    md += ["\n## Stages and every estimator's AUROC, per run\n\n",
           markdown_table(["data", "N", "method", "seed", "stage seconds", "AUROC per estimator"], detail)]
    write_results("bank_speed", {"machine": machine_info or machine(), "commands": commands, "notes": notes, "runs": runs}, "".join(md))


def _large_kind(i: int, n: int, large: list[int]) -> str:
    """The largest of the large sizes, from a million on, is read from a memory map."""
    return "planted-mmap" if i == len(large) - 1 and n >= 1_000_000 else "planted"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per method at the compared sizes (default 3)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[5000, 50_000], help="compared sizes (default 5000 50000)")
    parser.add_argument("--photos", type=int, default=5000, help="photo crops (0: none; default 5000)")
    parser.add_argument("--large", type=int, nargs="*", default=[200_000, 1_000_000],
                        help="default-only sizes; the largest is memory-mapped (default 200000 1000000)")
    parser.add_argument("--all-points-up-to", type=int, default=5000,
                        help="run openTSNE of every point only up to this N (default 5000: about 30 min at 50,000)")
    parser.add_argument("--slow-runs", type=int, default=1, help="runs of the every-point methods above 5,000 (default 1)")
    parser.add_argument("--budget", type=float, default=3600.0, help="seconds before a run is stopped (default 3600)")
    parser.add_argument("--note", action="append", default=[], help="a sentence to keep with the results; repeatable")
    parser.add_argument("--merge", action="store_true",
                        help="keep the runs already in the results file, except those of the (data, N, method) this run measures")
    parser.add_argument("--methods", nargs="+", choices=tuple(SHORT), default=list(SHORT),
                        help="which methods to run at the compared sizes (default: all)")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from the stored JSON")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    # Linux keeps a parent's peak RSS in a child it starts (getrusage's maxrss survives fork and exec), so the parent
    # never loads the embedding model: the photo crops are embedded in a process of their own.
    parser.add_argument("--cache-photos", help=argparse.SUPPRESS)
    parser.add_argument("--cache-planted", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.cache_planted:
        dataset("planted-mmap", *json.loads(args.cache_planted))
        return
    if args.child:
        print(json.dumps(one_run(*json.loads(args.child))))
        return
    if args.cache_photos:
        photos(*json.loads(args.cache_photos))
        return
    plan = [("planted", n) for n in args.sizes] + ([("photos", args.photos)] if args.photos else [])
    results = Path(__file__).resolve().parent / "results" / "bank_speed.json"
    runs: list[dict] = []
    commands = [machine()["command"]]
    if args.rewrite:
        stored = json.loads(results.read_text())
        write(stored["runs"], stored.get("notes", []), stored.get("commands") or [stored["machine"]["command"]], stored["machine"])
        return
    methods = [SHORT[m] for m in args.methods]
    if args.merge and results.exists():
        stored = json.loads(results.read_text())
        measured = {(kind, n, method) for kind, n in plan for method in methods}
        measured |= {(_large_kind(i, n, args.large), n, DEFAULT) for i, n in enumerate(args.large)}
        runs = [r for r in stored["runs"] if (r["kind"], r["n"], r["method"]) not in measured]
        args.note = stored.get("notes", []) + args.note
        commands = (stored.get("commands") or [stored["machine"]["command"]]) + commands
    for kind, n in plan:
        for method in methods:
            if method == ALL_POINTS and n > args.all_points_up_to:
                continue
            repeats = args.runs if method == DEFAULT or n <= 5000 else args.slow_runs
            for seed in range(repeats):
                if kind == "photos":  # embedded (and cached) first, in a process of its own: a child's peak RSS is the fit's
                    subprocess.run([sys.executable, __file__, "--cache-photos", json.dumps([n, seed])], check=True)
                runs.append(child(kind, method, n, seed, args.budget))
                print({k: runs[-1].get(k) for k in ("kind", "method", "n", "seconds", "peak_rss_gb", "auroc", "ari", "error")},
                      flush=True)
                write(runs, args.note, commands)
    for i, n in enumerate(args.large):
        kind = _large_kind(i, n, args.large)
        if kind == "planted-mmap":  # written by a process of its own: writing through a memory map here would raise
            # this process's RSS, and a child inherits its parent's peak (as the photos above)
            subprocess.run([sys.executable, __file__, "--cache-planted", json.dumps([n, 0])], check=True)
        runs.append(child(kind, DEFAULT, n, 0, args.budget))
        print({k: runs[-1].get(k) for k in ("kind", "n", "seconds", "peak_rss_gb", "auroc", "ari", "error")}, flush=True)
        write(runs, args.note, commands)


if __name__ == "__main__":
    main()
