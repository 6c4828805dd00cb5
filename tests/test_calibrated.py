"""The calibrated likelihood (the default) and its terms: lof against scikit-learn's
LocalOutlierFactor, global and frequency against brute force, the calibration's order and scale,
and what it finds on real digits."""

import numpy as np
import pytest
from sklearn.datasets import load_digits
from sklearn.metrics import roc_auc_score
from sklearn.neighbors import LocalOutlierFactor, NearestNeighbors

from datasetequity import DatasetEquity
from datasetequity.calibration import calibrated_likelihood, tail_probability
from datasetequity.likelihood_estimators import ESTIMATORS, neighbourhood_likelihoods
from datasetequity.fit_options import OPTIONS_BY_NAME
from datasetequity.likelihood import FREQUENCY_SHARES
from datasetequity.projection import pca


@pytest.fixture(scope="module")
def digits_space():
    """scikit-learn's digits with 10% inverted (16 - x), in the PCA-50 space analyze measures in."""
    X, _ = load_digits(return_X_y=True)
    rare = np.random.default_rng(0).random(len(X)) < 0.10
    X = np.where(rare[:, None], 16.0 - X, X).astype(np.float32)
    return pca(X, 50), rare


def test_the_default_is_calibrated_and_paper_is_untouched():
    from datasetequity.presets import PRESETS

    assert OPTIONS_BY_NAME["likelihood"].default == "calibrated" and PRESETS["tuned"]["likelihood"] == "calibrated"
    assert PRESETS["paper"]["likelihood"] == "cluster"


def test_lof_is_scikit_learns_local_outlier_factor(digits_space):
    space, _ = digits_space
    found = neighbourhood_likelihoods(space, backend="sklearn").lof
    factor = -LocalOutlierFactor(n_neighbors=10).fit(space).negative_outlier_factor_
    np.testing.assert_allclose(found, np.minimum(1.0, 1.0 / factor), rtol=1e-4)


def test_lof_against_a_reference_subset_is_scikit_learns_novelty_score(digits_space):
    """Past reference_size, the references' LOF is scikit-learn's fit on them, and every other
    sample's is its novelty score against them."""
    space, _ = digits_space
    fitted = neighbourhood_likelihoods(space, reference_size=600, seed=2, backend="sklearn")
    reference = np.sort(np.random.default_rng(2).choice(len(space), size=600, replace=False))
    others = np.setdiff1d(np.arange(len(space)), reference)
    lof = LocalOutlierFactor(n_neighbors=10, novelty=True).fit(space[reference])
    np.testing.assert_allclose(fitted.lof[reference], np.minimum(1.0, 1.0 / -lof.negative_outlier_factor_), rtol=1e-4)
    np.testing.assert_allclose(fitted.lof[others], np.minimum(1.0, 1.0 / -lof.score_samples(space[others])), rtol=1e-4)


def test_global_and_frequency_are_their_formulas_by_brute_force(digits_space):
    space, _ = digits_space
    n = len(space)
    found = neighbourhood_likelihoods(space, backend="sklearn")
    distances, _ = NearestNeighbors(n_neighbors=n).fit(space).kneighbors(space)
    distances = distances[:, 1:]  # itself left out
    k = round(0.15 * n)
    d_k = distances[:, k - 1]
    np.testing.assert_allclose(found.values["global"], np.minimum(1.0, np.median(d_k) / (0.7 * d_k)), rtol=1e-4)
    per_scale, typical = [], []
    for share in FREQUENCY_SHARES:  # at each scale: the samples within the median distance to the share-th neighbour
        count = (distances <= np.median(distances[:, round(share * n) - 1])).sum(axis=1)
        per_scale.append(np.minimum(1.0, (1 + count) / (1 + np.median(count))))
        typical.append(np.median(count))
    expected = np.min(per_scale, axis=0)  # the lowest over the scales
    # float32 round-off at a radius moves a few counts (or the median count) by one, never more
    one_count = 1 / (1 + min(typical))
    assert np.mean(np.abs(found.frequency - expected) > one_count) < 0.01
    np.testing.assert_allclose(found.frequency, expected, atol=2 * one_count)
    assert found.params["frequency"]["shares"] == list(FREQUENCY_SHARES)


def test_calibrated_orders_as_the_lowest_tail_probability_and_reads_as_a_frequency(digits_space):
    space, rare = digits_space
    found = neighbourhood_likelihoods(space, backend="sklearn")
    terms = {"multiscale_groups": found.multiscale_groups, "global": found.values["global"], "lof": found.lof}
    tails = np.sort([tail_probability(terms["multiscale_groups"], terms["multiscale_groups"]),
                     tail_probability(terms["global"], terms["global"]),
                     np.minimum(1.0, 2.0 * tail_probability(terms["lof"], terms["lof"]))], axis=0)
    lowest = tails[0]
    L = found.calibrated
    # The order of the lowest tail probability, its ties broken by the next-lowest, then the next:
    # L is non-decreasing along it and strictly increasing wherever the lowest changes.
    order = np.lexsort(tails[::-1])
    assert (np.diff(L[order]) >= -1e-12).all() and (np.diff(L[order])[np.diff(lowest[order]) > 0] > 0).all()
    assert ((L > 0) & (L <= 1)).all() and L.max() == 1.0
    # Ties of the lowest tail probability go to the next-lowest term: fewer ties than the lowest alone has.
    assert len(np.unique(L)) > len(np.unique(lowest))
    # Its values are the frequency of samples ranked alike: their means agree over the rank's deciles.
    for part in np.array_split(order, 10):
        assert abs(L[part].mean() - found.frequency[part].mean() / found.params["calibrated"]["most_typical_frequency"]) < 0.06
    # What it finds: the inverted tenth, below half as common, and few of the others.
    assert roc_auc_score(rare, 1 - L) > 0.95
    assert np.mean(L[rare] < 0.5) > 0.85 and np.mean(L[~rare] < 0.5) < 0.1  # measured 0.905 and 0.06
    assert found.params["calibrated"]["terms"] == ["multiscale_groups", "global", "lof"]


def test_new_samples_get_what_they_would_have_got_as_fitted_ones(digits_space):
    """A fitted sample outside the reference subset is measured exactly as a new one."""
    space, _ = digits_space
    fitted = neighbourhood_likelihoods(space, reference_size=600, seed=2, backend="sklearn")
    reference = np.sort(np.random.default_rng(2).choice(len(space), size=600, replace=False))
    others = np.setdiff1d(np.arange(len(space)), reference)[:200]
    new = neighbourhood_likelihoods(space, reference_size=600, seed=2, backend="sklearn", queries=space[others])
    for name in ("lof", "global", "frequency", "multiscale_groups", "calibrated"):
        np.testing.assert_allclose(getattr(new, name), getattr(fitted, name)[others], rtol=1e-6, err_msg=name)


def test_ties_of_the_rarest_term_go_to_the_next_rarest():
    """Two samples equally rare by their rarest term: the one rarer by its next term ranks rarer,
    and the order of distinct rarest values is never changed by the others."""
    a = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    b = np.array([0.2, 0.1, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])  # samples 0 and 1: lowest tail 1/8 each
    c = np.array([0.9, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])  # sample 1 is rarest by a third term too
    L, _ = calibrated_likelihood({"a": a, "b": b, "c": c}, {"a": a, "b": b, "c": c}, {}, np.ones(8))
    assert L[1] < L[0] < L[2:].min()


def test_calibration_refuses_nothing_and_handles_one_value_everywhere():
    """All samples alike: every tail probability is 1 and the calibrated likelihood is 1."""
    same = np.ones(50)
    L, used = calibrated_likelihood({"a": same}, {"a": same}, {}, same)
    assert (L == 1.0).all() and used["calibration_samples"] == 50


def test_the_bank_keeps_every_terms_column_and_says_what_it_means(digits_space):
    space, _ = digits_space
    model = DatasetEquity(clusters="skip", seed=0).fit(space, sample_ids=[str(i) for i in range(len(space))])
    for name in ("lof", "global", "frequency", "calibrated", "multiscale_groups"):
        assert name in model.likelihoods_ and name in ESTIMATORS
    np.testing.assert_array_equal(model.likelihood_, model.likelihoods_["calibrated"])
    frame = model.to_bank().to_pandas()
    assert {"likelihood_lof", "likelihood_global", "likelihood_frequency", "likelihood_calibrated"} <= set(frame.columns)
    assert "look like this one" in model.to_bank().meta["likelihood_meaning"]["meaning"]


def test_new_samples_are_refused_when_the_bank_was_measured_with_other_settings(digits_space):
    """A bank fitted by a release whose frequency read other scales: new images would be measured
    on another scale than its samples, so place() refuses and says how to rebuild it. The record a
    release before the multi-scale frequency wrote (one share, one k) reads as the same settings."""
    import copy

    space, _ = digits_space
    model = DatasetEquity(clusters="skip", seed=0).fit(space[:600])
    recorded = model.params_["likelihood_estimators"]
    older = copy.deepcopy(recorded)
    shares = recorded["frequency"]["shares"]
    if len(shares) == 1:  # a one-scale record as the earlier release spelled it: accepted
        older["frequency"] = {**older["frequency"], "share": shares[0], "k": recorded["frequency"]["k"][0]}
        del older["frequency"]["shares"]
        model.params_["likelihood_estimators"] = older
        assert len(model.place(space[600:620])) == 20
    model.params_["likelihood_estimators"] = {**copy.deepcopy(recorded),
                                              "frequency": {**recorded["frequency"], "shares": [0.5], "k": [300]}}
    with pytest.raises(ValueError, match="frequency likelihood was measured with .*Run analyze"):
        model.place(space[600:620])
    model.params_["likelihood_estimators"] = recorded
    assert len(model.place(space[600:620])) == 20
