"""PCA, the first projection step (and a projection of its own)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PCAFit", "fit_pca", "pca"]

# From this many values on (200,000 x 1280 is 2.6e8) PCA comes from the covariance matrix, read
# in blocks: scikit-learn's solvers copy the whole input (5 GB for a memory-mapped
# 1,000,000 x 1280 float32 matrix), the covariance is d x d.
GRAM_MIN_VALUES = 200_000_000
_BLOCK = 65536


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
        for start in range(0, embeddings.shape[0], 16384):  # bounded float64 temporaries (170 MB at 1280-d)
            chunk = embeddings[start:start + 16384].astype(np.float64) - self.mean
            out[start:start + 16384] = chunk @ self.components.T.astype(np.float64)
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
    if n * d >= GRAM_MIN_VALUES and d <= 4096:
        return _fit_pca_gram(embeddings, k)
    # "full" keeps the result independent of the randomized solver's thresholds.
    solver = "full" if min(n, d) <= 1000 else "randomized"
    model = PCA(n_components=k, svd_solver=solver, random_state=seed)
    reduced = model.fit_transform(embeddings).astype(np.float32)
    # New samples go through transform(): the same projection, equal to the fitted points up to
    # float round-off (1e-5 of the embedding's scale for an image seen again).
    return PCAFit(model.mean_.astype(np.float64), model.components_.astype(np.float64)), reduced


def _fit_pca_gram(embeddings: np.ndarray, k: int) -> tuple[PCAFit, np.ndarray]:
    """Exact PCA from the covariance matrix, accumulated in float64 over row blocks.

    Two passes over the rows (mean, then the centred covariance) and a third to project, each
    touching one block at a time, so a memory-mapped input is never read whole. Signs follow
    scikit-learn's convention: each component's largest-magnitude entry is positive.
    """
    n, d = embeddings.shape
    mean = np.zeros(d, np.float64)
    for start in range(0, n, _BLOCK):
        mean += embeddings[start:start + _BLOCK].sum(axis=0, dtype=np.float64)
    mean /= n
    covariance = np.zeros((d, d), np.float64)
    centre = mean.astype(np.float32)
    for start in range(0, n, _BLOCK):
        block = np.asarray(embeddings[start:start + _BLOCK], np.float32) - centre  # centred: no cancellation in float32
        covariance += (block.T @ block).astype(np.float64)
    covariance /= max(n - 1, 1)
    values, vectors = np.linalg.eigh(covariance)
    components = vectors[:, np.argsort(values)[::-1][:k]].T
    largest = np.abs(components).argmax(axis=1)
    components *= np.sign(components[np.arange(k), largest])[:, None]
    fit = PCAFit(mean, components)
    return fit, fit.transform(embeddings)


def pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0) -> np.ndarray:
    """The embeddings projected onto their leading principal components (see :func:`fit_pca`)."""
    return fit_pca(embeddings, n_components, seed)[1]
