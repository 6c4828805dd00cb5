"""How separable is each rare digit kind in each feature space, given ample labels?

A ceiling for benchmarks/results/likelihoods.md. There, the "supervised reference" learns from the
rare images of one training set alone (about 22 for the scattered kinds), so it is no ceiling:
the unsupervised estimators beat it on turned digits. Here a classifier is *told* the kind and
given plenty of examples: every digit of the benchmark task's test split (disjoint from its
training images), once plain and once in the rare style (about 1,440 labelled images, half
rare). It then scores the task's training images, and the AUROC of that score for finding the
rare training images is what the features allow a detector that knows the kind exactly. If it
stays below a target, no estimator that does not know the kind can be shown to reach the target
on these features; where it is near 1, a shortfall is the estimator's.

Classifiers: an RBF SVM on 50 principal components (C in 1, 10, 100) and a logistic regression
on the standardised features; the table gives the best of them *on the scored images*, an
optimistic ceiling. Features as likelihoods.md: EfficientNet-Lite0 embeddings and raw pixels,
each divided by its norm or not. Digit kinds only (the burst and photo kinds reach AUROC >= 0.98
without labels there): the compact and scattered kinds of likelihoods.md and the driving kinds of
peers.md (occlude, glare, motion).

    python benchmarks/separability.py [--seeds 3]

Writes benchmarks/results/separability.md and .json.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, markdown_table, write_results  # noqa: E402
from run import DRIVING_STYLES, EXTRA_STYLES, STYLES as COMPACT_STYLES, _digits_variants, digits_embeddings, digits_task  # noqa: E402

from datasetequity.projection import unit_rows  # noqa: E402

STYLES = COMPACT_STYLES + EXTRA_STYLES + DRIVING_STYLES
FEATURES = (("embeddings", True), ("embeddings", False), ("raw", False), ("raw", True))
TITLES = {("embeddings", True): "embeddings, normalised", ("embeddings", False): "embeddings, not normalised",
          ("raw", False): "raw pixels, not normalised", ("raw", True): "raw pixels, normalised"}


def classifiers(seed: int) -> dict:
    from sklearn.decomposition import PCA
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    out = {f"RBF SVM C={C:g}": make_pipeline(StandardScaler(), PCA(50, random_state=seed), SVC(C=C)) for C in (1.0, 10.0, 100.0)}
    out["logistic regression"] = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000))
    return out


def evaluate(style: str, seed: int) -> list[dict]:
    """AUROC of each classifier, trained on the task's test digits (plain and styled), on the
    task's training images, for every feature space."""
    from sklearn.metrics import roc_auc_score

    task = digits_task(style, seed, 0.03 if style in COMPACT_STYLES else 0.02, with_embeddings=True)
    variants = _digits_variants(style)
    test_idx = task["test_idx"]  # the labelled digits: the task's test digits, never among its training images
    labelled = {"embeddings": np.concatenate([digits_embeddings(style, "plain")[test_idx], digits_embeddings(style, "styled")[test_idx]]),
                "raw": np.concatenate([variants["plain"][test_idx], variants["styled"][test_idx]]).reshape(2 * len(test_idx), -1)}
    scored = {"embeddings": task["embeddings"], "raw": task["raw"]}
    target = np.repeat([0, 1], len(test_idx))
    rows = []
    for features, normalize in FEATURES:
        fit_x, score_x = (np.asarray(a, np.float32) for a in (labelled[features], scored[features]))
        if normalize:
            fit_x, score_x = unit_rows(fit_x), unit_rows(score_x)
        for name, model in classifiers(seed).items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model.fit(fit_x, target)
            auroc = float(roc_auc_score(task["rare_train"], model.decision_function(score_x)))
            rows.append({"task": task["name"], "seed": seed, "features": features, "normalize": normalize, "classifier": name,
                         "labelled_images": int(len(target)), "rare_training_images": int(task["rare_train"].sum()), "auroc": auroc})
    return rows


def render(rows: list[dict], command: str, date: str) -> str:
    import pandas as pd

    table = pd.DataFrame(rows)
    seeds = sorted(table["seed"].unique())
    best = table.groupby(["features", "normalize", "task", "seed"])["auroc"].max().groupby(["features", "normalize", "task"]).median()
    tasks = list(dict.fromkeys(table["task"]))
    header = ["# Separability of the rare digit kinds, given ample labels", "",
              f"Command: `{command}` on {date}. A classifier told the kind, trained on every digit of the task's test "
              f"split plain and styled ({int(table['labelled_images'].iloc[0])} labelled images, half rare, disjoint from the "
              "training images), scores the task's training images; AUROC of that score for finding their rare images. "
              f"Best of {table['classifier'].nunique()} classifiers ({', '.join(table['classifier'].unique())}) per run, "
              f"chosen on the scored images (optimistic); median over {len(seeds)} seed(s). What the features allow a detector "
              "that knows the kind: below 0.95, no label-free estimator can be shown to reach 0.95 on them.", ""]
    body = [[TITLES[(f, n)]] + [best.loc[(f, n, t)] for t in tasks] for f, n in FEATURES]
    per_classifier = table.groupby(["features", "normalize", "classifier", "task"])["auroc"].median().unstack("task")[tasks]
    detail = [[TITLES[(f, n)], c] + list(per_classifier.loc[(f, n, c)]) for f, n in FEATURES for c in table["classifier"].unique()]
    return ("\n".join(header) + "\n" + markdown_table(["features"] + tasks, body)
            + "\n## Each classifier (median AUROC over seeds)\n\n" + markdown_table(["features", "classifier"] + tasks, detail))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    rows = []
    for style in STYLES:
        for seed in range(args.seeds):
            rows += evaluate(style, seed)
            print(style, seed, "done", flush=True)
    info = machine()
    text = render(rows, f"python benchmarks/separability.py --seeds {args.seeds}", info["date"])
    print(text)
    write_results("separability", {"machine": info, "rows": rows}, text)


if __name__ == "__main__":
    main()
