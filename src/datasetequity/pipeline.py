"""The stages wired together: ``DatasetEquity`` (embeddings -> bank) and ``analyze`` (source -> bank)."""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import os
import platform
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from . import __version__
from ._io import atomic_path, write_text_atomic
from ._validation import check_embeddings, check_positive_int, check_sample_ids
from .bank import LikelihoodBank
from .clustering import CLUSTER_METHODS, EPS_METHODS, HDBSCAN_BACKENDS, cluster_points
from .likelihood import NOISE_POLICIES, cluster_likelihood
from .projection import DEFAULT_MAX_SAMPLES, PROJECTIONS, TSNE_BACKENDS, TSNE_DIMS, project, resolve_dof
from .weights import generalized_focal_weight

__all__ = ["AnalysisResult", "DatasetEquity", "analyze", "embed_source", "fit_bank", "package_versions"]


class DatasetEquity:
    """Embeddings -> projection -> clustering -> cluster-size likelihood.

    Parameters
    ----------
    projection : {"tsne3d", "tsne2d", "pca", "none"}, default="tsne3d"
        PCA then t-SNE with PCA initialisation to 3-D is the paper's setting.
    pca_components : int, default=50
    perplexity : float, default=30.0
    tsne_backend : {"opentsne", "fft", "sklearn"}, default="opentsne"
    tsne_max_samples : int, default=5000
        Above this many samples, t-SNE embeds a seeded random subset of this size and
        places the others at the median of their 5 nearest subset members; the subset
        is clustered and each other sample takes the majority label of those 5; 0: never.
    tsne_dof : float or "auto", default="auto"
        Degrees of freedom of t-SNE's output kernel: "auto" is scikit-learn's
        ``max(1, dims - 1)``, 2 in 3-D (1 for the fft backend).
    cluster : {"dbscan", "hdbscan"}, default="dbscan"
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
    seed : int, default=0
        Seeds every random step: the same inputs and seed give the same result.
    n_jobs : int, optional
        Threads for t-SNE (all cores by default).
    max_dbscan_bytes : int, optional
        Refuse a DBSCAN whose neighbourhoods are estimated to need more memory (default 8 GiB).

    Attributes
    ----------
    coordinates_ : ndarray (n_samples, n_dims)
        Projected points.
    labels_ : ndarray of int (n_samples,)
        Raw cluster labels, -1 for noise.
    cluster_id_ : ndarray of int (n_samples,)
        Labels after the noise policy.
    cluster_size_ : ndarray of int (n_samples,)
    largest_cluster_size_ : int
    likelihood_ : ndarray of float (n_samples,)
        |C_i| / max_j |C_j| (eq. 3), in (0, 1]; 1 = most common appearance.
    probability_ : ndarray of float (n_samples,)
        |C_i| / N (eq. 1).
    eps_ : float or None
        The DBSCAN eps used.
    params_ : dict
        Every parameter used, for the bank's record.

    Examples
    --------
    >>> from sklearn.datasets import make_blobs
    >>> X, _ = make_blobs([60, 20, 5], n_features=8, cluster_std=0.5, random_state=0)
    >>> model = DatasetEquity(projection="none", eps=3.0, min_samples=3).fit(X)
    >>> sorted(set(model.likelihood_.round(3).tolist()))
    [0.083, 0.333, 1.0]
    """

    def __init__(
        self,
        *,
        projection: str = "tsne3d",
        pca_components: int = 50,
        perplexity: float = 30.0,
        tsne_backend: str = "opentsne",
        tsne_max_samples: int = DEFAULT_MAX_SAMPLES,
        tsne_dof: float | str = "auto",
        cluster: str = "dbscan",
        eps: float | None = None,
        eps_method: str = "quantile",
        eps_quantile: float = 0.9,
        min_samples: int = 5,
        min_cluster_size: int | None = None,
        hdbscan_backend: str = "auto",
        noise_policy: str = "singleton",
        seed: int = 0,
        n_jobs: int | None = None,
        max_dbscan_bytes: int | None = None,
    ):
        self.projection = projection
        self.pca_components = pca_components
        self.perplexity = perplexity
        self.tsne_backend = tsne_backend
        self.tsne_max_samples = tsne_max_samples
        self.tsne_dof = tsne_dof
        self.cluster = cluster
        self.eps = eps
        self.eps_method = eps_method
        self.eps_quantile = eps_quantile
        self.min_samples = min_samples
        self.min_cluster_size = min_cluster_size
        self.hdbscan_backend = hdbscan_backend
        self.noise_policy = noise_policy
        self.seed = seed
        self.n_jobs = n_jobs
        self.max_dbscan_bytes = max_dbscan_bytes

    def _check_params(self) -> None:
        choices = {
            "projection": (self.projection, PROJECTIONS),
            "tsne_backend": (self.tsne_backend, TSNE_BACKENDS),
            "cluster": (self.cluster, CLUSTER_METHODS),
            "eps_method": (self.eps_method, EPS_METHODS),
            "hdbscan_backend": (self.hdbscan_backend, HDBSCAN_BACKENDS),
            "noise_policy": (self.noise_policy, NOISE_POLICIES),
        }
        for name, (value, allowed) in choices.items():
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        check_positive_int(self.min_samples, "min_samples")
        check_positive_int(self.seed, "seed", minimum=0)
        check_positive_int(self.tsne_max_samples or 0, "tsne_max_samples", minimum=0)
        resolve_dof(self.tsne_dof, TSNE_DIMS.get(self.projection, 2), self.tsne_backend)
        if not (isinstance(self.perplexity, (int, float)) and self.perplexity > 0):
            raise ValueError(f"perplexity must be a number > 0, got {self.perplexity!r}")

    def fit(self, embeddings, sample_ids=None) -> "DatasetEquity":
        """Fit on ``embeddings`` (n_samples, n_features); returns ``self``."""
        self._check_params()
        embeddings = check_embeddings(embeddings, ids=list(sample_ids) if sample_ids is not None else None)
        if sample_ids is not None:
            check_sample_ids(sample_ids, embeddings.shape[0])
        self.timings_ = {}
        start = time.perf_counter()
        coordinates, projection_params, layout = project(
            embeddings,
            self.projection,
            pca_components=self.pca_components,
            perplexity=self.perplexity,
            seed=self.seed,
            n_jobs=self.n_jobs,
            tsne_backend=self.tsne_backend,
            tsne_max_samples=self.tsne_max_samples,
            tsne_dof=self.tsne_dof,
            return_layout=True,
        )
        self.timings_["project"] = time.perf_counter() - start
        start = time.perf_counter()
        # With landmarks, cluster the embedded points only and let the others vote: placed
        # points sit at medians of landmark coordinates, denser than any embedded point, and
        # shifted DBSCAN's eps (docs/method.md).
        clustering = cluster_points(
            coordinates if layout is None else coordinates[layout.landmarks],
            method=self.cluster,
            eps=self.eps,
            min_samples=self.min_samples,
            eps_method=self.eps_method,
            eps_quantile=self.eps_quantile,
            min_cluster_size=self.min_cluster_size,
            hdbscan_backend=self.hdbscan_backend,
            **({"max_dbscan_bytes": self.max_dbscan_bytes} if self.max_dbscan_bytes else {}),
        )
        if layout is not None:
            clustering = replace(
                clustering, labels=layout.spread_labels(clustering.labels),
                params={**clustering.params, "clustered": f"landmarks; the others take the majority label of their {layout.nearest.shape[1]} nearest"})
        result = cluster_likelihood(clustering.labels, self.noise_policy, coordinates)
        self.timings_["cluster"] = time.perf_counter() - start
        self.coordinates_ = coordinates
        self.labels_ = clustering.labels
        self.cluster_id_ = result.cluster_id
        self.is_noise_ = result.is_noise
        self.cluster_size_ = result.cluster_size
        self.largest_cluster_size_ = result.largest_cluster_size
        self.likelihood_ = result.likelihood
        self.probability_ = result.probability
        self.eps_ = clustering.params.get("eps")
        self.n_clusters_ = clustering.n_clusters
        self.noise_fraction_ = clustering.noise_fraction
        self.params_ = {
            **projection_params,
            "cluster": self.cluster,
            **clustering.params,
            "noise_policy": self.noise_policy,
            "seed": self.seed,
        }
        return self

    def weights(self, eta: float = 1.0, gamma: float = 5.0) -> np.ndarray:
        """Generalized Focal Loss weight (eq. 4) of every fitted sample."""
        return generalized_focal_weight(self.likelihood_, eta=eta, gamma=gamma)

    def to_bank(self, sample_ids=None, *, paths=None, metadata: pd.DataFrame | None = None, meta: dict | None = None) -> LikelihoodBank:
        """The fitted result as a :class:`LikelihoodBank`."""
        n = self.likelihood_.shape[0]
        ids = check_sample_ids(sample_ids if sample_ids is not None else [str(i) for i in range(n)], n)
        table = pd.DataFrame(
            {
                "sample_id": ids,
                "path": pd.Series(list(paths) if paths is not None else [None] * n, dtype="object"),
                "cluster_id": self.cluster_id_,
                "cluster_size": self.cluster_size_,
                "largest_cluster_size": np.full(n, self.largest_cluster_size_, dtype=np.int64),
                "likelihood": self.likelihood_,
                "probability": self.probability_,
            }
        )
        for axis, name in enumerate("xyz"):
            table[name] = self.coordinates_[:, axis].astype(np.float64) if self.coordinates_.shape[1] > axis else np.nan
        table["is_noise"] = self.is_noise_
        if metadata is not None:
            for column in metadata.columns:
                if column not in table.columns:
                    table[column] = metadata[column].to_numpy()
        record = {"parameters": dict(self.params_), "counts": {"clusters": self.n_clusters_, "noise_fraction": self.noise_fraction_}}
        record.update(meta or {})
        return LikelihoodBank(table, record)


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
    """What ``analyze`` returns: the bank plus what happened on the way."""

    bank: LikelihoodBank | None
    out: Path
    embedded: int = 0
    reused: int = 0
    errors: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    interrupted: bool = False
    model_id: str | None = None
    model_config: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)
    image_fingerprints: dict = field(default_factory=dict)  # sample id -> fingerprint of each of its images


def _write_errors(path: Path, errors) -> None:
    from .sources.base import printable_name

    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["sample_id", "path", "stage", "reason"])
            writer.writerows([printable_name(str(field)) for field in row] for row in errors)


def embed_source(
    source,
    out,
    *,
    model: str = "efficientnet-lite0",
    device: str = "cpu",
    batch_size: int | None = None,
    workers: int | None = None,
    resize: str = "squash",
    image_size: int = 224,
    draft: bool = True,
    weights=None,
    store_dtype: str = "float32",
    shard_size: int = 1024,
    max_pixels: int | None = None,
    progress: bool = True,
    dataset_options: dict | None = None,
    view_combine: str = "mean",
    errors_file: str = "errors.csv",
    model_options: dict | None = None,
    engine: str = "local",
    engine_options: dict | None = None,
):
    """Embed every sample of ``source`` into the store under ``out``; embed only what is missing.

    Returns ``(samples, embeddings, result)``: the samples that have an embedding, their
    embeddings (float32, in sample order) and an :class:`AnalysisResult` without a bank.
    Holds the output folder's lock while it runs.
    """
    from ._lock import RunLock

    with RunLock(out):
        return _embed_source(
            source, out, model=model, device=device, batch_size=batch_size, workers=workers, resize=resize,
            image_size=image_size, draft=draft, weights=weights, store_dtype=store_dtype, shard_size=shard_size,
            max_pixels=max_pixels, progress=progress, dataset_options=dataset_options, view_combine=view_combine,
            errors_file=errors_file, model_options=model_options, engine=engine, engine_options=engine_options,
        )


def _embed_source(
    source, out, *, model, device, batch_size, workers, resize, image_size, draft, weights,
    store_dtype, shard_size, max_pixels, progress, dataset_options, view_combine, errors_file="errors.csv", model_options=None,
    engine="local", engine_options=None,
):
    if view_combine not in VIEW_COMBINE:
        raise ValueError(f"view_combine must be one of {VIEW_COMBINE}, got {view_combine!r}")
    from .decode import DEFAULT_MAX_PIXELS
    from .embedding import Preprocess, create_embedding
    from .embedding.run import embed_samples
    from .sources import resolve_source
    from .store import EmbeddingStore, FingerprintCache

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source = resolve_source(source, **(dataset_options or {}))
    batch_size = default_batch_size(device) if batch_size is None else check_positive_int(batch_size, "batch_size")
    result = AnalysisResult(bank=None, out=out)

    start = time.perf_counter()
    samples = source.samples()
    if not samples:
        raise ValueError(f"no images found in {source.root} (looked for {', '.join(getattr(source, 'extensions', ()))})")
    cache = FingerprintCache(out / "store" / "fingerprints.parquet")
    file_fps: dict[str, str | None] = {}

    def fingerprint(path, member) -> str:
        key = str(path)
        if key not in file_fps:
            try:
                file_fps[key] = cache.fingerprint(path)
            except OSError as error:
                reason = "file not found (broken symbolic link?)" if isinstance(error, FileNotFoundError) else (error.strerror or str(error))
                file_fps[key] = None
                raise _ReadError(f"{path}: {reason}") from None
        if file_fps[key] is None:
            raise _ReadError(f"{path}: unreadable (see its first error)")
        if member is None:
            return file_fps[key]
        # An image inside a file: the file's content plus the position names it exactly.
        position = f"{file_fps[key]}:{member.row_group}:{member.row}:{member.column}"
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
    cache.save()
    result.timings["ingest"] = time.perf_counter() - start

    start = time.perf_counter()
    backend_options = dict(model_options or {}, device=device)
    if model == "efficientnet-lite0":
        # The resize flags shape the default backend's input; other backends bring their own presets.
        backend_options.setdefault("preprocess", Preprocess(size=image_size, resize=resize, draft=draft))
    if weights:
        backend_options["weights"] = weights
    backend = create_embedding(model, **backend_options)
    store = EmbeddingStore(out / "store", backend.model_id, backend.resolve_dim(), config=backend.config(), dtype=store_dtype, shard_size=shard_size)
    todo = [(_printable_locator(path, member), (path, member), fp) for fp, (path, member) in locator.items() if fp not in store]
    # File and row-group order keeps Parquet reads sequential (see embedding.run._ParquetBytes).
    todo.sort(key=lambda item: (str(item[1][0]), item[1][1].row_group if item[1][1] else 0, item[1][1].row if item[1][1] else 0))
    report = embed_samples(
        todo, backend, store, batch_size=batch_size, workers=workers,
        max_pixels=max_pixels or DEFAULT_MAX_PIXELS, progress=progress, engine=engine, engine_options=engine_options,
    )
    bad = dict(report.errors)
    result.embedded, result.interrupted = report.embedded, report.interrupted
    result.timings["embed"] = time.perf_counter() - start

    kept = []
    for sample in samples:
        fps = image_fps.get(sample.sample_id)
        if fps is None:
            continue
        reasons = [bad[fp] for fp in fps if fp in bad]
        if reasons:
            result.errors.append((sample.sample_id, sample.relpath, "decode", "; ".join(reasons)))
        elif all(fp in store for fp in fps):
            kept.append(sample)
    result.reused = sum(len(image_fps[s.sample_id]) for s in kept) - report.embedded
    _write_errors(out / errors_file, result.errors)
    start = time.perf_counter()
    embeddings = _combine_views([image_fps[s.sample_id] for s in kept], store, backend.dim, view_combine)
    result.timings["load"] = time.perf_counter() - start
    result.model_config = dict(backend.config(), view_combine=view_combine) if any(s.views for s in samples) else backend.config()
    result.model_id = backend.model_id
    result.source = source.describe()
    result.image_fingerprints = {s.sample_id: image_fps[s.sample_id] for s in kept}
    return kept, embeddings, result


def default_batch_size(device: str) -> int:
    """8 on CPU, 64 on a GPU.

    EfficientNet-Lite0 on 2 CPU threads runs 72 img/s at batch 4-8 but 46 img/s at batch 32
    (its depthwise convolutions stop fitting in cache; benchmarks/results/embedding_throughput.md);
    embeddings do not depend on the batch size.
    """
    return 8 if str(device).startswith("cpu") else 64


class _ReadError(OSError):
    pass


def _printable_locator(path, member) -> str:
    from .sources.base import printable_name

    text = printable_name(str(path))
    return text if member is None else f"{text} [row group {member.row_group}, row {member.row}]"


VIEW_COMBINE = ("mean", "concat")


def _combine_views(fingerprints: list[list[str]], store, dim: int, how: str) -> np.ndarray:
    """One embedding per sample from its images': the mean, or their concatenation."""
    if not fingerprints:
        return np.empty((0, dim), np.float32)
    views = len(fingerprints[0])
    # One pass over the shards for every view of every sample: (n, views, dim).
    stacked = store.get([fp for fps in fingerprints for fp in fps]).reshape(len(fingerprints), views, dim)
    if views == 1:
        return stacked[:, 0]
    if how == "mean":
        return stacked.mean(axis=1, dtype=np.float64).astype(np.float32)
    return stacked.reshape(len(fingerprints), views * dim)


def analyze(
    source,
    out,
    *,
    model: str = "efficientnet-lite0",
    device: str = "cpu",
    batch_size: int | None = None,
    workers: int | None = None,
    resize: str = "squash",
    image_size: int = 224,
    draft: bool = True,
    weights=None,
    store_dtype: str = "float32",
    shard_size: int = 1024,
    max_pixels: int | None = None,
    progress: bool = True,
    dataset_options: dict | None = None,
    view_combine: str = "mean",
    model_options: dict | None = None,
    engine: str = "local",
    engine_options: dict | None = None,
    **fit_options,
) -> AnalysisResult:
    """Run every stage on ``source`` and save the bank under ``out``.

    ``source`` is a folder of images, a CSV/JSONL manifest or a :class:`Source`;
    ``dataset_options`` pick and configure a registered source (``{"dataset": "kitti",
    "split": "train"}``). A sample with several images (nuScenes cameras) gets the mean
    of their embeddings, or with ``view_combine="concat"`` their concatenation.
    ``fit_options`` go to :class:`DatasetEquity` (projection, cluster, eps, min_samples,
    noise_policy, seed, ...). Images already embedded under ``out`` are not embedded
    again. Returns an :class:`AnalysisResult`; ``result.bank`` is the
    :class:`LikelihoodBank` also written to ``out/bank.parquet`` and ``out/bank.json``.
    """
    from ._lock import RunLock

    with RunLock(out):
        samples, embeddings, result = _embed_source(
            source, out, model=model, device=device, batch_size=batch_size, workers=workers, resize=resize,
            image_size=image_size, draft=draft, weights=weights, store_dtype=store_dtype, shard_size=shard_size,
            max_pixels=max_pixels, progress=progress, dataset_options=dataset_options, view_combine=view_combine,
            model_options=model_options, engine=engine, engine_options=engine_options,
        )
        if result.interrupted:
            return result
        if not samples:
            raise ValueError(f"no image could be embedded; see {result.out / 'errors.csv'} for the reasons")
        metadata = pd.DataFrame([s.metadata for s in samples]) if any(s.metadata for s in samples) else pd.DataFrame(index=range(len(samples)))
        # Which stored embeddings the bank was fitted on: scoring new images needs them.
        metadata["fingerprint"] = [" ".join(result.image_fingerprints[s.sample_id]) for s in samples]
        meta = {"model": {"id": result.model_id, **result.model_config}, "source": result.source}
        result.bank = fit_bank(
            [s.sample_id for s in samples], embeddings, result.out, paths=[s.relpath for s in samples],
            metadata=metadata, meta=meta, errors=len(result.errors), timings=result.timings, **fit_options,
        )
        return result


def fit_bank(sample_ids, embeddings, out, *, paths=None, metadata=None, meta=None, errors: int = 0, timings=None, **fit_options) -> LikelihoodBank:
    """Fit :class:`DatasetEquity` on embeddings and save the bank under ``out``."""
    model = DatasetEquity(**fit_options)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.fit(embeddings, sample_ids)
    for warning in caught:
        if issubclass(warning.category, UserWarning):
            warnings.warn(warning.message, warning.category, stacklevel=2)
    if timings is not None:
        timings.update(model.timings_)
    record = dict(meta or {})
    record.update(
        {
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "versions": package_versions(),
            "skipped_inputs": errors,
            "warnings": [str(w.message) for w in caught if issubclass(w.category, UserWarning)],
        }
    )
    bank = model.to_bank(sample_ids, paths=paths, metadata=metadata, meta=record)
    bank.save(out)
    return bank
