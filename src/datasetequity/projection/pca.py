"""PCA, the first projection step (and a projection of its own)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._io import release_pages

__all__ = ["PCAFit", "fit_pca", "pca", "unit_rows"]

# From this many values on (200,000 x 1280 is 2.6e8) PCA comes from the covariance matrix, read
# in blocks: scikit-learn's solvers copy the whole input (5 GB for a memory-mapped
# 1,000,000 x 1280 float32 matrix), the covariance is d x d.
GRAM_MIN_VALUES = 200_000_000
_BLOCK = 16384  # rows a pass holds at once: 84 MB of float32 at 1280-d (65,536 held 1 GB more, and was slower)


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
        components = self.components.T.astype(np.float64)
        for start in range(0, embeddings.shape[0], 4096):  # bounded float64 temporaries (42 MB at 1280-d)
            rows = embeddings[start:start + 4096]
            chunk = (unit_rows(rows) if self.normalize else rows).astype(np.float64) - self.mean
            out[start:start + 4096] = chunk @ components
            release_pages(rows)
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
    elif embeddings.dtype == np.float16:  # a memory map read as stored (check_embeddings); small on this path
        embeddings = np.asarray(embeddings, np.float32)
    # "full" keeps the result independent of the randomized solver's thresholds.
    solver = "full" if min(n, d) <= 1000 else "randomized"
    model = PCA(n_components=k, svd_solver=solver, random_state=seed)
    reduced = model.fit_transform(embeddings).astype(np.float32)
    # New samples go through transform(): the same projection, equal to the fitted points up to
    # float round-off (1e-5 of the embedding's scale for an image seen again).
    return PCAFit(model.mean_.astype(np.float64), model.components_.astype(np.float64), normalize), reduced


def _fit_pca_gram(embeddings: np.ndarray, k: int, normalize: bool = False) -> tuple[PCAFit, np.ndarray]:
    """Exact PCA from the covariance matrix, accumulated in float64 over row blocks.

    One pass over the rows gathers the mean and the covariance, a second projects them, each
    touching one block at a time, so a memory-mapped input is never read whole (its pages are
    released as they are read, :func:`~datasetequity._io.release_pages`). The rows are shifted by
    the mean of a spread sample of them before their products are taken, so the float32 block
    products see centred values (no cancellation) and the shift is taken back exactly in float64:
    with ``d = mean - shift``, ``cov = (sum (x - shift)(x - shift)^T - n d d^T) / (n - 1)``.
    Signs follow scikit-learn's convention: each component's largest-magnitude entry is positive.
    """
    n, d = embeddings.shape

    def rows_as_read(rows) -> np.ndarray:
        block = np.asarray(rows, np.float32)
        return unit_rows(block) if normalize else block

    shift = rows_as_read(_spread_rows(embeddings, 4096)).mean(axis=0, dtype=np.float64).astype(np.float32)
    total = np.zeros(d, np.float64)
    products = np.zeros((d, d), np.float64)
    for start in range(0, n, _BLOCK):
        rows = embeddings[start:start + _BLOCK]
        block = rows_as_read(rows) - shift
        release_pages(rows)
        total += block.sum(axis=0, dtype=np.float64)
        products += (block.T @ block).astype(np.float64)
    offset = total / n
    mean = shift.astype(np.float64) + offset
    covariance = (products - n * np.outer(offset, offset)) / max(n - 1, 1)
    values, vectors = np.linalg.eigh(covariance)
    components = vectors[:, np.argsort(values)[::-1][:k]].T
    largest = np.abs(components).argmax(axis=1)
    components *= np.sign(components[np.arange(k), largest])[:, None]
    fit = PCAFit(mean, components, normalize)
    return fit, fit.transform(embeddings)


def _spread_rows(embeddings: np.ndarray, count: int) -> np.ndarray:
    """``count`` rows evenly spread over ``embeddings``, read 64 at a time. Each row read from a
    memory map faults in a window of the file around it (about 0.5 MB here), so 4,096 rows read at
    once had mapped a 1,000,000-row file whole (2.5 GB of resident set): the pages are released
    after every 64."""
    spread = np.unique(np.linspace(0, len(embeddings) - 1, min(len(embeddings), count)).astype(np.int64))
    rows = np.empty((len(spread), embeddings.shape[1]), embeddings.dtype)
    for start in range(0, len(spread), 64):
        rows[start:start + 64] = embeddings[spread[start:start + 64]]
        release_pages(embeddings)
    return rows


def pca(embeddings: np.ndarray, n_components: int = 50, seed: int = 0, normalize: bool = False) -> np.ndarray:
    """The embeddings projected onto their leading principal components (see :func:`fit_pca`)."""
    return fit_pca(embeddings, n_components, seed, normalize)[1]
