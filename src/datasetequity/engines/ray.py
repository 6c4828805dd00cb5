"""Embedding on Ray Data (extra ``datasetequity[ray]``).

The standard batch-inference shape: the sample list becomes a Ray dataset; images are
decoded and preprocessed in CPU tasks (``map_batches`` with a function); a pool of model
actors (``map_batches`` with a callable class, ``concurrency`` actors, ``num_gpus`` each
when GPUs exist) embeds them; the driver streams the results into the same sharded store
the local engine writes, so resume and incremental runs behave the same.

``RAY_ADDRESS`` (or ``address=``, ``--ray-address``) points at an existing cluster;
without it a local Ray instance is started and shut down again.
"""

from __future__ import annotations

import os

import numpy as np

from .._optional import require

__all__ = ["actor_options", "ray_batches"]


def _decode_batch(batch: dict, preprocess, max_pixels: int) -> dict:
    from ..sources.base import decode_member
    from .decoding import DecodeItems

    items = [(str(name), (str(path), decode_member(str(member))), "") for name, path, member in
             zip(batch["name"], batch["path"], batch["member"])]
    dataset = DecodeItems(items, preprocess, max_pixels, run_length=len(items))
    pixels = np.zeros((len(items), 3, preprocess.size, preprocess.size), dtype=np.float32)
    errors = []
    for k in range(len(items)):
        _, array, error = dataset[k]
        if error is None:
            pixels[k] = array
        errors.append(error or "")
    return {"index": batch["index"], "pixels": pixels, "error": np.array(errors, dtype=object)}


class _EmbedActor:
    """One model per actor, built once, on the GPU when the actor was given one."""

    def __init__(self, model: str, options: dict):
        from ..embedding import create_embedding

        device = options.pop("device", "cpu")
        if device == "auto":
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.backend = create_embedding(model, device=device, **options)
        self.backend.network

    def __call__(self, batch: dict) -> dict:
        good = np.array([not e for e in batch["error"]], dtype=bool)
        vectors = np.zeros((len(good), self.backend.resolve_dim()), dtype=np.float32)
        if good.any():
            vectors[good] = self.backend.embed(batch["pixels"][good])
        return {"index": batch["index"], "embedding": vectors, "error": batch["error"]}


def actor_options(backend, *, gpu: bool) -> dict:
    """What a model actor needs to rebuild ``backend`` exactly: everything in its model id."""
    # The runtime and precision always: an actor left to "auto" could pick others than the
    # driver's, and put their embeddings under the driver's model id. ONNX Runtime runs on the CPU.
    runtime = getattr(backend, "runtime", "torch")
    options = {"preprocess": backend.preprocess, "device": "auto" if gpu and runtime == "torch" else "cpu", "runtime": runtime,
               "precision": getattr(backend, "precision", "fp32")}
    if backend.checkpoint is not None:
        options["checkpoint"] = str(backend.checkpoint)  # its content is in the model id
    return options


CONNECT_TIMEOUT_S = 10.0


def check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, within ``timeout`` seconds, a Ray address nothing answers at: ``ray.init`` would
    wait on it without bound. ``auto`` and addresses without a port are left to Ray."""
    import socket

    text = address.split("://", 1)[-1].rstrip("/")
    host, _, port = text.rpartition(":")
    if address == "auto" or not host or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as error:
        raise ConnectionError(f"cannot reach the Ray cluster at {address!r} (--ray-address / RAY_ADDRESS) within "
                              f"{timeout:g} s: {error.strerror or error}") from None


def ray_batches(items, backend, *, batch_size: int = 32, max_pixels: int, address: str | None = None,
                concurrency: int | None = None, num_gpus: float | None = None, num_cpus: int | None = None):
    """Yield ``(indices, vectors, bad)`` like the local engine, computed on Ray."""
    ray = require("ray", "ray")
    require("ray.data", "ray")
    address = address or os.environ.get("RAY_ADDRESS")
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            check_reachable(address)
        kwargs = {"address": address} if address else {"num_cpus": num_cpus or os.cpu_count() or 1}
        ray.init(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True, **kwargs)
    try:
        gpus = ray.cluster_resources().get("GPU", 0) if num_gpus is None else num_gpus
        per_actor_gpu = 1 if gpus and num_gpus is None else (num_gpus or 0)
        actors = concurrency or (int(gpus) if per_actor_gpu else max(1, int(ray.cluster_resources().get("CPU", 1)) // 2))
        from ..sources.base import encode_member

        rows = [{"index": i, "name": name, "path": str(path), "member": encode_member(member)}
                for i, (name, (path, member), _) in enumerate(items)]
        options = actor_options(backend, gpu=bool(per_actor_gpu))
        preprocess = backend.preprocess
        dataset = (
            ray.data.from_items(rows)
            .map_batches(_decode_batch, batch_size=batch_size, batch_format="numpy",
                         fn_kwargs={"preprocess": preprocess, "max_pixels": max_pixels})
            .map_batches(_EmbedActor, batch_size=batch_size, batch_format="numpy", concurrency=actors,
                         num_gpus=per_actor_gpu, fn_constructor_kwargs={"model": backend.name, "options": options})
        )
        for batch in dataset.iter_batches(batch_size=batch_size, batch_format="numpy"):
            index = batch["index"].astype(int)
            errors = batch["error"]
            good = np.array([not e for e in errors], dtype=bool)
            bad = [(int(i), str(e)) for i, e in zip(index, errors) if e]
            yield index[good].tolist(), batch["embedding"][good], bad
    finally:
        if started_here:
            ray.shutdown()
