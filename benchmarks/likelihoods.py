"""Which likelihood finds which rare kind: AUROC of (1 - L) per estimator, projection and clustering.

Rare kinds (scikit-learn digits unless said; the rare share of the training set in brackets):
- invert, blur, night (3%): compact rare styles, the equity benchmark's own;
- rotate, speckle (2%): scattered rare images, each unlike the others;
- burst (3 bursts of 20 jittered near-duplicate frames, about 5%): each burst one rare scene (a
  digit turned a quarter, with a lifted black level) seen 20 times with small shifts and sensor
  noise, as rare scenes come in driving data;
- photos/night (3%): night crops of six real photos.
Each on raw pixels and on EfficientNet-Lite0 embeddings, each with and without dividing every
row by its norm before PCA (``normalize``, the default for analyze). Estimators: ``cluster`` (the
paper's |C_i| / max |C| after each projection and clustering), ``density`` (k-NN distance,
k = 10), ``multiscale`` (k-NN distance at several data-chosen scales), ``groups`` (the size of the
mutual-nearest-neighbour group), ``multiscale_groups`` (the lower of multiscale and groups, the
default before calibrated), ``combined`` (the lower of multiscale and cluster), ``lof``, ``global``
and ``frequency`` (the default's terms) and ``calibrated`` (the default) - see docs/method.md. Wall time of
each choice beside it (density, multiscale and groups share one neighbour search). Seeds: --seeds
(medians over seeds in the summary).

    python benchmarks/likelihoods.py [--seeds 3] [--quick]

Writes benchmarks/results/likelihoods.md and .json.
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
from run import _digits_variants, burst_task, digits_task, efficientnet_embeddings, photo_task  # noqa: E402

from datasetequity.clustering import cluster_points  # noqa: E402
from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.likelihood import cluster_likelihood  # noqa: E402
from datasetequity.projection import fit_pca, project, unit_rows  # noqa: E402

CONFIGS = (("tsne3d", "dbscan"), ("tsne3d", "hdbscan"), ("pca", "dbscan"))
# (features, normalize): the default for embeddings first
FEATURES = (("embeddings", True), ("embeddings", False), ("raw", False), ("raw", True))
TITLES = {("embeddings", True): "EfficientNet-Lite0 embeddings, normalised (the default)",
          ("embeddings", False): "EfficientNet-Lite0 embeddings, not normalised (--no-normalize-embeddings)",
          ("raw", False): "raw pixels, not normalised (--no-normalize-embeddings)", ("raw", True): "raw pixels, normalised (the default)"}
TASKS = ("digits/invert", "digits/blur", "digits/night", "digits/rotate", "digits/speckle", "digits/burst", "photos/night")


def make_task(name: str, seed: int) -> dict:
    if name == "digits/burst":
        task = burst_task(seed)
        task["embeddings"] = efficientnet_embeddings(task["images"])
        return task
    if name.startswith("digits/"):
        style = name.split("/")[1]
        fraction = 0.02 if style in ("rotate", "speckle") else 0.03
        task = digits_task(style, seed, fraction)
        _digits_variants(style)
        task["embeddings"] = efficientnet_embeddings(task["images"])
        return task
    task = photo_task(seed, 0.03)
    task["embeddings"] = efficientnet_embeddings(task["images"])
    return task


def _auroc(rare, likelihood) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(rare, 1 - np.asarray(likelihood)))


def supervised_reference(X: np.ndarray, rare: np.ndarray, seed: int) -> float:
    """AUROC of a classifier that is *told* which images are rare: an RBF SVM on 50 principal
    components, 5-fold cross-validated, the best of three C. Not an estimator we ship: a
    measure of how separable the rare kind is in these features at all."""
    from sklearn.decomposition import PCA
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    folds = StratifiedKFold(5, shuffle=True, random_state=seed)
    best = 0.0
    for C in (1.0, 10.0, 100.0):
        model = make_pipeline(StandardScaler(), PCA(min(50, X.shape[1]), random_state=seed), SVC(C=C, class_weight="balanced"))
        scores = cross_val_predict(model, X, rare, cv=folds, method="decision_function")
        best = max(best, roc_auc_score(rare, scores))
    return best


NEIGHBOURHOOD = ("calibrated", "multiscale_groups", "lof", "global", "frequency", "density", "multiscale", "groups")


def evaluate(task: dict, seed: int, clusters: bool = True) -> list[dict]:
    rows = []
    rare = task["rare_train"]
    for features, normalize in FEATURES:
        X = np.asarray(task[features], dtype=np.float32)
        start = time.perf_counter()
        _, reduced = fit_pca(X, 50, seed, normalize)
        pca_seconds = time.perf_counter() - start
        start = time.perf_counter()
        neighbourhood = neighbourhood_likelihoods(reduced, seed=seed)
        knn_seconds = time.perf_counter() - start + pca_seconds
        base = {"task": task["name"], "features": features, "normalize": normalize, "seed": seed}
        if clusters:
            start = time.perf_counter()
            separable = supervised_reference(unit_rows(X) if normalize else X, rare, seed)
            rows.append({**base, "estimator": "supervised reference", "projection": "pca50", "clustering": "labels known",
                         "auroc": separable, "seconds": time.perf_counter() - start})
        for estimator in NEIGHBOURHOOD:
            rows.append({**base, "estimator": estimator, "projection": "pca50", "clustering": "-",
                         "auroc": _auroc(rare, getattr(neighbourhood, estimator)), "seconds": knn_seconds})
        for projection in ("tsne3d", "pca") if clusters else ():
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                points = project(X, projection, seed=seed, normalize=normalize).points
            project_seconds = time.perf_counter() - start
            for p, clustering in CONFIGS:
                if p != projection:
                    continue
                start = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    labels = cluster_points(points, method=clustering).labels
                cluster = cluster_likelihood(labels, "singleton").likelihood
                seconds = project_seconds + time.perf_counter() - start
                rows.append({**base, "estimator": "cluster", "projection": projection, "clustering": clustering,
                             "auroc": _auroc(rare, cluster), "seconds": seconds})
                rows.append({**base, "estimator": "combined", "projection": projection, "clustering": clustering,
                             "auroc": _auroc(rare, np.minimum(cluster, neighbourhood.multiscale)), "seconds": seconds + knn_seconds})
    return rows


def summary(rows: list[dict]) -> str:
    import pandas as pd

    table = pd.DataFrame(rows)
    table["choice"] = table["estimator"] + " (" + table["projection"] + ", " + table["clustering"] + ")"
    table.loc[table["clustering"] == "-", "choice"] = table["estimator"] + " (PCA 50)"
    table.loc[table["clustering"] == "labels known", "choice"] = "supervised reference (labels known: RBF SVM, 5-fold CV)"
    if "normalize" not in table:
        table["normalize"] = False
    med = table.groupby(["features", "normalize", "choice", "task"])["auroc"].median().unstack("task")[list(dict.fromkeys(table["task"]))]
    worst = med.min(axis=1)
    seconds = table.groupby(["features", "normalize", "choice"])["seconds"].median()
    lines = []
    for features, normalize in FEATURES:
        if (features, normalize) not in med.index.droplevel("choice"):
            continue
        part = med.loc[(features, normalize)]
        lines += [f"### {TITLES[(features, normalize)]}", "",
                  "| choice | " + " | ".join(part.columns) + " | worst | median seconds |",
                  "|---|" + "---|" * (len(part.columns) + 2)]
        for choice in part.index:
            cells = " | ".join(f"{v:.3f}" for v in part.loc[choice])
            lines.append(f"| {choice} | {cells} | {worst.loc[(features, normalize, choice)]:.3f} | "
                         f"{seconds.loc[(features, normalize, choice)]:.2f} |")
        lines.append("")
    return "\n".join(lines)


def render(rows: list[dict], command: str) -> str:
    seeds = sorted({r["seed"] for r in rows})
    header = ["# Likelihood estimators against rare kinds", "",
              f"Command: `{command}`. "
              f"AUROC of (1 - L) for finding the rare training images, medians over {len(seeds)} seed(s); "
              "'worst' is the lowest over the rare kinds. Seconds: the choice's own wall time on 2 cores "
              "(projection + clustering, or PCA + neighbour search), median over tasks and seeds. The default is "
              "calibrated (PCA 50) on normalised features; multiscale_groups was the default before it. The supervised reference is not an estimator: a "
              "classifier told which training images are rare (5-fold cross-validated), a rough measure of how "
              "separable each rare kind is in each feature space. It learns from the rare images of the training set "
              "alone (about 22 for the scattered kinds), so it is no ceiling: on turned digits the unsupervised "
              "multiscale does better than it. The ceiling, a classifier given about 1,440 labelled images of each digit "
              "kind, is in separability.md.", ""]
    return "\n".join(header) + summary(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="one seed, three tasks")
    parser.add_argument("--rewrite", action="store_true",
                        help="measure nothing: write the Markdown again from the stored results/likelihoods.json")
    parser.add_argument("--keep-clusters", action="store_true",
                        help="measure the PCA-50 neighbourhood estimators only and keep the other rows of "
                             "results/likelihoods.json (cluster, combined, the supervised reference: the same tasks and seeds, "
                             "and none reads an estimator this measures)")
    args = parser.parse_args()
    if args.rewrite:
        stored = json.loads((RESULTS / "likelihoods.json").read_text())
        write_results("likelihoods", stored, render(stored["rows"], stored["machine"]["command"]))
        return
    tasks = TASKS[:1] + TASKS[3:6:2] if args.quick else TASKS
    seeds = range(1 if args.quick else args.seeds)
    kept, note = [], ""
    if args.keep_clusters:
        stored = json.loads((RESULTS / "likelihoods.json").read_text())
        kept = [row for row in stored["rows"] if row["clustering"] != "-" and row["seed"] in seeds]
        note = f" --keep-clusters (the cluster, combined and supervised rows kept from: `{stored['machine'].get('command')}`)"
    rows = []
    for name in tasks:
        for seed in seeds:
            task = make_task(name, seed)
            rows += evaluate(task, seed, clusters=not args.keep_clusters)
            print(name, seed, "done", flush=True)
    rows += kept
    command = f"python benchmarks/likelihoods.py --seeds {args.seeds}{' --quick' if args.quick else ''}{note}"
    text = render(rows, command)
    print(text)
    write_results("likelihoods-quick" if args.quick else "likelihoods", {"machine": {**machine(), "command": command}, "rows": rows}, text)


if __name__ == "__main__":
    main()
