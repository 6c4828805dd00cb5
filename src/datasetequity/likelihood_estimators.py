"""The likelihood estimators, one class each, registered once in :data:`ESTIMATORS`.

Each class says what its estimator is called (its bank column), what its L means, whether it is
made from the clusters or is the lower of others, which parameters it takes, and, for a
neighbourhood estimator, how it computes L from the nearest reference samples: how many it needs
(:meth:`~NeighbourhoodEstimator.neighbours`), what it derives from the reference samples' own
neighbours (:meth:`~NeighbourhoodEstimator.prepare`) and how it measures a chunk of samples
against them. :func:`neighbourhood_likelihoods` runs one neighbour search for all of them. Adding
an estimator is one class here and its entry in :data:`ESTIMATORS`; the CLI's choices, the bank's
columns, bank.json's meaning and the report read them from here. The formulas are the functions
of :mod:`.likelihood` (docs/method.md).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from ._registry import Registry
from .calibration import calibrated_likelihood
from .likelihood import (DENSITY_K, FREQUENCY_SHARES, GLOBAL_SCALE, GLOBAL_SHARE, GROUP_K, LOF_K, MIN_GROUP, MULTISCALE_SHARES, density_likelihood,
                         distance_summary, far_likelihood, frequency_likelihood, group_likelihood, linked_group_sizes,
                         local_outlier_likelihood, multiscale_likelihood, mutual_groups, reference_reachability_density)

__all__ = ["ESTIMATORS", "ESTIMATOR_COLUMNS", "ESTIMATOR_MEANINGS", "Estimator", "LIKELIHOOD_ESTIMATORS", "LOWER_OF", "available", "register_estimator",
           "NeighbourhoodEstimator", "NeighbourhoodLikelihoods", "every_likelihood", "neighbourhood_likelihoods", "reads_clusters",
           "with_cluster_likelihood"]


class Estimator:
    """One likelihood estimator. ``name`` is also its bank column (``likelihood_<name>``);
    ``meaning`` says what its L means (bank.json records it, the report shows it); ``lower_of``:
    the estimators it is the lower of, empty for a measured one; ``made_from_clusters``: its L is
    computed from the clusters (the cluster sizes)."""

    name: str = ""
    meaning: str = ""
    lower_of: tuple[str, ...] = ()
    made_from_clusters = False

    @property
    def column(self) -> str:
        return f"likelihood_{self.name}"

    @classmethod
    def from_options(cls, options: dict) -> "Estimator":
        """The estimator with the parameters ``options`` sets (the fit options and the
        neighbourhood settings of :func:`neighbourhood_likelihoods`); the rest at their defaults."""
        return cls()


class ClusterSizes(Estimator):
    name = "cluster"
    meaning = ("the size of the sample's cluster over the largest cluster's (the paper's |C_i| / max |C_j|): how many "
               "samples share its appearance, against the most common appearance")
    made_from_clusters = True  # computed from the clustering by likelihood.cluster_likelihood


class LowerOf(Estimator):
    """The lower of other estimators' likelihoods, per sample."""

    def __init__(self, name: str, parts: tuple[str, ...], meaning: str):
        self.name, self.lower_of, self.meaning = name, tuple(parts), meaning


@dataclass(frozen=True)
class ReferenceNeighbours:
    """The reference samples' own nearest other reference samples (``k`` columns, nearest first),
    and their coordinates (``points``)."""

    distances: np.ndarray
    indices: np.ndarray
    count: int
    k: int
    points: np.ndarray


@dataclass(frozen=True)
class NeighbourChunk:
    """Some samples' nearest reference samples; ``own[i]``: sample i's position among the
    references (a fitted reference sample, whose own entry was left out), -1 for any other;
    ``points``: the samples' coordinates."""

    distances: np.ndarray
    indices: np.ndarray
    own: np.ndarray
    points: np.ndarray


class NeighbourhoodEstimator(Estimator, abc.ABC):
    """An estimator read from each sample's nearest reference samples."""

    @abc.abstractmethod
    def neighbours(self, n_reference: int) -> int:
        """How many nearest reference samples it reads, among ``n_reference``."""

    @abc.abstractmethod
    def prepare(self, reference: ReferenceNeighbours) -> "Measurement":
        """What it needs from the reference samples' own neighbours, and how it then measures."""

    def alone(self, count: int) -> dict:
        """Its arrays where there are too few samples to have neighbours: typical (1) for all."""
        return {self.name: np.ones(count)}


@dataclass
class Measurement:
    """A prepared neighbourhood estimator: ``measure(chunk)`` returns its arrays (its likelihood
    under its name, and any other per-sample array it keeps); ``record``: what it used."""

    measure: object
    record: dict


class KNeighbourEstimator(NeighbourhoodEstimator):
    """A neighbourhood estimator of one neighbour count ``k``, set by the fit option ``option``
    (default ``default_k``): it needs the ``k`` nearest references."""

    option: str
    default_k: int

    def __init__(self, k: int | None = None):
        self.k = int(self.default_k if k is None else k)

    @classmethod
    def from_options(cls, options: dict) -> "KNeighbourEstimator":
        return cls(options.get(cls.option, cls.default_k))

    def neighbours(self, n_reference: int) -> int:
        return self.k


class Density(KNeighbourEstimator):
    name = "density"
    meaning = ("how close the sample's k-th nearest neighbour is, against the median sample's (k-NN distance in the PCA "
               "space; 1 at or above the median density): low where a sample has few close neighbours")
    option, default_k = "density_k", DENSITY_K

    def prepare(self, reference: ReferenceNeighbours) -> Measurement:
        k = min(self.k, reference.k)
        typical = float(np.median(reference.distances[:, k - 1]))
        return Measurement(lambda chunk: {self.name: density_likelihood(chunk.distances, k, reference=typical)}, {"density_k": k})


class Multiscale(NeighbourhoodEstimator):
    name = "multiscale"
    meaning = ("the k-NN density against the median's at several data-chosen scales, the lowest of them: low for scattered "
               "images and for compact rare groups, which are dense at small scales but empty at a scale larger than the group")

    def __init__(self, scales=MULTISCALE_SHARES):
        self.scales = tuple(scales)

    @classmethod
    def from_options(cls, options: dict) -> "Multiscale":
        return cls(options.get("scales", MULTISCALE_SHARES))

    def neighbours(self, n_reference: int) -> int:
        return max(5, round(max(self.scales) * n_reference))

    def prepare(self, reference: ReferenceNeighbours) -> Measurement:
        measurement = Measurement(None, {})

        def measure(chunk):
            likelihood, used = multiscale_likelihood(chunk.distances, reference.distances, scales=self.scales,
                                                     n_reference=reference.count)
            measurement.record = {"multiscale": used}  # from the reference samples alone: the same for every chunk
            return {self.name: likelihood}

        measurement.measure = measure
        return measurement


class Groups(NeighbourhoodEstimator):
    name = "groups"
    meaning = ("the size of the sample's group of mutual nearest neighbours against a fixed share of the data (1 for "
               "groups larger than it, and for groups too small to judge)")

    def __init__(self, k: int = GROUP_K, share: float = max(MULTISCALE_SHARES), min_group: int = MIN_GROUP):
        self.k, self.share, self.min_group = int(k), float(share), int(min_group)

    @classmethod
    def from_options(cls, options: dict) -> "Groups":
        return cls(options.get("group_k", GROUP_K), max(options.get("scales", MULTISCALE_SHARES)), options.get("min_group", MIN_GROUP))

    def neighbours(self, n_reference: int) -> int:
        return self.k

    def alone(self, count: int) -> dict:
        return {self.name: np.ones(count), "group_size": np.zeros(count, dtype=np.int64)}

    def prepare(self, reference: ReferenceNeighbours) -> Measurement:
        k = min(self.k, reference.k)
        labels = mutual_groups(reference.indices, k, reference.distances)
        group_sizes = np.bincount(labels)
        reference_group_size = group_sizes[labels]
        radius = reference.distances[:, k - 1]

        def measure(chunk):
            # A reference sample's group is its own component; any other sample links to groups.
            size = np.empty(len(chunk.own), dtype=np.int64)
            own = chunk.own >= 0
            size[own] = reference_group_size[chunk.own[own]]
            size[~own] = linked_group_sizes(chunk.distances[~own], chunk.indices[~own], radius, labels, group_sizes, k)
            return {self.name: group_likelihood(size, reference.count, self.share, self.min_group), "group_size": size}

        return Measurement(measure, {"groups": {"k": k, "share": self.share, "min_group": self.min_group,
                                                "groups_of_min_size": int(np.sum(group_sizes >= self.min_group))}})


class LocalOutlier(KNeighbourEstimator):
    name = "lof"
    meaning = ("min(1, 1/LOF): the density of the sample's neighbours over its own (scikit-learn's local outlier factor, "
               f"k = {LOF_K}); low for an image unlike its own neighbours, such as glare on one digit")
    option, default_k = "lof_k", LOF_K

    def prepare(self, reference: ReferenceNeighbours) -> Measurement:
        k = min(self.k, reference.k)
        density = reference_reachability_density(reference.distances, reference.indices, k)
        return Measurement(lambda chunk: {self.name: local_outlier_likelihood(chunk.distances, chunk.indices, reference.distances,
                                                                             density, k)}, {"lof": {"k": k}})


class Global(NeighbourhoodEstimator):
    """Two terms from each sample's distances to every reference sample, in blocks: how far it is
    from most of the data (``global``) and how many references lie within the typical radius
    (``frequency``). Neither keeps a neighbour list."""

    name = "global"
    meaning = ("how far the sample's K-th nearest neighbour is (K = 15% of the samples), against the median sample's "
               "(1 up to 1.43 times the median): low for a group of its own holding up to a tenth of the data, such as night frames")

    def __init__(self, share: float = GLOBAL_SHARE, scale: float = GLOBAL_SCALE, frequency_shares: tuple[float, ...] = FREQUENCY_SHARES):
        self.share, self.scale = float(share), float(scale)
        self.frequency_shares = tuple(float(s) for s in frequency_shares)

    def neighbours(self, n_reference: int) -> int:
        return 1  # it reads distances to every reference, not the shared neighbour lists

    def alone(self, count: int) -> dict:
        return {self.name: np.ones(count), "frequency": np.ones(count)}

    def prepare(self, reference: ReferenceNeighbours) -> Measurement:
        m = reference.count
        k, *k_frequency = (max(1, min(m - 1, round(share * m))) for share in (self.share, *self.frequency_shares))
        own = np.arange(m)
        kth, _ = distance_summary(reference.points, reference.points, own, (k, *k_frequency))
        typical, radii = float(np.median(kth[:, 0])), tuple(float(r) for r in np.median(kth[:, 1:], axis=0))
        far, count = distance_summary(reference.points, reference.points, own, (k,), radii)
        typical_count = np.median(count, axis=0)
        kept = {"far": far[:, 0], "count": count}

        def measure(chunk):
            far, count = np.empty(len(chunk.own)), np.empty((len(chunk.own), len(radii)), dtype=np.int64)
            mine = chunk.own >= 0  # a fitted reference sample: measured above
            far[mine], count[mine] = kept["far"][chunk.own[mine]], kept["count"][chunk.own[mine]]
            if not mine.all():
                others, others_count = distance_summary(chunk.points[~mine], reference.points, chunk.own[~mine], (k,), radii)
                far[~mine], count[~mine] = others[:, 0], others_count
            return {self.name: far_likelihood(far, typical, self.scale), "frequency": frequency_likelihood(count, typical_count)}

        return Measurement(measure, {"global": {"k": k, "share": self.share, "scale": self.scale, "typical_distance": typical},
                                     "frequency": {"k": list(k_frequency), "shares": list(self.frequency_shares), "radius": list(radii),
                                                   "typical_count": typical_count.tolist()}})


class MeasuredWith(Estimator):
    """An estimator whose likelihood another estimator's measurement returns beside its own."""

    def __init__(self, name: str, measured_by: str, meaning: str):
        self.name, self.measured_by, self.meaning = name, measured_by, meaning


class Calibrated(Estimator):
    """The default: its terms calibrated against each other and its values against a count
    (:func:`.calibration.calibrated_likelihood`)."""

    name = "calibrated"
    meaning = ("about how many samples look like this one, against a typical sample (0.3: about 30% as many; 1: as many or "
               "more): the samples are ranked by the rarest of three terms (multiscale_groups, lof, global), each as the share "
               "of samples at least as rare by it, and each rank is given the mean frequency of the samples ranked alike")
    terms = ("multiscale_groups", "global", "lof")
    # LOF's tail holds the most ordinary images (any sample at the edge of a digit's cloud): its
    # tail probability counts twice as large (benchmarks/results/screen.md: worst gap -0.091
    # against -0.128 counted once, -0.161 four times).
    discounts = {"lof": 2.0}

    def calibrate(self, values: dict, reference_values: dict) -> tuple[np.ndarray, dict]:
        return calibrated_likelihood({t: values[t] for t in self.terms}, {t: reference_values[t] for t in self.terms},
                                     self.discounts, reference_values["frequency"])


# Every likelihood estimator, in the order the bank's columns take: register(estimator.name, estimator) adds one.
ESTIMATORS = Registry("likelihood estimator")
register_estimator = ESTIMATORS.register
available = ESTIMATORS.available
for _estimator in (
    ClusterSizes(),
    Density(),
    Multiscale(),
    Groups(),
    LowerOf("multiscale_groups", ("multiscale", "groups"),
            "the lower of multiscale (the k-NN density against the median's, at several scales) and groups (the size of "
            "the sample's group of mutual nearest neighbours): says that a sample ranks rare, and how far; it is not a count "
            "of the samples that share its appearance"),
    LowerOf("combined", ("cluster", "multiscale"),
            "the lower of cluster (its cluster's size over the largest cluster's) and multiscale (the k-NN density against "
            "the median's, at several scales)"),
    LocalOutlier(),
    Global(),
    MeasuredWith("frequency", "global",
                 "how many samples lie within the typical radius of this one (the median sample's distance to its K-th nearest "
                 "neighbour, K = 30% of the samples), against the median sample's number: 0.3 reads 30% as many look-alikes"),
    Calibrated(),
):
    ESTIMATORS.register(_estimator.name, _estimator)
del _estimator
# Views of the registry, for the callers that take names (docs/method.md says what each is).
LIKELIHOOD_ESTIMATORS = tuple(ESTIMATORS)
LOWER_OF = {name: e.lower_of for name, e in ESTIMATORS.items() if e.lower_of}
ESTIMATOR_MEANINGS = {name: e.meaning for name, e in ESTIMATORS.items()}
ESTIMATOR_COLUMNS = tuple(e.column for e in ESTIMATORS.values())


def reads_clusters(estimator: str) -> bool:
    """Whether an estimator's likelihood is made from the clusters (the t-SNE's, so the projection
    must serve the clustering rather than only the picture).

    >>> [reads_clusters(name) for name in ("cluster", "combined", "multiscale_groups")]
    [True, True, False]
    """
    entry = ESTIMATORS[estimator]
    return entry.made_from_clusters or any(reads_clusters(part) for part in entry.lower_of)


def _lower_ofs(parts: dict) -> dict:
    """``parts`` and every lower-of estimator that can be made from them, in registry order."""
    values = dict(parts)

    def computable(name: str) -> bool:
        return name in parts or bool(ESTIMATORS[name].lower_of) and all(computable(p) for p in ESTIMATORS[name].lower_of)

    def value(name: str) -> np.ndarray:
        if name not in values:
            values[name] = np.minimum.reduce([value(part) for part in ESTIMATORS[name].lower_of])
        return values[name]

    return {name: value(name) for name in ESTIMATORS if computable(name)}


@dataclass(frozen=True)
class NeighbourhoodLikelihoods:
    """Every neighbourhood estimator's likelihood per sample (``values``, by name; read them as
    attributes: ``.density``, ``.multiscale``, ``.groups``, and the lower-ofs of them such as
    ``.multiscale_groups``), ``group_size`` (the number of reference samples in each sample's
    mutual-neighbour group; 0: linked to none), and how they were computed (``params``)."""

    values: dict
    params: dict

    def __getattr__(self, name: str):
        values = self.__dict__.get("values", {})
        if name in values:
            return values[name]
        likelihoods = _lower_ofs({k: v for k, v in values.items() if k in ESTIMATORS})
        if name in likelihoods:
            return likelihoods[name]
        raise AttributeError(name)


def neighbourhood_likelihoods(space: np.ndarray, *, density_k: int = DENSITY_K, scales=MULTISCALE_SHARES, reference_size: int = 5000,
                              seed: int = 0, backend: str = "auto", chunk: int = 65536, queries: np.ndarray | None = None,
                              group_k: int = GROUP_K, min_group: int = MIN_GROUP) -> NeighbourhoodLikelihoods:
    """Every registered neighbourhood estimator's likelihood of every row of ``space`` (or of
    ``queries``, new samples measured against ``space`` without refitting), from one search, and
    the calibrated likelihood made from them.

    Neighbours are counted among a seeded reference subset of ``reference_size`` samples
    (every sample when there are fewer), so memory and time grow linearly with N: each
    sample's ``K`` nearest references are found in chunks and only what the estimators keep is
    kept. The reference radii, the typical density, the mutual-neighbour groups and the
    calibration come from the reference samples alone, so a new sample gets what it would have
    got as one of the fitted ones: the groups of the references it would be mutual neighbours with.
    """
    options = {"density_k": density_k, "scales": scales, "group_k": group_k, "min_group": min_group}
    estimators = [type(e).from_options(options) for e in ESTIMATORS.values() if isinstance(e, NeighbourhoodEstimator)]
    calibrated = [e for e in ESTIMATORS.values() if isinstance(e, Calibrated)]
    space = np.ascontiguousarray(space, dtype=np.float32)
    n = space.shape[0]
    count = n if queries is None else len(queries)
    if n < 2:
        alone = {k: v for e in estimators for k, v in e.alone(count).items()}
        return NeighbourhoodLikelihoods({**alone, **{e.name: np.ones(count) for e in calibrated}}, {"skipped": f"only {n} samples"})
    m = min(n, int(reference_size))
    reference = np.arange(n) if m == n else np.sort(np.random.default_rng(seed).choice(n, size=m, replace=False))
    k_needed = int(max(1, min(m - 1, max(e.neighbours(m) for e in estimators))))
    from .knn import knn

    ref_points = space[reference]
    ref_distances, ref_indices, used_backend = knn(ref_points, k_needed, backend=backend)
    measurements = [e.prepare(ReferenceNeighbours(ref_distances, ref_indices, m, k_needed, ref_points)) for e in estimators]
    values: dict[str, np.ndarray] = {}
    for rows, neighbours in _chunks(space, reference, ref_distances, ref_indices, k_needed, backend, chunk, queries):
        _measure(measurements, neighbours, rows, values, count)
    if queries is None:
        reference_values = {name: array[reference] for name, array in values.items()}
    else:  # the references measured as the fitted samples they are
        reference_values = {}
        _measure(measurements, NeighbourChunk(ref_distances, ref_indices, np.arange(m), ref_points), np.arange(m), reference_values, m)
    params = {key: value for measurement in measurements for key, value in measurement.record.items()}
    values, reference_values = (_lower_ofs_of(v) for v in (values, reference_values))
    for estimator in calibrated:
        values[estimator.name], params[estimator.name] = estimator.calibrate(values, reference_values)
    params.update({"reference_samples": int(m), "knn_backend": used_backend, "neighbours": int(k_needed)})
    return NeighbourhoodLikelihoods(values, params)


def _measure(measurements, neighbours: NeighbourChunk, rows: np.ndarray, values: dict, count: int) -> None:
    """Every prepared estimator's arrays of one chunk, written into ``values`` at ``rows``."""
    for measurement in measurements:
        for name, array in measurement.measure(neighbours).items():
            if name not in values:
                values[name] = np.empty(count, dtype=array.dtype)
            values[name][rows] = array


def _lower_ofs_of(values: dict) -> dict:
    """``values`` with the lower-of estimators that can be made from its likelihoods added."""
    return {**values, **_lower_ofs({k: v for k, v in values.items() if k in ESTIMATORS})}


def _chunks(space, reference, ref_distances, ref_indices, k_needed: int, backend: str, chunk: int, queries):
    """``(rows, NeighbourChunk)`` for every sample (or query): each one's nearest references,
    its own entry left out for a fitted reference sample."""
    from .knn import drop_own, knn

    n, m = space.shape[0], len(reference)
    if m == n and queries is None:  # every sample is a reference: the search already made is theirs
        yield np.arange(n), NeighbourChunk(ref_distances, ref_indices, np.arange(m), space)
        return
    targets = space if queries is None else np.ascontiguousarray(queries, dtype=np.float32)
    position = np.full(n, -1, dtype=np.int64)
    position[reference] = np.arange(m)
    ref_points = space[reference]
    for start in range(0, len(targets), chunk):
        rows = np.arange(start, min(len(targets), start + chunk))
        if queries is None:  # fitted samples: leave each reference sample's own entry out
            distances, indices, _ = knn(ref_points, k_needed + 1, backend=backend, queries=targets[rows])
            distances, indices = drop_own(distances, indices, position[rows])
            own = position[rows]
        else:
            distances, indices, _ = knn(ref_points, k_needed, backend=backend, queries=targets[rows])
            own = np.full(len(rows), -1, dtype=np.int64)
        yield rows, NeighbourChunk(distances, indices, own, targets[rows])


def with_cluster_likelihood(likelihoods: dict, cluster: np.ndarray) -> dict:
    """``likelihoods`` (a fit's, made without clusters) with the cluster likelihood and the
    lower-ofs made from it added, in :data:`ESTIMATORS` order, as :func:`every_likelihood` gives them."""
    return _lower_ofs({"cluster": cluster, **{k: v for k, v in likelihoods.items() if k != "cluster"}})


def every_likelihood(cluster: np.ndarray, neighbourhood: NeighbourhoodLikelihoods) -> dict:
    """Every estimator's likelihood, in :data:`ESTIMATORS` order: the cluster sizes' and the
    neighbourhood estimators', then each lower-of from its parts (docs/method.md). ``cluster``
    None (no clusters were fitted): those made from the clusters are left out."""
    parts = {**({} if cluster is None else {"cluster": cluster}), **{k: v for k, v in neighbourhood.values.items() if k in ESTIMATORS}}
    return _lower_ofs(parts)
