"""Why the default likelihood trails a peer where it does: what the rare images look like to it.

For every kind, share and feature space of benchmarks/results/peers.md (same tasks, same seeds,
the same PCA-50 space the default reads), this measures what decides a neighbourhood estimator:

- **group**: the rare images against the largest scale the default judges (15% of the data, K
  images, its ``global`` term's): how many there are, and what share of a rare image's 10 and K nearest neighbours are
  rare (a rare kind that is its own group, or one mixed into common images);
- **density**: the rare images' distance to their 10th and K-th nearest neighbour over the common
  images' (below 1: denser than common data, which a density reads as typical);
- **local contrast**: LOF (k=20), the rare images' median over the common's (what LOF sees);
- **mutual group**: the median size of a rare image's mutual-10-NN group and its share of rare
  images (the default's ``groups`` term);
- **ceiling**: benchmarks/results/separability.json, what a classifier told the kind reaches.

and gives each cell where the default misses AUROC 0.9 or trails the best peer (peers.json) by
more than 0.01 the reason the measurements show. Two lower-of combinations a user could build
from the peers are scored beside it, as evidence of what would close each gap and what it costs
elsewhere: the default with the paper's every-point t-SNE + DBSCAN cluster likelihood, and the
default with min(1, 1/LOF)^2.

    python benchmarks/peers_why.py [--seeds 2] [--quick] [--rewrite]

Reads benchmarks/results/peers.json and separability.json; writes benchmarks/results/peers_why.md
and .json.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import RESULTS, machine, write_results  # noqa: E402
from peers import KINDS, PEERS, SHARES, SPACES, TITLES, local_outlier_factor  # noqa: E402
from run import digits_task  # noqa: E402

from datasetequity.clustering import cluster_points  # noqa: E402
from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.fit_options import OPTIONS_BY_NAME  # noqa: E402
from datasetequity.likelihood import GLOBAL_SHARE, cluster_likelihood, mutual_groups  # noqa: E402
from datasetequity.projection import fit_pca, project  # noqa: E402

TARGET, TOLERANCE = 0.9, 0.01
CANDIDATES = ("default ∧ cluster", "default ∧ LOF")


def _auroc(rare, score) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(rare, score))


def lowered_by_lof(likelihood: np.ndarray, lof: np.ndarray) -> np.ndarray:
    """The lead this file scores: a likelihood lowered to min(1, 1/LOF)^2 where LOF sees a sample
    sparser than its neighbours."""
    return np.minimum(likelihood, np.minimum(1.0, 1.0 / lof) ** 2)


def measure(task: dict, seed: int, share: float, with_cluster: bool) -> list[dict]:
    from sklearn.neighbors import NearestNeighbors

    rare = task["rare_train"]
    labels = task["train"][1].numpy()
    n = len(rare)
    largest = max(5, round(GLOBAL_SHARE * n))
    rows = []
    for features, normalize in SPACES:
        X = np.asarray(task["embeddings"] if features == "embeddings" else task["raw"], dtype=np.float32)
        _, space = fit_pca(X, 50, seed, normalize)
        default = getattr(neighbourhood_likelihoods(space, seed=seed), OPTIONS_BY_NAME["likelihood"].default)
        distances, indices = NearestNeighbors(n_neighbors=largest + 1).fit(space).kneighbors(space)
        distances, indices = distances[:, 1:], indices[:, 1:]
        groups = mutual_groups(indices, 10, distances)
        group_rare_share = np.bincount(groups, weights=rare) / np.bincount(groups)
        lof = local_outlier_factor(space)
        row = {"kind": task["name"].split("/")[1], "share": share, "features": features, "normalize": normalize, "seed": seed,
               "n": n, "n_rare": int(rare.sum()), "largest_scale": int(largest),
               "largest_common_class": int(np.bincount(labels[~rare]).max()),
               "default": _auroc(rare, 1 - default),
               "rare_neighbours_10": float(np.median(rare[indices[rare, :10]].mean(axis=1))),
               "rare_neighbours_largest": float(np.median(rare[indices[rare, :largest]].mean(axis=1))),
               "distance_ratio_10": float(np.median(distances[rare, 9]) / np.median(distances[~rare, 9])),
               "distance_ratio_largest": float(np.median(distances[rare, largest - 1]) / np.median(distances[~rare, largest - 1])),
               "lof_ratio": float(np.median(lof[rare]) / np.median(lof[~rare])),
               "group_size": float(np.median(np.bincount(groups)[groups[rare]])),
               "group_rare_share": float(np.median(group_rare_share[groups[rare]])),
               "default ∧ LOF": _auroc(rare, 1 - lowered_by_lof(default, lof))}
        if with_cluster:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                points = project(X, "tsne3d", seed=seed, normalize=normalize, tsne_max_samples=0).points
                cluster = cluster_likelihood(cluster_points(points, method="dbscan").labels, "singleton").likelihood
            row["default ∧ cluster"] = _auroc(rare, 1 - np.minimum(default, cluster))
        rows.append(row)
    return rows


def reason(cell: dict) -> str:
    """The measurement that explains a cell's shortfall, in words (empty where the default meets both bars)."""
    if cell["default"] >= TARGET and cell["gap"] >= -TOLERANCE:
        return ""
    if cell["ceiling"] < 0.95:
        return f"beyond the features: a classifier told the kind reaches {cell['ceiling']:.3f}"
    if cell["n_rare"] > cell["largest_scale"] and cell["rare_neighbours_largest"] >= 0.5:
        return (f"one group larger than the largest scale: {cell['n_rare']:.0f} rare images ({cell['rare_neighbours_largest']:.0%} "
                f"of their {cell['largest_scale']:.0f} nearest are rare) against {cell['largest_common_class']:.0f} in the largest "
                "common digit class; by count as common as a class, and the default judges no group above 15% of the data")
    if cell["rare_neighbours_10"] < 0.5 and cell["distance_ratio_10"] < 1.3:
        return (f"mixed into common images, at their distances: {1 - cell['rare_neighbours_10']:.0%} of a rare image's 10 "
                f"nearest are common, at only {cell['distance_ratio_10']:.2f}x the common images' 10-NN distance, so a density "
                f"reads it as nearly typical; LOF, which compares it with its own neighbours, sees {cell['lof_ratio']:.2f}x")
    if cell["rare_neighbours_10"] < 0.5:
        return (f"scattered among common images, farther out: {1 - cell['rare_neighbours_10']:.0%} of a rare image's 10 nearest "
                f"are common, at {cell['distance_ratio_10']:.2f}x their 10-NN distance; found (AUROC {cell['default']:.3f}), "
                f"and the common images with neighbours as far rank beside them (the gap: {cell['gap']:+.3f})")
    if cell["distance_ratio_largest"] < 1.0:
        return (f"a group denser than common data, joined to it: {cell['distance_ratio_10']:.2f}x the common images' 10-NN "
                f"distance, {cell['distance_ratio_largest']:.2f}x at the largest scale, in a mutual-neighbour group of "
                f"{cell['group_size']:.0f} images of which {cell['group_rare_share']:.0%} rare")
    return (f"a group of its own beside common images: {cell['rare_neighbours_10']:.0%} rare among its 10 nearest, but at the "
            f"largest scale only {cell['distance_ratio_largest']:.2f}x the common images' distance, and its mutual-neighbour group "
            f"({cell['group_size']:.0f} images, {cell['group_rare_share']:.0%} rare) joins them")


def cells(rows: list[dict]) -> "pd.DataFrame":  # noqa: F821
    """Median over seeds per kind, share and space, joined with peers.json's best peer and separability.json's ceiling."""
    import pandas as pd

    keys = ["kind", "share", "features", "normalize"]
    table = pd.DataFrame(rows).drop(columns="seed").groupby(keys).median().reset_index()
    peers = pd.DataFrame(json.loads((RESULTS / "peers.json").read_text())["rows"])
    peers = peers[peers["choice"].isin(PEERS)].groupby([*keys, "choice"])["auroc"].median().reset_index()
    best = peers.loc[peers.groupby(keys)["auroc"].idxmax()].rename(columns={"choice": "best_peer", "auroc": "best_peer_auroc"})
    separability = pd.DataFrame(json.loads((RESULTS / "separability.json").read_text())["rows"])
    separability["kind"] = separability["task"].str.split("/").str[1]
    ceiling = (separability.groupby(["kind", "features", "normalize", "seed"])["auroc"].max()
               .groupby(["kind", "features", "normalize"]).median().rename("ceiling").reset_index())
    table = table.merge(best, on=keys).merge(ceiling, on=["kind", "features", "normalize"], how="left")
    table["ceiling"] = table["ceiling"].fillna(1.0)
    table["gap"] = table["default"] - table["best_peer_auroc"]
    for name in CANDIDATES:
        if name in table:
            table[f"{name} gap"] = table[name] - table["best_peer_auroc"]
    table["why"] = [reason(cell) for cell in table.to_dict("records")]
    return table


def render(rows: list[dict], command: str, date: str) -> str:
    table = cells(rows)
    seeds = len({row["seed"] for row in rows})
    candidates = [c for c in CANDIDATES if c in table]
    lines = ["# Why the default trails where it does", "",
             f"Command: `{command}` on {date}; medians over {seeds} seed(s), the tasks and seeds of peers.md. For each kind, "
             "share and feature space: the default's AUROC, the best peer's (peers.json) and the ceiling a classifier told "
             "the kind reaches (separability.json); then what the default's neighbourhood sees of the rare images (the "
             "module docstring says how each is measured): 'rare in 10 NN' / 'rare in K NN', the median share of a rare "
             "image's 10 and K nearest neighbours that are rare (K: the largest scale the default judges, 15% of the data, its global term's); 'd10 ratio' / "
             "'dK ratio', the rare images' median distance to their 10th / K-th neighbour over the common images' "
             "(below 1: denser than common data); 'LOF ratio', their median local outlier factor over the common images'; "
             "'group', the median size of a rare image's mutual-10-NN group and its share of rare images. "
             f"'why' is given where the default misses AUROC {TARGET} or trails the best peer by more than {TOLERANCE}. "
             + (f"The last columns score two lower-of combinations with the peers ({', '.join(candidates)}: the default "
                "with the paper's every-point t-SNE + DBSCAN cluster likelihood, and with min(1, 1/LOF_20)^2), as evidence "
                "of what would close a gap and what it costs elsewhere; neither is shipped." if candidates else ""), ""]
    for features, normalize in SPACES:
        part = table[(table["features"] == features) & (table["normalize"] == normalize)]
        if part.empty:
            continue
        part = part.assign(order=[KINDS.index(k) * 10 + SHARES.index(s) for k, s in zip(part["kind"], part["share"])]).sort_values("order")
        short = sum(part["why"] != "")
        lines += [f"## {TITLES[(features, normalize)]}", "",
                  f"The default misses a bar in {short} of {len(part)} cells.", "",
                  "| cell | default | best peer | gap | ceiling | rare / K | rare in 10 NN | rare in K NN | d10 ratio | dK ratio | "
                  "LOF ratio | group | " + " | ".join(candidates) + (" | " if candidates else "") + "why |",
                  "|" + "---|" * (13 + len(candidates))]
        for c in part.to_dict("records"):
            lines.append(
                f"| {c['kind']} {c['share'] * 100:g}% | {c['default']:.3f} | {c['best_peer']} {c['best_peer_auroc']:.3f} | {c['gap']:+.3f} | "
                f"{c['ceiling']:.3f} | {c['n_rare']:.0f} / {c['largest_scale']:.0f} | {c['rare_neighbours_10']:.2f} | "
                f"{c['rare_neighbours_largest']:.2f} | {c['distance_ratio_10']:.2f} | {c['distance_ratio_largest']:.2f} | "
                f"{c['lof_ratio']:.2f} | {c['group_size']:.0f} ({c['group_rare_share']:.0%} rare) | "
                + "".join(f"{c[name]:.3f} | " for name in candidates) + f"{c['why'] or 'meets both'} |")
        lines += ["", "Over these cells:", ""]
        lines.append(f"- the default: within {TOLERANCE} of the best peer in {sum(part['gap'] >= -TOLERANCE)} of {len(part)}, "
                     f"AUROC >= {TARGET} in {sum(part['default'] >= TARGET)}, worst {part['default'].min():.3f}, widest gap {part['gap'].min():+.3f};")
        for name in candidates:
            lines.append(f"- {name}: within {TOLERANCE} of the best peer in {sum(part[f'{name} gap'] >= -TOLERANCE)} of {len(part)}, "
                         f"AUROC >= {TARGET} in {sum(part[name] >= TARGET)}, worst {part[name].min():.3f}, widest gap "
                         f"{part[f'{name} gap'].min():+.3f}; better than the default in {sum(part[name] > part['default'] + TOLERANCE)} "
                         f"cells, worse in {sum(part[name] < part['default'] - TOLERANCE)};")
        reasons = part.loc[part["why"] != "", "why"].str.split(":").str[0].value_counts()
        lines.append("- reasons: " + "; ".join(f"{why} ({count})" for why, count in reasons.items()) + ".")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 (peers.md ran 2)")
    parser.add_argument("--quick", action="store_true", help="one seed, two kinds, the 2%% share, no t-SNE")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from results/peers_why.json")
    parser.add_argument("--no-cluster", dest="cluster", action="store_false",
                        help="leave out the 'default with the cluster likelihood' column (its every-point t-SNE is most of the time)")
    args = parser.parse_args()
    if args.rewrite:
        stored = json.loads((RESULTS / "peers_why.json").read_text())
        write_results("peers_why", stored, render(stored["rows"], stored["machine"]["command"], stored["machine"]["date"]))
        return
    kinds = ("occlude", "night") if args.quick else KINDS
    shares = (0.02,) if args.quick else SHARES
    rows = []
    for kind in kinds:
        for share in shares:
            for seed in range(1 if args.quick else args.seeds):
                rows += measure(digits_task(kind, seed, share, with_embeddings=True), seed, share, with_cluster=args.cluster and not args.quick)
                print(kind, share, seed, "done", flush=True)
    info = machine()
    command = "python benchmarks/peers_why.py" + (" --quick" if args.quick else f" --seeds {args.seeds}") + ("" if args.cluster else " --no-cluster")
    text = render(rows, command, info["date"])
    print(text)
    write_results("peers_why-quick" if args.quick else "peers_why", {"machine": {**info, "command": command}, "rows": rows}, text)


if __name__ == "__main__":
    main()
