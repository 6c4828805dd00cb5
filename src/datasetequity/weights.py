"""Per-sample loss weights from likelihoods.

The numpy side of the weighting: plain functions of arrays, no torch import. A torch
tensor passed in is handled with its own operations, so its dtype and device are kept.
"""

from __future__ import annotations

import numpy as np

from ._validation import check_nonnegative, check_probability_array
from .options import Option

__all__ = ["DEFAULT_ETA", "DEFAULT_GAMMA", "EASIEST_ETA", "PAPER_ETA", "PAPER_GAMMA", "TAIL_BELOW", "TAIL_SHARE", "TAIL_SHARE_OPTION", "WEIGHT_OPTIONS", "check_gfl_parameters",
           "eta_for_tail_share", "generalized_focal_weight", "tail_share",
           "weight_bounds"]

# The defaults (docs/method.md#defaults): eta = 0.1 lets the rarest sample weigh up to (0.1 + 1) / 0.1
# = 11 times the commonest (benchmarks/results/equity.md; the paper's eta = 1 allows 2). gamma = 8 for
# the calibrated likelihood, whose values count look-alikes and put 11-15% of ordinary images below
# 0.5: a steep curve keeps their weight near the commonest's and gives it to the rarest
# (benchmarks/results/weight_strength_gfl.md: 4 of 5 training tasks meet the bar, gamma 2: 2 of 5).
DEFAULT_ETA = 0.1
DEFAULT_GAMMA = 8.0
# The paper's values (``--defaults paper``, ``DatasetEquity.from_preset("paper")``).
PAPER_ETA = 1.0
PAPER_GAMMA = 5.0

# The weight's options, for every command that makes weights ({what}: which weight they set).
WEIGHT_OPTIONS = (
    Option("eta", DEFAULT_ETA, "float", "GFL η of {what}: the floor, W >= η/(η+1); 0 gives the focal form", parse=float,
           check=lambda value: check_nonnegative(value, "eta")),
    Option("gamma", DEFAULT_GAMMA, "float", "GFL γ of {what}: larger weighs common samples down harder", parse=float,
           check=lambda value: check_nonnegative(value, "gamma")),
)
TAIL_SHARE_OPTION = Option(
    "tail_share", None, "float", "lower η (from --eta, never below 0.01) until the samples with L < 0.5 hold this share of the "
    "total weight; stronger rare weights at a cost in common accuracy (benchmarks/results/weight_strength.md); prints the η "
    "to pass to score and export", parse=float, metavar="S", default_text="the η given")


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
    gamma : float, default=8.0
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


# The data-chosen eta (docs/method.md#weight-strength): the tail is the samples whose likelihood
# is below TAIL_BELOW; eta is lowered from DEFAULT_ETA until the tail holds TAIL_SHARE of the
# total weight, never below EASIEST_ETA (the rarest sample then weighs at most 101 times the commonest).
TAIL_BELOW = 0.5
TAIL_SHARE = 0.25
EASIEST_ETA = 0.01


def tail_share(p, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, below: float = TAIL_BELOW) -> float:
    """Share of the total Generalized Focal Loss weight that the samples with ``p < below`` hold.

    A ranking is not a weight: this says how much of the training signal the samples a
    likelihood calls rare receive (0 when none is below ``below``).

    Examples
    --------
    >>> round(tail_share([0.1, 0.9, 0.95, 1.0], eta=0.1, gamma=2.0), 3)
    0.744
    """
    array = np.asarray(p, dtype=np.float64).ravel()
    check_probability_array(array, "p")
    weight = generalized_focal_weight(array, eta=eta, gamma=gamma)
    total = float(weight.sum())
    return float(weight[array < below].sum() / total) if total > 0 else 0.0


def eta_for_tail_share(p, share: float = TAIL_SHARE, *, gamma: float = DEFAULT_GAMMA, below: float = TAIL_BELOW,
                       eta_max: float = DEFAULT_ETA, eta_min: float = EASIEST_ETA) -> float:
    r"""The η at which the samples with likelihood below ``below`` hold ``share`` of the total weight.

    With :math:`a_i = (1 - p_i)^\gamma`, :math:`T` the tail ``p < below`` and :math:`n` the
    number of samples, the tail's share of :math:`\sum_i W(p_i, \eta, \gamma)` is
    :math:`(|T|\eta + \sum_T a_i) / (n\eta + \sum a_i)`, which falls as η grows; so

    .. math:: \eta = \frac{\sum_T a_i - s \sum_i a_i}{s\,n - |T|}

    clipped to ``[eta_min, eta_max]``. A dataset with no tail, or whose tail already holds
    ``share`` at ``eta_max``, keeps ``eta_max`` (the weights are never made flatter than
    that); one whose tail cannot reach ``share`` even at η = 0 gets ``eta_min``, which bounds
    the rarest sample's weight to ``(eta_min + 1) / eta_min`` times the commonest's.

    Parameters
    ----------
    p : array-like of shape (n_samples,)
        Every sample's likelihood, in [0, 1] (the whole training set: η is a property of
        the set, and one η serves every sample, also those scored later).
    share : float, default=0.25
        The tail's target share of the total weight, in (0, 1).
    gamma : float, default=8.0
    below : float, default=0.5
        A sample is in the tail when its likelihood is below this.
    eta_max, eta_min : float, default=0.1, 0.01

    Returns
    -------
    eta : float

    Examples
    --------
    >>> p = [0.2] * 2 + [0.95] * 98
    >>> eta = eta_for_tail_share(p, 0.25)
    >>> round(eta, 4), round(tail_share(p, eta), 3)
    (0.0109, 0.25)
    >>> eta_for_tail_share([0.9, 1.0, 0.97])  # no tail: the weights stay as flat as eta_max makes them
    0.1
    """
    array = np.asarray(p, dtype=np.float64).ravel()
    check_probability_array(array, "p")
    share = float(share)
    if not 0 < share < 1:
        raise ValueError(f"share must be in (0, 1), got {share!r}")
    gamma = check_nonnegative(gamma, "gamma")
    eta_max, eta_min = check_nonnegative(eta_max, "eta_max"), check_nonnegative(eta_min, "eta_min")
    if eta_min > eta_max:
        raise ValueError(f"eta_min must not exceed eta_max, got {eta_min!r} > {eta_max!r}")
    tail = array < float(below)
    n, n_tail = array.size, int(tail.sum())
    if n_tail == 0 or share * n <= n_tail:  # nothing to rebalance, or the tail already holds its head count's share
        return eta_max
    a = (1.0 - array) ** gamma
    eta = (float(a[tail].sum()) - share * float(a.sum())) / (share * n - n_tail)
    return float(min(eta_max, max(eta_min, eta)))
