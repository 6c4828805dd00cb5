"""Per-sample loss weights from likelihoods.

The numpy side of the weighting: plain functions of arrays, no torch import. A torch
tensor passed in is handled with its own operations, so its dtype and device are kept.
"""

from __future__ import annotations

import numpy as np

from ._validation import check_nonnegative, check_probability_array

__all__ = ["DEFAULT_ETA", "DEFAULT_GAMMA", "PAPER_ETA", "PAPER_GAMMA", "check_gfl_parameters", "generalized_focal_weight",
           "weight_bounds"]

# The defaults, chosen by benchmarks/results/equity.md (docs/method.md#defaults): eta = 0.1 lets the
# rarest sample weigh up to (0.1 + 1) / 0.1 = 11 times the commonest; the paper's eta = 1 allows 2.
DEFAULT_ETA = 0.1
DEFAULT_GAMMA = 2.0
# The paper's values (``--preset paper``).
PAPER_ETA = 1.0
PAPER_GAMMA = 5.0


def _is_torch_tensor(x) -> bool:
    return type(x).__module__.startswith("torch") and hasattr(x, "detach")


def check_gfl_parameters(eta, gamma) -> tuple[float, float]:
    """``(eta, gamma)`` as floats, or a ValueError/TypeError naming the bad one: call it
    before expensive work that ends in weights."""
    return check_nonnegative(eta, "eta"), check_nonnegative(gamma, "gamma")


def generalized_focal_weight(p, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA):
    r"""Generalized Focal Loss weight of the DatasetEquity paper (eq. 4).

    .. math:: W(p, \eta, \gamma) = \frac{\eta + (1 - p)^\gamma}{\eta + 1}

    Parameters
    ----------
    p : float, array-like or torch.Tensor
        Likelihood of each sample's appearance, in [0, 1]; 1 means the sample belongs to
        the most common appearance cluster, values near 0 mean a rare appearance.
    eta : float, default=0.1
        Floor of the weight, >= 0. The weight never falls below ``eta / (eta + 1)``;
        ``eta = 0`` gives the focal form ``(1 - p) ** gamma``. The paper used 1.0.
    gamma : float, default=2.0
        Focusing exponent, >= 0. Larger values down-weight common samples harder;
        ``gamma = 0`` gives weight 1 everywhere. The paper used 5.0.

    Returns
    -------
    weight : float, numpy.ndarray or torch.Tensor
        Same type and shape as ``p`` (a Python float for a scalar input; a tensor keeps
        its dtype and device). Values lie in ``[eta / (eta + 1), 1]`` and do not increase
        with ``p``: 1 means full weight (rarest), the floor means the most common.

    Examples
    --------
    >>> generalized_focal_weight(0.0, eta=1.0, gamma=5.0)
    1.0
    >>> generalized_focal_weight(1.0, eta=1.0, gamma=5.0)
    0.5
    >>> generalized_focal_weight([0.5], eta=0.0, gamma=2.0)
    array([0.25])
    """
    eta = check_nonnegative(eta, "eta")
    gamma = check_nonnegative(gamma, "gamma")
    if _is_torch_tensor(p):
        if p.is_complex() or not p.is_floating_point():
            p = p.float()
        bad = ~((p >= 0) & (p <= 1))
        if bool(bad.any()):
            first = int(bad.flatten().nonzero()[0])
            raise ValueError(f"p must be in [0, 1], got {float(p.flatten()[first])!r} for index {first}")
        return (eta + (1 - p) ** gamma) / (eta + 1)
    scalar = np.ndim(p) == 0
    array = np.asarray(p, dtype=np.float64)
    check_probability_array(array, "p")
    weight = (eta + (1.0 - array) ** gamma) / (eta + 1.0)
    return float(weight) if scalar else weight


def weight_bounds(eta: float) -> tuple[float, float]:
    """Return ``(lowest, highest)`` weight that :func:`generalized_focal_weight` can give.

    Examples
    --------
    >>> weight_bounds(1.0)
    (0.5, 1.0)
    """
    eta = check_nonnegative(eta, "eta")
    return eta / (eta + 1.0), 1.0
