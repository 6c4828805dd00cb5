"""Likelihood estimators: the paper's cluster size, and the neighbourhood estimators.

``cluster_likelihood``: the DatasetEquity paper's. Each sample's likelihood is its cluster's
size over the largest cluster's size (eq. 3), and its probability is its cluster's size over
the number of samples (eq. 1). What a noise sample's "cluster" is depends on the noise policy.

The neighbourhood estimators' formulas: density, multiscale, groups, lof, global and frequency,
read from neighbours in the PCA space without clustering; :mod:`.calibration` combines
multiscale_groups (the lower of multiscale and groups), lof and global into the default. :mod:`.estimators` has one class per estimator (its parameters, and what it reads
of the one neighbour search, ``estimators.neighbourhood_likelihoods``) and says in words what
each one's L means.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["DENSITY_K", "GROUP_K", "MIN_GROUP", "MULTISCALE_SHARES", "NOISE_POLICIES", "ClusterLikelihood", "Placement", "cluster_likelihood",
           "density_likelihood", "group_likelihood", "linked_group_sizes", "multiscale_likelihood", "mutual_groups", "place_samples"]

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
    spacing : float
        The median of those distances: how far apart the fitted samples typically lie.
    """

    nearest: np.ndarray
    distances: np.ndarray
    cluster_id: np.ndarray
    likelihood: np.ndarray
    novel: np.ndarray
    threshold: float
    spacing: float = 0.0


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
        threshold, spacing = float(np.quantile(own[:, 1], novelty_quantile)), float(np.median(own[:, 1]))
    else:
        threshold = spacing = 0.0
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
    return Placement(nearest, distances, out_cluster, out_likelihood, distances[:, 0] > threshold, threshold, spacing)


# -- likelihoods from neighbourhoods (no clustering) ---------------------------------------------
MULTISCALE_SHARES = (0.01, 0.03, 0.06)
GROUP_K = 10
MIN_GROUP = 5


# The density likelihood's neighbourhood size, the one default of density_k (fit option, estimator, function).
DENSITY_K = 10


def density_likelihood(distances: np.ndarray, k: int = DENSITY_K, reference: float | None = None) -> np.ndarray:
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


def mutual_groups(indices: np.ndarray, k: int = GROUP_K, distances: np.ndarray | None = None) -> np.ndarray:
    """Connected components of the mutual ``k``-nearest-neighbour graph of the reference samples.

    ``indices``: each reference sample's nearest other reference samples, nearest first (at
    least ``k`` columns); ``distances``: their distances. Two samples are joined when each is
    among the other's ``k`` nearest; with ``distances``, ties count: ``j`` among ``i``'s ``k``
    nearest and ``i`` no farther from ``j`` than ``j``'s own ``k``-th neighbour (so exact
    copies, whose neighbour lists are an arbitrary pick among equals, stay one group).
    Returns a component label per sample.

    >>> mutual_groups(np.array([[1, 2], [0, 2], [1, 0], [2, 1]]), k=1).tolist()
    [0, 0, 1, 2]
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    indices = np.asarray(indices)
    m = indices.shape[0]
    if indices.ndim != 2 or indices.shape[1] < k:
        raise ValueError(f"Expected neighbour indices of shape ({m}, >= {k}), got {indices.shape}")
    rows = np.repeat(np.arange(m), k)
    cols = indices[:, :k].ravel()
    if distances is None:
        graph = csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(m, m))
        graph = graph.multiply(graph.T)
    else:
        distances = np.asarray(distances)
        keep = distances[:, :k].ravel() <= distances[cols, k - 1]
        graph = csr_matrix((np.ones(int(keep.sum()), dtype=np.int8), (rows[keep], cols[keep])), shape=(m, m))
    _, labels = connected_components(graph, directed=False)
    return labels


def group_likelihood(group_size: np.ndarray, n_reference: int, share: float = max(MULTISCALE_SHARES),
                     min_group: int = MIN_GROUP) -> np.ndarray:
    """Likelihood from the size of a sample's mutual-neighbour group, in (0, 1]; 1 = typical.

    .. math:: L_i = \\min\\left(1, \\frac{|G_i|}{q\\, m}\\right) \\text{ if } |G_i| \\ge g_{min}, \\text{ else } 1

    with ``|G_i|`` the number of reference samples in the sample's group (:func:`mutual_groups`),
    ``m`` the number of reference samples and ``q`` the largest multi-scale share: a group of
    less than ``q`` of the data is rare, as in :func:`multiscale_likelihood`. A group of fewer
    than ``min_group`` says nothing (an isolated sample or pair is the multi-scale term's to
    judge) and gets 1.

    >>> group_likelihood(np.array([3, 30, 600]), 1000).tolist()
    [1.0, 0.5, 1.0]
    """
    size = np.asarray(group_size, dtype=np.float64)
    return np.where(size >= min_group, np.minimum(1.0, size / (share * n_reference)), 1.0)


def linked_group_sizes(distances: np.ndarray, indices: np.ndarray, radius: np.ndarray, labels: np.ndarray, group_sizes: np.ndarray,
                        k: int) -> np.ndarray:
    """Size of the group a sample outside the reference graph would join: the total size of
    the distinct groups of the references it would be mutual neighbours with (reference ``r``
    among its ``k`` nearest, and it within ``r``'s own ``k``-th neighbour distance)."""
    sizes = np.append(group_sizes, 0)  # label -1 (no link) counts 0
    linked = distances[:, :k] <= radius[indices[:, :k]]
    group = np.sort(np.where(linked, labels[indices[:, :k]], -1), axis=1)
    first = np.ones_like(group, dtype=bool)
    first[:, 1:] = group[:, 1:] != group[:, :-1]
    return np.where(first, sizes[group], 0).sum(axis=1)


LOF_K = 10
GLOBAL_SHARE, GLOBAL_SCALE = 0.15, 0.7
# The scales the frequency counts at (shares of the data): a sample's count is read at each, against
# the typical sample's there, and the lowest ratio kept (docs/method.md#frequency).
FREQUENCY_SHARES = (0.3,)


def reference_reachability_density(distances: np.ndarray, indices: np.ndarray, k: int = LOF_K) -> np.ndarray:
    """Each reference sample's local reachability density among the references (Breunig et al.
    2000, eq. for lrd): one over its mean reachability distance ``max(d(i, j), k-dist(j))`` to its
    ``k`` nearest references, as scikit-learn's ``LocalOutlierFactor`` computes it (with its 1e-10
    so that exact copies give a finite density)."""
    distances = np.asarray(distances, dtype=np.float64)
    k_distance = distances[:, k - 1]
    reach = np.maximum(distances[:, :k], k_distance[indices[:, :k]])
    return 1.0 / (reach.mean(axis=1) + 1e-10)


def local_outlier_likelihood(distances: np.ndarray, indices: np.ndarray, reference_distances: np.ndarray,
                             reference_density: np.ndarray, k: int = LOF_K) -> np.ndarray:
    """``min(1, 1 / LOF_k)`` in (0, 1]; 1 = as dense as its neighbours or denser.

    With ``lrd`` the local reachability density (:func:`reference_reachability_density`), a
    sample's local outlier factor is its ``k`` nearest references' mean ``lrd`` over its own
    (scikit-learn's ``LocalOutlierFactor(n_neighbors=k)``: on fitted references, its
    ``-negative_outlier_factor_``; on new samples, ``-score_samples``). It finds an image unlike
    its own neighbours (glare on one digit, a turned frame) where a density against the whole
    data's median does not.
    """
    k = min(k, distances.shape[1])
    k_distance = np.asarray(reference_distances[:, k - 1], dtype=np.float64)
    reach = np.maximum(np.asarray(distances[:, :k], dtype=np.float64), k_distance[indices[:, :k]])
    own_density = 1.0 / (reach.mean(axis=1) + 1e-10)
    factor = reference_density[indices[:, :k]].mean(axis=1) / own_density
    return np.minimum(1.0, 1.0 / np.maximum(factor, 1e-12))


def far_likelihood(kth_distance: np.ndarray, typical: float, scale: float = GLOBAL_SCALE) -> np.ndarray:
    """How far the sample is from most of the data, in (0, 1]; 1 = typical.

    .. math:: L_i = \\min\\left(1, \\frac{\\operatorname{median}_{j \\in R} d_K(j)}{s\\, d_K(i)}\\right)

    with ``d_K`` the distance to the ``K``-th nearest reference at a large share of the data
    (:data:`GLOBAL_SHARE`) and ``s`` :data:`GLOBAL_SCALE`: a sample whose ``K``-th reference is up
    to ``1/s`` times the median's distance is typical. A group of its own holding a tenth of the
    data (night frames) is dense inside, so the small scales call it common; at this scale its
    ``K``-th neighbour lies outside it, far away.
    """
    kth_distance = np.asarray(kth_distance, dtype=np.float64)
    if typical <= 0:
        return np.where(kth_distance <= 0, 1.0, 0.0)
    return np.minimum(1.0, typical / (scale * np.maximum(kth_distance, typical * 1e-12)))


def frequency_likelihood(count: np.ndarray, typical_count) -> np.ndarray:
    r"""How many samples share the sample's appearance, against the typical sample, in (0, 1].

    .. math:: F_i = \min_s \min\left(1, \frac{1 + |\{j \in R : d(i, j) \le r_s\}|}{1 + \operatorname{median}_{j \in R} |\{\ldots\}|}\right)

    with ``r_s`` the median reference sample's distance to its ``K``-th nearest reference at the
    share ``s`` of the data, for each share of :data:`FREQUENCY_SHARES`: the number of samples that
    look like it (the references within that radius, and itself) over the median reference
    sample's number, at the scale where it is lowest. ``F = 0.3`` reads "30% as many samples look
    like it as look like a typical sample"; it is the count the calibrated likelihood's values
    estimate. ``count`` holds one column per scale (or is one scale's counts), ``typical_count``
    the median count at each.

    >>> frequency_likelihood(np.array([0, 29, 99, 400]), 99).tolist()
    [0.01, 0.3, 1.0, 1.0]
    >>> frequency_likelihood(np.array([[9, 400], [99, 90]]), [9, 99]).tolist()
    [1.0, 0.91]
    """
    count = np.asarray(count, dtype=np.float64)
    typical = np.maximum(0.0, np.asarray(typical_count, dtype=np.float64))
    ratio = np.minimum(1.0, (1.0 + count) / (1.0 + typical))
    return ratio.min(axis=1) if ratio.ndim == 2 else ratio


def distance_summary(queries: np.ndarray, references: np.ndarray, own: np.ndarray, ks: tuple[int, ...], radii: tuple[float, ...] = (),
                     block: int = 256) -> tuple[np.ndarray, np.ndarray | None]:
    """Each query's distance to its ``k``-th nearest reference for each ``k`` of ``ks`` (columns)
    and its number of references within each radius of ``radii`` (columns; None without radii); its own entry left out (``own[i]``:
    query i's index among the references, -1 for none). In blocks of ``block`` queries, one
    partition per block and no neighbour list kept, so memory stays ``block x len(references)``
    at any N. In float32, as the neighbour search: half the time of float64 (the partition and the
    product are the cost), and these terms read distances at a large share of the data, far above
    float32's round-off."""
    references = np.asarray(references, dtype=np.float32)
    squared = np.einsum("ij,ij->i", references, references)
    positions = [k - 1 for k in ks]
    kth = np.empty((len(queries), len(ks)))
    count = np.empty((len(queries), len(radii)), dtype=np.int64) if radii else None
    for start in range(0, len(queries), block):
        rows = slice(start, min(len(queries), start + block))
        q = np.asarray(queries[rows], dtype=np.float32)
        d2 = np.maximum(np.einsum("ij,ij->i", q, q)[:, None] + squared[None, :] - np.float32(2.0) * (q @ references.T), np.float32(0.0))
        mine = np.flatnonzero(own[rows] >= 0)
        d2[mine, own[rows][mine]] = np.inf  # a reference sample is not its own neighbour
        kth[rows] = np.sqrt(np.partition(d2, positions, axis=1)[:, positions], dtype=np.float64)
        for column, radius in enumerate(radii):
            count[rows, column] = np.count_nonzero(d2 <= np.float32(radius) * np.float32(radius), axis=1)
    return kth, count
