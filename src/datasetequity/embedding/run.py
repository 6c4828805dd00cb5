"""Batched embedding of samples through a DataLoader, straight into the store."""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass, field

import numpy as np

from ..decode import DEFAULT_MAX_PIXELS, DecodeError, decode_image

__all__ = ["EmbedReport", "embed_samples"]


@dataclass
class EmbedReport:
    """What an embedding pass did: how many embedded, which failed and why."""

    embedded: int = 0
    errors: list = field(default_factory=list)  # (fingerprint, reason)
    interrupted: bool = False


class _ParquetBytes:
    """Reads image bytes out of Parquet row groups, keeping the last row group per worker.

    Items arrive in file and row-group order, so each worker reads a row group once for
    the run of items it holds, and never a whole file.
    """

    def __init__(self):
        self._key = None
        self._values = None

    def read(self, path, member) -> bytes:
        import pyarrow.parquet as pq

        key = (str(path), member.row_group, member.column)
        if key != self._key:
            with pq.ParquetFile(path) as handle:
                self._values = handle.read_row_group(member.row_group, columns=[member.column]).column(0)
            self._key = key
        value = self._values[member.row].as_py()
        if value is None:
            raise DecodeError(f"{path} row group {member.row_group} row {member.row}: the image value is null")
        return value


class _DecodeDataset:
    """Decodes and preprocesses one image per item; a bad image yields its error instead."""

    def __init__(self, items, preprocess, max_pixels):
        self.items = items  # (name, (path, member or None), fingerprint)
        self.preprocess = preprocess
        self.max_pixels = max_pixels
        self._parquet = _ParquetBytes()

    def __len__(self):
        return len(self.items)

    def __getitem__(self, index):
        name, (path, member), _ = self.items[index]
        try:
            source = path if member is None else self._parquet.read(path, member)
            image = decode_image(source, max_pixels=self.max_pixels, draft_size=self.preprocess.draft_size, name=name)
            return index, self.preprocess(image), None
        except DecodeError as error:
            return index, None, str(error)
        except Exception as error:  # any other failure of one file must not end the run
            return index, None, f"{path}: {type(error).__name__}: {error}"


def _collate(items):
    import torch

    good = [(i, a) for i, a, e in items if e is None]
    bad = [(i, e) for i, a, e in items if e is not None]
    batch = torch.from_numpy(np.stack([a for _, a in good])) if good else None
    return [i for i, _ in good], batch, bad


def _local_batches(items, backend, batch_size: int, workers: int | None, max_pixels: int):
    """Decode in DataLoader workers, embed in this process: yields (indices, vectors, bad)."""
    from torch.utils.data import DataLoader

    if workers is None:
        workers = 0 if len(items) < 4 * batch_size else min(4, os.cpu_count() or 1)
    loader = DataLoader(
        _DecodeDataset(items, backend.preprocess, max_pixels),
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        collate_fn=_collate,
        persistent_workers=False,
        prefetch_factor=2 if workers > 0 else None,
    )
    for indices, batch, bad in loader:
        yield indices, backend.embed(batch) if batch is not None else None, bad


def embed_samples(
    items,
    backend,
    store,
    *,
    batch_size: int = 32,
    workers: int | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    progress: bool = True,
    engine: str = "local",
    engine_options: dict | None = None,
) -> EmbedReport:
    """Embed ``items`` (name, (path, member), fingerprint) with ``backend`` into ``store``.

    ``engine="local"`` decodes in DataLoader workers and embeds here; ``engine="ray"``
    decodes in Ray tasks and embeds in a pool of model actors (``datasetequity.engines.ray``).
    Either way the results land in the same sharded store, so resuming, incremental runs
    and everything downstream are the same. Shards are written as they fill; on
    SIGINT/SIGTERM the current batch finishes, what is queued is flushed, and the pass
    returns with ``interrupted=True``.
    """
    from tqdm.auto import tqdm

    report = EmbedReport()
    if not items:
        return report
    if engine == "local":
        batches = _local_batches(items, backend, batch_size, workers, max_pixels)
    elif engine == "ray":
        from ..engines.ray import ray_batches

        batches = ray_batches(items, backend, batch_size=batch_size, max_pixels=max_pixels, **(engine_options or {}))
    else:
        raise ValueError(f"engine must be 'local' or 'ray', got {engine!r}")
    stop = {"requested": False}

    def request_stop(signum, frame):
        stop["requested"] = True

    previous = {}
    if _in_main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, request_stop)
    bar = tqdm(total=len(items), desc=f"embed ({backend.name}, {engine})", unit="img", disable=not progress)
    try:
        for indices, vectors, bad in batches:
            for index, reason in bad:
                report.errors.append((items[index][2], reason))
            if vectors is not None and len(indices):
                store.add([items[i][0] for i in indices], [items[i][2] for i in indices], vectors)
                report.embedded += len(indices)
            bar.update(len(indices) + len(bad))
            if stop["requested"]:
                report.interrupted = True
                break
    finally:
        close = getattr(batches, "close", None)
        if close:
            close()
        store.flush()
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return report


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
