"""Ingestion: list a source's samples, fingerprint their images, embed what the store lacks, and
record every skipped input (``AnalysisResult.errors``)."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from .._io import atomic_path
from ..bank import LikelihoodBank
from ..embed_config import EmbedConfig

log = logging.getLogger(__name__)

__all__ = ["AnalysisResult", "embed_samples", "write_errors"]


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


def write_errors(path: Path, errors) -> None:
    from ..sources.base import printable_name

    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["sample_id", "path", "stage", "reason"])
            writer.writerows([printable_name(str(field)) for field in row] for row in errors)


# How a store's numbers were computed, beside the model: what a store.json without the key ran.
_ARITHMETIC = {"runtime": "torch", "precision": "fp32"}


def _arithmetic_the_folder_was_made_with(root: Path, backend, free) -> dict | None:
    """The runtime and precision of embeddings this run folder already holds for this very model
    (same name, checkpoint and preprocessing, and the same value of every setting not in
    ``free``), when it holds none under the chosen ones: most often a run of an earlier release
    (eager PyTorch) rerun under the ONNX default, or a run started on a GPU resumed on a CPU.
    None when there is nothing to resume."""
    import json

    def apart_from_free(config: dict) -> dict:
        config = {**_ARITHMETIC, **json.loads(json.dumps(config))}
        return {k: v for k, v in config.items() if k not in free}

    if not root.is_dir() or any((root / backend.model_id).glob("shard-*.parquet")):
        return None
    mine = apart_from_free(backend.config())
    for folder in sorted(root.iterdir()):
        try:
            other = json.loads((folder / "store.json").read_text()).get("config") or {}
        except (OSError, ValueError):
            continue
        if apart_from_free(other) == mine and any(folder.glob("shard-*.parquet")):
            return {name: other.get(name, default) for name, default in _ARITHMETIC.items()}
    return None


def _resume_arithmetic(out: Path, config: EmbedConfig, backend):
    """The config and backend to embed with: the runtime and precision the folder's embeddings
    were made with, for those the user left to their defaults. A bank never mixes two, and
    embedding everything again because a default changed would lose hours."""
    free = [name for name in _ARITHMETIC if getattr(config, name) == "auto"]
    earlier = _arithmetic_the_folder_was_made_with(out / "store", backend, free) if free else None
    change = {name: earlier[name] for name in free if earlier and earlier[name] != getattr(backend, name)}
    if not change:
        return config, backend
    try:
        resumed = dataclasses.replace(config, **change)
    except ValueError as error:  # ONNX Runtime's embeddings in a folder now run on a GPU
        log.warning("%s holds this model's embeddings made with %s, which cannot run here (%s): embedding with %s", out,
                    _describe(earlier), error, _describe({name: getattr(backend, name) for name in _ARITHMETIC}))
        return config, backend
    flags = " ".join(f"--{name} {getattr(backend, name)}" for name in change)
    log.warning("%s holds this model's embeddings made with %s: resuming with %s (pass %s to embed again with it)", out,
                _describe(earlier), _describe(change), flags)
    return resumed, resumed.create_backend()


def _describe(arithmetic: dict) -> str:
    return ", ".join(f"{name} {value}" for name, value in arithmetic.items())


def embed_samples(source, out, config: EmbedConfig, *, dataset_options=None, progress=True, errors_file: str | None = "errors.csv",
                  expected_model_id: str | None = None):
    from ..image_decode import DEFAULT_MAX_PIXELS
    from ..engines import embed_items
    from ..sources import resolve_source
    from ..store import EmbeddingStore

    out = Path(out)
    source = resolve_source(source, **(dataset_options or {}))
    # The backend (and its checkpoint's digest) before any image is read: a wrong model,
    # checkpoint or option stops here.
    backend = config.create_backend()
    config, backend = _resume_arithmetic(out, config, backend)
    model_id = backend.model_id
    if expected_model_id is not None and model_id != expected_model_id:
        raise ValueError(f"these settings build the model id {model_id!r}, but the bank's model is {expected_model_id!r}; "
                         "was its checkpoint changed or moved?")
    out.mkdir(parents=True, exist_ok=True)
    result = AnalysisResult(bank=None, out=out, config=config)

    start = time.perf_counter()
    samples = source.samples()
    _check_metadata(samples)
    log.info("%s: %d samples listed", getattr(source, "root", source), len(samples))
    for row in getattr(source, "skipped", []):
        _skip(result.errors, *row)
    if not samples:
        errors_path = out / (errors_file or "errors.csv")
        if result.errors:
            write_errors(errors_path, result.errors)
        raise ValueError(source.nothing_listed(errors_path, len(result.errors)))
    image_fps, locator = _fingerprint_images(samples, out, result.errors)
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
            _skip(result.errors, sample.sample_id, sample.relpath, "decode", "; ".join(reasons))
        elif all(fp in store for fp in fps):
            kept.append(sample)
    result.reused = sum(len(image_fps[s.sample_id]) for s in kept) - report.embedded
    # An interrupted pass replaces nothing: the errors it saw are only part of the run's (the
    # store keeps what it embedded, and the same command resumes). analyze writes its errors
    # itself, with the bank (errors_file None).
    if errors_file is not None and not report.interrupted:
        write_errors(out / errors_file, result.errors)
    start = time.perf_counter()
    embeddings = store.combined([image_fps[s.sample_id] for s in kept], config.view_combine)
    result.timings["load"] = time.perf_counter() - start
    result.model = config.record(backend)
    result.source = source.describe()
    result.image_fingerprints = {s.sample_id: image_fps[s.sample_id] for s in kept}
    return kept, embeddings, result


def _skip(errors: list, sample_id: str, where: str, stage: str, reason: str) -> None:
    """Record a skipped input (errors.csv's row) and log it."""
    errors.append((sample_id, where, stage, reason))
    log.info("skipped %s (%s): %s", where, stage, reason)


def _fingerprint_images(samples, out: Path, errors: list) -> tuple[dict, dict]:
    """Each sample's image fingerprints (sample id -> one per image) and where each distinct
    image is (fingerprint -> (path, member)); a sample whose file cannot be read is recorded
    in ``errors`` and left out. Raises StorageError when the storage is out of reach."""
    from ..store import FingerprintCache

    cache = FingerprintCache(out / "store" / "fingerprints.parquet")
    file_fps: dict[str, str | None] = {}

    from ..locations import StorageError, is_url, remote_fingerprint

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
            _skip(errors, sample.sample_id, sample.relpath, "read", str(error))
    cache.save()
    return image_fps, locator


def _check_metadata(samples) -> None:
    """Metadata the bank can hold, settled before any image is embedded.

    A source column named like one of the bank's own (``cluster_id``, ``x``,
    ``likelihood_cluster``...) would be dropped or would replace it: it is renamed
    ``source_<name>``, with a warning naming it. A column whose values mix kinds (text for
    some samples, numbers for others) cannot be written to Parquet: it is kept as text, with
    a warning, instead of failing at the end of the run.
    """
    from ..bank import CORE_COLUMNS

    names = {key for sample in samples for key in sample.metadata}
    reserved = set(CORE_COLUMNS) | {"fingerprint"}
    # row_group/row are the bank's columns of where an image sits in a Parquet file (Waymo): a
    # source that fills them with exactly that is not colliding with them (renaming them hid the
    # images of every Waymo bank from its report).
    reserved -= {name for name in ("row_group", "row")
                 if all(name not in sample.metadata or _locates_its_image(sample, name) for sample in samples)}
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


def _locates_its_image(sample, name: str) -> bool:
    from ..sources.base import Crop, ParquetImage

    member = sample.member.image if isinstance(sample.member, Crop) else sample.member
    return isinstance(member, ParquetImage) and sample.metadata[name] == getattr(member, name)


class _ReadError(OSError):
    pass


def _printable_locator(path, member) -> str:
    from ..sources.base import printable_name

    text = printable_name(str(path))
    return text if member is None else f"{text} [{member.describe()}]"


