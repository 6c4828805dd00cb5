"""Cluster-size likelihood of the DatasetEquity paper.

Each sample's likelihood is its cluster's size over the largest cluster's size (eq. 3),
and its probability is its cluster's size over the number of samples (eq. 1). What a
noise sample's "cluster" is depends on the noise policy.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["NOISE_POLICIES", "ClusterLikelihood", "cluster_likelihood"]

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
    noise_policy : str
    """

    cluster_id: np.ndarray
    is_noise: np.ndarray
    cluster_size: np.ndarray
    largest_cluster_size: int
    likelihood: np.ndarray
    probability: np.ndarray
    noise_policy: str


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
        noise_policy=noise_policy,
    )
