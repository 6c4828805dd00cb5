"""Projection of embeddings before clustering: PCA, then t-SNE (3-D by default)."""

from __future__ import annotations

import numpy as np

from .._validation import check_embeddings, check_positive_int
from .pca import pca
from .tsne import DEFAULT_MAX_SAMPLES, TSNE_BACKENDS, LandmarkLayout, default_perplexity, nearest_landmarks, place_by_landmarks, resolve_dof, tsne

__all__ = ["DEFAULT_MAX_SAMPLES", "PROJECTIONS", "TSNE_BACKENDS", "TSNE_DIMS", "LandmarkLayout", "default_perplexity", "nearest_landmarks", "pca", "place_by_landmarks", "project", "resolve_dof", "tsne"]

PROJECTIONS = ("tsne3d", "tsne2d", "pca", "none")
TSNE_DIMS = {"tsne3d": 3, "tsne2d": 2}


def project(
    embeddings,
    method: str = "tsne3d",
    *,
    pca_components: int = 50,
    perplexity: float = 30.0,
    seed: int = 0,
    n_jobs: int | None = None,
    tsne_backend: str = "opentsne",
    tsne_max_samples: int | None = DEFAULT_MAX_SAMPLES,
    tsne_dof: float | str = "auto",
    return_layout: bool = False,
) -> tuple:
    """Project embeddings for clustering.

    Parameters
    ----------
    embeddings : array-like of shape (n_samples, n_features)
    method : {"tsne3d", "tsne2d", "pca", "none"}, default="tsne3d"
        ``"tsne3d"``/``"tsne2d"``: PCA to ``pca_components`` then t-SNE with PCA
        initialisation to 3 or 2 dimensions (the paper's setting is 3-D). ``"pca"``: the
        first 3 principal components. ``"none"``: the embeddings as they are.
    pca_components : int, default=50
        Capped by the number of samples and features.
    perplexity : float, default=30.0
        Capped at ``(n_samples - 1) / 3``.
    seed : int, default=0
    n_jobs : int, optional
        Threads for t-SNE; all cores by default.
    tsne_backend : {"opentsne", "fft", "sklearn"}, default="opentsne"
        openTSNE Barnes-Hut; our PyTorch FFT-interpolation gradient (CPU/GPU; its grid
        grows with the cube of the embedding's extent, see docs/performance.md);
        scikit-learn (reference).
    tsne_max_samples : int or None, default=5000
        Above this many samples t-SNE embeds a seeded random subset and places the rest
        at the median of their 5 nearest subset members' coordinates; 0/None: never.
    tsne_dof : float or "auto", default="auto"
        Degrees of freedom of t-SNE's output kernel; "auto" is scikit-learn's choice,
        ``max(1, dims - 1)`` (2 in 3-D), and 1 for the fft backend.

    Returns
    -------
    points : ndarray of float32, shape (n_samples, n_dims)
    params : dict
        What was used, for the bank's record.
    layout : LandmarkLayout or None
        Only with ``return_layout=True``: the landmarks when t-SNE embedded a subset.

    Examples
    --------
    >>> import numpy as np
    >>> project(np.eye(6), "pca")[0].shape
    (6, 3)
    """
    if method not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {method!r}")
    embeddings = check_embeddings(embeddings)
    pca_components = check_positive_int(pca_components, "pca_components")
    params: dict = {"projection": method}
    extra = (None,) if return_layout else ()
    if method == "none":
        return (embeddings.astype(np.float32, copy=False), params) + extra
    if method == "pca":
        reduced = pca(embeddings, 3, seed)
        params["pca_components"] = reduced.shape[1]
        return (reduced, params) + extra
    reduced = pca(embeddings, pca_components, seed)
    params["pca_components"] = reduced.shape[1]
    params["tsne_max_samples"] = int(tsne_max_samples or 0)
    coords, used, layout = tsne(
        reduced,
        TSNE_DIMS[method],
        perplexity=perplexity,
        seed=seed,
        n_jobs=n_jobs,
        backend=tsne_backend,
        max_samples=tsne_max_samples,
        dof=tsne_dof,
        return_layout=True,
    )
    params.update(used)
    return (coords, params) + ((layout,) if return_layout else ())
