"""Clustering of the projected points: DBSCAN (automatic eps) or HDBSCAN.

Labels follow scikit-learn: clusters are numbered 0..k-1 and noise is -1. What noise
means for the likelihood is decided later by the noise policy (see ``likelihood.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._validation import check_embeddings, check_positive_int, checked_once

__all__ = [
    "DEFAULT_MAX_DBSCAN_BYTES",
    "CLUSTER_METHODS",
    "EPS_METHODS",
    "HDBSCAN_BACKENDS",
    "ClusteringResult",
    "auto_eps",
    "cluster_points",
    "k_distances",
]

CLUSTER_METHODS = ("auto", "dbscan", "hdbscan")
# "auto": HDBSCAN from this many clustered points, DBSCAN below. benchmarks/results/cluster_by_size.md:
# on subsampled digits HDBSCAN was better in 5 of 6 comparisons at 400-1,000 images and worse at
# 50-100, where a rare group is about min_cluster_size and HDBSCAN merges it into a common one.
AUTO_HDBSCAN_FROM = 400
HDBSCAN_BACKENDS = ("auto", "fast_hdbscan", "sklearn")
DEFAULT_MAX_DBSCAN_BYTES = 8 * 1024**3
_BYTES_PER_NEIGHBOUR, _BYTES_PER_POINT = 8, 120  # int64 index per neighbour; a numpy array header per point
EPS_METHODS = ("knee", "quantile")


@dataclass(frozen=True)
class ClusteringResult:
    """Raw cluster labels and what produced them.

    Attributes
    ----------
    labels : ndarray of int, shape (n_samples,)
        Cluster index per sample, -1 for noise.
    params : dict
        The parameters actually used, including a chosen ``eps`` and how it was chosen.
    """

    labels: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def n_clusters(self) -> int:
        return int(self.labels.max() + 1) if self.labels.size and self.labels.max() >= 0 else 0

    @property
    def noise_fraction(self) -> float:
        return float(np.mean(self.labels < 0)) if self.labels.size else 0.0


def k_distances(points: np.ndarray, k: int) -> np.ndarray:
    """Distance of every point to its k-th nearest neighbour, the point itself counted first.

    With ``k = min_samples`` this is the smallest ``eps`` that makes a point a DBSCAN core
    point (scikit-learn counts the point itself among its ``min_samples``).
    """
    from sklearn.neighbors import NearestNeighbors

    points = check_embeddings(points, "points")
    k = min(check_positive_int(k, "k"), points.shape[0])
    distances, _ = NearestNeighbors(n_neighbors=k).fit(points).kneighbors(points)
    return distances[:, k - 1]


def dbscan_memory_estimate(points: np.ndarray, eps: float, sample: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Estimated (mean neighbours per point, bytes) of scikit-learn DBSCAN's neighbourhoods at ``eps``.

    scikit-learn computes every point's eps-neighbourhood up front and keeps them all, so
    memory grows with N times the mean neighbour count: counted here on a seeded sample.
    """
    from sklearn.neighbors import NearestNeighbors

    n = points.shape[0]
    rng = np.random.default_rng(seed)
    probe = points[rng.choice(n, size=min(sample, n), replace=False)]
    index = NearestNeighbors().fit(points)
    counts = np.array([len(r) for r in index.radius_neighbors(probe, radius=eps, return_distance=False)])
    mean = float(counts.mean())
    return mean, n * (mean * _BYTES_PER_NEIGHBOUR + _BYTES_PER_POINT)


def _knee(sorted_values: np.ndarray) -> float:
    """Kneedle knee of an increasing curve: the point farthest below the chord."""
    n = sorted_values.size
    if n < 3 or sorted_values[-1] <= sorted_values[0]:
        return float(sorted_values[-1])
    x = np.linspace(0.0, 1.0, n)
    y = (sorted_values - sorted_values[0]) / (sorted_values[-1] - sorted_values[0])
    return float(sorted_values[int(np.argmax(x - y))])


def auto_eps(points: np.ndarray, min_samples: int, method: str = "quantile", quantile: float = 0.9) -> float:
    """Choose DBSCAN's ``eps`` from the k-distance curve, k = ``min_samples``.

    Parameters
    ----------
    points : ndarray of shape (n_samples, n_dims)
    min_samples : int
    method : {"quantile", "knee"}, default="quantile"
        ``"quantile"`` takes the ``quantile`` of the k-distances: that share of the
        points become core points. ``"knee"`` takes the knee of the sorted k-distance
        curve (Kneedle), the textbook heuristic. On 3-D t-SNE output the 0.9 quantile
        matched or beat the knee on planted clusters and on real photos
        (``benchmarks/results/defaults.md``); lower quantiles split t-SNE clusters into
        many pieces. See docs/method.md.
    quantile : float, default=0.9

    Returns
    -------
    eps : float
        Always > 0.
    """
    if method not in EPS_METHODS:
        raise ValueError(f"eps method must be one of {EPS_METHODS}, got {method!r}")
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"eps quantile must be in (0, 1], got {quantile!r}")
    distances = np.sort(k_distances(points, min_samples))
    eps = _knee(distances) if method == "knee" else float(np.quantile(distances, quantile))
    if not eps > 0:
        # Duplicated points give zero distances; any positive eps joins exact duplicates.
        positive = distances[distances > 0]
        eps = float(positive.min()) if positive.size else 1e-6
    return eps


def cluster_points(
    points,
    *,
    method: str = "auto",
    eps: float | None = None,
    min_samples: int = 5,
    eps_method: str = "quantile",
    eps_quantile: float = 0.9,
    min_cluster_size: int | None = None,
    max_dbscan_bytes: int = DEFAULT_MAX_DBSCAN_BYTES,
    hdbscan_backend: str = "auto",
) -> ClusteringResult:
    """Cluster projected points.

    Parameters
    ----------
    points : array-like of shape (n_samples, n_dims)
    method : {"auto", "dbscan", "hdbscan"}, default="auto"
        ``"auto"`` (:class:`DatasetEquity`'s default): HDBSCAN from ``AUTO_HDBSCAN_FROM``
        (400) points, DBSCAN below or whenever ``eps`` is given; the method used is recorded
        in ``params["cluster_used"]``. The paper's is ``"dbscan"``.
    eps : float, optional
        DBSCAN neighbourhood radius. When omitted it is chosen by :func:`auto_eps` and
        the chosen value is recorded in ``params``.
    min_samples : int, default=5
        DBSCAN/HDBSCAN ``min_samples`` (the point itself included). Capped at the number
        of samples, and the cap is recorded.
    eps_method, eps_quantile :
        How :func:`auto_eps` chooses eps.
    min_cluster_size : int, optional
        HDBSCAN only; defaults to ``max(2, min_samples)``.
    max_dbscan_bytes : int, default=8 GiB
        Above 20,000 points the memory of DBSCAN's neighbourhoods is estimated first
        (:func:`dbscan_memory_estimate`); a run that would need more is refused with the
        estimate and what to change, instead of exhausting the machine.
    hdbscan_backend : {"auto", "fast_hdbscan", "sklearn"}, default="auto"
        ``"auto"``: fast_hdbscan when it is installed (``pip install
        'datasetequity[hdbscan]'``; 13-31x scikit-learn's on 20k-50k 3-D points, same clusters: its
        ``min_samples`` excludes the point itself, so it is passed ``min_samples - 1``)
        and the points have at most 30 dimensions (above, fast_hdbscan's kNN is
        approximate), else scikit-learn. The implementation used is recorded in ``params``.

    Returns
    -------
    ClusteringResult

    Examples
    --------
    >>> from sklearn.datasets import make_blobs
    >>> X, _ = make_blobs(200, centers=3, cluster_std=0.3, random_state=0)
    >>> cluster_points(X, eps=0.5).n_clusters
    3
    """
    if method not in CLUSTER_METHODS:
        raise ValueError(f"clustering method must be one of {CLUSTER_METHODS}, got {method!r}")
    if hdbscan_backend not in HDBSCAN_BACKENDS:
        raise ValueError(f"hdbscan_backend must be one of {HDBSCAN_BACKENDS}, got {hdbscan_backend!r}")
    points = check_embeddings(points, "points")
    min_samples = check_positive_int(min_samples, "min_samples")
    n = points.shape[0]
    params: dict = {"min_samples": min_samples}
    if min_samples > n:
        params["min_samples_requested"] = min_samples
        min_samples = n
        params["min_samples"] = n
    if n == 1:
        # No neighbourhood to speak of: one sample is its own cluster.
        return ClusteringResult(np.zeros(1, dtype=np.int64), params)
    if method == "auto":
        # A given eps is DBSCAN's radius: it picks DBSCAN (HDBSCAN would silently ignore it).
        method = "dbscan" if eps is not None or n < AUTO_HDBSCAN_FROM else "hdbscan"
        params["cluster_used"] = method

    if method == "dbscan":
        with checked_once(points):  # auto_eps reads the points checked above
            labels = _dbscan_labels(points, eps, min_samples, eps_method, eps_quantile, max_dbscan_bytes, params)
    else:
        labels = _hdbscan_labels(points, min_samples, min_cluster_size, hdbscan_backend, params)
    return ClusteringResult(np.asarray(labels, dtype=np.int64), params)


def _dbscan_labels(points, eps, min_samples, eps_method, eps_quantile, max_dbscan_bytes, params: dict) -> np.ndarray:
    """DBSCAN's labels, eps chosen by :func:`auto_eps` when None; what was used goes into ``params``."""
    from sklearn.cluster import DBSCAN

    n = points.shape[0]
    if eps is None:
        eps = auto_eps(points, min_samples, method=eps_method, quantile=eps_quantile)
        params.update(eps=eps, eps_source=f"auto:{eps_method}")
        if eps_method == "quantile":
            params["eps_quantile"] = eps_quantile
    else:
        if not (isinstance(eps, (int, float)) and np.isfinite(eps) and eps > 0):
            raise ValueError(f"eps must be a finite number > 0, got {eps!r}")
        params.update(eps=float(eps), eps_source="given")
    if n > 20_000:
        mean, needed = dbscan_memory_estimate(points, float(eps))
        params["dbscan_memory_estimate_bytes"] = int(needed)
        if needed > max_dbscan_bytes:
            raise MemoryError(
                f"DBSCAN at eps={eps:.4g} would hold about {needed / 1e9:.1f} GB of neighbourhoods "
                f"({mean:.0f} neighbours per point for {n:,} points), above the limit of {max_dbscan_bytes / 1e9:.1f} GB. "
                "Use a smaller --eps, --cluster hdbscan, or raise the limit (--max-dbscan-gb)."
            )
    return DBSCAN(eps=float(eps), min_samples=min_samples).fit_predict(points)


def _hdbscan_labels(points, min_samples, min_cluster_size, hdbscan_backend, params: dict) -> np.ndarray:
    """HDBSCAN's labels (fast_hdbscan or scikit-learn's); what was used goes into ``params``."""
    n = points.shape[0]
    min_cluster_size = max(2, min_samples) if min_cluster_size is None else check_positive_int(min_cluster_size, "min_cluster_size", 2)
    min_cluster_size = min(min_cluster_size, n)
    # fast_hdbscan needs more points than min_samples; scikit-learn handles the tiny case.
    implementation = _hdbscan_implementation(hdbscan_backend, points.shape[1]) if n > min_samples else "sklearn"
    params.update(min_cluster_size=min_cluster_size, hdbscan_implementation=implementation)
    if implementation == "fast_hdbscan":
        import fast_hdbscan

        return fast_hdbscan.HDBSCAN(min_cluster_size=min_cluster_size, min_samples=max(1, min_samples - 1)).fit_predict(
            np.ascontiguousarray(points, dtype=np.float64))
    from sklearn.cluster import HDBSCAN

    return HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_samples, copy=True).fit_predict(points)


def _hdbscan_implementation(backend: str, n_dims: int) -> str:
    # Above 30 dimensions fast_hdbscan switches to an approximate kNN graph (pynndescent),
    # which no longer gives scikit-learn's clusters: "auto" keeps exact scikit-learn there.
    if backend == "sklearn" or (backend == "auto" and n_dims > 30):
        return "sklearn"
    try:
        import fast_hdbscan  # noqa: F401
    except ImportError:
        if backend == "fast_hdbscan":
            from ._optional import require

            require("fast_hdbscan", "hdbscan")
        return "sklearn"
    return "fast_hdbscan"
