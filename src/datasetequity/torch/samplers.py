"""Weighted sampling by equity weight, on one process or under DistributedDataParallel.

Sampling and loss weighting are two ways to spend the same weights. Loss weighting keeps
every sample in every epoch and only rescales gradients; it is what the paper does and
the default to reach for. Sampling draws rare samples more often (with replacement), so
the gradient variance of common samples drops and rare ones are seen repeatedly; prefer
it when the loss cannot be unreduced per sample, or when weights span orders of magnitude
(a weight of 1e-3 in the loss is nearly a wasted forward pass).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import Sampler

__all__ = ["DistributedEquitySampler", "EquitySampler"]


def _check_weights(weights) -> torch.Tensor:
    w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
    if w.ndim != 1 or w.numel() == 0:
        raise ValueError(f"Expected a non-empty 1D array of weights, got shape {tuple(w.shape)}")
    if not torch.isfinite(w).all() or (w < 0).any():
        raise ValueError("weights must be finite and >= 0")
    if w.sum() <= 0:
        raise ValueError("weights must not all be zero")
    return w


class EquitySampler(Sampler):
    """Draw ``num_samples`` indices with probability proportional to ``weights``, with replacement.

    Seeded: the draw depends only on ``seed`` and the epoch set by :meth:`set_epoch`.
    """

    def __init__(self, weights, num_samples: int | None = None, *, seed: int = 0):
        self.weights = _check_weights(weights)
        self.num_samples = int(num_samples if num_samples is not None else self.weights.numel())
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        self.seed, self.epoch = int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _draw(self, count: int) -> torch.Tensor:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return torch.multinomial(self.weights, count, replacement=True, generator=generator)

    def __iter__(self):
        return iter(self._draw(self.num_samples).tolist())

    def __len__(self) -> int:
        return self.num_samples


class DistributedEquitySampler(EquitySampler):
    """Each rank takes a disjoint share of one seeded weighted draw.

    All ranks make the same draw of ``num_samples`` rounded up to a multiple of
    ``num_replicas`` (the same seed and epoch), and rank ``r`` takes positions
    ``r, r + num_replicas, ...``: the shares partition the draw and have equal length,
    so no rank waits for another at the end of an epoch. Call :meth:`set_epoch` every
    epoch (Lightning and most loops do) for a new draw.

    Parameters
    ----------
    weights : array-like (N,)
    num_samples : int, optional
        Total over all ranks; default N.
    num_replicas, rank : int, optional
        Default: from ``torch.distributed``.
    seed : int, default=0
    """

    def __init__(self, weights, num_samples: int | None = None, *, num_replicas: int | None = None,
                 rank: int | None = None, seed: int = 0):
        super().__init__(weights, num_samples, seed=seed)
        if num_replicas is None or rank is None:
            import torch.distributed as dist

            if not (dist.is_available() and dist.is_initialized()):
                raise ValueError("pass num_replicas= and rank=, or initialise torch.distributed first")
            num_replicas = dist.get_world_size() if num_replicas is None else num_replicas
            rank = dist.get_rank() if rank is None else rank
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank must be in [0, {num_replicas - 1}], got {rank}")
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.total = int(math.ceil(self.num_samples / self.num_replicas) * self.num_replicas)

    def __iter__(self):
        return iter(self._draw(self.total)[self.rank :: self.num_replicas].tolist())

    def __len__(self) -> int:
        return self.total // self.num_replicas
