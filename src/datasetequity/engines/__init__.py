"""Where embedding runs, registered by name: ``local`` (DataLoader workers + this process)
or ``ray`` (a Ray cluster). Either way the results land in the same sharded store.

Imports run one way: the pipeline calls :func:`embed_items`; the engines use the
embedding backends, the decoder and the store, and none of those imports an engine.
"""

from __future__ import annotations

import signal
from dataclasses import dataclass, field
from .._registry import Registry

__all__ = ["ENGINES", "EmbedReport", "available", "embed_items", "register_engine"]

# The one place engine names live: name -> function yielding (indices, vectors, bad) per batch.
ENGINES = Registry("engine")
register_engine = ENGINES.register
available = ENGINES.available


@register_engine("local")
def _local(items, backend, config, max_pixels):
    from .local import local_batches

    return local_batches(items, backend, config, max_pixels)


@register_engine("ray")
def _ray(items, backend, config, max_pixels):
    from .ray import ray_batches

    return ray_batches(items, backend, batch_size=config.resolved_batch_size(), max_pixels=max_pixels,
                       address=config.ray_address, concurrency=config.ray_actors)



@dataclass
class EmbedReport:
    """What an embedding pass did: how many embedded, which failed and why."""

    embedded: int = 0
    errors: list = field(default_factory=list)  # (fingerprint, reason)
    interrupted: bool = False


def embed_items(items, backend, store, config, *, max_pixels: int, progress: bool = True) -> EmbedReport:
    """Embed ``items`` (name, (path, member), fingerprint) with ``backend`` into ``store``.

    ``config`` (an :class:`~datasetequity.embedding.EmbedConfig`) picks the engine, batch
    size and workers. Shards are written as they fill; on SIGINT/SIGTERM the current batch
    finishes, what is queued is flushed, and the pass returns with ``interrupted=True``.
    """
    from tqdm.auto import tqdm

    report = EmbedReport()
    if not items:
        return report
    if config.engine not in ENGINES:
        raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {config.engine!r}")
    batches = ENGINES[config.engine](items, backend, config, max_pixels)
    stop = {"requested": False}

    def request_stop(signum, frame):
        stop["requested"] = True

    previous = {}
    if _in_main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, request_stop)
    bar = tqdm(total=len(items), desc=f"embed ({backend.name}, {config.engine})", unit="img", disable=not progress)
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
