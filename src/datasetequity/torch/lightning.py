"""Lightning integration (extra ``datasetequity[lightning]``).

The weighting itself needs nothing from Lightning: use :class:`EquityWeightedLoss` in
``training_step`` (docs/recipes/lightning.md). This module adds a callback that logs the
equity weights a training batch carried, so a run shows that weighting is on and how
strong it is.
"""

from __future__ import annotations

import torch

from .._optional import require
from .data import WEIGHT_KEY, batch_weights

__all__ = ["EquityWeightMonitor"]


def _monitor_class():
    """The callback class, built on first use: importing this module needs no Lightning (the
    package's doctests collect without the extra); using the callback without it raises the
    ImportError that names the extra."""
    pl = require("lightning.pytorch", "lightning", alternatives=("pytorch_lightning",))

    class EquityWeightMonitor(pl.Callback):
        """Log ``equity/weight_mean``, ``_min`` and ``_max`` of every training batch.

        Batches must carry ``sample_weight`` (from :class:`EquityDataset` with
        :func:`equity_collate`); a batch without it raises, since silently training
        unweighted is the failure this callback exists to catch.
        """

        def __init__(self, key: str = WEIGHT_KEY):
            super().__init__()
            self.key = key
            self.seen = 0

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            try:
                weights = batch_weights(batch, self.key) if isinstance(batch, (dict, list)) else batch[-1]
            except (KeyError, ValueError):
                raise ValueError(f"training batch {batch_idx} carries no {self.key!r}; wrap the dataset in EquityDataset") from None
            weights = torch.as_tensor(weights, dtype=torch.float32)
            self.seen += int(weights.numel())
            size = int(weights.numel())
            pl_module.log("equity/weight_mean", weights.mean(), on_step=True, on_epoch=True, batch_size=size)
            pl_module.log("equity/weight_min", weights.min(), on_step=False, on_epoch=True, reduce_fx="min", batch_size=size)
            pl_module.log("equity/weight_max", weights.max(), on_step=False, on_epoch=True, reduce_fx="max", batch_size=size)

    EquityWeightMonitor.__qualname__ = "EquityWeightMonitor"
    return EquityWeightMonitor


def __getattr__(name: str):
    if name == "EquityWeightMonitor":
        monitor = _monitor_class()
        globals()[name] = monitor
        return monitor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
