"""The likelihood estimators, registered once: what each is called (its bank column), what its L
means, and whether it is a measured part or the lower of others. Adding an estimator is an entry
in :data:`ESTIMATORS` (and, for a new measurement, its part in :func:`every_likelihood`); the
CLI's choices, the bank's columns, bank.json's meaning and the report read it from here."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ESTIMATORS", "ESTIMATOR_COLUMNS", "ESTIMATOR_MEANINGS", "Estimator", "LIKELIHOOD_ESTIMATORS", "LOWER_OF",
           "every_likelihood", "reads_clusters"]


@dataclass(frozen=True)
class Estimator:
    """One likelihood estimator, registered in :data:`ESTIMATORS`: adding one is an entry there
    (and, for a new measurement, its part in :func:`every_likelihood`).

    ``name`` is also its bank column (``likelihood_<name>``); ``meaning`` says what its L means
    (bank.json records it, the report shows it); ``lower_of``: the estimators it is the lower of,
    empty for a measured part (the cluster sizes or a neighbourhood estimator).
    """

    name: str
    meaning: str
    lower_of: tuple[str, ...] = ()

    @property
    def column(self) -> str:
        return f"likelihood_{self.name}"


ESTIMATORS = {estimator.name: estimator for estimator in (
    Estimator("cluster",
              "the size of the sample's cluster over the largest cluster's (the paper's |C_i| / max |C_j|): how "
              "many samples share its appearance, against the most common appearance"),
    Estimator("density",
              "how close the sample's k-th nearest neighbour is, against the median sample's (k-NN distance in "
              "the PCA space; 1 at or above the median density): low where a sample has few close neighbours"),
    Estimator("multiscale",
              "the k-NN density against the median's at several data-chosen scales, the lowest of them: low for "
              "scattered images and for compact rare groups, which are dense at small scales but empty at a "
              "scale larger than the group"),
    Estimator("groups",
              "the size of the sample's group of mutual nearest neighbours against a fixed share of the data (1 "
              "for groups larger than it, and for groups too small to judge)"),
    Estimator("multiscale_groups",
              "the lower of multiscale (the k-NN density against the median's, at several scales) and groups "
              "(the size of the sample's group of mutual nearest neighbours): says that a sample ranks rare, "
              "and how far; it is not a count of the samples that share its appearance", lower_of=("multiscale", "groups")),
    Estimator("combined",
              "the lower of cluster (its cluster's size over the largest cluster's) and multiscale (the k-NN "
              "density against the median's, at several scales)", lower_of=("cluster", "multiscale")),
)}
# Views of the registry, for the callers that take names (docs/method.md says what each is).
LIKELIHOOD_ESTIMATORS = tuple(ESTIMATORS)
LOWER_OF = {name: e.lower_of for name, e in ESTIMATORS.items() if e.lower_of}
ESTIMATOR_MEANINGS = {name: e.meaning for name, e in ESTIMATORS.items()}
ESTIMATOR_COLUMNS = tuple(e.column for e in ESTIMATORS.values())


def reads_clusters(estimator: str) -> bool:
    """Whether an estimator's likelihood is made from the clusters (the t-SNE's, so the projection
    must serve the clustering rather than only the picture).

    >>> [reads_clusters(name) for name in ("cluster", "combined", "multiscale_groups")]
    [True, True, False]
    """
    return estimator == "cluster" or any(reads_clusters(part) for part in ESTIMATORS[estimator].lower_of)


def every_likelihood(cluster: np.ndarray, neighbourhood) -> dict:
    """Every estimator's likelihood, in :data:`ESTIMATORS` order: the measured parts, then each
    lower-of from its parts (docs/method.md)."""
    parts = {"cluster": cluster, "density": neighbourhood.density, "multiscale": neighbourhood.multiscale, "groups": neighbourhood.groups}

    def value(name):
        if name not in parts:
            parts[name] = np.minimum.reduce([value(part) for part in ESTIMATORS[name].lower_of])
        return parts[name]

    return {name: value(name) for name in ESTIMATORS}
