"""The local engine, in this process.

On the CPU (unless ``workers`` is given) every core runs one pipeline thread that decodes a
batch and then embeds it with one inference thread: decoding and inference overlap across the
threads, every core is busy, and intra-op threads x pipelines never exceed the cores (Pillow,
numpy and both runtimes release the GIL while they work). The ceiling any split can reach is
cores / (decode + inference seconds per image on one thread); this one needs no measurement to
find the split, and measures 0.83-0.94 of that ceiling (benchmarks/results/embedding_throughput.md).

On a GPU, or with ``workers`` given, DataLoader worker processes decode and this process runs
inference. On CUDA the batches come in pinned memory and are copied without blocking, the
network runs channels-last (in half precision where :mod:`..embedding.agreement` allows), and by
default every core but the one feeding the device decodes: a GPU embeds far faster than one core
decodes. None of the GPU path has run on a GPU in this project's tests (none was available);
``benchmarks/gpu_throughput.py`` measures it where one is.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
from collections import deque

import numpy as np

from .decoding import DecodeItems

__all__ = ["loader_workers", "local_batches", "pipeline_threads", "pipelined_batches"]


def _collate(items):
    import torch

    good = [(i, a) for i, a, e in items if e is None]
    bad = [(i, e) for i, a, e in items if e is not None]
    batch = torch.from_numpy(np.stack([a for _, a in good])) if good else None
    return [i for i, _ in good], batch, bad


def _worker_init(worker_id: int) -> None:
    from .._lock import detach_from_parent

    detach_from_parent()


def pipeline_threads() -> int:
    """Pipelines to run: torch's thread count (the cores it found, or what the user set with
    ``torch.set_num_threads`` / ``OMP_NUM_THREADS``), at most the cores this process may use."""
    import torch

    return max(1, min(torch.get_num_threads(), usable_cores()))


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def loader_workers(count: int, batch_size: int, device) -> int:
    """Decode workers for the DataLoader path: none for small inputs; on CUDA every core but the
    one feeding the device; elsewhere up to 4."""
    if count < 4 * batch_size:
        return 0
    if str(device).startswith("cuda"):
        return max(1, usable_cores() - 1)
    return min(4, usable_cores())


def local_batches(items, backend, config, max_pixels: int):
    """Yield ``(indices, vectors, bad)`` per batch, in item order."""
    batch_size = config.resolved_batch_size()
    if config.workers == "auto" and str(backend.device).startswith("cpu"):
        yield from pipelined_batches(items, backend, batch_size, max_pixels, pipeline_threads())
        return
    yield from _loader_batches(items, backend, batch_size, max_pixels, config.workers)


@contextlib.contextmanager
def _torch_threads(count: int):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pipelined_batches(items, backend, batch_size: int, max_pixels: int, threads: int):
    """``threads`` threads, each decoding a batch and embedding it with one inference thread.

    At most two batches per thread are in flight; results come back in item order. Closing the
    generator (an interrupted run) cancels what has not started and waits for what has.
    """
    from concurrent.futures import ThreadPoolExecutor

    readers = threading.local()

    def embed_batch(start: int):
        if not hasattr(readers, "items"):  # a reader per thread: it keeps the Parquet row group / tar run it read last
            readers.items = DecodeItems(items, backend.preprocess, max_pixels, run_length=batch_size)
        decoded = [readers.items[k] for k in range(start, min(start + batch_size, len(items)))]
        good = [(k, array) for k, array, error in decoded if error is None]
        bad = [(k, error) for k, _, error in decoded if error is not None]
        vectors = backend.embed(np.stack([a for _, a in good]), threads=1) if good else None
        return [k for k, _ in good], vectors, bad

    starts = iter(range(0, len(items), batch_size))
    backend.resolve_dim()  # build the network (and its ONNX graph) once, before the threads need it
    if backend.runtime == "onnx":
        backend.embed(np.zeros((1, 3, backend.preprocess.size, backend.preprocess.size), np.float32), threads=1)
    with _torch_threads(1) if backend.runtime == "torch" else contextlib.nullcontext(), ThreadPoolExecutor(threads) as pool:
        pending = deque(pool.submit(embed_batch, start) for start in itertools.islice(starts, 2 * threads))
        try:
            while pending:
                result = pending.popleft().result()
                following = next(starts, None)
                if following is not None:
                    pending.append(pool.submit(embed_batch, following))
                yield result
        finally:
            for future in pending:
                future.cancel()


def _loader_batches(items, backend, batch_size: int, max_pixels: int, workers):
    """Decode in DataLoader worker processes, embed here."""
    from torch.utils.data import DataLoader

    if workers in (None, "auto"):
        workers = loader_workers(len(items), batch_size, backend.device)
    cuda = str(backend.device).startswith("cuda")
    loader = DataLoader(
        DecodeItems(items, backend.preprocess, max_pixels, run_length=batch_size),
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        collate_fn=_collate,
        persistent_workers=False,
        pin_memory=cuda,  # pinned batches let embed's copy to the device run without blocking
        prefetch_factor=(4 if cuda else 2) if workers > 0 else None,
        worker_init_fn=_worker_init if workers > 0 else None,
    )
    for indices, batch, bad in loader:
        yield indices, backend.embed(batch) if batch is not None else None, bad
