"""Calibrating likelihood terms against each other, and their values against a count.

The default likelihood reads three terms that each find some rare kinds: the multi-scale density
and mutual-neighbour groups (``multiscale_groups``), the local outlier factor (``lof``) and the
distance to most of the data (``global``). Their raw values are on different scales, so the lower
of them lets each term's tail of ordinary images crowd out the kinds only another term finds. Here
each term becomes its empirical tail probability among the reference samples (the same scale for
all: the share of references at least as rare by that term), the lowest of those ranks the
samples, and an isotonic map from that rank to the samples' ``frequency`` (how many samples lie
within the typical radius of it, against the typical sample's count) gives the values a count's
meaning. docs/method.md has the measurements behind each choice.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TIE_BREAK", "calibrated_likelihood", "tail_probability"]

# The share of the rank mixed into the calibrated value, so that samples the isotonic map puts on
# one step keep the rank's order (the value moves by at most this much).
TIE_BREAK = 0.01


def tail_probability(values: np.ndarray, reference_values: np.ndarray) -> np.ndarray:
    """The share of ``reference_values`` at or below each of ``values`` (in (0, 1] for a value of
    the references): how rare a sample is by one term, on the same scale for every term.

    >>> tail_probability(np.array([0.2, 1.0, 0.5]), np.array([0.2, 0.5, 1.0, 1.0])).tolist()
    [0.25, 1.0, 0.5]
    """
    ordered = np.sort(np.asarray(reference_values, dtype=np.float64))
    return np.searchsorted(ordered, np.asarray(values, dtype=np.float64), side="right") / len(ordered)


def calibrated_likelihood(terms: dict, reference_terms: dict, discounts: dict, reference_frequency: np.ndarray,
                          tie_break: float = TIE_BREAK) -> tuple[np.ndarray, dict]:
    r"""The calibrated likelihood of samples, from their terms' likelihoods, in (0, 1]; 1 = typical.

    ``terms``: each term's likelihood of the samples; ``reference_terms``: the same for the reference
    samples, against which the tail probabilities are taken and the map fitted; ``discounts``: a
    factor a term's tail probability is multiplied by (a term whose tail holds more ordinary images,
    counted as less telling); ``reference_frequency``: the references' frequency likelihood.

    .. math:: s_i = \min_t \min(1, c_t\, P_t(i)), \qquad
              L_i = \frac{(1 - \epsilon)\, g(s_i) + \epsilon\, r_i}{\max_{j \in R} [(1 - \epsilon)\, g(s_j) + \epsilon\, r_j]}

    with ``P_t`` the tail probability (:func:`tail_probability`), ``g`` the non-decreasing map from
    ``s`` to the references' frequency fitted by isotonic regression, ``\epsilon`` the tie break and
    ``r_i`` ``s_i`` with its ties broken by the next-rarest term, then the next. ``L`` then orders the
    samples as ``r`` does, and its value is the mean frequency of the
    references ranked alike, against that of the references ranked most typical (so the most
    common appearance has 1, as in the paper's |C_i| / max |C|): ``L = 0.3`` reads "samples this
    unusual have about 30% as many look-alikes as the most typical ones". Returns L and what was used.
    """
    from sklearn.isotonic import IsotonicRegression

    m = len(next(iter(reference_terms.values())))

    def tails(values: dict) -> np.ndarray:
        """Each sample's discounted tail probabilities, rarest first (terms x samples)."""
        return np.sort([np.minimum(1.0, discounts.get(name, 1.0) * tail_probability(values[name], reference_terms[name]))
                        for name in reference_terms], axis=0)

    def rank(sorted_tails: np.ndarray) -> np.ndarray:
        """The lowest tail probability, ties broken by the next-lowest, then the next: distinct
        lowest values differ by at least 1/(2m) (multiples of 1/m, times discounts in halves), so
        the later terms, weighted by powers of 1/(4m), never reorder them."""
        return sum(row * (4.0 * m) ** -j for j, row in enumerate(sorted_tails))

    reference_tails, sample_tails = tails(reference_terms), tails(terms)
    mapping = IsotonicRegression(y_min=0.0, y_max=1.0, increasing=True, out_of_bounds="clip")
    mapping.fit(reference_tails[0], np.asarray(reference_frequency, dtype=np.float64))

    def value(sorted_tails: np.ndarray) -> np.ndarray:
        return (1.0 - tie_break) * mapping.predict(sorted_tails[0]) + tie_break * np.minimum(1.0, rank(sorted_tails))

    most_typical = float(value(reference_tails).max())
    likelihood = np.clip(value(sample_tails) / most_typical, np.finfo(float).tiny, 1.0)
    return likelihood, {"terms": list(reference_terms), "discounts": dict(discounts), "tie_break": tie_break,
                        "calibration_samples": int(m), "most_typical_frequency": most_typical}
