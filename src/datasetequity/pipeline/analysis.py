"""The runs: ``analyze`` (source -> bank), ``embed_source`` (source -> store) and ``fit_bank``
(embeddings -> bank), with the option split between embedding and fit."""

from __future__ import annotations

import datetime as _dt
import logging
import platform
import time
import warnings
from pathlib import Path

import pandas as pd

import numpy as np

from .. import __version__
from ..bank import LikelihoodBank
from ..object_likelihoods import class_likelihoods, frame_summary, has_object_columns
from ..embed_config import DEPRECATED_NAMES, EmbedConfig
from ..fit_options import resolve_clusters
from .estimator import DatasetEquity
from .ingest import AnalysisResult, embed_samples, write_errors

log = logging.getLogger(__name__)

__all__ = ["FRAMES_FILE", "analyze", "embed_source", "fit_bank", "package_versions"]

# An object bank's frames, each with its rarest object (objects.frame_summary), beside the bank.
FRAMES_FILE = "frames.parquet"


def package_versions() -> dict:
    from importlib import metadata

    versions = {"python": platform.python_version(), "datasetequity": __version__}
    for name in ("numpy", "scikit-learn", "openTSNE", "pyarrow", "pandas", "pillow", "torch"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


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
    from .._lock import RunLock

    config, rest = _split_options(embed_options, embed)
    if rest:
        raise TypeError(f"embed_source() got unknown option(s) {sorted(rest)}")
    with RunLock(out):
        return embed_samples(source, out, config, dataset_options=dataset_options, progress=progress, errors_file=errors_file,
                             expected_model_id=expected_model_id)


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
    from .._lock import RunLock

    config, fit_options = _split_options(options, embed)
    estimator = _estimator(fit_options)
    with RunLock(out):
        samples, embeddings, result = embed_samples(source, out, config, dataset_options=dataset_options, progress=progress,
                                                    errors_file=None)
        if result.interrupted:
            return result
        if not samples:
            write_errors(result.out / "errors.csv", result.errors)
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
    from dataclasses import fields

    names = DatasetEquity().get_params().keys()
    unknown = sorted(set(fit_options) - set(names))
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; expected embedding options ({', '.join(sorted(f.name for f in fields(EmbedConfig)))}) "
                        f"or fit options ({', '.join(sorted(names))})")
    return DatasetEquity(**fit_options).validate()


def fit_bank(sample_ids, embeddings, out, *, paths=None, metadata=None, meta=None, errors=0, timings=None,
             estimator: DatasetEquity | None = None, unit: str | None = None, **fit_options) -> LikelihoodBank:
    """Fit :class:`DatasetEquity` on embeddings and save the bank (and the fitted model
    :meth:`DatasetEquity.load` reads) under ``out``.

    ``errors`` is the count of skipped inputs, or their ``(sample_id, path, stage, reason)``
    rows: then ``errors.csv`` is written with the bank, only once the fit has succeeded, and
    ``bank.json`` records its digest, so a bank never stands beside another run's errors.
    ``unit`` is what a row is, ``"frame"`` or ``"object"`` (rows with ``frame_id`` and ``class``
    metadata, each then measured among its class too), written to bank.json; None takes the
    source's (``meta["source"]["unit"]``, as ``analyze --unit object`` records it), else frame.
    A saved bank is what the report draws, so ``clusters="auto"`` fits the t-SNE and the clusters
    here (pass ``clusters="skip"`` for a likelihood not made from them and no report).
    """
    if estimator is None:
        estimator = _estimator(fit_options)
    elif fit_options:
        raise TypeError("pass either estimator= or fit options, not both")
    if estimator.clusters == "auto":  # a saved run is what the report draws: "auto" fits the clusters for it
        estimator.set_params(clusters=resolve_clusters(estimator.get_params(), report=True))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimator.fit(embeddings, sample_ids=sample_ids)
    for warning in caught:
        if issubclass(warning.category, UserWarning):
            warnings.warn(warning.message, warning.category, stacklevel=2)
    if timings is not None:
        timings.update(estimator.timings_)
    record = dict(meta or {})
    objects = _unit(unit, record, metadata) == "object"
    record["unit"] = "object" if objects else "frame"
    if objects:  # an object bank: each object among its class's objects too
        metadata = metadata.copy()
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught_in_class:
            warnings.simplefilter("always")
            metadata["likelihood_in_class"], record["objects"] = class_likelihoods(
                estimator, np.asarray(embeddings, dtype=np.float32), metadata["class"].to_numpy(), estimator.likelihood_)
        if timings is not None:
            timings["in_class"] = time.perf_counter() - start
        caught += caught_in_class
        for warning in caught_in_class:
            warnings.warn(warning.message, warning.category, stacklevel=2)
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
        write_errors(Path(out) / "errors.csv", errors)
        companions["errors.csv"] = Path(out) / "errors.csv"
    if objects:
        from .._io import atomic_path

        with atomic_path(Path(out) / FRAMES_FILE) as tmp:
            frame_summary(bank.to_pandas()).to_parquet(tmp, index=False)
        companions[FRAMES_FILE] = Path(out) / FRAMES_FILE
    bank.save(out, fitted=estimator.fitted_arrays(), companions=companions)
    log.info("bank of %d samples written to %s", len(bank), out)
    return bank


def _unit(unit, record: dict, metadata) -> str:
    """The bank's unit: the one given, else the source's recorded one, else "frame"; an object bank
    needs its rows' frame_id and class."""
    if unit not in (None, "frame", "object"):
        raise ValueError(f"unit must be 'frame' or 'object', got {unit!r}")
    given = unit is not None
    unit = unit or (record.get("source") or {}).get("unit") or "frame"
    if unit == "object" and not (metadata is not None and has_object_columns(metadata)):
        if given:
            raise ValueError("unit='object' needs metadata with each object's frame_id and class columns")
        unit = "frame"  # embeddings of an object run clustered again without their boxes: rows, not objects
    return unit
