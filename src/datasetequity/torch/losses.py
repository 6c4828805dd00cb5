"""Per-sample loss weighting: every sample's loss times its own Generalized Focal Loss weight."""

from __future__ import annotations

import torch
from torch import nn

from .._validation import check_nonnegative
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight

__all__ = ["EquityWeightedLoss", "weighted_reduce"]

_REDUCTIONS = ("mean", "sum", "weighted_mean", "none")


def _per_sample_weights(weights: torch.Tensor, loss: torch.Tensor) -> torch.Tensor:
    if weights.ndim != 1 or weights.shape[0] != loss.shape[0]:
        raise ValueError(f"Expected one weight per sample, shape ({loss.shape[0]},), got {tuple(weights.shape)}")
    bad = ~(torch.isfinite(weights) & (weights >= 0))  # a NaN weight would make the whole batch's loss NaN
    if bool(bad.any()):
        where = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"weights must be finite numbers >= 0, got {float(weights[where])!r} for sample {where} of the batch")
    # (N,) -> (N, 1, ..., 1) so a per-pixel or per-box loss of shape (N, ...) is weighted per sample.
    return weights.to(device=loss.device, dtype=loss.dtype).reshape(-1, *([1] * (loss.ndim - 1)))


def weighted_reduce(loss: torch.Tensor, weights: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Multiply each sample's loss by its weight and reduce.

    Parameters
    ----------
    loss : Tensor of shape (N,) or (N, ...)
        Unreduced loss; the first dimension is the sample.
    weights : Tensor of shape (N,)
    reduction : {"mean", "sum", "weighted_mean", "none"}, default="mean"
        ``"mean"``: mean of ``w_i * l_i`` over all elements, as the paper applies the
        weight. ``"weighted_mean"``: ``sum(w_i * l_i) / sum(w_i)`` (per element), which
        keeps the loss scale whatever the batch's weights. ``"sum"``, ``"none"``.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    w = _per_sample_weights(weights, loss)
    weighted = loss * w
    if reduction == "none":
        return weighted
    if reduction == "sum":
        return weighted.sum()
    if reduction == "mean":
        return weighted.mean()
    return weighted.sum() / (w.expand_as(loss).sum()).clamp_min(torch.finfo(loss.dtype).tiny)


class EquityWeightedLoss(nn.Module):
    """Wrap a criterion so each sample's loss is multiplied by its equity weight.

    Parameters
    ----------
    criterion : nn.Module or callable
        Must return an unreduced, per-sample loss (``reduction="none"``); a module with
        another ``reduction`` is refused, since its batch mean cannot be re-weighted.
    bank : LikelihoodBank, optional
        Where weights come from when ``forward`` gets ``sample_ids``.
    eta, gamma : float, default=0.1, 8.0 (the paper: 1.0, 5.0)
        Generalized Focal Loss parameters (paper eq. 4).
    reduction : {"mean", "sum", "weighted_mean", "none"}, default="mean"
        See :func:`weighted_reduce`. ``"mean"`` with ``normalize=False`` reproduces the
        paper exactly.
    normalize : bool, default=False
        Divide every weight by the mean weight over the whole bank, so the average weight
        over the training set is 1 and the learning rate keeps its meaning (the
        paper's weights lie in [eta/(eta+1), 1] and shrink the loss).
    default_likelihood : float, optional
        Likelihood for ids missing from the bank; without it a missing id raises
        KeyError (as the authors' code used 1.0 for samples outside the bank, pass 1.0
        to reproduce that).

    Examples
    --------
    >>> import torch
    >>> loss = EquityWeightedLoss(torch.nn.CrossEntropyLoss(reduction="none"))
    >>> logits, target = torch.zeros(2, 3), torch.tensor([0, 1])
    >>> round(float(loss(logits, target, weights=torch.tensor([1.0, 0.5]))), 4)
    0.824
    """

    def __init__(self, criterion, bank=None, *, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, reduction: str = "mean",
                 normalize: bool = False, default_likelihood: float | None = None):
        super().__init__()
        if getattr(criterion, "reduction", "none") != "none":
            raise ValueError(
                f"criterion must return per-sample losses (reduction='none'), got reduction={criterion.reduction!r}; "
                f"build it as {type(criterion).__name__}(reduction='none')"
            )
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        check_nonnegative(eta, "eta"), check_nonnegative(gamma, "gamma")
        self.criterion, self.bank = criterion, bank
        self.eta, self.gamma, self.reduction = eta, gamma, reduction
        self.default_likelihood = default_likelihood
        self.scale = 1.0
        if normalize:
            if bank is None:
                raise ValueError("normalize=True needs the bank, to know the mean weight over the training set")
            all_weights = bank.weights(bank.sample_ids, eta=eta, gamma=gamma)
            self.scale = float(1.0 / all_weights.mean())

    def weights_for(self, sample_ids) -> torch.Tensor:
        """Weights (float32 tensor) of ``sample_ids`` from the bank, normalisation applied."""
        if self.bank is None:
            raise ValueError("pass weights= or build the loss with a bank to look sample ids up")
        kwargs = {} if self.default_likelihood is None else {"default": self.default_likelihood}
        weights = self.bank.weights(list(sample_ids), eta=self.eta, gamma=self.gamma, **kwargs)
        return torch.as_tensor(weights * self.scale, dtype=torch.float32)

    def forward(self, *inputs, sample_ids=None, weights=None, likelihood=None):
        """Loss of ``criterion(*inputs)`` weighted per sample.

        Give exactly one of ``sample_ids`` (looked up in the bank), ``weights`` (used
        as they are, times the normalisation) or ``likelihood`` (turned into weights).
        """
        given = sum(x is not None for x in (sample_ids, weights, likelihood))
        if given != 1:
            raise ValueError("pass exactly one of sample_ids=, weights= or likelihood=")
        loss = self.criterion(*inputs)
        if sample_ids is not None:
            w = self.weights_for(sample_ids)
        elif likelihood is not None:
            w = generalized_focal_weight(torch.as_tensor(likelihood, dtype=torch.float32), eta=self.eta, gamma=self.gamma) * self.scale
        else:
            w = torch.as_tensor(weights) * self.scale
        return weighted_reduce(loss, w, self.reduction)

    def extra_repr(self) -> str:
        return f"eta={self.eta}, gamma={self.gamma}, reduction={self.reduction!r}, scale={self.scale:.4g}"
