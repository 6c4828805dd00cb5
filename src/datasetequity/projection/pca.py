"""PCA, the first projection step (and a projection of its own)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PCAFit", "fit_pca", "pca", "unit_rows"]

# From this many values on (200,000 x 1280 is 2.6e8) PCA comes from the covariance matrix, read
# in blocks: scikit-learn's solvers copy the whole input (5 GB for a memory-mapped
# 1,000,000 x 1280 float32 matrix), the covariance is d x d.
GRAM_MIN_VALUES = 200_000_000
_BLOCK = 65536


def unit_rows(embeddings) -> np.ndarray:
    """Each row divided by its Euclidean norm (float32; an all-zero row stays zero).

    >>> unit_rows(np.array([[3.0, 4.0], [0.0, 0.0]])).tolist()
    [[0.6000000238418579, 0.800000011920929], [0.0, 0.0]]
    """
    rows = np.asarray(embeddings, dtype=np.float32)
    with np.errstate(over="ignore", under="ignore"):
        norms = np.linalg.norm(rows, axis=1, keepdims=True)
    # The squares of float32 values above ~1e19 overflow (and below ~1e-23 vanish), which makes
    # a norm inf (or 0): those rows are divided by their largest magnitude first.
    extreme = ~np.isfinite(norms[:, 0]) | ((norms[:, 0] == 0) & np.any(rows != 0, axis=1))
    if extreme.any():
        scale = np.abs(rows[extreme]).max(axis=1, keepdims=True)
        scaled = rows[extreme] / scale
        norms[extreme] = scale * np.linalg.norm(scaled, axis=1, keepdims=True)
        unit = rows / np.where(norms > 0, norms, 1.0)
        unit[extreme] = scaled / np.linalg.norm(scaled, axis=1, keepdims=True)
        return unit
    return rows / np.where(norms > 0, norms, 1.0)


@dataclass(frozen=True)
class PCAFit:
    """A fitted PCA: ``transform(X) = (X - mean) @ components.T`` (no whitening), each row of
    ``X`` first divided by its norm when ``normalize`` (:func:`unit_rows`).

    Attributes
    ----------
    mean : ndarray of float64 (n_features,)
    components : ndarray of float64 (n_components, n_features)
    normalize : bool
    """

    mean: np.ndarray
    components: np.ndarray
    normalize: bool = False

    def transform(self, embeddings) -> np.ndarray:
        embeddings = np.asarray(embeddings)
        if embeddings.shape[1] != self.mean.shape[0]:
            raise ValueError(f"Expected embeddings with {self.mean.shape[0]} features (the fitted ones), got {embeddings.shape[1]}")
        out = np.empty((embeddings.shape[0], self.components.shape[0]), dtype=np.float32)
        for start in range(0, embeddings.shape[0], 16384):  # bounded float64 temporaries (170 MB at 1280-d)
            chunk = embeddings[start:start + 16384]
            chunk = (unit_rows(chunk) if self.normalize else chunk).astype(np.float64) - self.mean
            out[start:start + 16384] = chunk @ self.components.T.astype(np.float64)
        return out


def fit_pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0, normalize: bool = False) -> tuple[PCAFit, np.ndarray]:
    """Fit PCA on ``embeddings`` (each row divided by its norm first when ``normalize``);
    return the fit and the projected points (float32).

    ``n_components`` is capped by the number of samples and of features; with one
    sample there is no variance to keep and the result is a single zero row.
    """
    from sklearn.decomposition import PCA

    n, d = embeddings.shape
    k = min(n_components, n, d)
    if n < 2:
        first = unit_rows(embeddings[:1])[0] if normalize else np.asarray(embeddings[0], np.float32)
        fit = PCAFit(first.astype(np.float64), np.zeros((k, d), np.float64), normalize)
        return fit, np.zeros((n, k), dtype=np.float32)
    if n * d >= GRAM_MIN_VALUES and d <= 4096:
        return _fit_pca_gram(embeddings, k, normalize)
    if normalize:
        embeddings = unit_rows(embeddings)
    # "full" keeps the result independent of the randomized solver's thresholds.
    solver = "full" if min(n, d) <= 1000 else "randomized"
    model = PCA(n_components=k, svd_solver=solver, random_state=seed)
    reduced = model.fit_transform(embeddings).astype(np.float32)
    # New samples go through transform(): the same projection, equal to the fitted points up to
    # float round-off (1e-5 of the embedding's scale for an image seen again).
    return PCAFit(model.mean_.astype(np.float64), model.components_.astype(np.float64), normalize), reduced


def _fit_pca_gram(embeddings: np.ndarray, k: int, normalize: bool = False) -> tuple[PCAFit, np.ndarray]:
    """Exact PCA from the covariance matrix, accumulated in float64 over row blocks.

    Two passes over the rows (mean, then the centred covariance) and a third to project, each
    touching one block at a time, so a memory-mapped input is never read whole. Signs follow
    scikit-learn's convention: each component's largest-magnitude entry is positive.
    """
    n, d = embeddings.shape

    def block_at(start: int) -> np.ndarray:
        block = np.asarray(embeddings[start:start + _BLOCK], np.float32)
        return unit_rows(block) if normalize else block

    mean = np.zeros(d, np.float64)
    for start in range(0, n, _BLOCK):
        mean += block_at(start).sum(axis=0, dtype=np.float64)
    mean /= n
    covariance = np.zeros((d, d), np.float64)
    centre = mean.astype(np.float32)
    for start in range(0, n, _BLOCK):
        block = block_at(start) - centre  # centred: no cancellation in float32
        covariance += (block.T @ block).astype(np.float64)
    covariance /= max(n - 1, 1)
    values, vectors = np.linalg.eigh(covariance)
    components = vectors[:, np.argsort(values)[::-1][:k]].T
    largest = np.abs(components).argmax(axis=1)
    components *= np.sign(components[np.arange(k), largest])[:, None]
    fit = PCAFit(mean, components, normalize)
    return fit, fit.transform(embeddings)


def pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0, normalize: bool = False) -> np.ndarray:
    """The embeddings projected onto their leading principal components (see :func:`fit_pca`)."""
    return fit_pca(embeddings, n_components, seed, normalize)[1]
