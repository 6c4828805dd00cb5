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


# -- likelihoods from neighbourhoods (no clustering) ---------------------------------------------
LIKELIHOOD_ESTIMATORS = ("cluster", "density", "multiscale", "combined")
MULTISCALE_SHARES = (0.01, 0.03, 0.06)


def density_likelihood(distances: np.ndarray, k: int = 10, reference: float | None = None) -> np.ndarray:
    """k-nearest-neighbour density likelihood, in (0, 1]; 1 = the most typical samples.

    With ``d_k(i)`` the distance from sample ``i`` to its ``k``-th nearest neighbour (in
    the PCA space), the k-NN density is proportional to ``1 / d_k(i)^m``; here

    .. math:: L_i = \\min\\left(1, \\frac{\\operatorname{median}_j d_k(j)}{d_k(i)}\\right)

    so the denser half of the samples gets 1 and a sample ``s`` times farther from its
    neighbours than the median sample gets ``1/s``. It finds scattered rare samples; a
    compact rare style, denser than anything common, gets 1 (docs/method.md).

    ``distances``: each sample's nearest-neighbour distances, nearest first, itself left
    out, at least ``k`` columns. ``reference``: the typical ``d_k`` to compare with (default:
    the median of these samples'; new or non-reference samples pass the reference set's).
    """
    distances = np.asarray(distances, dtype=np.float64)
    if distances.ndim != 2 or distances.shape[1] < k:
        raise ValueError(f"Expected neighbour distances of shape (n, >= {k}), got {distances.shape}")
    d_k = distances[:, k - 1]
    reference = float(np.median(d_k)) if reference is None else float(reference)
    if reference <= 0:  # more than half the samples have k exact duplicates
        return np.where(d_k <= 0, 1.0, np.finfo(float).tiny / np.maximum(d_k, np.finfo(float).tiny)).clip(0, 1)
    return np.minimum(1.0, reference / np.maximum(d_k, reference * 1e-12))


def multiscale_likelihood(distances: np.ndarray, reference_distances: np.ndarray | None = None, scales=MULTISCALE_SHARES,
                          n_reference: int | None = None) -> tuple[np.ndarray, dict]:
    """Multi-scale k-NN density likelihood, in (0, 1]; 1 = typical.

    For each scale ``q`` (a share of the data) take ``K = round(q m)`` (at least 5; ``m``
    the number of reference samples) and each sample's distance ``d_K(i)`` to its ``K``-th
    nearest reference sample; then

    .. math:: L_i = \\min_q \\min\\left(1, \\frac{\\operatorname{median}_{j \\in R} d_K(j)}{d_K(i)}\\right)

    A sample is as rare as its emptiest scale. A scattered outlier is far from its
    neighbours at every scale. A compact rare style, or a burst of near-duplicate frames, is
    dense at small scales but, at a scale larger than its whole group, its ``K``-th
    neighbour lies outside the group, far away. A common sample stays near the median at
    every scale (distances, unlike counts within a radius, change gently at a group's edge).
    Groups larger than ``max(scales)`` of the data are not rare at any scale.

    ``distances``: each sample's distances to its nearest reference samples (itself left
    out), nearest first, at least ``K`` columns for the largest scale;
    ``reference_distances``: the same for the reference samples among themselves (default:
    ``distances``, when every sample is a reference). Returns the likelihoods and what was
    used.
    """
    distances = np.asarray(distances, dtype=np.float64)
    reference = distances if reference_distances is None else np.asarray(reference_distances, dtype=np.float64)
    m = int(n_reference or reference.shape[0])
    columns = min(distances.shape[1], reference.shape[1])
    likelihood = np.ones(distances.shape[0])
    used = {"scales": [], "k": [], "median_distance": []}
    for q in scales:
        k = int(min(columns, max(5, round(q * m))))
        typical = float(np.median(reference[:, k - 1]))
        d_k = distances[:, k - 1]
        if typical > 0:
            likelihood = np.minimum(likelihood, np.minimum(1.0, typical / np.maximum(d_k, typical * 1e-12)))
        used["scales"].append(float(q))
        used["k"].append(k)
        used["median_distance"].append(typical)
    return likelihood, used


def neighbours_needed(n_reference: int, density_k: int = 10, scales=MULTISCALE_SHARES) -> int:
    """How many reference neighbours the density and multi-scale likelihoods need."""
    largest = max(5, round(max(scales) * n_reference))
    return int(max(1, min(n_reference - 1, max(density_k, largest))))


@dataclass(frozen=True)
class NeighbourhoodLikelihoods:
    """The density and multi-scale likelihoods of every sample, and how they were computed."""

    density: np.ndarray
    multiscale: np.ndarray
    params: dict


def neighbourhood_likelihoods(space: np.ndarray, *, density_k: int = 10, scales=MULTISCALE_SHARES, reference_size: int = 5000,
                              seed: int = 0, backend: str = "auto", chunk: int = 65536, queries: np.ndarray | None = None
                              ) -> NeighbourhoodLikelihoods:
    """:func:`density_likelihood` and :func:`multiscale_likelihood` of every row of ``space``
    (or of ``queries``, new samples measured against ``space`` without refitting).

    Neighbours are counted among a seeded reference subset of ``reference_size`` samples
    (every sample when there are fewer), so memory and time grow linearly with N: each
    sample's ``K`` nearest references are found in chunks and only the counts are kept.
    The reference radii and the typical density come from the reference samples alone, so a
    new sample gets what it would have got as one of the fitted ones.
    """
    from .neighbors import drop_own, knn

    space = np.ascontiguousarray(space, dtype=np.float32)
    n = space.shape[0]
    if n < 2:
        ones = np.ones(n)
        return NeighbourhoodLikelihoods(ones, ones, {"skipped": f"only {n} samples"})
    m = min(n, int(reference_size))
    reference = np.arange(n) if m == n else np.sort(np.random.default_rng(seed).choice(n, size=m, replace=False))
    k_needed = neighbours_needed(m, density_k, scales)
    density_k = min(density_k, k_needed)
    ref_points = space[reference]
    ref_distances, _, used_backend = knn(ref_points, k_needed, backend=backend)
    density_reference = float(np.median(ref_distances[:, density_k - 1]))
    if m == n and queries is None:
        density = density_likelihood(ref_distances, density_k)
        multiscale, multiscale_params = multiscale_likelihood(ref_distances, scales=scales, n_reference=m)
    else:
        targets = space if queries is None else np.ascontiguousarray(queries, dtype=np.float32)
        position = np.full(n, -1, dtype=np.int64)
        position[reference] = np.arange(m)
        density = np.empty(len(targets))
        multiscale = np.empty(len(targets))
        for start in range(0, len(targets), chunk):
            rows = np.arange(start, min(len(targets), start + chunk))
            if queries is None:  # fitted samples: leave each reference sample's own entry out
                distances, indices, _ = knn(ref_points, k_needed + 1, backend=backend, queries=targets[rows])
                distances, _ = drop_own(distances, indices, position[rows])
            else:
                distances, _, _ = knn(ref_points, k_needed, backend=backend, queries=targets[rows])
            density[rows] = density_likelihood(distances, density_k, reference=density_reference)
            multiscale[rows], multiscale_params = multiscale_likelihood(distances, ref_distances, scales=scales, n_reference=m)
    params = {"density_k": int(density_k), "multiscale": multiscale_params, "reference_samples": int(m), "knn_backend": used_backend,
              "neighbours": int(k_needed)}
    return NeighbourhoodLikelihoods(density, multiscale, params)
