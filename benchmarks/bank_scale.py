"""The bank build at fleet scale: planted embeddings at 1, 3 and 10 million x 1280, stored float16.

Data: bank_speed.py's planted points (1280-d, 30 Gaussian clusters of Pareto-law sizes; rare = the
samples of the 10 smallest clusters). The scale runs read one population: 10,000,000 points
written once, in blocks, to a float16 ``.npy`` under the temp folder (25.6 GB), and its first
1,000,000 and 3,000,000 rows copied to files of their own (the labels are shuffled, so a prefix is
a random sample with the same cluster shares), so that the AUROC at each N compares like with like.
The precision pair: 1,000,000 points drawn on their own in float32 and the same points rounded to
float16, the two banks' likelihoods compared column by column (the float16 check the issue asks for).

Each run is a fresh process doing what ``datasetequity cluster points.npy --out BANK --clusters skip``
does: ``load_precomputed`` (the .npy memory-mapped), ``fit_bank`` with
``DatasetEquity(seed=0, clusters=...)`` (fit, to_bank, bank.parquet + fitted.npz + bank.json).
``--clusters skip`` (what ``analyze --no-report`` fits too: the default likelihood reads no t-SNE
and no clusters) or ``fit`` (the t-SNE of 1,000 landmarks and the clusters a report reads, what
``cluster`` fits by default; the report itself is not written). Reported: seconds per stage (load, the
fit's own stages, the bank written), peak RSS (``ru_maxrss``: the process's largest resident set,
the memory-mapped pages it read and released included while they were held), the bank folder's
size on disk, AUROC of ``1 - likelihood`` for the rare samples.

    python benchmarks/bank_scale.py [--sizes 1000000 3000000 10000000] [--clusters skip fit]
                                    [--float16-check] [--merge] [--rewrite] [--note TEXT]

Run it alone on the machine (each size's file is read from the disk: the 10,000,000-row one is
more than this machine's memory). Writes benchmarks/results/bank_scale.md and .json.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, machine, markdown_table, write_results  # noqa: E402
from bank_speed import DIM, RARE_CLUSTERS, planted  # noqa: E402

CACHE = Path(tempfile.gettempdir()) / "datasetequity-bench" / "scale"
CLUSTERS = ("skip", "fit")
FULL = 10_000_000
TARGET_SECONDS, TARGET_RSS_GB, TARGET_AUROC_DROP = 45 * 60, 12.0, 0.01


def points_file(points: str, n: int) -> tuple[Path, Path]:
    """(the .npy, its labels) of ``points``: "nested", the first ``n`` of the 10,000,000-row float16
    population; "float32" or "float16", the precision pair at ``n`` (drawn alone; float16: rounded).
    Each is written on first use, under a temporary name renamed when whole."""
    if points == "nested":
        path, labels = CACHE / f"nested-{n}-float16.npy", CACHE / f"nested-{n}.labels.npy"
        full, full_labels = CACHE / f"planted-{FULL}-float16.npy", CACHE / f"planted-{FULL}.labels.npy"
        if n == FULL:
            _write_planted(full, full_labels, FULL, "float16")
            return full, full_labels
        if not path.exists() or not labels.exists():
            _write_planted(full, full_labels, FULL, "float16")
            source = np.load(full, mmap_mode="r")
            partial = path.with_suffix(".partial.npy")
            out = np.lib.format.open_memmap(partial, mode="w+", dtype=np.float16, shape=(n, DIM))
            for start in range(0, n, 65536):
                out[start:start + 65536] = source[start:min(n, start + 65536)]
            out.flush()
            del out, source
            np.save(labels, np.load(full_labels)[:n])
            partial.rename(path)
        return path, labels
    path, labels = CACHE / f"planted-{n}-{points}.npy", CACHE / f"planted-{n}.labels.npy"
    _write_planted(path, labels, n, points)
    return path, labels


def _write_planted(path: Path, labels: Path, n: int, dtype: str) -> None:
    if path.exists() and labels.exists():
        return
    CACHE.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npy")
    out = np.lib.format.open_memmap(partial, mode="w+", dtype=dtype, shape=(n, DIM))
    _, planted_labels = planted(n, 0, out=out)  # seed 0: the same points whatever the dtype (float16: rounded)
    out.flush()
    del out
    np.save(labels, planted_labels)
    partial.rename(path)


def one_run(points: str, n: int, method: str, keep_likelihoods: bool, seed: int = 0) -> dict:
    """In a child process: build and write the bank as the CLI does; time, memory, disk, AUROC."""
    from sklearn.metrics import roc_auc_score

    from datasetequity import DatasetEquity
    from datasetequity.embedding import load_precomputed
    from datasetequity.pipeline import fit_bank

    path, labels_path = points_file(points, n)
    labels = np.load(labels_path)
    rare = np.isin(labels, np.argsort(np.bincount(labels))[:RARE_CLUSTERS])
    del labels
    out = CACHE / "banks" / f"{points}-{n}-{method}-{seed}"
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    ids, embeddings = load_precomputed(path)
    timings = {"load": time.perf_counter() - start}
    estimator = DatasetEquity(seed=seed, clusters=method)
    bank = fit_bank(ids, embeddings, out, estimator=estimator, timings=timings)
    seconds = time.perf_counter() - start
    timings["write"] = seconds - sum(v for k, v in timings.items() if k != "write")
    likelihood = bank.to_pandas()["likelihood"].to_numpy()
    if keep_likelihoods:
        np.savez(CACHE / f"likelihoods-{points}-{n}-{method}.npz", **estimator.likelihoods_)
    return {
        "points": points, "n": n, "method": method, "seed": seed, "dtype": str(embeddings.dtype), "seconds": seconds,
        "stages": {k: round(v, 1) for k, v in timings.items()},
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        "input_gb": path.stat().st_size / 1e9,
        "bank_disk_gb": sum(f.stat().st_size for f in out.iterdir()) / 1e9,
        "auroc": float(roc_auc_score(rare, 1 - likelihood)), "rare_samples": int(rare.sum()),
        "likelihood": estimator.likelihood,
    }


def child(points: str, n: int, method: str, keep_likelihoods: bool, seed: int) -> dict:
    command = [sys.executable, __file__, "--child", json.dumps([points, n, method, keep_likelihoods, seed])]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        return {"points": points, "n": n, "method": method, "seed": seed, "error": (done.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def float16_check(method: str) -> dict:
    """How far each likelihood column moves at 1,000,000 when the points are stored as float16."""
    stored = {dtype: np.load(CACHE / f"likelihoods-{dtype}-1000000-{method}.npz") for dtype in ("float32", "float16")}
    columns = {}
    for name in stored["float32"].files:
        moved = np.abs(stored["float16"][name] - stored["float32"][name])
        median, p90, p99 = np.quantile(moved, [0.5, 0.9, 0.99])
        columns[name] = {"median": float(median), "p90": float(p90), "p99": float(p99), "max": float(moved.max()),
                         "share_over_1e-3": float((moved > 1e-3).mean()), "share_over_0.05": float((moved > 0.05).mean())}
    return {"n": 1_000_000, "method": method, "columns": columns}


POINTS = {"nested": "the first N of the 10,000,000 (float16)", "float32": "drawn alone, float32",
          "float16": "drawn alone, rounded to float16"}


def targets(runs: list[dict]) -> list[list]:
    def run(n, points="nested", method="skip"):
        return next((r for r in runs if r["n"] == n and r["points"] == points and r["method"] == method and r.get("seed", 0) == 0
                     and "error" not in r), None)

    big, base = run(FULL), run(1_000_000)
    if big is None:
        return [[f"{FULL:,} x {DIM} bank built <= 45 min, peak RSS <= 12 GB", "not run", "missed", ""]]
    rows = [[f"{FULL:,} x {DIM} bank built <= 45 min", f"{big['seconds'] / 60:.1f} min",
             "met" if big["seconds"] <= TARGET_SECONDS else "missed", ""],
            [f"{FULL:,} x {DIM}: peak RSS <= 12 GB", f"{big['peak_rss_gb']:.2f} GB",
             "met" if big["peak_rss_gb"] <= TARGET_RSS_GB else "missed", ""]]
    if base is not None:
        drop = base["auroc"] - big["auroc"]
        draws = {n: [r["auroc"] for r in runs if r["n"] == n and r["points"] == "nested" and r["method"] == "skip" and "error" not in r]
                 for n in (1_000_000, FULL)}
        why = "" if drop <= TARGET_AUROC_DROP else (
            f"seed 0 at both sizes; over {len(draws[1_000_000])} seeds (each its own 5,000 references) at 1,000,000 the AUROC spans "
            f"{min(draws[1_000_000]):.4f}-{max(draws[1_000_000]):.4f}, so a gap of {drop:.4f} is "
            + ("within one draw's spread: the reference draw, not N" if max(draws[1_000_000]) - min(draws[1_000_000]) >= drop
               else "more than the draws' spread: N itself"))
        rows.append([f"AUROC of the planted rare groups at {FULL:,} no lower than at 1,000,000 (its first million) by more than 0.01",
                     f"{big['auroc']:.4f} against {base['auroc']:.4f}", "met" if drop <= TARGET_AUROC_DROP else "missed", why])
    return rows


def write(runs: list[dict], checks: list[dict], commands: list[str], notes: list[str]) -> None:
    runs = sorted(runs, key=lambda r: (r["points"] != "nested", r["method"], r["n"], r["points"], r.get("seed", 0)))
    rows = [[f"{r['n']:,}", POINTS[r["points"]], r["method"], r.get("seed", 0), "error: " + r["error"]] + [""] * 7 if "error" in r else
            [f"{r['n']:,}", POINTS[r["points"]], r["method"], r.get("seed", 0), f"{r['seconds']:.0f}", f"{r['seconds'] / 60:.1f}",
             json.dumps(r["stages"]), f"{r['peak_rss_gb']:.2f}", f"{r['input_gb']:.1f}", f"{r['bank_disk_gb']:.2f}",
             f"{r['auroc']:.4f}", f"{r['rare_samples']:,}"] for r in runs]
    check_rows = [[c["method"], f"{c['n']:,}", name, *(f"{v[key]:.1e}" for key in ("median", "p90", "p99", "max")),
                   f"{v['share_over_1e-3']:.4f}", f"{v['share_over_0.05']:.4f}"] for c in checks for name, v in c["columns"].items()]
    markdown = (
        "# The bank build at fleet scale\n\n"
        + "Commands (the file merges their runs): " + "; ".join(f"`{c}`" for c in commands) + ". "
        + "Planted 1280-d points (bank_speed.py's: 30 Gaussian clusters of Pareto-law sizes; rare = the 10 smallest), "
        "stored as a .npy file read memory-mapped, each run a fresh process doing what `datasetequity cluster points.npy "
        "--out BANK --clusters skip` does (load_precomputed, fit_bank: fit, bank.parquet, fitted.npz, bank.json). "
        "The scale runs read one population (the first N rows of the 10,000,000, a random sample of it: the labels are "
        "shuffled); the precision pair is 1,000,000 points drawn alone, in float32 and rounded to float16. "
        "clusters 'skip': what `analyze --no-report` fits too (the default likelihood reads no t-SNE and no clusters); "
        "'fit': the landmarks' t-SNE and the clusters a report reads (the report itself not written). Peak RSS: ru_maxrss. "
        "AUROC: of 1 - likelihood for the rare samples. Alone on the machine.\n\n"
        + "".join(f"- {note}\n" for note in notes) + "\n"
        + markdown_table(["N", "points", "clusters", "seed (reference draw)", "seconds", "minutes", "stage seconds", "peak RSS GB", "input GB",
                          "bank on disk GB", "AUROC", "rare samples"], rows)
        + "\n## Targets\n\n" + markdown_table(["target", "measured", "result", "why it is missed"], targets(runs))
        + ("\n## float16 against float32 storage\n\nThe precision pair at 1,000,000: how far each likelihood column "
           "moves when the points are stored as float16 (the absolute difference per sample: its quantiles, its largest, "
           "and the shares of the samples it moves by more than 1e-3 and by more than 0.05).\n\n"
           + markdown_table(["clusters", "N", "likelihood", "median", "90%", "99%", "largest", "share > 1e-3", "share > 0.05"],
                            check_rows) if checks else "")
    )
    write_results("bank_scale", {"machine": machine(), "commands": commands, "notes": notes, "runs": runs, "float16": checks},
                  markdown)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 3_000_000, FULL])
    parser.add_argument("--clusters", dest="methods", nargs="+", choices=CLUSTERS, default=["skip"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="the fit's seeds (each draws its own 5,000 references)")
    parser.add_argument("--float16-check", action="store_true", help="build the precision pair at 1,000,000 and compare")
    parser.add_argument("--merge", action="store_true", help="keep the results file's other runs")
    parser.add_argument("--rewrite", action="store_true", help="only write the files again from the JSON (and the kept likelihoods)")
    parser.add_argument("--note", default=None)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--prepare", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(one_run(*json.loads(args.child))))
        return
    if args.prepare:
        points_file(*json.loads(args.prepare))
        return
    previous = json.loads((RESULTS / "bank_scale.json").read_text()) if (args.merge or args.rewrite) and (RESULTS / "bank_scale.json").exists() else {}
    if args.rewrite:
        checks = [float16_check(c["method"]) for c in previous.get("float16", [])]
        write(previous["runs"], checks, previous["commands"], previous["notes"] + ([args.note] if args.note else []))
        return
    plan = [("nested", n, method, seed) for method in args.methods for n in args.sizes for seed in args.seeds]
    if args.float16_check:
        plan = [(dtype, 1_000_000, method, 0) for method in args.methods for dtype in ("float32", "float16")] + plan
    mine = set(plan)
    runs = [r for r in previous.get("runs", []) if (r["points"], r["n"], r["method"], r.get("seed", 0)) not in mine]
    checks = [c for c in previous.get("float16", []) if not (args.float16_check and c["method"] in args.methods)]
    commands = previous.get("commands", []) + ["python benchmarks/bank_scale.py " + " ".join(sys.argv[1:])]
    notes = previous.get("notes", []) + ([args.note] if args.note else [])
    for points, n, method, seed in plan:
        # Written by a process of its own: a run's child would inherit the peak RSS of a parent
        # that had written a file through a memory map (Linux keeps it across fork and exec).
        subprocess.run([sys.executable, __file__, "--prepare", json.dumps([points, n])], check=True)
        print(f"{n:,} {points} {method} seed {seed} ...", flush=True)
        run = child(points, n, method, args.float16_check and points != "nested", seed)
        print(json.dumps(run), flush=True)
        runs.append(run)
        write(runs, checks, commands, notes)
    if args.float16_check:
        checks += [float16_check(method) for method in args.methods]
    write(runs, checks, commands, notes)


if __name__ == "__main__":
    main()
