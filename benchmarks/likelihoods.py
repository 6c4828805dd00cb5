"""Which likelihood finds which rare kind: AUROC of (1 - L) per estimator, projection and clustering.

Rare kinds (scikit-learn digits unless said; the rare share of the training set in brackets):
- invert, blur, night (3%): compact rare styles, the equity benchmark's own;
- rotate, speckle (2%): scattered rare images, each unlike the others;
- burst (3 bursts of 20 jittered near-duplicate frames, about 5%): each burst one rare scene (a
  digit turned a quarter, with a lifted black level) seen 20 times with small shifts and sensor
  noise, as rare scenes come in driving data;
- photos/night (3%): night crops of six real photos.
Each on raw pixels and on EfficientNet-Lite0 embeddings. Estimators: ``cluster`` (the paper's
|C_i| / max |C| after each projection and clustering), ``density`` (k-NN distance, k = 10),
``multiscale`` (k-NN distance at several data-chosen scales) and ``combined`` (the lower of
multiscale and cluster) - see docs/method.md. Wall time of each choice beside it (density and multiscale share one
neighbour search). Seeds: --seeds (medians over seeds in the summary).

    python benchmarks/likelihoods.py [--seeds 3] [--quick]

Writes benchmarks/results/likelihoods.md and .json.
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
from _common import machine, write_results  # noqa: E402
from run import _digits_variants, burst_task, digits_task, efficientnet_embeddings, photo_task  # noqa: E402

from datasetequity.clustering import cluster_points  # noqa: E402
from datasetequity.likelihood import cluster_likelihood, neighbourhood_likelihoods  # noqa: E402
from datasetequity.projection import fit_pca, project  # noqa: E402

CONFIGS = (("tsne3d", "dbscan"), ("tsne3d", "hdbscan"), ("pca", "dbscan"))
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


def evaluate(task: dict, seed: int) -> list[dict]:
    rows = []
    rare = task["rare_train"]
    for features in ("raw", "embeddings"):
        X = np.asarray(task[features], dtype=np.float32)
        start = time.perf_counter()
        _, reduced = fit_pca(X, 50, seed)
        pca_seconds = time.perf_counter() - start
        start = time.perf_counter()
        neighbourhood = neighbourhood_likelihoods(reduced, seed=seed)
        knn_seconds = time.perf_counter() - start + pca_seconds
        for estimator, values in (("density", neighbourhood.density), ("multiscale", neighbourhood.multiscale)):
            rows.append({"task": task["name"], "features": features, "seed": seed, "estimator": estimator, "projection": "pca50",
                         "clustering": "-", "auroc": _auroc(rare, values), "seconds": knn_seconds})
        for projection in ("tsne3d", "pca"):
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                points = project(X, projection, seed=seed).points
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
                rows.append({"task": task["name"], "features": features, "seed": seed, "estimator": "cluster", "projection": projection,
                             "clustering": clustering, "auroc": _auroc(rare, cluster), "seconds": seconds})
                rows.append({"task": task["name"], "features": features, "seed": seed, "estimator": "combined", "projection": projection,
                             "clustering": clustering, "auroc": _auroc(rare, np.minimum(cluster, neighbourhood.multiscale)),
                             "seconds": seconds + knn_seconds})
    return rows


def summary(rows: list[dict]) -> str:
    import pandas as pd

    table = pd.DataFrame(rows)
    table["choice"] = table["estimator"] + " (" + table["projection"] + ", " + table["clustering"] + ")"
    table.loc[table["clustering"] == "-", "choice"] = table["estimator"] + " (PCA 50)"
    med = table.groupby(["features", "choice", "task"])["auroc"].median().unstack("task")[list(dict.fromkeys(table["task"]))]
    worst = med.min(axis=1)
    seconds = table.groupby(["features", "choice"])["seconds"].median()
    lines = []
    for features in ("raw", "embeddings"):
        part = med.loc[features]
        lines += [f"### {'raw pixels' if features == 'raw' else 'EfficientNet-Lite0 embeddings'}", "",
                  "| choice | " + " | ".join(part.columns) + " | worst | median seconds |",
                  "|---|" + "---|" * (len(part.columns) + 2)]
        for choice in part.index:
            cells = " | ".join(f"{v:.3f}" for v in part.loc[choice])
            lines.append(f"| {choice} | {cells} | {worst.loc[(features, choice)]:.3f} | {seconds.loc[(features, choice)]:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="one seed, three tasks")
    args = parser.parse_args()
    tasks = TASKS[:1] + TASKS[3:6:2] if args.quick else TASKS
    seeds = range(1 if args.quick else args.seeds)
    rows = []
    for name in tasks:
        for seed in seeds:
            task = make_task(name, seed)
            rows += evaluate(task, seed)
            print(name, seed, "done", flush=True)
    text = summary(rows)
    print(text)
    header = ["# Likelihood estimators against rare kinds", "",
              f"Command: `python benchmarks/likelihoods.py --seeds {args.seeds}{' --quick' if args.quick else ''}`. "
              f"AUROC of (1 - L) for finding the rare training images, medians over {len(seeds)} seed(s); "
              "'worst' is the lowest over the rare kinds. Seconds: the choice's own wall time on 2 cores "
              "(projection + clustering, or PCA + neighbour search), median over tasks and seeds.", ""]
    write_results("likelihoods-quick" if args.quick else "likelihoods", {"machine": machine(), "rows": rows}, "\n".join(header) + text)


if __name__ == "__main__":
    main()
