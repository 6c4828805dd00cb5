"""PCA, the first projection step (and a projection of its own)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PCAFit", "fit_pca", "pca"]


@dataclass(frozen=True)
class PCAFit:
    """A fitted PCA: ``transform(X) = (X - mean) @ components.T`` (no whitening).

    Attributes
    ----------
    mean : ndarray of float64 (n_features,)
    components : ndarray of float64 (n_components, n_features)
    """

    mean: np.ndarray
    components: np.ndarray

    def transform(self, embeddings) -> np.ndarray:
        embeddings = np.asarray(embeddings)
        if embeddings.shape[1] != self.mean.shape[0]:
            raise ValueError(f"Expected embeddings with {self.mean.shape[0]} features (the fitted ones), got {embeddings.shape[1]}")
        out = np.empty((embeddings.shape[0], self.components.shape[0]), dtype=np.float32)
        for start in range(0, embeddings.shape[0], 65536):  # bounded float64 temporaries
            chunk = embeddings[start:start + 65536].astype(np.float64) - self.mean
            out[start:start + 65536] = chunk @ self.components.T.astype(np.float64)
        return out


def fit_pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0) -> tuple[PCAFit, np.ndarray]:
    """Fit PCA on ``embeddings``; return the fit and the projected points (float32).

    ``n_components`` is capped by the number of samples and of features; with one
    sample there is no variance to keep and the result is a single zero row.
    """
    from sklearn.decomposition import PCA

    n, d = embeddings.shape
    k = min(n_components, n, d)
    if n < 2:
        fit = PCAFit(np.asarray(embeddings[0], np.float32), np.zeros((k, d), np.float32))
        return fit, np.zeros((n, k), dtype=np.float32)
    # "full" keeps the result independent of the randomized solver's thresholds.
    solver = "full" if min(n, d) <= 1000 else "randomized"
    model = PCA(n_components=k, svd_solver=solver, random_state=seed)
    reduced = model.fit_transform(embeddings).astype(np.float32)
    # New samples go through transform(): the same projection, equal to the fitted points up to
    # float round-off (1e-5 of the embedding's scale for an image seen again).
    return PCAFit(model.mean_.astype(np.float64), model.components_.astype(np.float64)), reduced


def pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0) -> np.ndarray:
    """The embeddings projected onto their leading principal components (see :func:`fit_pca`)."""
    return fit_pca(embeddings, n_components, seed)[1]
