"""Cluster-size likelihood of the DatasetEquity paper.

Each sample's likelihood is its cluster's size over the largest cluster's size (eq. 3),
and its probability is its cluster's size over the number of samples (eq. 1). What a
noise sample's "cluster" is depends on the noise policy.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["NOISE_POLICIES", "ClusterLikelihood", "Placement", "cluster_likelihood", "place_samples"]

NOISE_POLICIES = ("singleton", "group", "nearest")


@dataclass(frozen=True)
class ClusterLikelihood:
    """Per-sample cluster sizes and likelihoods.

    Attributes
    ----------
    cluster_id : ndarray of int, shape (n_samples,)
        Cluster index after the noise policy; -1 marks a sample that stayed noise.
    is_noise : ndarray of bool, shape (n_samples,)
        Whether the clustering called the sample noise (before the policy).
    cluster_size : ndarray of int, shape (n_samples,)
        |C_i| for the sample's cluster under the policy.
    largest_cluster_size : int
        max_j |C_j| under the policy.
    likelihood : ndarray of float, shape (n_samples,)
        |C_i| / max_j |C_j| in (0, 1]; 1 means the most common appearance, small values
        a rare one.
    probability : ndarray of float, shape (n_samples,)
        |C_i| / N in (0, 1].
    """

    cluster_id: np.ndarray
    is_noise: np.ndarray
    cluster_size: np.ndarray
    largest_cluster_size: int
    likelihood: np.ndarray
    probability: np.ndarray


def _nearest_cluster(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    from sklearn.neighbors import NearestNeighbors

    clustered = labels >= 0
    joined = labels.copy()
    _, index = NearestNeighbors(n_neighbors=1).fit(points[clustered]).kneighbors(points[~clustered])
    joined[~clustered] = labels[clustered][index[:, 0]]
    return joined


def cluster_likelihood(labels, noise_policy: str = "singleton", points=None) -> ClusterLikelihood:
    """Likelihood per sample from cluster labels (paper eqs. 1 and 3).

    Parameters
    ----------
    labels : array-like of int, shape (n_samples,)
        Cluster labels with -1 for noise, as scikit-learn returns them.
    noise_policy : {"singleton", "group", "nearest"}, default="singleton"
        ``"singleton"``: each noise sample is a cluster of one, so outliers are the rarest.
        ``"group"``: all noise counts as one cluster, as the authors' code did (their
        DBSCAN label -1 became one cluster); a large noise set then looks common.
        ``"nearest"``: each noise sample joins the cluster of its nearest clustered
        point (needs ``points``).
    points : array-like of shape (n_samples, n_dims), optional
        The clustered points; required for ``"nearest"``.

    Returns
    -------
    ClusterLikelihood

    Examples
    --------
    >>> r = cluster_likelihood([0, 0, 0, 1, -1], noise_policy="group")
    >>> r.likelihood.tolist()
    [1.0, 1.0, 1.0, 0.3333333333333333, 0.3333333333333333]
    >>> cluster_likelihood([0, 0, 0, 1, -1]).cluster_size.tolist()
    [3, 3, 3, 1, 1]
    """
    if noise_policy not in NOISE_POLICIES:
        raise ValueError(f"noise_policy must be one of {NOISE_POLICIES}, got {noise_policy!r}")
    labels = np.asarray(labels)
    if labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"Expected a non-empty 1D array of cluster labels, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise TypeError(f"Expected integer cluster labels, got dtype {labels.dtype}")
    if labels.min() < -1:
        raise ValueError(f"cluster labels must be >= -1 (-1 is noise), got {int(labels.min())}")
    labels = labels.astype(np.int64)
    is_noise = labels < 0
    n = labels.size
    cluster_id = labels.copy()

    if is_noise.all():
        warnings.warn(
            f"all {n} samples are noise: no cluster was found, so every sample gets likelihood 1. "
            "Try a larger eps or a smaller min_samples.",
            stacklevel=2,
        )
        sizes = np.full(n, n, dtype=np.int64)
    elif noise_policy == "nearest" and is_noise.any():
        if points is None:
            raise ValueError("noise_policy='nearest' needs the clustered points")
        points = np.asarray(points, dtype=np.float64)
        if points.shape[0] != n:
            raise ValueError(f"Expected {n} points for {n} labels, got {points.shape[0]}")
        cluster_id = _nearest_cluster(points, labels)
        sizes = np.bincount(cluster_id)[cluster_id]
    else:
        counts = np.bincount(labels[~is_noise], minlength=labels.max() + 1)
        sizes = np.where(is_noise, 0, counts[np.maximum(labels, 0)]).astype(np.int64)
        if noise_policy == "group":
            sizes[is_noise] = int(is_noise.sum())
        else:
            sizes[is_noise] = 1
    largest = int(sizes.max())
    return ClusterLikelihood(
        cluster_id=cluster_id,
        is_noise=is_noise,
        cluster_size=sizes.astype(np.int64),
        largest_cluster_size=largest,
        likelihood=sizes / largest,  # eq. 3
        probability=sizes / n,  # eq. 1
    )


@dataclass(frozen=True)
class Placement:
    """Where new samples fall among fitted ones (:func:`place_samples`).

    Attributes
    ----------
    nearest : ndarray of int (n_new, k)
        Rows of the fitted samples nearest to each new one, nearest first.
    distances : ndarray of float (n_new, k)
    cluster_id : ndarray of int (n_new,)
        The distance-weighted majority cluster of those neighbours.
    likelihood : ndarray of float (n_new,)
        That cluster's likelihood (a noise sample's own, for a noise neighbourhood).
    novel : ndarray of bool (n_new,)
        Nearest fitted sample farther than ``threshold``.
    threshold : float
        The ``novelty_quantile`` of the fitted samples' own nearest-neighbour distances.
    """

    nearest: np.ndarray
    distances: np.ndarray
    cluster_id: np.ndarray
    likelihood: np.ndarray
    novel: np.ndarray
    threshold: float


def place_samples(fitted_points, cluster_id, likelihood, new_points, *, k: int = 5, novelty_quantile: float = 0.99) -> Placement:
    """Place new points among fitted ones without refitting.

    Each new point takes the cluster that wins a distance-weighted vote of its ``k``
    nearest fitted points (an exact duplicate of a fitted point decides alone) and that
    cluster's likelihood; it is *novel* when its nearest fitted point is farther than the
    ``novelty_quantile`` of the fitted points' own nearest-neighbour distances.
    """
    from sklearn.neighbors import NearestNeighbors

    fitted_points = np.asarray(fitted_points)
    new_points = np.asarray(new_points)
    if not 0 < novelty_quantile <= 1:
        raise ValueError(f"novelty_quantile must be in (0, 1], got {novelty_quantile!r}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    n = fitted_points.shape[0]
    k = min(int(k), n)
    index = NearestNeighbors(n_neighbors=min(k + 1, n)).fit(fitted_points)
    if n > 1:
        own, _ = index.kneighbors(fitted_points, n_neighbors=2)
        threshold = float(np.quantile(own[:, 1], novelty_quantile))
    else:
        threshold = 0.0
    distances, nearest = index.kneighbors(new_points, n_neighbors=k)
    cluster_id = np.asarray(cluster_id)
    likelihood = np.asarray(likelihood, dtype=np.float64)
    scale = float(np.median(distances[:, -1])) or 1.0
    out_cluster = np.empty(len(new_points), dtype=np.int64)
    out_likelihood = np.empty(len(new_points), dtype=np.float64)
    for row, (dist, nbr) in enumerate(zip(distances, nearest)):
        weight = 1.0 / (dist + 1e-9 * scale)
        votes: dict[int, float] = {}
        for c, w in zip(cluster_id[nbr], weight):
            votes[int(c)] = votes.get(int(c), 0.0) + float(w)
        # Ties go to the cluster with the nearer member.
        best = max(votes, key=lambda c: (votes[c], -min(d for d, cc in zip(dist, cluster_id[nbr]) if cc == c)))
        members = nbr[cluster_id[nbr] == best]
        out_cluster[row] = best
        out_likelihood[row] = likelihood[members[0]]
    return Placement(nearest, distances, out_cluster, out_likelihood, distances[:, 0] > threshold, threshold)
