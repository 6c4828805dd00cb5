"""How a faster way of running a network is checked against eager fp32 PyTorch.

Two are checked: ONNX Runtime (:mod:`.onnx_runtime`, cosine >= 0.9999 per image) and half
precision on eager PyTorch (:func:`half_precision_agreement`, cosine >= :data:`MIN_HALF_COSINE`),
both on the same probe batch.
"""

from __future__ import annotations

import contextlib
import logging

import numpy as np

__all__ = ["MIN_HALF_COSINE", "autocast", "cosines", "half_precision_agreement", "probe_batch"]

log = logging.getLogger(__name__)

# What "the same embeddings" means for half precision: per image, against fp32.
MIN_HALF_COSINE = 0.999


def probe_batch(size: int) -> np.ndarray:
    """Two smooth images in the normalised range: the checks' input (noise would test nothing a
    photo exercises, zeros too little)."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    first = np.stack([np.sin(6 * x + 1), np.cos(5 * y), np.sin(4 * (x + y))])
    second = np.stack([np.cos(9 * x * y), 2 * x - 1, 1 - 2 * y])
    return np.ascontiguousarray(np.stack([first, second]), dtype=np.float32)


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row cosine similarity of two (n, d) arrays."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-30)


def autocast(device, precision: str):
    """The context eager inference runs in: float16 autocast for ``"fp16"`` (matrix products and
    convolutions in half precision, reductions and normalisations kept in float32), else nothing."""
    if precision != "fp16":
        return contextlib.nullcontext()
    import torch

    return torch.autocast(device_type=torch.device(device).type, dtype=torch.float16)


def half_precision_agreement(backend) -> float:
    """The lowest per-image cosine between ``backend``'s network under float16 autocast and in
    float32, on the probe batch, on the backend's device (builds the network)."""
    import torch

    probe = torch.from_numpy(probe_batch(backend.preprocess.size))
    with torch.inference_mode():
        batch = probe.to(backend.device).contiguous(memory_format=torch.channels_last)
        full = backend.forward_with(backend.network, batch).float().cpu().numpy()
        with autocast(backend.device, "fp16"):
            half = backend.forward_with(backend.network, batch).float().cpu().numpy()
    agreement = float(cosines(full, half).min())
    log.info("%s in half precision on %s: cosine %.6f against float32 on the probe batch", backend.name, backend.device, agreement)
    return agreement
