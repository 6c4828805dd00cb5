"""Projection of embeddings before clustering: PCA, then t-SNE (3-D by default)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .._validation import check_embeddings, check_positive_int
from .landmarks import DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, LandmarkLayout, check_max_samples, landmark_tsne, nearest_landmarks
from .pca import PCAFit, fit_pca, pca, unit_rows
from .tsne import DEFAULT_THETA, PICTURE_THETA, TSNE_BACKENDS, check_backend, check_theta, default_perplexity, resolve_dof, tsne

__all__ = [
    "DEFAULT_MAX_SAMPLES", "DEFAULT_THETA", "PICTURE_MAX_SAMPLES", "PICTURE_THETA", "PROJECTIONS", "TSNE_BACKENDS", "TSNE_DIMS", "LandmarkLayout", "PCAFit", "Projection",
    "add_tsne", "check_backend", "check_max_samples", "check_theta", "default_perplexity", "fit_pca", "landmark_tsne", "nearest_landmarks", "pca", "project",
    "resolve_dof", "tsne", "unit_rows",
]

PROJECTIONS = ("tsne3d", "tsne2d", "pca", "none")
TSNE_DIMS = {"tsne3d": 3, "tsne2d": 2}


@dataclass(frozen=True)
class Projection:
    """What :func:`project` returns.

    Attributes
    ----------
    points : ndarray of float32 (n_samples, n_dims) or None
        The projected points, what clustering runs on; None where the t-SNE was not run
        (``tsne_points=False``).
    params : dict
        What was used, for the bank's record.
    pca : PCAFit or None
        The fitted PCA (``None`` for ``"none"``), to bring new samples into ``space``.
    space : ndarray of float32 (n_samples, k)
        The points in the space where neighbours are found: the PCA output for t-SNE and
        ``"pca"``, the embeddings themselves for ``"none"``.
    layout : LandmarkLayout or None
        The landmarks when t-SNE embedded a subset. With exact duplicates among the samples,
        its indices are positions in ``unique_index``.
    unique_index, inverse : ndarray of int or None
        Set when some samples are exact duplicates: t-SNE ran on the distinct rows
        (``space[unique_index]``) and ``points = points[unique_index][inverse]``, so copies
        of one image share one place.
    """

    points: np.ndarray
    params: dict = field(default_factory=dict)
    pca: PCAFit | None = None
    space: np.ndarray | None = None
    layout: LandmarkLayout | None = None
    unique_index: np.ndarray | None = None
    inverse: np.ndarray | None = None

    def __iter__(self):
        # ``points, params = project(...)`` kept working for one release.
        import warnings

        warnings.warn("project() now returns a Projection; use .points and .params instead of unpacking it",
                      DeprecationWarning, stacklevel=2)
        return iter((self.points, self.params))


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
    tsne_theta: float | None = None,
    normalize: bool = True,
    tsne_points: bool = True,
) -> Projection:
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
    tsne_backend : {"opentsne", "sklearn"}, default="opentsne"
        openTSNE Barnes-Hut; scikit-learn (reference).
    tsne_max_samples : int or None, default=5000
        Above this many samples t-SNE embeds a seeded random subset and places the rest
        at the median of their 5 nearest subset members' coordinates
        (:mod:`.landmarks`); 0/None: never. The default is what :class:`DatasetEquity`'s
        ``"auto"`` takes when the clusters are the likelihood, as they are for a caller who
        clusters these points.
    tsne_dof : float or "auto", default="auto"
        Degrees of freedom of t-SNE's output kernel; "auto" is scikit-learn's choice,
        ``max(1, dims - 1)`` (2 in 3-D).
    tsne_theta : float, optional
        Barnes-Hut opening angle in (0, 1] (openTSNE's ``theta``, scikit-learn's ``angle``):
        larger is faster and coarser; None: 0.5, both libraries' default.
    normalize : bool, default=True
        Divide each embedding by its Euclidean norm first (cosine geometry): every later
        step, PCA, t-SNE and the neighbourhoods in ``space``, sees directions only. The
        default is :class:`DatasetEquity`'s (``normalize_embeddings``); False keeps
        magnitudes, as the paper did.
    tsne_points : bool, default=True
        False: the PCA ``space`` only, no t-SNE (``points`` None), for a fit that neither clusters nor draws.

    Returns
    -------
    Projection

    Examples
    --------
    >>> import numpy as np
    >>> project(np.eye(6), "pca").points.shape
    (6, 3)
    """
    if method not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {method!r}")
    embeddings = check_embeddings(embeddings)
    pca_components = check_positive_int(pca_components, "pca_components")
    max_samples = check_max_samples(tsne_max_samples)
    check_backend(tsne_backend)
    check_theta(tsne_theta)
    if not isinstance(normalize, (bool, np.bool_)):
        raise TypeError(f"normalize must be True or False, got {normalize!r}")
    params: dict = {"projection": method, "normalize_embeddings": bool(normalize)}
    if method == "none":
        points = unit_rows(embeddings) if normalize else embeddings.astype(np.float32, copy=False)
        return Projection(points, params, None, points)
    if method == "pca":
        return _pca_projection(embeddings, seed, normalize, params)
    options = {"perplexity": perplexity, "backend": tsne_backend, "dof": tsne_dof, "theta": tsne_theta} if tsne_points else None
    return _tsne_projection(embeddings, method, pca_components, seed, normalize, max_samples, n_jobs, options, params)


def _pca_projection(embeddings, seed, normalize, params) -> Projection:
    """The first 3 principal components, copies of one image in one place to the last bit."""
    fit, reduced = fit_pca(embeddings, 3, seed, normalize)
    params["pca_components"] = reduced.shape[1]
    unique_index, inverse = _duplicate_rows(embeddings)
    if unique_index is not None:
        reduced = reduced[unique_index][inverse]
    return Projection(reduced, params, fit, reduced)


def _tsne_projection(embeddings, method, pca_components, seed, normalize, max_samples, n_jobs, options, params) -> Projection:
    """PCA to ``pca_components``, then t-SNE of the distinct rows (of landmarks above ``max_samples``);
    ``options`` None: the PCA space only, no t-SNE (:func:`add_tsne` runs it later)."""
    fit, reduced = fit_pca(embeddings, pca_components, seed, normalize)
    params["pca_components"] = reduced.shape[1]
    params["tsne_max_samples"] = max_samples
    # Exact duplicates (copies of one image) would be pulled apart by t-SNE's repulsion and
    # scattered into noise: embed each distinct row once and give every copy its place.
    unique_index, inverse = _duplicate_rows(embeddings, normalize)
    if unique_index is not None:
        params["duplicates_merged"] = int(reduced.shape[0] - unique_index.shape[0])
        reduced = reduced[unique_index][inverse]  # copies in one place in the PCA space too, to the last bit
    if options is None:
        params["tsne"] = "not run: nothing reads its points"
        return Projection(None, params, fit, reduced, None, unique_index, inverse)
    return _with_tsne(Projection(None, params, fit, reduced, None, unique_index, inverse), method, seed, n_jobs, options)


def add_tsne(projected: Projection, method: str, *, perplexity: float = 30.0, seed: int = 0, n_jobs: int | None = None,
             tsne_backend: str = "opentsne", tsne_dof: float | str = "auto", tsne_theta: float | None = None) -> Projection:
    """The t-SNE a ``project(..., tsne_points=False)`` left out, run on its PCA space: the same
    points, to the last bit, as ``project`` with ``tsne_points=True`` and the same settings."""
    if projected.points is not None:
        raise ValueError("this projection already has its points")
    params = {k: v for k, v in projected.params.items() if k != "tsne"}
    options = {"perplexity": perplexity, "backend": tsne_backend, "dof": tsne_dof, "theta": tsne_theta}
    return _with_tsne(replace(projected, params=params), method, seed, n_jobs, options)


def _with_tsne(projected: Projection, method, seed, n_jobs, options) -> Projection:
    max_samples = projected.params["tsne_max_samples"]
    unique_index, inverse = projected.unique_index, projected.inverse
    distinct = projected.space if unique_index is None else projected.space[unique_index]
    if max_samples and distinct.shape[0] > max_samples:
        coords, used, layout = landmark_tsne(distinct, TSNE_DIMS[method], max_samples, seed=seed, n_jobs=n_jobs, **options)
    else:
        (coords, used), layout = tsne(distinct, TSNE_DIMS[method], seed=seed, n_jobs=n_jobs, **options), None
    params = {**projected.params, **used}
    if unique_index is not None:
        coords = coords[inverse]
    return replace(projected, points=coords, params=params, layout=layout)


def _duplicate_rows(embeddings: np.ndarray, normalize: bool = False):
    """(first index of each distinct row, in first-seen order; each row's position among
    them) for exact duplicates among the input rows, or (None, None) when there are none.

    Rows are compared by a BLAKE2b-128 digest of their bytes, before PCA: PCA's output for two
    equal rows can differ in the last bits, and that would hide the copies from t-SNE. Digests
    keep the memory small (16 bytes a row, where sorting the rows themselves copied them all).
    With ``normalize`` the rows are compared as PCA sees them, divided by their norms: rows that
    become equal there (one feature: every row is -1 or 1) are copies for t-SNE too, whose
    perplexity search fails on points at distance 0.
    """
    import hashlib

    from .._io import release_pages
    from .pca import unit_rows

    n = embeddings.shape[0]
    digests = np.empty(n, dtype="S16")
    block_rows = 8192  # a 1280-d float32 block is 42 MB: the normalised copy adds little to the peak
    for start in range(0, n, block_rows):
        rows = embeddings[start:start + block_rows]
        block = np.ascontiguousarray(unit_rows(rows) if normalize else rows)
        digests[start:start + len(block)] = [hashlib.blake2b(row.tobytes(), digest_size=16).digest() for row in block]
        release_pages(rows)
    _, first, inverse = np.unique(digests, return_index=True, return_inverse=True)
    if len(first) == n:
        return None, None
    order = np.argsort(first)  # first-seen order keeps the seeded steps independent of sorting
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.ravel()]
