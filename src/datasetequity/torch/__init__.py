"""PyTorch adapters: weighted losses, dataset wrapper and collate, samplers, detection helpers.

Only this subpackage imports torch; it converts between the numpy core and tensors.
"""

from .data import EquityDataset, batch_weights, equity_collate
from .detection import box_weights, broadcast_to_instances, weight_box_loss, weight_instance_loss, weight_loss_dict
from .losses import EquityWeightedLoss, weighted_reduce
from .samplers import DistributedEquitySampler, EquitySampler

__all__ = [
    "DistributedEquitySampler",
    "EquityDataset",
    "EquitySampler",
    "EquityWeightedLoss",
    "batch_weights",
    "box_weights",
    "broadcast_to_instances",
    "equity_collate",
    "weight_box_loss",
    "weight_instance_loss",
    "weight_loss_dict",
    "weighted_reduce",
]
