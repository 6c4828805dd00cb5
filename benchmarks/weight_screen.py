"""Screening the default's weights by training: frequency scales and GFL gamma, on digits and photos.

The calibrated likelihood's values come from ``frequency``: how many samples lie within the typical
radius of a sample, the radius at one scale (the median distance to the 30%-th nearest sample). A
rare kind that forms a tight group of its own (the equity benchmark's 3% night photos) has many
samples within that wide radius, so it gets L near 1 and the shipped weights give it nothing more
than its share of the data. This script trains, side by side, on the tasks where the weights must
win (the oracle gains) and on tasks where they must do no harm:

- the frequency measured at one scale (30%, shipped) or as the lowest over several scales (the
  rare group is counted at the scale where it is smallest against the typical sample);
- GFL (eta 0.1) at gamma 8 (shipped), 4 and 2 (CANDIDATES: the pairs trained).

The likelihood's ranking is the same for every candidate (the isotonic map keeps the rank's
order); only its values, so the weights, change. Per task: each candidate's share of the oracle's
rare-accuracy gain, its common-accuracy change, the rare images' share of the weight beside the
oracle's (50%), the rare kind's median L and the share of common images below L 0.5; the issue's
bar (weight_strength.meets_bar) per candidate. Means over seeds, from cached embeddings.

    python benchmarks/weight_screen.py [--seeds 5] [--epochs 20] [--tasks photos/night digits/invert@0.02 ...]

Writes benchmarks/results/weight_screen.md and .json (a stopped run keeps the tasks it finished).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import RESULTS, machine, markdown_table, write_results  # noqa: E402
from run import digits_task, efficientnet_embeddings, photo_task, train_and_test  # noqa: E402
from weight_strength import GAIN_THRESHOLD, meets_bar  # noqa: E402

from datasetequity import DatasetEquity  # noqa: E402
from datasetequity.calibration import calibrated_likelihood  # noqa: E402
from datasetequity.likelihood_estimators import ESTIMATORS  # noqa: E402
from datasetequity.weights import generalized_focal_weight  # noqa: E402

# (kind, share): the photos task at the equity benchmark's 3%; digits where the oracle gains
# (weight_strength.md) and two where it does not (the weights must do no harm there).
TASKS = ("photos/night@0.03", "digits/invert@0.005", "digits/invert@0.02", "digits/invert@0.1", "digits/rotate@0.02",
         "digits/rotate@0.1", "digits/glare@0.02", "digits/motion@0.005")
SCALES = {"30%": (0.3,), "min 3%, 30%": (0.03, 0.3), "min 1%, 3%, 10%, 30%": (0.01, 0.03, 0.1, 0.3)}
# (scale, gamma) pairs trained: the shipped pair first.
CANDIDATES = (("30%", 8.0), ("30%", 4.0), ("min 3%, 30%", 8.0), ("min 3%, 30%", 4.0), ("min 3%, 30%", 2.0),
              ("min 1%, 3%, 10%, 30%", 8.0), ("min 1%, 3%, 10%, 30%", 4.0))
ETA = 0.1
SHIPPED = ("30%", 8.0)


def frequency_at(space: np.ndarray, shares: tuple[float, ...]) -> np.ndarray:
    """The frequency likelihood at each scale (the library's formula: references within the median
    sample's distance to its K-th nearest, K = share of the samples, over the median sample's
    count), the lowest over the scales. Every sample is a reference here (n <= 5,000)."""
    from sklearn.metrics import pairwise_distances

    distances = pairwise_distances(np.asarray(space, dtype=np.float64))
    np.fill_diagonal(distances, np.inf)
    ordered = np.sort(distances, axis=1)
    n = len(space)
    values = []
    for share in shares:
        k = max(1, min(n - 1, round(share * n)))
        count = (distances <= np.median(ordered[:, k - 1])).sum(axis=1)
        values.append(np.minimum(1.0, (1.0 + count) / (1.0 + np.median(count))))
    return np.min(values, axis=0)


def make_task(name: str, seed: int) -> dict:
    kind, share = name.split("@")
    family, style = kind.split("/")
    if family == "photos":
        task = photo_task(seed, float(share))
        task["embeddings"] = efficientnet_embeddings(task["images"])
    else:
        task = digits_task(style, seed, float(share), with_embeddings=True)
    return task


def trained_baselines(name: str, seed: int, epochs: int):
    """One task and seed: the task, the default model fitted on its embeddings, the row fields
    every candidate shares, and the plain and oracle rows (trained)."""
    from sklearn.metrics import roc_auc_score

    task = make_task(name, seed)
    rare = task["rare_train"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DatasetEquity(seed=seed).fit(task["embeddings"])
    base = {"task": name, "seed": seed, "n": int(len(rare)), "n_rare": int(rare.sum()),
            "auroc": float(roc_auc_score(rare, 1 - model.likelihood_))}
    oracle = np.where(rare, (~rare).sum() / max(rare.sum(), 1), 1.0)
    rows = [{**base, "method": "plain CE", **train_and_test(task, "plain CE", None, seed, epochs)},
            {**base, "method": "oracle", "rare_weight_share": float(oracle[rare].sum() / oracle.sum()),
             **train_and_test(task, "oracle", oracle / oracle.mean(), seed, epochs)}]
    return task, model, base, rows


def run_task(name: str, seed: int, epochs: int) -> list[dict]:
    task, model, base, rows = trained_baselines(name, seed, epochs)
    rare = task["rare_train"]
    calibrated = ESTIMATORS["calibrated"]
    terms = {t: model.likelihoods_[t] for t in calibrated.terms}
    for scale, shares in SCALES.items():
        likelihood, _ = calibrated_likelihood(terms, terms, calibrated.discounts, frequency_at(model.space_, shares))
        if scale == SHIPPED[0]:  # the shipped row is the shipped bank; the screen's formula (float64) is within round-off of it
            assert np.abs(likelihood - model.likelihood_).max() < 0.02, "the screen's frequency is not the library's"
            likelihood = model.likelihood_
        for gamma in (g for sc, g in CANDIDATES if sc == scale):
            weights = generalized_focal_weight(likelihood, eta=ETA, gamma=gamma)
            method = f"frequency {scale}, GFL γ={gamma:g}" + (" (shipped)" if (scale, gamma) == SHIPPED else "")
            rows.append({**base, "method": method, "scale": scale, "gamma": gamma,
                         "rare_weight_share": float(weights[rare].sum() / weights.sum()),
                         "median_l_rare": float(np.median(likelihood[rare])), "rare_below_half": float((likelihood[rare] < 0.5).mean()),
                         "common_below_half": float((likelihood[~rare] < 0.5).mean()),
                         **train_and_test(task, method, weights, seed, epochs)})
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for name in dict.fromkeys(r["task"] for r in rows):
        here = [r for r in rows if r["task"] == name]

        def mean(method, field):
            values = [r[field] for r in here if r["method"] == method and field in r]
            return float(np.mean(values)) if values else float("nan")

        plain_rare, plain_common = mean("plain CE", "rare"), mean("plain CE", "common")
        gain = mean("oracle", "rare") - plain_rare
        for method in dict.fromkeys(r["method"] for r in here):
            rare_acc = mean(method, "rare")
            out.append({"task": name, "method": method, "seeds": len({r["seed"] for r in here if r["method"] == method}),
                        "auroc": mean(method, "auroc"), "common": mean(method, "common"), "rare": rare_acc, "oracle_gain": gain,
                        "gain_share": (rare_acc - plain_rare) / gain if gain > 0 else float("nan"),
                        "common_delta": mean(method, "common") - plain_common, "rare_delta": rare_acc - plain_rare,
                        **{f: mean(method, f) for f in ("rare_weight_share", "median_l_rare", "rare_below_half", "common_below_half")}})
    return out


NO_HARM = 0.01


def passes(r: dict) -> bool:
    """The issue's bar where the oracle gains; elsewhere no harm: rare and common accuracy each
    within 1 point of plain training."""
    if r["oracle_gain"] >= GAIN_THRESHOLD:
        return meets_bar(r)
    return r["rare_delta"] >= -NO_HARM and r["common_delta"] >= -NO_HARM


ABOUT_VALUES = ("The likelihood is the default (calibrated) on EfficientNet-Lite0 embeddings, its values made from the "
                "frequency at the scales named (the ranking is the same in every row); GFL η 0.1. ")


def render(summary: list[dict], command: str, seconds: float, epochs: int, info: dict | None = None,
           title: str = "Weight screen: frequency scales and GFL γ for the default's weights, by training",
           about_values: str = ABOUT_VALUES) -> str:
    info = info or machine()
    fmt = lambda v, spec: "-" if v != v else format(v, spec)  # noqa: E731  (nan -> '-')
    lines = [f"# {title}", "",
             f"Command: `{command}` on {info['date']}, {info['cpu_count']} cores; datasetequity {info['versions']['datasetequity']}, "
             f"torch {info['versions'].get('torch', '-')}. Time: {seconds:.0f} s.", "",
             "The equity benchmark's small CNN, " + f"{epochs} epochs, on each task (photos/night: 32x32 crops of six bundled photos, "
             "3% darkened; digits/KIND@SHARE: scikit-learn digits with the rare kind on that share of the training set); test sets "
             "half rare. " + about_values + "'share of gain': the rare-accuracy "
             "gain over plain training against the oracle's (inverse kind frequency; where the oracle gains); 'rare weight': the rare "
             "images' share of the total weight (the oracle: 50%); 'L rare': the rare images' median L; 'common < 0.5': the share of "
             "common images with L below 0.5. ✓/✗: the issue's bar (where the oracle gains at least 5 points and the ranking's AUROC "
             "is >= 0.9: half the gain at <= 1.5 points of common accuracy, below 0.9 rare accuracy no worse than plain and common within "
             "1 point; where the oracle does not gain, no harm: rare and common accuracy each within 1 point of plain). Means over seeds.", ""]
    methods = [m for m in dict.fromkeys(r["method"] for r in summary) if m not in ("plain CE", "oracle")]
    for name in dict.fromkeys(r["task"] for r in summary):
        here = [r for r in summary if r["task"] == name]
        lines += [f"## {name} (oracle gain {here[0]['oracle_gain'] * 100:+.1f} points, ranking AUROC {here[0]['auroc']:.3f}, "
                  f"{here[0]['seeds']} seeds)", ""]
        table = [[r["method"], f"{r['common']:.3f}", f"{r['rare']:.3f}", fmt(r["gain_share"], ".2f"), f"{r['common_delta'] * 100:+.1f}",
                  fmt(r["rare_weight_share"], ".1%"), fmt(r["median_l_rare"], ".2f"), fmt(r["common_below_half"], ".0%"),
                  "" if r["method"] in ("plain CE", "oracle") else ("✓" if passes(r) else "✗")] for r in here]
        lines += [markdown_table(["method", "common", "rare", "share of gain", "common Δ (points)", "rare weight", "L rare",
                                  "common < 0.5", "bar"], table), ""]
    lines += ["## Summary", "", "Tasks on which each candidate meets the bar, and its worst common-accuracy change.", ""]
    table = []
    for method in methods:
        mine = [r for r in summary if r["method"] == method]
        table.append([method, f"{sum(passes(r) for r in mine)} of {len(mine)}",
                      f"{sum(passes(r) for r in mine if r['oracle_gain'] >= GAIN_THRESHOLD)} of "
                      f"{sum(r['oracle_gain'] >= GAIN_THRESHOLD for r in mine)}",
                      f"{min(r['common_delta'] for r in mine) * 100:+.1f}"])
    lines.append(markdown_table(["method", "tasks passed", "of which the oracle gains", "worst common Δ (points)"], table))
    best = max(methods, key=lambda m: (sum(passes(r) for r in summary if r["method"] == m), m.endswith("(shipped)")))
    lines += ["", f"Most tasks passed: {best}" + (" (the shipped weights stay)." if best.endswith("(shipped)") else "."), ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--merge", action="store_true", help="keep the stored rows of the tasks this run does not measure")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from results/weight_screen.json")
    args = parser.parse_args()
    if args.rewrite:
        import json

        stored = json.loads((RESULTS / "weight_screen.json").read_text())
        (RESULTS / "weight_screen.md").write_text(render(stored["summary"], stored.get("command", "python benchmarks/weight_screen.py"),
                                                         stored["seconds"], stored["settings"]["epochs"], stored["machine"]))
        return
    import torch

    torch.set_num_threads(2)
    command = "python benchmarks/weight_screen.py " + " ".join(sys.argv[1:])
    started, rows = time.perf_counter(), []
    if args.merge and (RESULTS / "weight_screen.json").exists():
        import json

        rows = [r for r in json.loads((RESULTS / "weight_screen.json").read_text())["rows"] if r["task"] not in args.tasks]
    for name in args.tasks:
        for seed in range(args.seeds):
            rows += run_task(name, seed, args.epochs)
            print(f"{name} seed {seed} done ({time.perf_counter() - started:.0f}s)", flush=True)
            summary = summarise(rows)
            payload = {"settings": {"seeds": args.seeds, "epochs": args.epochs, "tasks": args.tasks, "eta": ETA, "scales": SCALES,
                                    "candidates": CANDIDATES}, "machine": machine(), "command": command.strip(), "seconds": time.perf_counter() - started, "rows": rows,
                       "summary": summary}
            write_results("weight_screen", payload, render(summary, command.strip(), time.perf_counter() - started, args.epochs))


if __name__ == "__main__":
    main()
