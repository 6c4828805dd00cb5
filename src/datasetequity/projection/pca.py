"""PCA, the first projection step (and a projection of its own)."""

from __future__ import annotations

import numpy as np

__all__ = ["pca"]


def pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0) -> np.ndarray:
    """Project onto the leading principal components.

    ``n_components`` is capped by the number of samples and of features; with one
    sample there is no variance to keep and the result is a single zero row.
    """
    from sklearn.decomposition import PCA

    n, d = embeddings.shape
    k = min(n_components, n, d)
    if n < 2:
        return np.zeros((n, k), dtype=np.float32)
    # "full" keeps the result independent of the randomized solver's thresholds.
    solver = "full" if min(n, d) <= 1000 else "randomized"
    reduced = PCA(n_components=k, svd_solver=solver, random_state=seed).fit_transform(embeddings)
    return reduced.astype(np.float32)
