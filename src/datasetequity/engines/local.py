"""The local engine: decoding in DataLoader worker processes, inference in this one."""

from __future__ import annotations

import os

import numpy as np

from .decoding import DecodeItems

__all__ = ["local_batches"]


def _collate(items):
    import torch

    good = [(i, a) for i, a, e in items if e is None]
    bad = [(i, e) for i, a, e in items if e is not None]
    batch = torch.from_numpy(np.stack([a for _, a in good])) if good else None
    return [i for i, _ in good], batch, bad


def _worker_init(worker_id: int) -> None:
    from .._lock import detach_from_parent

    detach_from_parent()


def local_batches(items, backend, config, max_pixels: int):
    """Yield ``(indices, vectors, bad)`` per batch: decode in workers, embed here."""
    from torch.utils.data import DataLoader

    batch_size = config.resolved_batch_size()
    workers = config.workers
    if workers is None:
        workers = 0 if len(items) < 4 * batch_size else min(4, os.cpu_count() or 1)
    loader = DataLoader(
        DecodeItems(items, backend.preprocess, max_pixels, run_length=batch_size),
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        collate_fn=_collate,
        persistent_workers=False,
        prefetch_factor=2 if workers > 0 else None,
        worker_init_fn=_worker_init if workers > 0 else None,
    )
    for indices, batch, bad in loader:
        yield indices, backend.embed(batch) if batch is not None else None, bad
