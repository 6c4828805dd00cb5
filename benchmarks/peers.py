"""The default likelihood against what a user would pick instead, on rare kinds and shares beyond
the equity benchmark's, with the share of the total weight the rare images get.

Rare kinds (scikit-learn digits, 8x8): invert, blur, night (compact styles), rotate, speckle
(scattered), and three that driving data holds: occlude (a gray 4x4 occluder over part of the
digit), glare (a saturated bright spot), motion (a horizontal smear). Each at rare shares of 0.5%,
2% and 10% of the training set (60% of the 1,797 digits). Feature spaces: EfficientNet-Lite0
embeddings (normalised, the default) and raw pixels (normalised, the default, and not).

Choices, all on the same PCA-50 space the default reads:
- multiscale_groups (the default), multiscale, groups, density: ours (``neighbourhood_likelihoods``);
- cluster (paper): every-point openTSNE 3-D + DBSCAN with the automatic eps, |C_i| / max |C|;
- LOF: scikit-learn ``LocalOutlierFactor(n_neighbors=20)``'s negative outlier factor;
- IsolationForest: scikit-learn's, 200 trees, ``score_samples``;
- cleanlab: ``Datalab.find_issues(features=..., issue_types={"outlier": {}})``'s outlier score
  (skipped, and said, when cleanlab is not installed: ``pip install 'cleanlab[datalab]'``).

AUROC of the rarity score for finding the rare training images, medians over seeds. For the
likelihoods (ours and the paper's), the rare images' share of the total weight under the GFL
weight each is shipped with (ours: eta 0.1, gamma 2; the paper's: eta 1, gamma 5), beside the
oracle's: weighting by inverse kind frequency gives the rare kind half of the total. A ranking is
not a weight: the peers give scores, not weights, so they have no share.

    python benchmarks/peers.py [--seeds 3] [--quick]

Writes benchmarks/results/peers.md and .json.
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
from run import DRIVING_STYLES, EXTRA_STYLES, STYLES, digits_task  # noqa: E402

from datasetequity.clustering import cluster_points  # noqa: E402
from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.likelihood import cluster_likelihood  # noqa: E402
from datasetequity.projection import fit_pca, project  # noqa: E402
from datasetequity.weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight  # noqa: E402

KINDS = (*STYLES, *EXTRA_STYLES, *DRIVING_STYLES)
SHARES = (0.005, 0.02, 0.10)
SPACES = (("embeddings", True), ("raw", True), ("raw", False))
TITLES = {("embeddings", True): "EfficientNet-Lite0 embeddings, normalised (the default)",
          ("raw", True): "raw pixels, normalised (the default)", ("raw", False): "raw pixels, not normalised"}
DEFAULT = "calibrated"
OURS = (DEFAULT, "multiscale_groups", "lof", "global", "frequency", "multiscale", "groups", "density")
PEERS = ("cluster (paper: every-point t-SNE + DBSCAN)", "LOF (k=20)", "IsolationForest", "cleanlab outlier")
SHIPPED_GFL = {DEFAULT: (DEFAULT_ETA, DEFAULT_GAMMA), "multiscale_groups": (0.1, 2.0), "cluster (paper: every-point t-SNE + DBSCAN)": (1.0, 5.0)}


def _auroc(rare, score) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(rare, score))


def _share(rare, likelihood, eta, gamma) -> float:
    weights = generalized_focal_weight(np.asarray(likelihood, dtype=np.float64), eta=eta, gamma=gamma)
    return float(weights[rare].sum() / weights.sum())


def _cleanlab_scores(space: np.ndarray):
    try:
        from cleanlab import Datalab
    except ImportError:
        return None
    lab = Datalab(data={"row": list(range(len(space)))})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lab.find_issues(features=np.ascontiguousarray(space, dtype=np.float32), issue_types={"outlier": {}})
    return 1.0 - lab.get_issues("outlier")["outlier_score"].to_numpy()


def local_outlier_factor(space: np.ndarray) -> np.ndarray:
    """The LOF peer's score: scikit-learn's local outlier factor (k=20) of every row, about 1 for a
    sample as dense as its neighbours, above 1 for one sparser than them."""
    from sklearn.neighbors import LocalOutlierFactor

    return -LocalOutlierFactor(n_neighbors=20).fit(space).negative_outlier_factor_


def evaluate(task: dict, seed: int, share: float, peers: bool = True) -> list[dict]:
    from sklearn.ensemble import IsolationForest

    rare = task["rare_train"]
    rows = []
    for features, normalize in SPACES:
        X = np.asarray(task["embeddings"] if features == "embeddings" else task["raw"], dtype=np.float32)
        base = {"kind": task["name"].split("/")[1], "share": share, "features": features, "normalize": normalize, "seed": seed,
                "n_rare": int(rare.sum()), "n": int(len(rare))}
        start = time.perf_counter()
        _, space = fit_pca(X, 50, seed, normalize)
        neighbourhood = neighbourhood_likelihoods(space, seed=seed)
        ours_seconds = time.perf_counter() - start
        for name in OURS:
            likelihood = getattr(neighbourhood, name)
            row = {**base, "choice": name, "auroc": _auroc(rare, 1 - likelihood), "seconds": ours_seconds}
            if name in SHIPPED_GFL:
                row["weight_share"] = _share(rare, likelihood, *SHIPPED_GFL[name])
                row["rare_below_half"] = float(np.mean(likelihood[rare] < 0.5))
                row["common_below_half"] = float(np.mean(likelihood[~rare] < 0.5))
            rows.append(row)
        if not peers:
            continue
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            points = project(X, "tsne3d", seed=seed, normalize=normalize, tsne_max_samples=0).points
            labels = cluster_points(points, method="dbscan").labels
        cluster = cluster_likelihood(labels, "singleton").likelihood
        name = PEERS[0]
        rows.append({**base, "choice": name, "auroc": _auroc(rare, 1 - cluster), "seconds": time.perf_counter() - start,
                     "weight_share": _share(rare, cluster, *SHIPPED_GFL[name])})
        start = time.perf_counter()
        rows.append({**base, "choice": PEERS[1], "auroc": _auroc(rare, local_outlier_factor(space)),
                     "seconds": time.perf_counter() - start})
        start = time.perf_counter()
        forest = IsolationForest(n_estimators=200, random_state=seed).fit(space)
        rows.append({**base, "choice": PEERS[2], "auroc": _auroc(rare, -forest.score_samples(space)), "seconds": time.perf_counter() - start})
        start = time.perf_counter()
        scores = _cleanlab_scores(space)
        if scores is not None:
            rows.append({**base, "choice": PEERS[3], "auroc": _auroc(rare, scores), "seconds": time.perf_counter() - start})
    return rows


def render(rows: list[dict], command: str) -> str:
    import pandas as pd

    table = pd.DataFrame(rows)
    seeds = sorted(table["seed"].unique())
    lines = ["# The default likelihood against its peers", "",
             f"Command: `{command}`. AUROC of each choice's rarity score for finding the rare training images (medians over "
             f"{len(seeds)} seed(s)), on 1,078 training digits with one rare kind at the share in the column's name (0.5% is "
             "about 5 images, 2% about 22, 10% about 108). Every choice reads the same PCA-50 space (of the normalised rows "
             "where the space is normalised); the paper's cluster likelihood runs an every-point openTSNE + DBSCAN. "
             "'worst' is the lowest over the columns; 'gap' is the default's AUROC minus the best peer's in each column, "
             "its lowest shown. The default is calibrated (docs/method.md); multiscale_groups was the default before it, lof, "
             "global and frequency are its terms. The weight tables give the rare images' share of the total weight under the "
             f"GFL weight each likelihood ships with (calibrated: eta {DEFAULT_ETA:g}, gamma {DEFAULT_GAMMA:g}; multiscale_groups, "
             "the default before: eta 0.1, gamma 2; the paper's cluster: eta 1, gamma 5), "
             "beside the oracle's (inverse kind frequency): 0.500 everywhere.", ""]
    if PEERS[3] not in set(table["choice"]):
        lines += ["cleanlab was not installed for this run, so it has no rows (`pip install 'cleanlab[datalab]'`).", ""]
    table["column"] = table["kind"] + " " + (table["share"] * 100).map(lambda v: f"{v:g}%")
    columns = [f"{k} {s * 100:g}%" for k in KINDS for s in SHARES if f"{k} {s * 100:g}%" in set(table["column"])]
    order = [*OURS, *PEERS]
    for features, normalize in SPACES:
        part = table[(table["features"] == features) & (table["normalize"] == normalize)]
        if part.empty:
            continue
        med = part.groupby(["choice", "column"])["auroc"].median().unstack("column").reindex(columns=columns)
        med = med.reindex([c for c in order if c in med.index])
        peers = med.loc[[c for c in PEERS if c in med.index]]
        gap = med.loc[DEFAULT] - peers.max()
        lines += [f"## {TITLES[(features, normalize)]}", "", "AUROC:", ""]
        lines += ["| choice | " + " | ".join(columns) + " | worst |", "|---|" + "---|" * (len(columns) + 1)]
        for choice in med.index:
            lines.append(f"| {choice} | " + " | ".join(f"{v:.3f}" for v in med.loc[choice]) + f" | {med.loc[choice].min():.3f} |")
        lines.append("| gap: default minus best peer | " + " | ".join(f"{v:+.3f}" for v in gap) + f" | {gap.min():+.3f} |")
        lines += ["", "Rare images' share of the total weight (the oracle's: 0.500):", ""]
        shares = part.dropna(subset=["weight_share"]).groupby(["choice", "column"])["weight_share"].median().unstack("column")
        shares = shares.reindex(columns=columns)
        lines += ["| likelihood, GFL | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
        for choice in shares.index:
            eta, gamma = SHIPPED_GFL[choice]
            lines.append(f"| {choice}, eta {eta:g} gamma {gamma:g} | " + " | ".join(f"{v:.3f}" for v in shares.loc[choice]) + " |")
        lines += ["", f"How the default's likelihood reads as a count: the share of the rare images with L < 0.5 (rare) and "
                  "of the other images (common), beside the AUROC; the issue asks for rare near 1 wherever AUROC >= 0.9:", "",
                  "| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
        default = part[part["choice"] == DEFAULT].groupby("column")[["rare_below_half", "common_below_half"]].median().reindex(columns)
        lines.append("| AUROC | " + " | ".join(f"{v:.3f}" for v in med.loc[DEFAULT]) + " |")
        lines.append("| rare L < 0.5 | " + " | ".join(f"{v:.3f}" for v in default["rare_below_half"]) + " |")
        lines.append("| common L < 0.5 | " + " | ".join(f"{v:.3f}" for v in default["common_below_half"]) + " |")
        lines.append("")
    seconds = table.groupby("choice")["seconds"].median().reindex([c for c in order if c in set(table["choice"])])
    lines += ["Median seconds per fit (2 cores; ours: PCA + one neighbour search and the block distances for all of them): "
              + ", ".join(f"{c} {s:.2f}" for c, s in seconds.items()), ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="one seed, two kinds, the 2% share")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from results/peers.json")
    parser.add_argument("--keep-peers", action="store_true",
                        help="measure ours only and keep the peers' rows of results/peers.json (the same tasks and seeds; the "
                             "peers read none of the estimators this measures)")
    args = parser.parse_args()
    if args.rewrite:
        stored = json.loads((RESULTS / "peers.json").read_text())
        write_results("peers", stored, render(stored["rows"], stored["machine"]["command"]))
        return
    kinds = ("occlude", "night") if args.quick else KINDS
    shares = (0.02,) if args.quick else SHARES
    seeds = range(1 if args.quick else args.seeds)
    kept, note = [], ""
    if args.keep_peers:
        stored = json.loads((RESULTS / "peers.json").read_text())
        kept = [row for row in stored["rows"] if row["choice"] in PEERS and row["seed"] in seeds]
        note = f" --keep-peers (the peers' rows kept from: `{stored['machine'].get('command', 'an earlier run')}`)"
    rows = []
    for kind in kinds:
        for share in shares:
            for seed in seeds:
                task = digits_task(kind, seed, share, with_embeddings=True)
                rows += evaluate(task, seed, share, peers=not args.keep_peers)
                print(kind, share, seed, "done", flush=True)
    rows += kept
    command = f"python benchmarks/peers.py --seeds {args.seeds}{' --quick' if args.quick else ''}{note}"
    text = render(rows, command)
    print(text)
    write_results("peers-quick" if args.quick else "peers", {"machine": {**machine(), "command": command}, "rows": rows}, text)


if __name__ == "__main__":
    main()
