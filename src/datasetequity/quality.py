"""The ``quality`` command's measure: how well embedding neighbourhoods follow a metadata column."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._validation import check_embeddings
from .score import check_k

__all__ = ["knn_agreement"]


def knn_agreement(embeddings, labels, k: int = 10) -> dict:
    """How well embedding neighbourhoods agree with a metadata column.

    Returns the mean share of each sample's k nearest neighbours that share its label,
    the share expected by chance (sum of squared label shares), and their ratio ("lift").
    A backend whose neighbourhoods follow time of day or weather finds those rare
    appearances; compare backends on the same bank metadata.
    """
    from sklearn.neighbors import NearestNeighbors

    X = check_embeddings(embeddings)
    check_k(k)
    labels = pd.Series(labels).astype("string").fillna("<missing>").to_numpy()
    if len(labels) != X.shape[0]:
        raise ValueError(f"Expected {X.shape[0]} labels, got {len(labels)}")
    if X.shape[0] < 2:
        raise ValueError("neighbourhood agreement needs at least 2 samples")
    k = min(int(k), X.shape[0] - 1)
    _, neighbours = NearestNeighbors(n_neighbors=k + 1).fit(X).kneighbors(X)
    agreement = float(np.mean(labels[neighbours[:, 1:]] == labels[:, None]))
    _, counts = np.unique(labels, return_counts=True)
    chance = float(np.sum((counts / counts.sum()) ** 2))
    return {"k": k, "agreement": agreement, "chance": chance, "lift": agreement / chance if chance else float("nan")}
