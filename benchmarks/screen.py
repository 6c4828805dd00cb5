"""Screen candidate likelihood estimators on every cell of peers.md, in minutes, before the long reruns.

Each candidate is a function of the PCA-50 space (the one every choice of peers.md reads) that
returns a likelihood per sample (1 typical, towards 0 rare). It is scored on the same digits tasks
(8 rare kinds x 0.5/2/10% shares x seeds, EfficientNet-Lite0 embeddings normalised and raw pixels
normalised or not), and compared with the peers' AUROCs stored in ``results/peers.json`` (measured
once, by ``benchmarks/peers.py``; the peers do not change between candidates, so they are not
measured again). The embeddings come from the benchmarks' cache (``benchmarks/.cache``), made
once by the first run.

Per candidate and feature space: the worst gap to the best peer over the 24 cells (the regret),
the cells within 0.01 of the best peer, the worst AUROC, the 10% night and blur cells, and how the
likelihood's values read as a tail: the share of the rare images with L < 0.5 and of the common
ones (where the ranking's AUROC is >= 0.9), and the rare images' share of the total weight under
the shipped GFL weight (eta 0.1, gamma 2) beside the oracle's 0.5.

    python benchmarks/screen.py [--seeds 2] [--candidates default,lead,...] [--spaces embeddings]

Writes benchmarks/results/screen.md and .json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import RESULTS, machine, write_results  # noqa: E402
from peers import KINDS, PEERS, SHARES, SPACES, TITLES  # noqa: E402
from run import digits_task  # noqa: E402

from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.projection import fit_pca  # noqa: E402
from datasetequity.weights import generalized_focal_weight  # noqa: E402


# ---- candidate terms (each: a likelihood, 1 typical, towards 0 rare) --------------------------------
def _lof(space: np.ndarray, k: int) -> np.ndarray:
    from sklearn.neighbors import LocalOutlierFactor

    return -LocalOutlierFactor(n_neighbors=k).fit(space).negative_outlier_factor_


def lof_term(space, k: int = 10, power: float = 2.0) -> np.ndarray:
    """min(1, 1/LOF_k)^power: 1 for a sample as dense as its neighbours, below for a sparser one."""
    return np.minimum(1.0, 1.0 / _lof(space, k)) ** power


def kth_reference_distance(space: np.ndarray, share: float = 0.15, reference_size: int = 5000, seed: int = 0,
                           block: int = 256) -> np.ndarray:
    """Each sample's distance to its K-th nearest reference sample (K = ``share`` of the
    references, its own entry left out), computed in blocks of queries against the reference
    subset: one partition per block, no neighbour list kept."""
    n = space.shape[0]
    m = min(n, reference_size)
    reference = np.arange(n) if m == n else np.sort(np.random.default_rng(seed).choice(n, size=m, replace=False))
    points = np.ascontiguousarray(space[reference], dtype=np.float64)
    k = max(1, int(round(share * m)))
    own = np.full(n, -1)
    own[reference] = np.arange(m)
    squared = (points ** 2).sum(axis=1)
    out = np.empty(n)
    for start in range(0, n, block):
        rows = np.arange(start, min(n, start + block))
        q = np.asarray(space[rows], dtype=np.float64)
        d2 = np.maximum((q ** 2).sum(axis=1)[:, None] + squared[None, :] - 2.0 * q @ points.T, 0.0)
        mine = own[rows] >= 0
        d2[np.flatnonzero(mine), own[rows][mine]] = np.inf  # a reference sample is not its own neighbour
        out[rows] = np.sqrt(np.partition(d2, k - 1, axis=1)[:, k - 1])
    return out


def global_term(space, share: float = 0.15, scale: float = 0.7, seed: int = 0) -> np.ndarray:
    """min(1, G / scale), G = min(1, median d_K / d_K(i)), K = ``share`` of the samples: low for a
    sample far from most of the data at the scale of a large share of it (a 10% group of its own)."""
    d = kth_reference_distance(space, share, seed=seed)
    return np.minimum(1.0, np.minimum(1.0, np.median(d) / np.maximum(d, 1e-12)) / scale)


def tail_probability(likelihood: np.ndarray) -> np.ndarray:
    """The empirical tail probability of each value: the share of samples at least as rare (<=)."""
    order = np.sort(likelihood)
    return np.searchsorted(order, likelihood, side="right") / len(likelihood)


# ---- candidates --------------------------------------------------------------------------------------
_TERMS: dict = {}


def _terms(space, seed, lof_k: int = 10, global_share: float = 0.15):
    """The lead's three terms of one space (kept for the candidates that recombine them)."""
    key = (space.shape, float(space[:3].sum()), seed, lof_k, global_share)
    if key not in _TERMS:
        _TERMS.clear()
        default = neighbourhood_likelihoods(space, seed=seed).multiscale_groups
        _TERMS[key] = default, lof_term(space, lof_k), global_term(space, global_share, seed=seed)
    return _TERMS[key]


def cand_default(space, seed):
    """The shipped default (calibrated), as analyze computes it."""
    return neighbourhood_likelihoods(space, seed=seed).calibrated


def cand_multiscale_groups(space, seed):
    """The default before calibrated."""
    return neighbourhood_likelihoods(space, seed=seed).multiscale_groups


def cand_lead(space, seed):
    """The issue's lead: the lower of the default, min(1, 1/LOF10)^2 and min(1, G/0.7)."""
    return np.minimum.reduce(_terms(space, seed))


def cand_rank_min(space, seed):
    """Each term as its empirical tail probability, then the lowest (every term on one scale)."""
    return np.minimum.reduce([tail_probability(t) for t in _terms(space, seed)])


def cand_rank_mean(space, seed):
    return np.mean([tail_probability(t) for t in _terms(space, seed)], axis=0)


def cand_rank_fisher(space, seed):
    """Fisher's combination of the terms' tail probabilities (-2 sum log p, large for the rare),
    as a tail probability again."""
    logs = -2.0 * np.sum([np.log(tail_probability(t)) for t in _terms(space, seed)], axis=0)
    return tail_probability(-logs)


def _rank_min_of(*names):
    def candidate(space, seed):
        default, lof, glob = _terms(space, seed)
        parts = {"default": default, "lof": lof, "global": glob}
        return np.minimum.reduce([tail_probability(parts[n]) for n in names])

    candidate.__doc__ = f"the lowest tail probability of {', '.join(names)}"
    return candidate


def _rank_min_discounted(lof_discount: float, lof_k: int = 10, global_share: float = 0.15):
    def candidate(space, seed):
        default, lof, glob = _terms(space, seed, lof_k, global_share)
        return np.minimum.reduce([tail_probability(default), tail_probability(glob),
                                  np.minimum(1.0, lof_discount * tail_probability(lof))])

    candidate.__doc__ = f"the lowest tail probability, LOF's counted {lof_discount:g} times larger"
    return candidate


def _lead_with(lof_power: float, global_scale: float = 0.7):
    """The lead's raw lower-of, with LOF's power and G's scale changed."""
    def candidate(space, seed):
        default = _terms(space, seed)[0]
        lof = np.minimum(1.0, 1.0 / _lof(space, 10)) ** lof_power
        glob = np.minimum(1.0, global_term(space, seed=seed) * 0.7 / global_scale)
        return np.minimum.reduce([default, lof, glob])

    return candidate


_LIBRARY: dict = {}


def _library_tails(space, seed) -> dict:
    """The shipped terms' tail probabilities (multiscale_groups, global, lof, frequency), as the
    library computes the terms, once per space."""
    key = (space.shape, float(space[:3].sum()), seed)
    if key not in _LIBRARY:
        _LIBRARY.clear()
        found = neighbourhood_likelihoods(space, seed=seed)
        _LIBRARY[key] = {name: tail_probability(values) for name, values in (
            ("d", found.multiscale_groups), ("g", found.values["global"]), ("l", found.lof), ("f", found.frequency))}
    return _LIBRARY[key]


def _discounted(lof: float, glob: float, frequency: float | None, default: float):
    """The lowest of the library's terms' tail probabilities, each multiplied by its factor
    (frequency None: left out)."""
    def candidate(space, seed):
        tails = _library_tails(space, seed)
        factors = {"d": default, "g": glob, "l": lof, **({"f": frequency} if frequency else {})}
        return np.minimum.reduce([np.minimum(1.0, c * tails[name]) for name, c in factors.items()])

    candidate.__doc__ = f"factors lof {lof:g}, global {glob:g}, frequency {frequency}, multiscale_groups {default:g}"
    return candidate


def _alone(index):
    return lambda space, seed: _terms(space, seed)[index]


CANDIDATES = {"default": cand_default, "multiscale_groups": cand_multiscale_groups, "lead": cand_lead, "rank_min": cand_rank_min, "rank_mean": cand_rank_mean,
              "rank_fisher": cand_rank_fisher, "lof10_alone": _alone(1), "global_alone": _alone(2),
              "rank_min_default_global": _rank_min_of("default", "global"), "rank_min_default_lof": _rank_min_of("default", "lof"),
              **{f"rank_min_lof_x{c:g}": _rank_min_discounted(c) for c in (2, 4, 8)},
              **{f"rank_min_lof{k}_x{c:g}_g{g:g}": _rank_min_discounted(c, k, g) for k in (10, 20) for c in (1, 2) for g in (0.1, 0.15, 0.3)},
              **{f"lead_lofpow{p:g}_gscale{g:g}": _lead_with(p, g) for p in (0.5, 1, 2, 4) for g in (0.6, 0.7, 0.8)},
              # The shipped terms' factors, and frequency as a fourth term (named l<lof>_g<global>_f<frequency>_d<default>).
              **{f"tails_l{lc:g}_g{gc:g}_f{fc or 0:g}_d{dc:g}": _discounted(lc, gc, fc, dc)
                 for lc in (1.5, 2, 2.5, 3) for gc in (1, 1.5) for fc in (None, 2, 4, 8) for dc in (1, 1.5)}}


# ---- scoring -----------------------------------------------------------------------------------------
def _auroc(rare, score) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(rare, score))


def best_peers(path: Path = RESULTS / "peers.json") -> dict:
    """(features, normalize, kind, share) -> the best peer's median AUROC in peers.json."""
    import pandas as pd

    rows = pd.DataFrame(json.loads(path.read_text())["rows"])
    peers = rows[rows["choice"].isin(PEERS)]
    medians = peers.groupby(["features", "normalize", "kind", "share", "choice"])["auroc"].median()
    return {key: float(value) for key, value in medians.groupby(level=[0, 1, 2, 3]).max().items()}


def evaluate(candidates: dict, kinds, shares, seeds, spaces) -> list[dict]:
    rows = []
    for kind in kinds:
        for share in shares:
            for seed in seeds:
                task = digits_task(kind, seed, share, with_embeddings=True)
                rare = task["rare_train"]
                for features, normalize in spaces:
                    X = np.asarray(task["embeddings"] if features == "embeddings" else task["raw"], dtype=np.float32)
                    _, space = fit_pca(X, 50, seed, normalize)
                    for name, candidate in candidates.items():
                        start = time.perf_counter()
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            likelihood = np.clip(np.asarray(candidate(space, seed), dtype=np.float64), 0.0, 1.0)
                        weights = generalized_focal_weight(likelihood, eta=0.1, gamma=2.0)
                        rows.append({"candidate": name, "kind": kind, "share": share, "seed": seed, "features": features,
                                     "normalize": normalize, "auroc": _auroc(rare, 1.0 - likelihood),
                                     "rare_below_half": float(np.mean(likelihood[rare] < 0.5)),
                                     "common_below_half": float(np.mean(likelihood[~rare] < 0.5)),
                                     "weight_share": float(weights[rare].sum() / weights.sum()),
                                     "seconds": time.perf_counter() - start})
                print(kind, share, seed, "done", flush=True)
    return rows


def summarise(rows: list[dict], peers: dict) -> list[dict]:
    import pandas as pd

    table = pd.DataFrame(rows)
    out = []
    for (name, features, normalize), part in table.groupby(["candidate", "features", "normalize"], sort=False):
        cells = part.groupby(["kind", "share"]).median(numeric_only=True)
        gaps = np.array([cells.loc[(k, s), "auroc"] - peers[(features, normalize, k, s)] for k, s in cells.index
                         if (features, normalize, k, s) in peers])
        strong = cells[cells["auroc"] >= 0.9]
        pick = lambda k, s: float(cells.loc[(k, s), "auroc"]) if (k, s) in cells.index else float("nan")  # noqa: E731
        out.append({"candidate": name, "features": features, "normalize": bool(normalize), "cells": int(len(cells)),
                    "worst_gap": float(gaps.min()) if len(gaps) else float("nan"), "within_001": int(np.sum(gaps >= -0.01)),
                    "worst_auroc": float(cells["auroc"].min()), "night_10": pick("night", 0.10), "blur_10": pick("blur", 0.10),
                    "rare_below_half_strong": float(strong["rare_below_half"].mean()) if len(strong) else float("nan"),
                    "common_below_half": float(cells["common_below_half"].mean()),
                    "weight_share": float(cells["weight_share"].median()), "seconds": float(part["seconds"].median())})
    return out


def render(summary: list[dict], command: str, seeds: int) -> str:
    lines = ["# Screening candidate likelihoods on the peers' cells", "",
             f"Command: `{command}`. Medians over {seeds} seed(s) per cell (a rare kind at a share); the best peer per cell "
             "from `results/peers.json` (LOF k=20, IsolationForest, cleanlab outlier, the paper's cluster sizes). "
             "'default' is the shipped default, `calibrated` (rank_min_lof_x2's order, valued by calibration to a count, "
             "docs/method.md); 'multiscale_groups' the default before it; in the other candidates' names 'default' is "
             "multiscale_groups, the term they were screened with. "
             "'rare L<0.5' is the share of the rare images whose likelihood is below 0.5, averaged over the cells where "
             "the candidate's AUROC is >= 0.9; 'common L<0.5' the share of the other images below 0.5 (all cells); "
             "'weight' the rare images' median share of the total GFL weight (eta 0.1, gamma 2; the oracle's: 0.500). "
             "'s/fit' is the median seconds of one fit on 1,078 samples; the lead's three terms are computed once per space "
             "and shared, so the candidates after the first that recombine them show the recombination only (0.00).", ""]
    for features, normalize in SPACES:
        part = [row for row in summary if row["features"] == features and row["normalize"] == normalize]
        if not part:
            continue
        lines += [f"## {TITLES[(features, normalize)]}", "",
                  "| candidate | cells | worst gap | within 0.01 | worst AUROC | night 10% | blur 10% | rare L<0.5 | common L<0.5 | weight | s/fit |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for row in part:
            lines.append(f"| {row['candidate']} | {row['cells']} | {row['worst_gap']:+.3f} | {row['within_001']} | {row['worst_auroc']:.3f} "
                         f"| {row['night_10']:.3f} | {row['blur_10']:.3f} | {row['rare_below_half_strong']:.3f} | "
                         f"{row['common_below_half']:.3f} | {row['weight_share']:.3f} | {row['seconds']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds per cell (peers.json holds 2)")
    parser.add_argument("--candidates", default=",".join(CANDIDATES), help=f"comma-separated, of {sorted(CANDIDATES)}")
    parser.add_argument("--spaces", default="all", help="all, or embeddings (the default feature space only)")
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from results/screen.json")
    parser.add_argument("--merge", action="store_true", help="keep the other candidates' rows of results/screen.json")
    args = parser.parse_args()
    if args.rewrite:
        stored = json.loads((RESULTS / "screen.json").read_text())
        seeds = len({row["seed"] for row in stored["rows"]})
        write_results("screen", stored, render(stored["summary"], stored["machine"]["command"], seeds) + stored.get("footer", ""))
        return
    names = [c for c in args.candidates.split(",") if c]
    unknown = sorted(set(names) - set(CANDIDATES))
    if unknown:
        raise SystemExit(f"unknown candidate(s) {unknown}; expected some of {sorted(CANDIDATES)}")
    spaces = SPACES if args.spaces == "all" else tuple(s for s in SPACES if s[0] == args.spaces)
    start = time.perf_counter()
    rows = evaluate({n: CANDIDATES[n] for n in names}, args.kinds.split(","), SHARES, range(args.seeds), spaces)
    command = " ".join(["python benchmarks/screen.py", *sys.argv[1:]])
    footer = f"\nWall time {time.perf_counter() - start:.0f} s on {machine()['cpu_count']} cores.\n"
    if args.merge:
        stored = json.loads((RESULTS / "screen.json").read_text())
        rows = [row for row in stored["rows"] if row["candidate"] not in names] + rows
        command = f"{stored['machine']['command']}; then {command} (these candidates' rows replaced)"
        footer = stored.get("footer", "") + footer
    summary = summarise(rows, best_peers())
    text = render(summary, command, args.seeds) + footer
    print(text)
    write_results("screen", {"machine": {**machine(), "command": command}, "rows": rows, "summary": summary, "footer": footer}, text)


if __name__ == "__main__":
    main()
