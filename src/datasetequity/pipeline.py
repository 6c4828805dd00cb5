"""The stages wired together: ``DatasetEquity`` (embeddings -> bank) and ``analyze`` (source -> bank)."""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import json
import logging
import platform
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, ClusterMixin

from . import __version__
from ._io import atomic_path
from ._validation import check_embeddings, check_positive_int, check_sample_ids
from .bank import FITTED_FILE, LikelihoodBank, file_digest as _file_digest
from .clustering import CLUSTER_METHODS, EPS_METHODS, HDBSCAN_BACKENDS, cluster_points
from .config import DEPRECATED_NAMES, EmbedConfig
from .likelihood import (ESTIMATOR_MEANINGS, LIKELIHOOD_ESTIMATORS, LOWER_OF, NOISE_POLICIES, cluster_likelihood, neighbourhood_likelihoods, place_samples,
                         reads_clusters)
from .neighbors import KNN_BACKENDS
from .projection import (DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, PICTURE_THETA, PROJECTIONS, TSNE_DIMS, PCAFit,
                         check_backend, check_max_samples, check_theta, project, resolve_dof, unit_rows)
from .weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight

log = logging.getLogger(__name__)

__all__ = ["AnalysisResult", "DatasetEquity", "analyze", "embed_source", "fit_bank", "package_versions"]


# place(): a new sample this close to a fitted one, relative to the novelty threshold, is that one.
SAME_SAMPLE_TOLERANCE = 1e-4


def _every_likelihood(cluster: np.ndarray, neighbourhood) -> dict:
    """Every estimator's likelihood, in LIKELIHOOD_ESTIMATORS order (docs/method.md)."""
    parts = {"cluster": cluster, "density": neighbourhood.density, "multiscale": neighbourhood.multiscale, "groups": neighbourhood.groups}
    return {name: parts[name] if name in parts else np.minimum(*(parts[p] for p in LOWER_OF[name])) for name in LIKELIHOOD_ESTIMATORS}


class DatasetEquity(ClusterMixin, BaseEstimator):
    """Embeddings -> projection -> clustering -> cluster-size likelihood.

    A scikit-learn estimator: ``get_params``/``set_params``/``clone`` work, ``fit`` returns
    ``self`` and ``fit_predict`` the cluster labels. It keeps what it fitted (the PCA, the
    projected points) so that :meth:`place` puts new samples among the fitted ones without
    refitting.

    Parameters
    ----------
    projection : {"tsne3d", "tsne2d", "pca", "none"}, default="tsne3d"
        PCA then t-SNE with PCA initialisation to 3-D is the paper's setting.
    pca_components : int, default=50
    normalize_embeddings : bool, default=True
        Divide each embedding by its Euclidean norm before PCA (cosine geometry, as retrieval
        with network embeddings uses). It found night photo crops at AUROC 0.98 instead of
        0.87 (benchmarks/results/likelihoods.md); on raw pixels, where brightness is the rare
        style, it hides it: ``normalize_embeddings=False`` (the paper's preset) keeps magnitudes.
    perplexity : float, default=30.0
    tsne_backend : {"opentsne", "sklearn"}, default="opentsne"
    tsne_max_samples : int or "auto", default="auto"
        Above this many samples, t-SNE embeds a seeded random subset of this size and
        places the others at the median of their 5 nearest subset members; the subset is
        clustered and each other sample takes the majority label of those 5; 0: never.
        ``"auto"``: 5,000 when the chosen likelihood uses the clusters (``cluster``,
        ``combined``), else 1,000 (t-SNE then only draws the picture and fills the
        ``cluster`` column, at a fraction of the cost).
    tsne_dof : float or "auto", default="auto"
        Degrees of freedom of t-SNE's output kernel: "auto" is scikit-learn's
        ``max(1, dims - 1)``, 2 in 3-D.
    tsne_theta : float or "auto", default="auto"
        Barnes-Hut opening angle in (0, 1] of the opentsne and sklearn backends (larger:
        faster, coarser). ``"auto"``: 0.5, both libraries' default, when the chosen likelihood
        uses the clusters; 0.8 when t-SNE only draws the picture (the same planted clusters
        found in about two thirds of the time: docs/performance.md).
    cluster : {"auto", "dbscan", "hdbscan"}, default="auto"
        ``"auto"``: HDBSCAN from 400 clustered points, DBSCAN below (docs/method.md#defaults);
        the paper used DBSCAN.
    eps : float, optional
        DBSCAN radius in projected units. When omitted it is chosen from the
        k-distance curve (``eps_method``); the chosen value is in ``eps_``.
    eps_method : {"quantile", "knee"}, default="quantile"
    eps_quantile : float, default=0.9
    min_samples : int, default=5
    min_cluster_size : int, optional
        HDBSCAN only.
    hdbscan_backend : {"auto", "fast_hdbscan", "sklearn"}, default="auto"
        HDBSCAN only: fast_hdbscan when installed (the ``hdbscan`` extra), else scikit-learn.
    noise_policy : {"singleton", "group", "nearest"}, default="singleton"
        What a noise sample's cluster is; see :func:`cluster_likelihood`.
    likelihood : {"cluster", "density", "multiscale", "groups", "multiscale_groups", "combined"}, default="multiscale_groups"
        Which estimator ``likelihood_`` (and the bank's ``likelihood`` column) holds (the paper's
        is ``cluster``: ``DatasetEquity.from_preset("paper")``). Every
        one is computed, each in ``likelihoods_`` and a bank column of its own:
        ``cluster`` the paper's |C_i| / max |C|; ``density`` the k-NN distance in the PCA
        space; ``multiscale`` the k-NN distance at several data-chosen scales; ``groups`` the
        size of the sample's mutual-nearest-neighbour group; ``multiscale_groups`` the lower of
        ``multiscale`` and ``groups``; ``combined`` the lower of ``cluster`` and ``multiscale``
        (docs/method.md has the formulas and benchmarks/results/likelihoods.md where each wins
        and loses).
    density_k : int, default=10
        ``k`` of the density likelihood.
    knn_backend : {"auto", "faiss", "faiss-hnsw", "sklearn"}, default="auto"
        Nearest-neighbour search for ``density``, ``multiscale`` and ``groups`` (:mod:`datasetequity.neighbors`).
    seed : int, default=0
        Seeds every random step: the same inputs and seed give the same result.
    n_jobs : int, optional
        Threads for t-SNE (all cores by default).
    max_dbscan_bytes : int, optional
        Refuse a DBSCAN whose neighbourhoods are estimated to need more memory (default 8 GiB).

    Attributes
    ----------
    sample_ids_ : list of str or None
        The ids given to :meth:`fit`.
    coordinates_ : ndarray (n_samples, n_dims)
        Projected points.
    labels_ : ndarray of int (n_samples,)
        Raw cluster labels, -1 for noise.
    cluster_id_ : ndarray of int (n_samples,)
        Labels after the noise policy.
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

    def __init__(
        self,
        *,
        projection: str = "tsne3d",
        pca_components: int = 50,
        normalize_embeddings: bool = True,
        perplexity: float = 30.0,
        tsne_backend: str = "opentsne",
        tsne_max_samples: int | str = "auto",
        tsne_dof: float | str = "auto",
        tsne_theta: float | str = "auto",
        cluster: str = "auto",
        eps: float | None = None,
        eps_method: str = "quantile",
        eps_quantile: float = 0.9,
        min_samples: int = 5,
        min_cluster_size: int | None = None,
        hdbscan_backend: str = "auto",
        noise_policy: str = "singleton",
        likelihood: str = "multiscale_groups",
        density_k: int = 10,
        knn_backend: str = "auto",
        seed: int = 0,
        n_jobs: int | None = None,
        max_dbscan_bytes: int | None = None,
    ):
        self.projection = projection
        self.pca_components = pca_components
        self.normalize_embeddings = normalize_embeddings
        self.perplexity = perplexity
        self.tsne_backend = tsne_backend
        self.tsne_max_samples = tsne_max_samples
        self.tsne_dof = tsne_dof
        self.tsne_theta = tsne_theta
        self.cluster = cluster
        self.eps = eps
        self.eps_method = eps_method
        self.eps_quantile = eps_quantile
        self.min_samples = min_samples
        self.min_cluster_size = min_cluster_size
        self.hdbscan_backend = hdbscan_backend
        self.noise_policy = noise_policy
        self.likelihood = likelihood
        self.density_k = density_k
        self.knn_backend = knn_backend
        self.seed = seed
        self.n_jobs = n_jobs
        self.max_dbscan_bytes = max_dbscan_bytes

    @classmethod
    def from_preset(cls, name: str, **params) -> "DatasetEquity":
        """An estimator with preset ``name``'s settings (:data:`datasetequity.presets.PRESETS`);
        ``params`` override them. ``from_preset("paper")`` is the paper's pipeline.

        >>> DatasetEquity.from_preset("paper").get_params()["likelihood"]
        'cluster'
        """
        from .presets import preset_options

        settings = {k: v for k, v in preset_options(name).items() if k in cls._get_param_names()}
        return cls(**{**settings, **params})

    def validate(self) -> "DatasetEquity":
        """Check every parameter (ValueError/TypeError naming it); returns ``self``.

        ``fit`` calls it first, and ``analyze`` calls it before any image is read.
        """
        choices = {
            "projection": (self.projection, PROJECTIONS),
            "cluster": (self.cluster, CLUSTER_METHODS),
            "eps_method": (self.eps_method, EPS_METHODS),
            "hdbscan_backend": (self.hdbscan_backend, HDBSCAN_BACKENDS),
            "noise_policy": (self.noise_policy, NOISE_POLICIES),
            "likelihood": (self.likelihood, LIKELIHOOD_ESTIMATORS),
            "knn_backend": (self.knn_backend, KNN_BACKENDS),
        }
        check_backend(self.tsne_backend)
        for name, (value, allowed) in choices.items():
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        check_positive_int(self.min_samples, "min_samples")
        check_positive_int(self.pca_components, "pca_components")
        dims = TSNE_DIMS.get(self.projection)
        if dims is not None and self.pca_components < dims:
            raise ValueError(f"pca_components (--pca-components) must be at least {dims} for projection {self.projection!r}: "
                             f"t-SNE starts from the first {dims} of those components (PCA initialisation); got {self.pca_components}")
        check_positive_int(self.density_k, "density_k")
        check_positive_int(self.seed, "seed", minimum=0)
        if not isinstance(self.normalize_embeddings, (bool, np.bool_)):
            raise TypeError(f"normalize_embeddings must be True or False, got {self.normalize_embeddings!r}")
        if self.tsne_max_samples != "auto":
            check_max_samples(self.tsne_max_samples)
        resolve_dof(self.tsne_dof, TSNE_DIMS.get(self.projection, 2), self.tsne_backend)
        check_theta(None if self.tsne_theta == "auto" else self.tsne_theta)
        if not (_is_real(self.perplexity) and np.isfinite(self.perplexity) and self.perplexity > 0):
            raise ValueError(f"perplexity must be a finite number > 0, got {self.perplexity!r}")
        if self.eps is not None and not (_is_real(self.eps) and np.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"eps must be a finite number > 0, got {self.eps!r}")
        if not (_is_real(self.eps_quantile) and 0 < self.eps_quantile <= 1):
            raise ValueError(f"eps_quantile must be a number in (0, 1], got {self.eps_quantile!r}")
        if self.min_cluster_size is not None:
            check_positive_int(self.min_cluster_size, "min_cluster_size", minimum=2)
        if self.n_jobs is not None:
            check_positive_int(self.n_jobs, "n_jobs")
        if self.max_dbscan_bytes is not None:
            check_positive_int(self.max_dbscan_bytes, "max_dbscan_bytes")
        return self

    def fit(self, X, y=None, *, sample_ids=None) -> "DatasetEquity":
        """Fit on ``X`` (n_samples, n_features); returns ``self``.

        ``y`` is ignored, as scikit-learn's unsupervised estimators do; the rows' ids go in
        ``sample_ids`` and are kept for :meth:`to_bank`.
        """
        self.validate()
        ids = None if sample_ids is None else [str(s) for s in sample_ids]
        # scikit-learn's own input checks (sparse, complex, object and empty input refused in its
        # words; n_features_in_ set), then ours (non-finite rows named by their sample id).
        X = _validate_data(self, X)
        X = check_embeddings(X, ids=ids)
        zero = ~np.any(X != 0, axis=1)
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
        start = time.perf_counter()
        projected = project(
            X, self.projection, pca_components=self.pca_components, perplexity=self.perplexity, seed=self.seed,
            n_jobs=self.n_jobs, tsne_backend=self.tsne_backend, tsne_max_samples=self._max_samples(), tsne_dof=self.tsne_dof,
            tsne_theta=self._theta(),
            normalize=bool(self.normalize_embeddings),
        )
        self.timings_["project"] = time.perf_counter() - start
        log.info("projected (%s) in %.1f s", self.projection, self.timings_["project"])
        start = time.perf_counter()
        layout = projected.layout
        distinct = projected.points if projected.unique_index is None else projected.points[projected.unique_index]
        # With landmarks, cluster the embedded points only and let the others vote: placed
        # points sit at medians of landmark coordinates, denser than any embedded point, and
        # shifted DBSCAN's eps (docs/method.md).
        clustering = cluster_points(
            projected.points if layout is None else distinct[layout.landmarks],
            method=self.cluster, eps=self.eps, min_samples=self.min_samples, eps_method=self.eps_method,
            eps_quantile=self.eps_quantile, min_cluster_size=self.min_cluster_size, hdbscan_backend=self.hdbscan_backend,
            **({"max_dbscan_bytes": self.max_dbscan_bytes} if self.max_dbscan_bytes else {}),
        )
        if layout is not None:
            labels = layout.spread_labels(clustering.labels)
            if projected.inverse is not None:
                labels = labels[projected.inverse]
            clustering = replace(
                clustering, labels=labels,
                params={**clustering.params, "clustered": f"landmarks; the others take the majority label of their {layout.nearest.shape[1]} nearest"})
        result = cluster_likelihood(clustering.labels, self.noise_policy, projected.points)
        self.timings_["cluster"] = time.perf_counter() - start
        log.info("clustered with %s%s: %d clusters, %.1f%% noise, in %.1f s", clustering.params.get("cluster_used", self.cluster),
                 f" (eps {clustering.params['eps']:.4g})" if clustering.params.get("eps") is not None else "", clustering.n_clusters,
                 100 * clustering.noise_fraction, self.timings_["cluster"])
        start = time.perf_counter()
        neighbourhood = neighbourhood_likelihoods(projected.space, density_k=self.density_k, seed=self.seed, backend=self.knn_backend)
        self.timings_["density"] = time.perf_counter() - start
        log.info("neighbourhood likelihoods in %.1f s", self.timings_["density"])
        self.likelihoods_ = _every_likelihood(result.likelihood, neighbourhood)
        self.sample_ids_ = ids
        self.coordinates_ = projected.points
        self.pca_ = projected.pca
        self.space_ = projected.space
        self.labels_ = clustering.labels
        self.cluster_id_ = result.cluster_id
        self.is_noise_ = result.is_noise
        self.cluster_size_ = result.cluster_size
        self.largest_cluster_size_ = result.largest_cluster_size
        self.likelihood_ = self.likelihoods_[self.likelihood]
        self.probability_ = result.probability
        self.eps_ = clustering.params.get("eps")
        self.n_clusters_ = clustering.n_clusters
        self.noise_fraction_ = clustering.noise_fraction
        self.params_ = {
            **projected.params,
            "cluster": self.cluster,
            **clustering.params,
            "noise_policy": self.noise_policy,
            "likelihood": self.likelihood,
            "likelihood_estimators": {"density": {"k": neighbourhood.params.get("density_k")}, **{
                k: v for k, v in neighbourhood.params.items() if k != "density_k"}},
            "density_k": self.density_k,
            "knn_backend": self.knn_backend,
            "seed": self.seed,
        }
        return self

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
        each estimator, ``x, y, z``; the threshold is in ``attrs["novelty_threshold"]``.
        """
        self._check_fitted()
        ids = None if sample_ids is None else [str(s) for s in sample_ids]
        if ids is not None and len(ids) != np.shape(X_new)[0]:
            raise ValueError(f"place() got {len(ids)} sample ids for {np.shape(X_new)[0]} new embeddings: one id per row")
        X_new = check_embeddings(X_new, "new embeddings", ids=ids)
        n_features = self.pca_.mean.shape[0] if self.pca_ is not None else self.space_.shape[1]
        if X_new.shape[1] != n_features:
            raise ValueError(f"new embeddings have {X_new.shape[1]} features, the fitted ones {n_features}: not the same model")
        if self.pca_ is not None:
            space = self.pca_.transform(X_new)
        else:
            space = unit_rows(X_new) if self.params_.get("normalize_embeddings", False) else X_new.astype(np.float32)
        placed = place_samples(self.space_, self.cluster_id_, self.likelihoods_["cluster"], space, k=k, novelty_quantile=novelty_quantile)
        neighbourhood = neighbourhood_likelihoods(self.space_, density_k=self.density_k, seed=self.seed, backend=self.knn_backend,
                                                  queries=space)
        likelihoods = _every_likelihood(placed.likelihood, neighbourhood)
        # A fitted image scored again (its nearest fitted sample within float round-off of PCA's
        # transform) is that sample: it keeps its fitted likelihoods. Measured as new, it would
        # find itself among its own neighbours, which fitting left out.
        same = placed.distances[:, 0] <= SAME_SAMPLE_TOLERANCE * placed.threshold
        for name in likelihoods:
            likelihoods[name] = np.where(same, self.likelihoods_[name][placed.nearest[:, 0]], likelihoods[name])
        if self.projection in ("pca", "none"):
            coords = space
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
            table[name] = coords[:, axis].astype(np.float64) if coords.shape[1] > axis and self.coordinates_.shape[1] > axis else np.nan
        table.attrs["novelty_threshold"] = placed.threshold
        return table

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
        record = {"parameters": dict(self.params_), "counts": {"clusters": self.n_clusters_, "noise_fraction": self.noise_fraction_},
                  # What the bank's likelihood column means, in words (ESTIMATOR_MEANINGS).
                  "likelihood_meaning": {"estimator": self.likelihood, "meaning": ESTIMATOR_MEANINGS[self.likelihood]}}
        record.update(meta or {})
        estimators = pd.DataFrame({f"likelihood_{name}": values for name, values in self.likelihoods_.items()})
        if metadata is not None:
            estimators = pd.concat([estimators, metadata.reset_index(drop=True)], axis=1)
        return LikelihoodBank.from_columns(
            ids, cluster_id=self.cluster_id_, cluster_size=self.cluster_size_, largest_cluster_size=self.largest_cluster_size_,
            likelihood=self.likelihood_, probability=self.probability_, is_noise=self.is_noise_, coordinates=self.coordinates_,
            paths=paths, metadata=estimators, meta=record,
        )

    # -- what place() needs, kept beside the bank ---------------------------------------------
    def fitted_arrays(self) -> dict:
        """The fitted state :meth:`load` needs beyond the bank's own columns (plain arrays)."""
        self._check_fitted()
        arrays = {"space": np.ascontiguousarray(self.space_, dtype=np.float32)}
        if self.pca_ is not None:
            arrays.update(pca_mean=self.pca_.mean, pca_components=self.pca_.components)
        # What binds the state to its bank by content: the rows' ids, in the order of "space",
        # and the parameters it was fitted with (load() checks both against the bank).
        if self.sample_ids_ is not None:
            arrays["sample_ids"] = np.asarray(self.sample_ids_, dtype=str)
        arrays["parameters"] = np.asarray(_canonical_json(self.params_))
        return arrays

    @classmethod
    def load(cls, folder) -> "DatasetEquity":
        """The fitted estimator behind a saved bank (its folder or ``bank.parquet``).

        Reads ``fitted.npz`` (plain arrays, no pickle) and the bank; the result can
        :meth:`place` new samples and :meth:`to_bank`, not refit.
        """
        from .bank import resolve_bank_folder

        folder = resolve_bank_folder(folder)
        bank = LikelihoodBank.load(folder)
        fitted = folder / FITTED_FILE
        if not fitted.is_file():
            raise FileNotFoundError(
                f"{folder} has no {FITTED_FILE}: the bank was made before datasetequity kept its fitted model. Run analyze "
                "on the same folder again (its embeddings are reused from the store) to write it")
        digest = bank.meta.get("files", {}).get(FITTED_FILE)
        if digest is not None and _file_digest(fitted) != digest:
            raise ValueError(f"{fitted} does not belong to the bank beside it (a run was stopped between writing them?); "
                             "run the command that made the bank again")
        try:
            with np.load(fitted, allow_pickle=False) as arrays:
                arrays = {key: arrays[key] for key in arrays.files}
        except Exception as error:
            raise ValueError(f"{fitted} is not a readable fitted model: {error}") from None
        arrays = _bound_to_bank(arrays, bank, fitted, checked_by_digest=digest is not None)
        params = bank.meta.get("parameters", {})
        names = cls().get_params().keys()
        model = cls(**{k: v for k, v in params.items() if k in names and k not in ("eps",)})
        table = bank.to_pandas()
        if len(arrays["space"]) != len(table):
            raise ValueError(f"{fitted} holds {len(arrays['space'])} samples, the bank {len(table)}: they do not belong together")
        model.sample_ids_ = table["sample_id"].tolist()
        model.n_features_in_ = int(arrays["pca_mean"].shape[0] if "pca_mean" in arrays else arrays["space"].shape[1])
        dims = 3 if params.get("projection") in ("tsne3d", "pca") else 2 if params.get("projection") == "tsne2d" else 0
        model.coordinates_ = table[["x", "y", "z"][:dims]].to_numpy(dtype=np.float32) if dims else arrays["space"]
        model.space_ = arrays["space"]
        # Banks made before normalisation existed recorded no "normalize_embeddings": they were not normalised.
        normalized = bool(params.get("normalize_embeddings", False))
        model.pca_ = PCAFit(arrays["pca_mean"], arrays["pca_components"], normalized) if "pca_mean" in arrays else None
        model.cluster_id_ = table["cluster_id"].to_numpy(dtype=np.int64)
        model.labels_ = np.where(table["is_noise"].to_numpy(dtype=bool), -1, model.cluster_id_)
        model.is_noise_ = table["is_noise"].to_numpy(dtype=bool)
        model.cluster_size_ = table["cluster_size"].to_numpy(dtype=np.int64)
        model.largest_cluster_size_ = int(table["largest_cluster_size"].max())
        model.likelihood_ = table["likelihood"].to_numpy(dtype=np.float64)
        model.normalize_embeddings = normalized
        model.likelihoods_ = {name: table[f"likelihood_{name}"].to_numpy(dtype=np.float64) for name in LIKELIHOOD_ESTIMATORS
                              if f"likelihood_{name}" in table}
        if "likelihood_cluster" not in table:  # banks of format 1: the cluster likelihood only
            model.likelihoods_["cluster"] = (model.cluster_size_ / model.largest_cluster_size_).astype(np.float64)
        missing = [name for name in LIKELIHOOD_ESTIMATORS if name not in model.likelihoods_]
        if missing:  # a bank older than some estimator: compute it from the fitted space, as fit() would have
            neighbourhood = neighbourhood_likelihoods(model.space_, density_k=model.density_k, seed=model.seed, backend=model.knn_backend)
            every = _every_likelihood(model.likelihoods_["cluster"], neighbourhood)
            model.likelihoods_.update({name: every[name] for name in missing})
        model.probability_ = table["probability"].to_numpy(dtype=np.float64)
        model.eps_ = params.get("eps")
        model.params_ = dict(params)
        counts = bank.meta.get("counts", {})
        model.n_clusters_ = counts.get("clusters", bank.counts()["clusters"])
        model.noise_fraction_ = counts.get("noise_fraction", float(model.is_noise_.mean()))
        return model


def _canonical_json(value) -> str:
    from ._io import json_default

    return json.dumps(json.loads(json.dumps(value, default=json_default)), sort_keys=True)


def _bound_to_bank(arrays: dict, bank: LikelihoodBank, fitted: Path, *, checked_by_digest: bool) -> dict:
    """The fitted arrays in the bank's row order, after checking that they are this bank's.

    The state records the ids of its rows and its parameters; a bank whose rows were reordered
    (re-saved through the API) gets the rows realigned by id, and one with other samples, or a
    bank.json whose parameters were edited, is refused. State written before it recorded them
    is trusted only while bank.json's digest of it holds.
    """
    ids = np.asarray(bank.sample_ids, dtype=str)
    if "sample_ids" not in arrays:
        if not checked_by_digest:
            raise ValueError(f"{fitted} cannot be shown to belong to the bank beside it (bank.json records no digest of it, "
                             "and it predates the ids it now records): run analyze on the folder again to rewrite it")
        return arrays
    fitted_ids = arrays["sample_ids"].astype(str)
    if len(fitted_ids) != len(ids) or not np.array_equal(np.sort(fitted_ids), np.sort(ids)):
        extra = sorted(set(ids) - set(fitted_ids))[:3]
        raise ValueError(f"{fitted} was fitted on other samples than bank.parquet holds ({len(fitted_ids)} against {len(ids)}"
                         + (f"; e.g. {extra} are not in it" if extra else "") + "): run the command that made the bank again")
    if "parameters" in arrays:
        recorded = json.loads(str(arrays["parameters"]))
        stated = json.loads(_canonical_json(bank.meta.get("parameters", {})))
        changed = sorted(k for k in set(recorded) | set(stated) if recorded.get(k) != stated.get(k))
        if changed:
            raise ValueError(f"bank.json's parameters are not those the fitted state beside it was fitted with ({', '.join(changed)} "
                             f"differ: fitted with {', '.join(f'{k}={recorded.get(k)!r}' for k in changed[:3])}); was bank.json "
                             "edited? Refit (analyze or cluster) to change parameters")
    if not np.array_equal(fitted_ids, ids):  # the same samples in another order: follow the bank's
        order = {sample_id: row for row, sample_id in enumerate(fitted_ids)}
        rows = np.fromiter((order[i] for i in ids), dtype=np.int64, count=len(ids))
        arrays = {**arrays, "space": arrays["space"][rows], "sample_ids": fitted_ids[rows]}
    return arrays


def _validate_data(estimator, X):
    try:
        from sklearn.utils.validation import validate_data
    except ImportError:  # scikit-learn < 1.6
        return estimator._validate_data(X, reset=True, dtype=[np.float64, np.float32], force_all_finite=False)
    return validate_data(estimator, X, reset=True, dtype=[np.float64, np.float32], ensure_all_finite=False)


def _is_real(value) -> bool:
    from numbers import Real

    return isinstance(value, Real) and not isinstance(value, bool)


def package_versions() -> dict:
    from importlib import metadata

    versions = {"python": platform.python_version(), "datasetequity": __version__}
    for name in ("numpy", "scikit-learn", "openTSNE", "pyarrow", "pandas", "pillow", "torch"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


@dataclass
class AnalysisResult:
    """What ``analyze`` returns: the bank plus what happened on the way.

    ``model`` is what ``bank.json`` records of the embedding model
    (:meth:`EmbedConfig.record`); ``image_fingerprints`` maps each sample id to the
    fingerprints of its images.
    """

    bank: LikelihoodBank | None
    out: Path
    embedded: int = 0
    reused: int = 0
    errors: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    interrupted: bool = False
    config: EmbedConfig | None = None
    model: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)
    image_fingerprints: dict = field(default_factory=dict)

    @property
    def model_id(self) -> str | None:
        return self.model.get("id")


def _write_errors(path: Path, errors) -> None:
    from .sources.base import printable_name

    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["sample_id", "path", "stage", "reason"])
            writer.writerows([printable_name(str(field)) for field in row] for row in errors)


def _split_options(options: dict, embed: EmbedConfig | None) -> tuple[EmbedConfig, dict]:
    """Keyword options of analyze/embed_source -> (embedding config, the rest)."""
    from dataclasses import fields

    options = dict(options)
    # Names of the previous release: model_options={"preset", "runtime"}, engine_options={"address", "concurrency"}.
    legacy = {}
    for key, mapping in (("model_options", {"preset": "preset", "runtime": "runtime", "checkpoint": "checkpoint", "weights": "weights"}),
                         ("engine_options", {"address": "ray_address", "concurrency": "ray_actors"})):
        value = options.pop(key, None)
        if value:
            warnings.warn(f"{key}= is replaced by EmbedConfig (embed=EmbedConfig(...)); it will be removed in the next release",
                          DeprecationWarning, stacklevel=3)
            unknown = sorted(set(value) - set(mapping))
            if unknown:
                raise TypeError(f"unknown {key} key(s) {unknown}; expected some of {sorted(mapping)}")
            legacy.update({mapping[k]: v for k, v in value.items() if v is not None})
    names = {f.name for f in fields(EmbedConfig)} | set(DEPRECATED_NAMES)
    embed_options = {**legacy, **{k: options.pop(k) for k in list(options) if k in names}}
    return EmbedConfig.from_options(embed_options, base=embed), options


def embed_source(source, out, *, embed: EmbedConfig | None = None, dataset_options: dict | None = None, progress: bool = True,
                 errors_file: str = "errors.csv", expected_model_id: str | None = None, **embed_options):
    """Embed every sample of ``source`` into the store under ``out``; embed only what is missing.

    ``embed`` is an :class:`EmbedConfig`; keyword options (``model=``, ``batch_size=``, ...)
    set or override its fields. With ``expected_model_id`` (scoring against a bank), a
    config that builds another model id is refused before any image is read. Returns ``(samples, embeddings, result)``: the samples that
    have an embedding, their embeddings (float32, in sample order) and an
    :class:`AnalysisResult` without a bank. Holds the output folder's lock while it runs.
    """
    from ._lock import RunLock

    config, rest = _split_options(embed_options, embed)
    if rest:
        raise TypeError(f"embed_source() got unknown option(s) {sorted(rest)}")
    with RunLock(out):
        return _embed_source(source, out, config, dataset_options=dataset_options, progress=progress, errors_file=errors_file,
                             expected_model_id=expected_model_id)


def _embed_source(source, out, config: EmbedConfig, *, dataset_options=None, progress=True, errors_file: str | None = "errors.csv",
                  expected_model_id: str | None = None):
    from .decode import DEFAULT_MAX_PIXELS
    from .engines import embed_items
    from .sources import resolve_source
    from .store import EmbeddingStore, FingerprintCache

    out = Path(out)
    source = resolve_source(source, **(dataset_options or {}))
    # The backend (and its checkpoint's digest) before any image is read: a wrong model,
    # checkpoint or option stops here.
    backend = config.create_backend()
    model_id = backend.model_id
    if expected_model_id is not None and model_id != expected_model_id:
        raise ValueError(f"these settings build the model id {model_id!r}, but the bank's model is {expected_model_id!r}; "
                         "was its checkpoint changed or moved?")
    out.mkdir(parents=True, exist_ok=True)
    result = AnalysisResult(bank=None, out=out, config=config)

    start = time.perf_counter()
    samples = source.samples()
    _check_metadata(samples)
    result.errors.extend(getattr(source, "skipped", []))
    log.info("%s: %d samples listed%s", getattr(source, "root", source), len(samples),
             f", {len(result.errors)} input(s) skipped" if result.errors else "")
    for _, where, stage, reason in result.errors:
        log.info("skipped %s (%s): %s", where, stage, reason)
    if not samples:
        looked = f" (looked for {', '.join(source.extensions)})" if getattr(source, "extensions", None) else ""
        unlisted = f"; {len(result.errors)} folder(s) could not be listed, see {out / errors_file}" if result.errors else ""
        if result.errors:
            _write_errors(out / errors_file, result.errors)
        raise ValueError(f"no images found in {source.root}{looked}{unlisted}")
    cache = FingerprintCache(out / "store" / "fingerprints.parquet")
    file_fps: dict[str, str | None] = {}

    from .locations import StorageError, is_url, remote_fingerprint

    def fingerprint(path, member) -> str:
        key = str(path)
        if key not in file_fps:
            try:
                file_fps[key] = remote_fingerprint(key) if is_url(key) else cache.fingerprint(path)
            except StorageError:
                raise  # the storage is out of reach: stop here; the same command resumes
            except OSError as error:
                missing = "object not found" if is_url(key) else "file not found (broken symbolic link?)"
                reason = missing if isinstance(error, FileNotFoundError) else (error.strerror or str(error))
                file_fps[key] = None
                raise _ReadError(f"{path}: {reason}") from None
        if file_fps[key] is None:
            raise _ReadError(f"{path}: unreadable (see its first error)")
        if member is None:
            return file_fps[key]
        # An image inside a file: the file's content plus the position names it exactly.
        position = f"{file_fps[key]}:{member.position()}"
        return hashlib.blake2b(position.encode(), digest_size=16).hexdigest()

    image_fps: dict[str, list[str]] = {}  # sample id -> fingerprint of each of its images
    locator: dict[str, tuple] = {}
    for sample in samples:
        try:
            fps = []
            for path, member in sample.images():
                fp = fingerprint(path, member)
                locator.setdefault(fp, (path, member))
                fps.append(fp)
            image_fps[sample.sample_id] = fps
        except _ReadError as error:
            result.errors.append((sample.sample_id, sample.relpath, "read", str(error)))
            log.info("skipped %s (read): %s", sample.relpath, error)
    cache.save()
    result.timings["ingest"] = time.perf_counter() - start

    start = time.perf_counter()
    store = EmbeddingStore(out / "store", model_id, backend.resolve_dim(), config=backend.config(), dtype=config.store_dtype,
                           shard_size=config.shard_size)
    todo = [(_printable_locator(path, member), (path, member), fp) for fp, (path, member) in locator.items() if fp not in store]
    # File and row-group (tar offset) order keeps Parquet and tar reads sequential (see engines.decoding._ParquetBytes).
    todo.sort(key=lambda item: (str(item[1][0]), *(item[1][1].order() if item[1][1] else (0, 0))))
    report = embed_items(todo, backend, store, config, max_pixels=config.max_pixels or DEFAULT_MAX_PIXELS, progress=progress)
    bad = dict(report.errors)
    result.embedded, result.interrupted = report.embedded, report.interrupted
    result.timings["embed"] = time.perf_counter() - start
    log.info("embedded %d image(s) with %s in %.1f s%s", report.embedded, model_id, result.timings["embed"],
             "; interrupted" if report.interrupted else "")

    kept = []
    for sample in samples:
        fps = image_fps.get(sample.sample_id)
        if fps is None:
            continue
        reasons = [bad[fp] for fp in fps if fp in bad]
        if reasons:
            result.errors.append((sample.sample_id, sample.relpath, "decode", "; ".join(reasons)))
            log.info("skipped %s (decode): %s", sample.relpath, "; ".join(reasons))
        elif all(fp in store for fp in fps):
            kept.append(sample)
    result.reused = sum(len(image_fps[s.sample_id]) for s in kept) - report.embedded
    # An interrupted pass replaces nothing: the errors it saw are only part of the run's (the
    # store keeps what it embedded, and the same command resumes). analyze writes its errors
    # itself, with the bank (errors_file None).
    if errors_file is not None and not report.interrupted:
        _write_errors(out / errors_file, result.errors)
    start = time.perf_counter()
    embeddings = store.combined([image_fps[s.sample_id] for s in kept], config.view_combine)
    result.timings["load"] = time.perf_counter() - start
    result.model = config.record(backend)
    result.source = source.describe()
    result.image_fingerprints = {s.sample_id: image_fps[s.sample_id] for s in kept}
    return kept, embeddings, result


def _check_metadata(samples) -> None:
    """Metadata the bank can hold, settled before any image is embedded.

    A source column named like one of the bank's own (``cluster_id``, ``x``,
    ``likelihood_cluster``...) would be dropped or would replace it: it is renamed
    ``source_<name>``, with a warning naming it. A column whose values mix kinds (text for
    some samples, numbers for others) cannot be written to Parquet: it is kept as text, with
    a warning, instead of failing at the end of the run.
    """
    from .bank import CORE_COLUMNS

    names = {key for sample in samples for key in sample.metadata}
    reserved = set(CORE_COLUMNS) | {"fingerprint"}
    for name in sorted(names & reserved):
        new = f"source_{name}"
        while new in names:
            new = f"source_{new}"
        warnings.warn(f"the source's metadata column {name!r} is one of the bank's own columns: kept as {new!r}", UserWarning,
                      stacklevel=3)
        for sample in samples:
            if name in sample.metadata:
                sample.metadata[new] = sample.metadata.pop(name)
        names.add(new)
    kinds: dict = {}
    for sample in samples:
        for key, value in sample.metadata.items():
            if value is not None:
                kinds.setdefault(key, set()).add("bool" if isinstance(value, bool) else "number" if isinstance(value, (int, float))
                                                 else "text" if isinstance(value, str) else type(value).__name__)
    for key in sorted(k for k, found in kinds.items() if len(found) > 1):
        warnings.warn(f"metadata column {key!r} holds {' and '.join(sorted(kinds[key]))} values: kept as text", UserWarning, stacklevel=3)
        for sample in samples:
            if sample.metadata.get(key) is not None:
                sample.metadata[key] = str(sample.metadata[key])


class _ReadError(OSError):
    pass


def _printable_locator(path, member) -> str:
    from .sources.base import printable_name

    text = printable_name(str(path))
    return text if member is None else f"{text} [{member.describe()}]"


def analyze(source, out, *, embed: EmbedConfig | None = None, dataset_options: dict | None = None, progress: bool = True,
            **options) -> AnalysisResult:
    """Run every stage on ``source`` and save the bank under ``out``.

    ``source`` is a folder of images, a CSV/JSONL manifest or a :class:`Source`;
    ``dataset_options`` pick and configure a registered source (``{"dataset": "kitti",
    "split": "train"}``). ``embed`` is an :class:`EmbedConfig`; keyword options that name
    one of its fields (``model=``, ``checkpoint=``, ``batch_size=``, ...) set them, and the
    others go to :class:`DatasetEquity` (projection, cluster, eps, min_samples,
    noise_policy, seed, ...). Every option is checked before any image is read; an unknown
    one is a TypeError. A sample with several images (nuScenes cameras) gets the mean of
    their embeddings, or with ``view_combine="concat"`` their concatenation. Images
    already embedded under ``out`` are not embedded again. Returns an
    :class:`AnalysisResult`; ``result.bank`` is the :class:`LikelihoodBank` also written
    to ``out`` (``bank.parquet``, ``bank.json``, ``fitted.npz``).
    """
    from ._lock import RunLock

    config, fit_options = _split_options(options, embed)
    estimator = _estimator(fit_options)
    with RunLock(out):
        samples, embeddings, result = _embed_source(source, out, config, dataset_options=dataset_options, progress=progress,
                                                    errors_file=None)
        if result.interrupted:
            return result
        if not samples:
            _write_errors(result.out / "errors.csv", result.errors)
            raise ValueError(f"no image could be embedded; see {result.out / 'errors.csv'} for the reasons")
        metadata = pd.DataFrame([s.metadata for s in samples]) if any(s.metadata for s in samples) else pd.DataFrame(index=range(len(samples)))
        # Which stored embeddings the bank was fitted on: quality and reruns need them.
        metadata["fingerprint"] = [list(result.image_fingerprints[s.sample_id]) for s in samples]
        meta = {"model": result.model, "source": result.source}
        result.bank = fit_bank(
            [s.sample_id for s in samples], embeddings, result.out, paths=[s.relpath for s in samples],
            metadata=metadata, meta=meta, errors=result.errors, timings=result.timings, estimator=estimator,
        )
        return result


def _estimator(fit_options: dict) -> DatasetEquity:
    names = DatasetEquity().get_params().keys()
    unknown = sorted(set(fit_options) - set(names))
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; expected embedding options ({', '.join(sorted(f.name for f in _fields(EmbedConfig)))}) "
                        f"or fit options ({', '.join(sorted(names))})")
    return DatasetEquity(**fit_options).validate()


def _fields(cls):
    from dataclasses import fields

    return fields(cls)


def fit_bank(sample_ids, embeddings, out, *, paths=None, metadata=None, meta=None, errors=0, timings=None,
             estimator: DatasetEquity | None = None, **fit_options) -> LikelihoodBank:
    """Fit :class:`DatasetEquity` on embeddings and save the bank (and the fitted model
    :meth:`DatasetEquity.load` reads) under ``out``.

    ``errors`` is the count of skipped inputs, or their ``(sample_id, path, stage, reason)``
    rows: then ``errors.csv`` is written with the bank, only once the fit has succeeded, and
    ``bank.json`` records its digest, so a bank never stands beside another run's errors.
    """
    if estimator is None:
        estimator = _estimator(fit_options)
    elif fit_options:
        raise TypeError("pass either estimator= or fit options, not both")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimator.fit(embeddings, sample_ids=sample_ids)
    for warning in caught:
        if issubclass(warning.category, UserWarning):
            warnings.warn(warning.message, warning.category, stacklevel=2)
    if timings is not None:
        timings.update(estimator.timings_)
    record = dict(meta or {})
    record.update(
        {
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "versions": package_versions(),
            "skipped_inputs": errors if isinstance(errors, int) else len(errors),
            "warnings": [str(w.message) for w in caught if issubclass(w.category, UserWarning)],
        }
    )
    bank = estimator.to_bank(paths=paths, metadata=metadata, meta=record)
    companions = {}
    if not isinstance(errors, int):
        _write_errors(Path(out) / "errors.csv", errors)
        companions["errors.csv"] = Path(out) / "errors.csv"
    bank.save(out, fitted=estimator.fitted_arrays(), companions=companions)
    log.info("bank of %d samples written to %s", len(bank), out)
    return bank
