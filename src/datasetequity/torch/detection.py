"""Detection helpers: per-image weights for per-box, per-anchor and per-query losses, and each
box's own weight from an object bank (``analyze --unit object``)."""

from __future__ import annotations

import torch

from ..weights import DEFAULT_ETA, DEFAULT_GAMMA
from .losses import weighted_reduce

__all__ = ["box_weights", "broadcast_to_instances", "weight_box_loss", "weight_instance_loss", "weight_loss_dict"]

_MISSING = object()


def box_weights(bank, box_ids, *, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, column: str = "likelihood",
                default=_MISSING, device=None) -> torch.Tensor:
    """Each box's own GFL weight, from an object bank, as a float32 tensor (M,).

    ``box_ids`` are the object ids the bank is keyed by (KITTI ``"<frame>:<line>"``, the COCO
    annotation id, ...), one per ground-truth box of the batch, in the order of the per-box
    losses. ``column`` is ``"likelihood"`` (among all objects) or ``"likelihood_in_class"``
    (among the box's class). An id not in the bank (a box refused as too small, see
    ``errors.csv``) raises KeyError naming it, unless ``default`` (a likelihood; 1.0 gives the
    lowest weight) is given.
    """
    ids = [str(i) for i in box_ids]
    weights = bank.weights(ids, eta=eta, gamma=gamma, column=column) if default is _MISSING else \
        bank.weights(ids, eta=eta, gamma=gamma, column=column, default=default)
    return torch.as_tensor(weights, dtype=torch.float32, device=device)


def weight_box_loss(loss: torch.Tensor, weights: torch.Tensor, reduction: str = "mean",
                    normalizer: float | torch.Tensor | None = None) -> torch.Tensor:
    """Weight a per-box loss (M,) or (M, ...) (a head's classification or box-regression term
    on its matched ground-truth boxes) by each box's own weight (M,) and reduce.

    ``normalizer`` replaces the element count of ``"mean"``, as in :func:`weight_instance_loss`
    (a head that divides by its number of positive boxes keeps that divisor).
    """
    if normalizer is None:
        return weighted_reduce(loss, weights, reduction)
    return weighted_reduce(loss, weights, "sum") / _checked_normalizer(normalizer)


def _checked_normalizer(normalizer):
    """A divisor > 0 and finite: a head with no positive box in the batch would divide by 0 (a
    NaN or inf loss); clamp its count to at least 1, as mmdetection's ``avg_factor`` is."""
    value = float(normalizer.detach().sum()) if torch.is_tensor(normalizer) and normalizer.numel() == 1 else normalizer
    if torch.is_tensor(value) or isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and value < float("inf")):
        raise ValueError(f"normalizer must be one finite number > 0, got {normalizer!r}; with no positive box in the batch, "
                         "pass max(count, 1)")
    return normalizer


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
    return weighted_reduce(loss, weights, "sum") / _checked_normalizer(normalizer)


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
