"""Detection helpers: per-image weights for per-box, per-anchor and per-query losses."""

from __future__ import annotations

import torch

from .losses import weighted_reduce

__all__ = ["broadcast_to_instances", "weight_instance_loss", "weight_loss_dict"]


def broadcast_to_instances(image_weights: torch.Tensor, batch_index: torch.Tensor) -> torch.Tensor:
    """Weight of each box/anchor/query: the weight of the image it belongs to.

    Parameters
    ----------
    image_weights : Tensor (B,)
    batch_index : Tensor of int (M,)
        Image index of each of the M instances (as in ``torchvision.ops.roi_align`` boxes
        or a flattened ``(B, Q)`` query layout via ``arange(B).repeat_interleave(Q)``).
    """
    batch_index = torch.as_tensor(batch_index, device=image_weights.device).long()
    if batch_index.numel() and (batch_index.min() < 0 or batch_index.max() >= image_weights.shape[0]):
        raise ValueError(
            f"batch_index must lie in [0, {image_weights.shape[0] - 1}], got values in "
            f"[{int(batch_index.min())}, {int(batch_index.max())}]"
        )
    return image_weights[batch_index]


def weight_instance_loss(loss: torch.Tensor, image_weights: torch.Tensor, batch_index: torch.Tensor,
                         reduction: str = "mean", normalizer: float | torch.Tensor | None = None) -> torch.Tensor:
    """Weight a per-instance loss (M,) or (M, ...) by its image's weight and reduce.

    ``normalizer`` replaces the element count of ``"mean"`` (detection heads often divide
    by the number of positive boxes, and that divisor should stay what it was).
    """
    weights = broadcast_to_instances(image_weights, batch_index)
    if normalizer is None:
        return weighted_reduce(loss, weights, reduction)
    return weighted_reduce(loss, weights, "sum") / normalizer


def weight_loss_dict(loss_dict: dict, image_weights: torch.Tensor, reduction: str = "mean") -> dict:
    """Weight a ``loss_dict`` whose values are per-image losses of shape (B,) or (B, ...).

    A value that is already a scalar cannot be weighted per image; it raises a
    ValueError naming the key rather than silently weighting the whole batch by one
    number (the DD3D fork's mistake: the first image's weight for the whole batch).
    """
    out = {}
    for key, value in loss_dict.items():
        if not torch.is_tensor(value) or value.ndim == 0:
            raise ValueError(
                f"loss {key!r} is already reduced to a scalar; compute it with reduction='none' "
                "so each image's loss can take its own weight"
            )
        out[key] = weighted_reduce(value, image_weights, reduction)
    return out
