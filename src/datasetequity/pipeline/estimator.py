"""The estimator: ``DatasetEquity``, embeddings to a likelihood bank (scikit-learn API)."""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import replace

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, ClusterMixin

from .._validation import check_embeddings, check_sample_ids, checked_once, sample_id_list, zero_rows
from ..bank import LikelihoodBank
from ..clustering import cluster_points
from ..likelihood_estimators import ESTIMATOR_MEANINGS, every_likelihood, neighbourhood_likelihoods, reads_clusters, with_cluster_likelihood
from ..fit_options import FitParams, check_fit_options, parameters_doc, resolve_clusters
from ..likelihood import cluster_likelihood, place_samples
from ..projection import DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, PICTURE_THETA, add_tsne, project, unit_rows
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight
from .fitted_state import CLUSTER_ATTRIBUTES, check_measured_alike, fitted_arrays as state_arrays, forget_clusters, keep_clusters, load_estimator

log = logging.getLogger(__name__)

__all__ = ["DatasetEquity"]

# place(): a new sample this close to a fitted one, relative to the novelty threshold, is that one.
SAME_SAMPLE_TOLERANCE = 1e-4


class DatasetEquity(FitParams, ClusterMixin, BaseEstimator):
    """Embeddings -> projection -> clustering -> every likelihood estimator; ``likelihood_`` is the chosen one's.

    A scikit-learn estimator: ``get_params``/``set_params``/``clone`` work, ``fit`` returns
    ``self`` and ``fit_predict`` the cluster labels. It keeps what it fitted (the PCA, the
    projected points) so that :meth:`place` puts new samples among the fitted ones without
    refitting.

    Parameters
    ----------
    **fit_options
        One keyword per fit option of ``FIT_OPTIONS`` (docs/options.md); at run time this entry is the list of them.

    Attributes
    ----------
    sample_ids_ : list of str or None
        The ids given to :meth:`fit`.
    coordinates_ : ndarray (n_samples, n_dims)
        Projected points. This and every cluster attribute below (``labels_``, ``is_noise_``,
        ``cluster_size_``, ``largest_cluster_size_``, ``probability_``, ``eps_``,
        ``n_clusters_``, ``noise_fraction_``) exist only when the clusters were fitted
        (``clusters="fit"``, or ``"auto"`` with a likelihood made from them, or
        :meth:`fit_predict`); otherwise reading one raises an AttributeError that says so.
    labels_ : ndarray of int (n_samples,)
        Raw cluster labels, -1 for noise.
    cluster_id_ : ndarray of int (n_samples,)
        Labels after the noise policy (-1 everywhere when the clusters were not fitted).
    cluster_size_ : ndarray of int (n_samples,)
    largest_cluster_size_ : int
    likelihood_ : ndarray of float (n_samples,)
        The chosen estimator's likelihood, in (0, 1]; 1 = most common appearance. With
        ``likelihood="cluster"`` it is |C_i| / max_j |C_j| (eq. 3).
    likelihoods_ : dict of str -> ndarray
        Every estimator's likelihood.
    probability_ : ndarray of float (n_samples,)
        |C_i| / N (eq. 1).
    eps_ : float or None
        The DBSCAN eps used.
    pca_ : PCAFit or None
        The fitted PCA (None for ``projection="none"``).
    space_ : ndarray (n_samples, k)
        The fitted samples where :meth:`place` looks for neighbours (PCA space).
    params_ : dict
        Every parameter used, for the bank's record.

    Examples
    --------
    >>> from sklearn.datasets import make_blobs
    >>> X, _ = make_blobs([60, 20, 5], n_features=8, cluster_std=0.5, random_state=0)
    >>> model = DatasetEquity(projection="none", eps=3.0, min_samples=3, likelihood="cluster",
    ...                       normalize_embeddings=False).fit(X)  # eps in X's own units
    >>> sorted(set(model.likelihood_.round(3).tolist()))
    [0.083, 0.333, 1.0]
    >>> placed = model.place(X[:3] + 0.01)  # new samples next to fitted ones
    >>> bool((placed["likelihood"].to_numpy() == model.likelihood_[:3]).all())
    True
    """

    @classmethod
    def from_preset(cls, name: str, **params) -> "DatasetEquity":
        """An estimator with preset ``name``'s settings (:data:`datasetequity.presets.PRESETS`);
        ``params`` override them. ``from_preset("paper")`` is the paper's pipeline.

        >>> DatasetEquity.from_preset("paper").get_params()["likelihood"]
        'cluster'
        """
        from ..presets import preset_options

        settings = {k: v for k, v in preset_options(name).items() if k in cls._get_param_names()}
        return cls(**{**settings, **params})

    def validate(self) -> "DatasetEquity":
        """Check every parameter (ValueError/TypeError naming it); returns ``self``.

        ``fit`` calls it first, and ``analyze`` calls it before any image is read.
        """
        check_fit_options(self.get_params())
        return self

    def fit(self, X, y=None, *, sample_ids=None) -> "DatasetEquity":
        """Fit on ``X`` (n_samples, n_features); returns ``self``.

        ``y`` is ignored, as scikit-learn's unsupervised estimators do; the rows' ids go in
        ``sample_ids`` and are kept for :meth:`to_bank`. With ``clusters="auto"`` (the default)
        the t-SNE and the clustering run only when the likelihood is made from them; the report
        (``analyze``) and :meth:`fit_predict` ask for them.
        """
        return self._fit(X, sample_ids, ask_clusters=False)

    def _fit(self, X, sample_ids, *, ask_clusters: bool) -> "DatasetEquity":
        """Validate the input once, here, then fit: the stages below do not scan it again."""
        self.validate()
        ids = None if sample_ids is None else sample_id_list(sample_ids)
        # scikit-learn's own input checks (sparse, complex, object and empty input refused in its
        # words; n_features_in_ set), then ours (non-finite rows named by their sample id). A memory
        # map is read as stored, in blocks, by ours alone: scikit-learn's would copy it whole (a
        # float16 one as float64, 100 GB at 10,000,000 x 1280).
        if isinstance(X, np.memmap):
            X = check_embeddings(X, ids=ids)
            self.n_features_in_ = X.shape[1]
        else:
            X = check_embeddings(_validate_data(self, X), ids=ids)
        zero = zero_rows(X)
        if zero.any() and self.normalize_embeddings:
            first = ids[int(np.flatnonzero(zero)[0])] if ids is not None else int(np.flatnonzero(zero)[0])
            warnings.warn(f"{int(zero.sum())} embedding(s) are all zeros (the first: {first!r}): they have no direction, so "
                          "normalisation leaves them at the origin, all alike; was the model's output empty?", UserWarning, stacklevel=2)
        if ids is not None:
            ids = check_sample_ids(ids, X.shape[0])
        self.timings_ = {}
        log.info("fit: %d samples x %d features; likelihood %s", X.shape[0], X.shape[1], self.likelihood)
        if self.tsne_max_samples == "auto" or self.tsne_theta == "auto":
            log.info("chosen: tsne_max_samples %s, tsne_theta %s (%s)", self._max_samples(), self._theta() or "library default 0.5",
                     "the clusters make the likelihood" if reads_clusters(self.likelihood) else "t-SNE only draws the picture")
        clusters = resolve_clusters(self.get_params(), report=True if ask_clusters else None)
        with checked_once(X):
            return self._fit_checked(X, ids, clusters)

    def _fit_checked(self, X, ids, clusters: str) -> "DatasetEquity":
        start = time.perf_counter()
        projected = project(
            X, self.projection, pca_components=self.pca_components, perplexity=self.perplexity, seed=self.seed,
            n_jobs=self.n_jobs, tsne_backend=self.tsne_backend, tsne_max_samples=self._max_samples(), tsne_dof=self.tsne_dof,
            tsne_theta=self._theta(), normalize=bool(self.normalize_embeddings), tsne_points=clusters == "fit",
        )
        self.timings_["project"] = time.perf_counter() - start
        log.info("projected (%s%s) in %.1f s", self.projection, "" if clusters == "fit" else ": PCA only, the t-SNE skipped",
                 self.timings_["project"])
        clustering, result = self._clusters_of(projected) if clusters == "fit" else (None, None)
        if clustering is None:
            log.info("clustering skipped (clusters %s): the likelihood %s is not made from the clusters", self.clusters, self.likelihood)
        start = time.perf_counter()
        neighbourhood = self.neighbourhoods(projected.space)
        self.timings_["density"] = time.perf_counter() - start
        log.info("neighbourhood likelihoods in %.1f s", self.timings_["density"])
        self.likelihoods_ = every_likelihood(None if result is None else result.likelihood, neighbourhood)
        self.sample_ids_ = ids
        self.pca_ = projected.pca
        self.space_ = projected.space
        self.likelihood_ = self.likelihoods_[self.likelihood]
        self._keep_clusters(clustering, result, X.shape[0])
        self._record(projected, clustering, {"density": {"k": neighbourhood.params.get("density_k")}, **{
            k: v for k, v in neighbourhood.params.items() if k != "density_k"}})
        # "auto" skipped them: kept to fit them, from this PCA space, when something reads them
        self._unclustered = projected if clusters == "skip" and self.clusters == "auto" else None
        return self

    def _clusters_of(self, projected):
        """The clustering of the projected points and its cluster likelihood."""
        start = time.perf_counter()
        clustering = self._cluster(projected)
        result = cluster_likelihood(clustering.labels, self.noise_policy, projected.points)
        self.timings_["cluster"] = time.perf_counter() - start
        log.info("clustered with %s%s: %d clusters, %.1f%% noise, in %.1f s", clustering.params.get("cluster_used", self.cluster),
                 f" (eps {clustering.params['eps']:.4g})" if clustering.params.get("eps") is not None else "",
                 clustering.n_clusters, 100 * clustering.noise_fraction, self.timings_["cluster"])
        return clustering, result

    def _record(self, projected, clustering, estimators: dict) -> None:
        """``coordinates_`` (where the projection made points) and ``params_``, the bank's record
        (``estimators``: what each likelihood estimator used)."""
        if projected.points is not None:  # the PCA's or the t-SNE's points
            self.coordinates_ = projected.points
        self.params_ = {
            **projected.params,
            "clusters": "skip" if clustering is None else "fit",
            **({"cluster": self.cluster, **clustering.params, "noise_policy": self.noise_policy} if clustering is not None else {}),
            "likelihood": self.likelihood,
            "likelihood_estimators": estimators,
            "density_k": self.density_k,
            "knn_backend": self.knn_backend,
            "seed": self.seed,
        }

    def _fit_skipped_clusters(self) -> None:
        """The t-SNE and the clustering that ``clusters="auto"`` left out, run now that something
        reads them: on the fitted PCA space, with the fit's settings, so every attribute is what
        ``clusters="fit"`` gives. The other likelihoods and the chosen one do not change."""
        projected = self.__dict__.pop("_unclustered")
        log.info("fitting the t-SNE and the clusters that the fit skipped: a cluster attribute was read")
        if projected.points is None:
            start = time.perf_counter()
            projected = add_tsne(projected, self.projection, perplexity=self.perplexity, seed=self.seed, n_jobs=self.n_jobs,
                                 tsne_backend=self.tsne_backend, tsne_dof=self.tsne_dof, tsne_theta=self._theta())
            self.timings_["project"] = self.timings_.get("project", 0.0) + time.perf_counter() - start
        clustering, result = self._clusters_of(projected)
        self.likelihoods_ = with_cluster_likelihood(self.likelihoods_, result.likelihood)
        self._keep_clusters(clustering, result, len(self.space_))
        self._record(projected, clustering, self.params_["likelihood_estimators"])

    def _keep_clusters(self, clustering, result, count: int) -> None:
        """The clustering's attributes; without clusters the ids are -1 and the cluster-made
        attributes absent (reading one says why), as in a bank of given likelihoods."""
        if clustering is None:
            forget_clusters(self)
            self.cluster_id_ = np.full(count, -1, dtype=np.int64)
            return
        keep_clusters(self, labels=clustering.labels, cluster_id=result.cluster_id, is_noise=result.is_noise,
                      cluster_size=result.cluster_size, largest_cluster_size=result.largest_cluster_size,
                      probability=result.probability, eps=clustering.params.get("eps"), n_clusters=clustering.n_clusters,
                      noise_fraction=clustering.noise_fraction)

    def fit_predict(self, X, y=None, *, sample_ids=None):
        """Fit and return the cluster labels (``labels_``): ``clusters="auto"`` fits them for it;
        refused with ``clusters="skip"``."""
        if self.clusters == "skip":
            raise ValueError("fit_predict returns cluster labels, and clusters='skip' fits none: use clusters 'fit'")
        return self._fit(X, sample_ids, ask_clusters=True).labels_

    def __getattr__(self, name):
        # Only reached when normal lookup fails: a cluster attribute of a fit that skipped the clusters.
        if name in CLUSTER_ATTRIBUTES and self.__dict__.get("_clusters_skipped"):
            if self.__dict__.get("_unclustered") is not None:  # "auto" skipped them: fit them now, as asked
                self._fit_skipped_clusters()
                return getattr(self, name)
            raise AttributeError(
                f"{name} was not fitted: this fit skipped the t-SNE and the clustering (clusters={self.clusters!r}"
                f"{'' if self.__dict__.get('_unclustered', 0) is None else ', or a bank saved without them'}). Fit with "
                "clusters='fit', or call fit_predict(X), to have them")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _cluster(self, projected):
        """Cluster the projected points; with landmarks, the embedded points only, and the others vote:
        placed points sit at medians of landmark coordinates, denser than any embedded point, and
        shifted DBSCAN's eps (docs/method.md)."""
        layout = projected.layout
        distinct = projected.points if projected.unique_index is None else projected.points[projected.unique_index]
        clustering = cluster_points(
            projected.points if layout is None else distinct[layout.landmarks],
            method=self.cluster, eps=self.eps, min_samples=self.min_samples, eps_method=self.eps_method,
            eps_quantile=self.eps_quantile, min_cluster_size=self.min_cluster_size, hdbscan_backend=self.hdbscan_backend,
            **({"max_dbscan_bytes": self.max_dbscan_bytes} if self.max_dbscan_bytes else {}),
        )
        if layout is None:
            return clustering
        labels = layout.spread_labels(clustering.labels)
        if projected.inverse is not None:
            labels = labels[projected.inverse]
        return replace(clustering, labels=labels, params={
            **clustering.params, "clustered": f"landmarks; the others take the majority label of their {layout.nearest.shape[1]} nearest"})

    def neighbourhoods(self, space, queries=None):
        """Every neighbourhood estimator of the rows of ``space`` (or of ``queries`` against them),
        with this estimator's settings: fit, place and loading an older bank all measure so."""
        return neighbourhood_likelihoods(space, density_k=self.density_k, seed=self.seed, backend=self.knn_backend, queries=queries)

    def _max_samples(self) -> int:
        if self.tsne_max_samples != "auto":
            return self.tsne_max_samples
        return DEFAULT_MAX_SAMPLES if reads_clusters(self.likelihood) else PICTURE_MAX_SAMPLES

    def _theta(self) -> float | None:
        """The Barnes-Hut angle to pass; None leaves the library's default (check_theta)."""
        if self.tsne_theta != "auto":
            return self.tsne_theta
        return None if reads_clusters(self.likelihood) else PICTURE_THETA

    def _check_fitted(self) -> None:
        if not hasattr(self, "likelihood_"):
            raise ValueError("this DatasetEquity is not fitted yet: call fit() first (or DatasetEquity.load(folder))")

    def space_of(self, X_new, *, sample_ids=None) -> np.ndarray:
        """New embeddings in the fitted space the likelihoods are measured in (the fitted PCA's,
        or the normalised embeddings with ``projection="none"``), shape (n, ``space_.shape[1]``)."""
        self._check_fitted()
        X_new = check_embeddings(X_new, "new embeddings", ids=None if sample_ids is None else sample_id_list(sample_ids))
        n_features = self.pca_.mean.shape[0] if self.pca_ is not None else self.space_.shape[1]
        if X_new.shape[1] != n_features:
            raise ValueError(f"new embeddings have {X_new.shape[1]} features, the fitted ones {n_features}: not the same model")
        if self.pca_ is not None:
            return self.pca_.transform(X_new)
        return unit_rows(X_new) if self.params_.get("normalize_embeddings", False) else X_new.astype(np.float32)

    def place(self, X_new, *, k: int = 5, novelty_quantile: float = 0.99, sample_ids=None) -> pd.DataFrame:
        """Place new samples among the fitted ones, without refitting.

        New embeddings go through the fitted PCA; each takes the cluster of a
        distance-weighted vote of its ``k`` nearest fitted samples there, and that cluster's
        likelihood (:func:`~datasetequity.likelihood.place_samples`). Its coordinates are the
        fitted PCA's for ``projection="pca"``/``"none"`` and, for t-SNE, the median of its
        neighbours' coordinates (the rule landmark t-SNE places samples by). ``novel``: the
        nearest fitted sample is farther than ``novelty_quantile`` of the fitted samples' own
        nearest-neighbour distances.

        The density and multi-scale likelihoods of a new sample are measured against the fitted
        samples (the same reference samples and radii as in fitting), without refitting.

        Returns one row per new sample: ``sample_id, nearest_id, nn_distance, novel,
        cluster_id, likelihood`` (the chosen estimator's), ``likelihood_<estimator>`` for
        each estimator, ``x, y, z``; the threshold is in ``attrs["novelty_threshold"]``, the fitted
        samples' median nearest-neighbour distance in ``attrs["fitted_spacing"]``.
        """
        self._check_fitted()
        ids = None if sample_ids is None else sample_id_list(sample_ids)
        if ids is not None and len(ids) != np.shape(X_new)[0]:
            raise ValueError(f"place() got {len(ids)} sample ids for {np.shape(X_new)[0]} new embeddings: one id per row")
        space = self.space_of(X_new, sample_ids=ids)
        clustered = "cluster" in self.likelihoods_  # not with clusters="skip": no cluster to vote for, no cluster likelihood
        placed = place_samples(self.space_, self.cluster_id_, self.likelihoods_["cluster"] if clustered else np.ones(len(self.space_)),
                               space, k=k, novelty_quantile=novelty_quantile)
        neighbourhood = self.neighbourhoods(self.space_, queries=space)
        check_measured_alike(self.params_.get("likelihood_estimators"), neighbourhood.params)
        likelihoods = every_likelihood(placed.likelihood if clustered else None, neighbourhood)
        # A fitted image scored again (its nearest fitted sample within float round-off of PCA's
        # transform) is that sample: it keeps its fitted likelihoods. Measured as new, it would
        # find itself among its own neighbours, which fitting left out.
        same = placed.distances[:, 0] <= SAME_SAMPLE_TOLERANCE * placed.threshold
        for name in likelihoods:
            likelihoods[name] = np.where(same, self.likelihoods_[name][placed.nearest[:, 0]], likelihoods[name])
        if self.projection in ("pca", "none"):
            coords = space
        elif self.__dict__.get("coordinates_") is None:  # the t-SNE was skipped: no place to take
            coords = np.empty((len(space), 0))
        else:
            coords = np.median(self.coordinates_[placed.nearest], axis=1)
        fitted_ids = np.asarray(self.sample_ids_ if self.sample_ids_ is not None else [str(i) for i in range(len(self.likelihood_))], dtype=object)
        table = pd.DataFrame({
            "sample_id": ids if ids is not None else [str(i) for i in range(X_new.shape[0])],
            "nearest_id": fitted_ids[placed.nearest[:, 0]],
            "nn_distance": placed.distances[:, 0],
            "novel": placed.novel,
            "cluster_id": placed.cluster_id,
            "likelihood": likelihoods[self.likelihood],
            **{f"likelihood_{name}": values for name, values in likelihoods.items()},
        })
        for axis, name in enumerate("xyz"):
            table[name] = coords[:, axis].astype(np.float64) if coords.shape[1] > axis and self._dims() > axis else np.nan
        table.attrs["novelty_threshold"] = placed.threshold
        table.attrs["fitted_spacing"] = placed.spacing
        return table

    def _dims(self) -> int:
        coordinates = self.__dict__.get("coordinates_")
        return 0 if coordinates is None else coordinates.shape[1]

    def weights(self, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
        """Generalized Focal Loss weight (eq. 4) of every fitted sample."""
        self._check_fitted()
        return generalized_focal_weight(self.likelihood_, eta=eta, gamma=gamma)

    def to_bank(self, sample_ids=None, *, paths=None, metadata: pd.DataFrame | None = None, meta: dict | None = None) -> LikelihoodBank:
        """The fitted result as a :class:`LikelihoodBank`, keyed by the ids given to
        :meth:`fit` (or ``sample_ids`` here). Without ids it refuses: row numbers are no
        stable id."""
        self._check_fitted()
        ids = sample_ids if sample_ids is not None else self.sample_ids_
        if ids is None:
            raise ValueError("no sample ids: pass sample_ids= to fit() or to_bank() "
                             "(row numbers would not be stable ids; pass [str(i) for i in range(n)] to use them anyway)")
        fitted = {name: self.__dict__.get(name) for name in CLUSTER_ATTRIBUTES}  # what was fitted; no lazy t-SNE for it
        record = {"parameters": dict(self.params_), "counts": {"clusters": fitted["n_clusters_"], "noise_fraction": fitted["noise_fraction_"]},
                  # What the bank's likelihood column means, in words (ESTIMATOR_MEANINGS).
                  "likelihood_meaning": {"estimator": self.likelihood, "meaning": ESTIMATOR_MEANINGS[self.likelihood]},
                  "unit": "frame"}  # what a row is; fit_bank says "object" for a bank of boxes
        record.update(meta or {})
        estimators = pd.DataFrame({f"likelihood_{name}": values for name, values in self.likelihoods_.items()})
        if metadata is not None:
            estimators = pd.concat([estimators, metadata.reset_index(drop=True)], axis=1)
        return LikelihoodBank.from_columns(
            ids, cluster_id=self.cluster_id_, cluster_size=fitted["cluster_size_"], largest_cluster_size=fitted["largest_cluster_size_"],
            likelihood=self.likelihood_, probability=fitted["probability_"], is_noise=fitted["is_noise_"], coordinates=fitted["coordinates_"],
            paths=paths, metadata=estimators, meta=record,
        )

    # -- what place() needs, kept beside the bank (pipeline/fitted_state.py) ---------------------
    def fitted_arrays(self) -> dict:
        """The fitted state :meth:`load` needs beyond the bank's own columns (plain arrays)."""
        self._check_fitted()
        return state_arrays(self)

    @classmethod
    def load(cls, folder) -> "DatasetEquity":
        """The fitted estimator behind a saved bank (its folder or ``bank.parquet``).

        Reads ``fitted.npz`` (plain arrays, no pickle) and the bank; the result can
        :meth:`place` new samples and :meth:`to_bank`, not refit.
        """
        return load_estimator(cls, folder)


# The parameters' entries come from the option table, written once (fit_options.py).
DatasetEquity.__doc__ = DatasetEquity.__doc__.replace(
    "    **fit_options\n        One keyword per fit option of ``FIT_OPTIONS`` (docs/options.md); at run time this entry is the list of "
    "them.", parameters_doc())


def _validate_data(estimator, X):
    try:
        from sklearn.utils.validation import validate_data
    except ImportError:  # scikit-learn < 1.6
        return estimator._validate_data(X, reset=True, dtype=[np.float64, np.float32], force_all_finite=False)
    return validate_data(estimator, X, reset=True, dtype=[np.float64, np.float32], ensure_all_finite=False)
