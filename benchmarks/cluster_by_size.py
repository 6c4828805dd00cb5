"""DBSCAN (auto eps) or HDBSCAN: which finds rare styles better, by dataset size?

Digits with 3% of the training images inverted or blurred (as in benchmarks/equity), subsampled
to N training images, EfficientNet-Lite0 embeddings, PCA + 3-D t-SNE, singleton noise policy.
AUROC of (1 - L) for the rare-style samples; means over seeds.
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


def main() -> None:
    rows, raw = [], []
    for style in ("invert", "blur"):
        for n in SIZES:
            scores = {"dbscan": [], "hdbscan": []}
            for seed in SEEDS:
                task = equity.digits_task(style, seed, 0.03, with_embeddings=True)
                rng = np.random.default_rng(seed)
                rare_idx, common_idx = np.flatnonzero(task["rare_train"]), np.flatnonzero(~task["rare_train"])
                n_rare = max(2, round(0.03 * n))
                pick = np.concatenate([rng.choice(rare_idx, min(n_rare, rare_idx.size), replace=False),
                                       rng.choice(common_idx, n - min(n_rare, rare_idx.size), replace=False)])
                X, rare = task["embeddings"][pick], task["rare_train"][pick]
                for method in scores:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        model = DatasetEquity(cluster=method, seed=seed).fit(X)
                    scores[method].append(float(roc_auc_score(rare, 1 - model.likelihood_)))
                    raw.append({"style": style, "n": n, "seed": seed, "method": method, "auroc": scores[method][-1], "n_rare": int(rare.sum())})
            rows.append([style, n, int(round(0.03 * n)) or 2, float(np.mean(scores["dbscan"])), float(np.mean(scores["hdbscan"]))])
            print(rows[-1], flush=True)
    payload = {"machine": machine(), "sizes": SIZES, "seeds": SEEDS, "runs": raw}
    md = ("# DBSCAN or HDBSCAN by dataset size\n\n" + __doc__.split("\n\n")[1].replace("\n", " ") +
          f"\n\nCommand: `{payload['machine']['command']}` on {payload['machine']['date']}.\n\n" +
          markdown_table(["style", "N training images", "rare images", "AUROC DBSCAN (auto eps)", "AUROC HDBSCAN"], rows))
    write_results("cluster_by_size", payload, md)
    print(md)


if __name__ == "__main__":
    main()
