"""DBSCAN (auto eps) or HDBSCAN: which finds rare styles better, by dataset size?

Digits with 3% of the training images inverted or blurred (as in benchmarks/equity), subsampled
to N training images, EfficientNet-Lite0 embeddings, PCA + 3-D t-SNE, singleton noise policy.
AUROC of (1 - L) of the cluster likelihood for the rare-style samples, means over seeds, in two
settings: with `--likelihood cluster` (the clusters are the likelihood; t-SNE at Barnes-Hut angle
0.5) and with the shipped defaults, where the clusters only fill the `cluster` column and the
report's picture (angle 0.8). Clusters: the number found (noise not counted), mean over seeds.
Run: python benchmarks/cluster_by_size.py
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, markdown_table, write_results  # noqa: E402

import run as equity  # noqa: E402

from datasetequity import DatasetEquity  # noqa: E402

SIZES = (50, 100, 200, 400, 800, 1000)
SEEDS = (0, 1, 2)


SETTINGS = {"likelihood cluster": {"likelihood": "cluster"}, "picture": {"clusters": "fit"}}  # the picture: what the report fits
METHODS = {"dbscan": "DBSCAN (auto eps)", "hdbscan": "HDBSCAN"}


def main() -> None:
    rows, raw = [], []
    for style in ("invert", "blur"):
        for n in SIZES:
            scores = {(setting, method): [] for setting in SETTINGS for method in METHODS}
            clusters = {key: [] for key in scores}
            for seed in SEEDS:
                task = equity.digits_task(style, seed, 0.03, with_embeddings=True)
                rng = np.random.default_rng(seed)
                rare_idx, common_idx = np.flatnonzero(task["rare_train"]), np.flatnonzero(~task["rare_train"])
                n_rare = max(2, round(0.03 * n))
                pick = np.concatenate([rng.choice(rare_idx, min(n_rare, rare_idx.size), replace=False),
                                       rng.choice(common_idx, n - min(n_rare, rare_idx.size), replace=False)])
                X, rare = task["embeddings"][pick], task["rare_train"][pick]
                for (setting, method), mine in scores.items():
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        model = DatasetEquity(cluster=method, seed=seed, **SETTINGS[setting]).fit(X)
                    # the cluster likelihood in both settings (the default's `likelihood` is another estimator)
                    mine.append(float(roc_auc_score(rare, 1 - model.likelihoods_["cluster"])))
                    clusters[(setting, method)].append(int(model.n_clusters_))
                    raw.append({"style": style, "n": n, "seed": seed, "setting": setting, "method": method, "auroc": mine[-1],
                                "n_clusters": int(model.n_clusters_), "n_rare": int(rare.sum())})
            rows.append([style, n, int(round(0.03 * n)) or 2, *(float(np.mean(scores[key])) for key in scores),
                         *(round(float(np.mean(clusters[("picture", m)])), 1) for m in METHODS)])
            print(rows[-1], flush=True)
    payload = {"machine": machine(), "sizes": SIZES, "seeds": SEEDS, "runs": raw}
    headers = ["style", "N training images", "rare images", *(f"AUROC {METHODS[m]}, {s}" for s in SETTINGS for m in METHODS),
               *(f"clusters found, picture, {METHODS[m]}" for m in METHODS)]
    md = ("# DBSCAN or HDBSCAN by dataset size\n\n" + __doc__.split("\n\n")[1].replace("\n", " ") +
          f"\n\nCommand: `{payload['machine']['command']}` on {payload['machine']['date']}.\n\n" + markdown_table(headers, rows))
    write_results("cluster_by_size", payload, md)
    print(md)


if __name__ == "__main__":
    main()
