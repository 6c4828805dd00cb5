"""How strong must the weights be? The shipped GFL weights against a data-chosen eta, by training.

A ranking is not a weight: a likelihood can rank the rare images first (AUROC 1.0) and still give
them a small part of the training signal, because GFL's weight ratio is capped at (eta + 1) / eta
and a neighbourhood likelihood says that an image ranks rare, not how rare it is. This benchmark
trains the equity benchmark's small CNN (benchmarks/equity/run.py) on scikit-learn digits with a
rare kind at 0.5%, 2% and 10% of the training set, the likelihood made by the default estimator
(calibrated on the normalised PCA-50 space) from EfficientNet-Lite0 embeddings and from raw pixels
(``--features`` picks), and compares these weights:

- plain cross-entropy, and the oracle (inverse kind frequency: the rare kind holds half the weight);
- the shipped GFL weights (eta 0.1, gamma 8: weights.DEFAULT_ETA, DEFAULT_GAMMA) on the likelihood;
- GFL with a data-chosen eta (``eta_for_tail_share``): eta lowered from 0.1 (never below 0.01)
  until the samples with likelihood < 0.5 hold a target share (25% or 50%) of the total weight;
- with ``--candidate lof``: the shipped weights on a candidate likelihood, the default's lower with
  min(1, 1/LOF_20)^2 (an earlier round's lead), written to weight_strength_lof.md
  (``--no-tail-share`` leaves the data-chosen eta out).

Per task: the oracle's gain in rare accuracy over plain training, each method's share of that gain,
its common accuracy against plain's, and the rare images' share of the total weight beside the
oracle's. Means over seeds.

    python benchmarks/weight_strength.py [--seeds 5] [--kinds invert rotate ...] [--quick] [--candidate lof]

Writes benchmarks/results/weight_strength.md and .json (a stopped run keeps the tasks it finished).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import RESULTS, machine, markdown_table, write_results  # noqa: E402
from peers import local_outlier_factor  # noqa: E402
from peers_why import cells, lowered_by_lof  # noqa: E402
from run import DRIVING_STYLES, digits_task, train_and_test  # noqa: E402

from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.fit_options import OPTIONS_BY_NAME  # noqa: E402
from datasetequity.projection import fit_pca  # noqa: E402
from datasetequity.weights import DEFAULT_ETA, DEFAULT_GAMMA, eta_for_tail_share, generalized_focal_weight  # noqa: E402

KINDS = ("invert", "rotate", *DRIVING_STYLES)
SHARES = (0.005, 0.02, 0.10)
FEATURES = ("embeddings", "raw pixels")
TARGETS = (0.25, 0.5)
GAIN_THRESHOLD = 0.05  # the bar: tasks where the oracle gains at least 5 points
COMMON_LOSS = 0.01
# Issue #39's bar: where the ranking is right (AUROC >= 0.9), half the oracle's gain at <= 1.5 points of
# common accuracy; where it is weaker, rare accuracy no worse than plain training, common within 1 point.
STRONG_RANKING, STRONG_COMMON_LOSS = 0.9, 0.015


def meets_bar(r: dict) -> bool:
    """Whether a method's result on a task meets the bar for its ranking's strength."""
    if r["auroc"] >= STRONG_RANKING:
        return r["gain_share"] >= 0.5 and r["common_delta"] >= -STRONG_COMMON_LOSS
    return r["gain_share"] >= 0.0 and r["common_delta"] >= -COMMON_LOSS
DEFAULT = OPTIONS_BY_NAME["likelihood"].default


def _rare_share(rare: np.ndarray, weights: np.ndarray) -> float:
    return float(weights[rare].sum() / weights.sum())


def candidate_weights(likelihood: np.ndarray) -> list[tuple[str, np.ndarray, float]]:
    """(method, weights, eta) for the shipped weights and the data-chosen eta at each target share."""
    out = [(f"GFL η={DEFAULT_ETA:g} γ={DEFAULT_GAMMA:g} (shipped)", generalized_focal_weight(likelihood, DEFAULT_ETA, DEFAULT_GAMMA), DEFAULT_ETA)]
    for target in TARGETS:
        eta = eta_for_tail_share(likelihood, target, gamma=DEFAULT_GAMMA)
        out.append((f"GFL, η for a {target:.0%} tail share", generalized_focal_weight(likelihood, eta, DEFAULT_GAMMA), eta))
    return out


CANDIDATE_METHOD = f"GFL η={DEFAULT_ETA:g} γ={DEFAULT_GAMMA:g} on default ∧ LOF (candidate)"
# --candidate gfl: other GFL settings on the default likelihood, and the shipped ones on the default before it.
GFL_CANDIDATES = ((0.1, 4.0), (0.1, 8.0), (0.3, 4.0))
PREVIOUS_DEFAULT = "multiscale_groups"


def gfl_candidates(neighbourhood, likelihood: np.ndarray) -> list[tuple[str, np.ndarray, float, np.ndarray]]:
    """(method, weights, eta, the likelihood used) for --candidate gfl."""
    out = [(f"GFL η={eta:g} γ={gamma:g} (candidate)", generalized_focal_weight(likelihood, eta, gamma), eta, likelihood)
           for eta, gamma in GFL_CANDIDATES]
    previous = getattr(neighbourhood, PREVIOUS_DEFAULT)
    out.append((f"GFL η={DEFAULT_ETA:g} γ={DEFAULT_GAMMA:g} on {PREVIOUS_DEFAULT} (the default before)",
                generalized_focal_weight(previous, DEFAULT_ETA, DEFAULT_GAMMA), DEFAULT_ETA, previous))
    return out


def run_task(kind: str, share: float, seed: int, epochs: int, candidate: str | None = None, tail_share: bool = True,
             features_used=FEATURES) -> list[dict]:
    from sklearn.metrics import roc_auc_score

    task = digits_task(kind, seed, share, with_embeddings=True)
    rare = task["rare_train"]
    base = {"kind": kind, "share": share, "seed": seed, "n_rare": int(rare.sum()), "n": int(len(rare))}
    oracle = np.where(rare, (~rare).sum() / max(rare.sum(), 1), 1.0)
    rows = [{**base, "features": "-", "method": "plain CE", **train_and_test(task, "plain CE", None, seed, epochs)},
            {**base, "features": "-", "method": "oracle", "rare_weight_share": _rare_share(rare, oracle),
             **train_and_test(task, "oracle", oracle / oracle.mean(), seed, epochs)}]
    for features in features_used:
        X = np.asarray(task["embeddings"] if features == "embeddings" else task["raw"], dtype=np.float32)
        _, space = fit_pca(X, 50, seed, True)
        neighbourhood = neighbourhood_likelihoods(space, seed=seed)
        likelihood = getattr(neighbourhood, DEFAULT)
        auroc = float(roc_auc_score(rare, 1 - likelihood))
        methods = [(m, w, e, likelihood, auroc) for m, w, e in candidate_weights(likelihood)[: None if tail_share else 1]]
        if candidate == "gfl":
            methods += [(m, w, e, used, float(roc_auc_score(rare, 1 - used))) for m, w, e, used in gfl_candidates(neighbourhood, likelihood)]
        if candidate == "lof":
            lowered = lowered_by_lof(likelihood, local_outlier_factor(space))
            methods.append((CANDIDATE_METHOD, generalized_focal_weight(lowered, DEFAULT_ETA, DEFAULT_GAMMA), DEFAULT_ETA, lowered,
                            float(roc_auc_score(rare, 1 - lowered))))
        for method, weights, eta, used, used_auroc in methods:
            result = train_and_test(task, method, weights, seed, epochs)
            rows.append({**base, "features": features, "auroc": used_auroc, "eta": eta, "rare_weight_share": _rare_share(rare, weights),
                         "tail_size": int((used < 0.5).sum()), **result, "method": method})
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Means over seeds per (kind, share, features, method), with each method's share of the oracle's gain."""
    keys = sorted({(r["kind"], r["share"]) for r in rows}, key=lambda k: (KINDS.index(k[0]) if k[0] in KINDS else 99, k[1]))
    out = []
    for kind, share in keys:
        here = [r for r in rows if (r["kind"], r["share"]) == (kind, share)]
        seeds = sorted({r["seed"] for r in here})

        def mean(method, features, field):
            values = [r[field] for r in here if r["method"] == method and r["features"] == features and field in r]
            return float(np.mean(values)) if values else float("nan")

        plain_rare, plain_common = mean("plain CE", "-", "rare"), mean("plain CE", "-", "common")
        gain = mean("oracle", "-", "rare") - plain_rare
        for features, method in [("-", "plain CE"), ("-", "oracle")] + sorted({(r["features"], r["method"]) for r in here if r["features"] != "-"},
                                                                             key=lambda fm: (FEATURES.index(fm[0]), fm[1])):
            rare_acc = mean(method, features, "rare")
            out.append({"kind": kind, "share": share, "features": features, "method": method, "seeds": len(seeds),
                        "auroc": mean(method, features, "auroc"), "eta": mean(method, features, "eta"),
                        "common": mean(method, features, "common"), "rare": rare_acc, "oracle_gain": gain,
                        "gain_share": (rare_acc - plain_rare) / gain if gain > 0 else float("nan"),
                        "common_delta": mean(method, features, "common") - plain_common,
                        "rare_weight_share": mean(method, features, "rare_weight_share")})
    return out


def render(summary: list[dict], command: str, seconds: float, epochs: int, info: dict | None = None) -> str:
    info = info or machine()
    fmt = lambda v, spec: "-" if v != v else format(v, spec)  # noqa: E731  (nan -> '-')
    title = ("# Weight strength: the shipped GFL weights on the default likelihood and on a candidate (default ∧ LOF), by training"
             if any(r["method"] == CANDIDATE_METHOD for r in summary) else
             "# Weight strength: GFL settings on the default likelihood, and the shipped ones on the default before it, by training"
             if any(r["method"].endswith("(candidate)") for r in summary) else
             "# Weight strength: the shipped GFL weights against a data-chosen η, by training")
    lines = [title, "",
             f"Command: `{command}` on {info['date']}, {info['cpu_count']} cores; datasetequity {info['versions']['datasetequity']}, "
             f"torch {info['versions'].get('torch', '-')}. "
             f"Time: {seconds:.0f} s.", "",
             "Scikit-learn digits with a rare kind on the given share of the 1,078 training images (the rest plain); test set half "
             f"plain, half rare. The equity benchmark's small CNN, {epochs} epochs, Adam. The likelihood is the default estimator "
             f"({DEFAULT} on the normalised PCA-50 space) of the features named; the oracle weighs each image by the inverse "
             "frequency of its kind (the rare kind holds half the weight). 'share of gain': the method's rare-accuracy gain over "
             "plain training against the oracle's (shown where the oracle gains); 'common Δ': its common accuracy minus plain's; "
             "'rare weight': the rare images' share of the total weight. Means over seeds.", ""]
    passing = {}
    for kind, share in dict.fromkeys((r["kind"], r["share"]) for r in summary):
        here = [r for r in summary if (r["kind"], r["share"]) == (kind, share)]
        gain = here[0]["oracle_gain"]
        lines += [f"## {kind} at {share:.1%} (oracle gain in rare accuracy {gain:+.3f}, {here[0]['seeds']} seeds)", ""]
        table = []
        for r in here:
            table.append([r["features"], r["method"], fmt(r["auroc"], ".3f"), fmt(r["eta"], ".3f"), f"{r['common']:.3f}", f"{r['rare']:.3f}",
                          fmt(r["gain_share"], ".2f"), f"{r['common_delta']:+.3f}", fmt(r["rare_weight_share"], ".1%")])
            if gain >= GAIN_THRESHOLD and r["features"] != "-":
                passing.setdefault((r["features"], r["method"]), []).append(meets_bar(r))
        lines += [markdown_table(["features", "method", "AUROC", "η", "common", "rare", "share of gain", "common Δ", "rare weight"], table), ""]
    lines += ["## Summary", "",
              f"Tasks where the oracle gains at least {GAIN_THRESHOLD * 100:g} points of rare accuracy: on how many each method meets "
              f"the bar: where its ranking's AUROC is >= {STRONG_RANKING:g}, at least half of the oracle's gain at no more than "
              f"{STRONG_COMMON_LOSS * 100:g} points of common accuracy; where it is weaker, rare accuracy no worse than plain "
              f"training and common within {COMMON_LOSS * 100:g} point.", ""]
    lines.append(markdown_table(["features", "method", "tasks passed"],
                                [[f, m, f"{sum(v)} of {len(v)}"] for (f, m), v in sorted(passing.items())]))
    methods = list(dict.fromkeys((r["features"], r["method"]) for r in summary if r["features"] != "-"))
    table = []
    for kind, share in dict.fromkeys((r["kind"], r["share"]) for r in summary):
        here = {(r["features"], r["method"]): r for r in summary if (r["kind"], r["share"]) == (kind, share)}
        gain = next(iter(here.values()))["oracle_gain"]
        if gain < GAIN_THRESHOLD:
            continue
        cells = []
        for key in methods:
            r = here.get(key)
            mark = "" if r is None or meets_bar(r) else " ✗"
            cells.append("-" if r is None else f"{r['gain_share']:.2f} ({r['common_delta'] * 100:+.1f}){mark}")
        table.append([f"{kind} {share:.1%}", f"{gain * 100:+.1f}", f"{here[('-', 'oracle')]['common_delta'] * 100:+.1f}", *cells])
    lines += ["", "Per task: the share of the oracle's gain each method wins, its common accuracy change in points in brackets; "
                  "✗ where it misses the bar above.", ""]
    lines.append(markdown_table(["task", "oracle gain (points)", "oracle common Δ", *[f"{m} ({f})" for f, m in methods]], table))
    lines += _misses(summary)
    return "\n".join(lines) + "\n"


def _miss_reason(r: dict, diagnosis: dict, others: list[dict]) -> str:
    """Why the shipped weights miss on one task, from what the run measured (and peers_why's diagnosis of the ranking)."""
    data_share = r["share"]
    if r["auroc"] < 0.5:
        why = (f"the ranking is inverted (AUROC {r['auroc']:.3f}): the rare images rank more common than the common ones, so "
               f"they hold {r['rare_weight_share']:.1%} of the weight, about their {data_share:.1%} share of the data")
    elif r["auroc"] < 0.9:
        why = (f"the ranking is weak (AUROC {r['auroc']:.3f}): the rare images hold {r['rare_weight_share']:.1%} of the weight "
               "(the oracle: 50%)")
    elif r["common_delta"] < -STRONG_COMMON_LOSS:
        why = (f"the ranking is right (AUROC {r['auroc']:.3f}) and the gain won, but common accuracy falls "
               f"{-r['common_delta'] * 100:.1f} points (the bar: {STRONG_COMMON_LOSS * 100:g})")
    else:
        why = (f"the ranking is right (AUROC {r['auroc']:.3f}) but the weight too weak: the rare images hold "
               f"{r['rare_weight_share']:.1%} of it (the oracle: 50%)")
    if others:  # what the other weights did on the same task and features
        def label(o):
            return f"η {o['eta']:.3f} for a {o['method'].split('η for a ')[-1]}" if "tail share" in o["method"] else o["method"]
        why += "; on the same task " + ", ".join(f"{label(o)}: {o['gain_share']:.2f} of the gain at {o['common_delta'] * 100:+.1f} points"
                                                 for o in others)
    ranking = diagnosis.get((r["kind"], r["share"], "embeddings" if r["features"] == "embeddings" else "raw"))
    return why + (f". The ranking, in peers_why.md: {ranking}" if ranking and r["auroc"] < 0.9 else "")


def _misses(summary: list[dict]) -> list[str]:
    """The tasks where the shipped weights miss the bar: by how much, and why."""
    import json

    diagnosis = {}
    if (RESULTS / "peers_why.json").exists():
        found = cells(json.loads((RESULTS / "peers_why.json").read_text())["rows"])
        diagnosis = {(c["kind"], c["share"], c["features"]): c["why"] for c in found.to_dict("records") if c["normalize"]}
    shipped = [r for r in summary if r["method"].endswith("(shipped)") and r["oracle_gain"] >= GAIN_THRESHOLD]
    missed = [r for r in shipped if not meets_bar(r)]
    lines = ["", "## Where the shipped weights miss, and why", ""]
    if not missed:
        return lines + ["They meet the bar on every task where the oracle gains.", ""]
    for r in missed:
        others = [o for o in summary if (o["kind"], o["share"], o["features"]) == (r["kind"], r["share"], r["features"])
                  and o["method"] != r["method"]]
        bar = "0.50" if r["auroc"] >= STRONG_RANKING else "0.00, the ranking being weak"
        lines.append(f"- {r['kind']} {r['share']:.1%}, {r['features']}: {r['gain_share']:.2f} of the oracle's gain (the bar: {bar}), "
                     f"common {r['common_delta'] * 100:+.1f} points. Why: {_miss_reason(r, diagnosis, others)}.")
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--kinds", nargs="+", default=list(KINDS))
    parser.add_argument("--shares", nargs="+", type=float, default=list(SHARES))
    parser.add_argument("--quick", action="store_true", help="one kind, one share, 2 seeds, 5 epochs")
    parser.add_argument("--candidate", choices=("lof", "gfl"), default=None,
                        help="lof: also train the shipped weights on a candidate likelihood (written to weight_strength_lof); "
                             f"gfl: GFL at {', '.join(f'eta {e:g} gamma {g:g}' for e, g in GFL_CANDIDATES)} on the default "
                             f"likelihood and the shipped weights on {PREVIOUS_DEFAULT} (weight_strength_gfl)")
    parser.add_argument("--no-tail-share", dest="tail_share", action="store_false", help="leave the data-chosen eta out")
    parser.add_argument("--features", nargs="+", choices=FEATURES, default=list(FEATURES), help="the feature spaces (default both)")
    parser.add_argument("--name", default=None, help="the results file's name (default weight_strength, with the candidate's suffix)")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from results/weight_strength.json")
    args = parser.parse_args()
    name = args.name or "weight_strength" + (f"_{args.candidate}" if args.candidate else "") + ("-quick" if args.quick else "")
    if args.rewrite:
        import json

        stored = json.loads((RESULTS / f"{name}.json").read_text())
        epochs = int(stored.get("epochs", 20))
        write_results(name, stored, render(summarise(stored["runs"]), stored["command"].strip(), stored["seconds"], epochs,
                                                        stored["machine"]))
        return
    torch.set_num_threads(2)
    if args.quick:
        args.seeds, args.epochs, args.kinds, args.shares = 2, 5, ["invert"], [0.02]
    command = "python benchmarks/weight_strength.py " + " ".join(sys.argv[1:])
    rows: list[dict] = []
    started = time.perf_counter()
    for kind in args.kinds:
        for share in args.shares:
            for seed in range(args.seeds):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    rows += run_task(kind, share, seed, args.epochs, args.candidate, args.tail_share, args.features)
            summary = summarise(rows)
            seconds = time.perf_counter() - started
            write_results(name, {"command": command, "machine": machine(), "seconds": seconds, "epochs": args.epochs, "runs": rows, "summary": summary},
                          render(summary, command.strip(), seconds, args.epochs))
            print(f"{kind} {share:.1%} done ({seconds:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
