import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasetequity import cluster_likelihood


def test_group_counts_noise_as_one_cluster():
    r = cluster_likelihood([0, 0, 0, 0, 1, 1, -1, -1, -1], noise_policy="group")
    assert r.cluster_size.tolist() == [4, 4, 4, 4, 2, 2, 3, 3, 3]
    assert r.largest_cluster_size == 4
    np.testing.assert_allclose(r.likelihood, r.cluster_size / 4)
    np.testing.assert_allclose(r.probability, r.cluster_size / 9)
    assert r.is_noise.tolist() == [False] * 6 + [True] * 3


def test_group_noise_can_be_the_largest_cluster():
    r = cluster_likelihood([0, 0, -1, -1, -1])
    assert r.likelihood.tolist()[:2] == [1.0, 1.0]  # singleton: noise is rare
    g = cluster_likelihood([0, 0, -1, -1, -1], noise_policy="group")
    assert g.largest_cluster_size == 3 and g.likelihood[-1] == 1.0 and g.likelihood[0] == pytest.approx(2 / 3)


def test_singleton_makes_noise_the_rarest():
    r = cluster_likelihood([0, 0, 0, 0, 1, 1, -1])
    assert r.cluster_size.tolist() == [4, 4, 4, 4, 2, 2, 1]
    assert r.likelihood[-1] == 0.25
    assert r.cluster_id[-1] == -1


def test_nearest_joins_the_nearest_cluster():
    points = np.array([[0.0], [0.1], [0.2], [10.0], [10.1], [0.5], [9.0]])
    labels = [0, 0, 0, 1, 1, -1, -1]
    r = cluster_likelihood(labels, noise_policy="nearest", points=points)
    assert r.cluster_id.tolist() == [0, 0, 0, 1, 1, 0, 1]
    assert r.cluster_size.tolist() == [4, 4, 4, 3, 3, 4, 3]
    assert r.is_noise.tolist() == [False] * 5 + [True] * 2


def test_all_noise_warns_and_gives_one():
    with pytest.warns(UserWarning, match="all 4 samples are noise"):
        r = cluster_likelihood([-1, -1, -1, -1])
    assert r.likelihood.tolist() == [1.0] * 4


def test_single_sample():
    r = cluster_likelihood([0])
    assert r.likelihood.tolist() == [1.0] and r.probability.tolist() == [1.0]


@pytest.mark.parametrize(
    "labels, kwargs, error, match",
    [
        ([0, 1], {"noise_policy": "drop"}, ValueError, "noise_policy must be one of"),
        ([], {}, ValueError, "non-empty 1D"),
        ([[0, 1]], {}, ValueError, "non-empty 1D"),
        ([0.5, 1.0], {}, TypeError, "integer cluster labels"),
        ([0, -2], {}, ValueError, "must be >= -1"),
        ([0, -1], {"noise_policy": "nearest"}, ValueError, "needs the clustered points"),
    ],
)
def test_bad_arguments(labels, kwargs, error, match):
    with pytest.raises(error, match=match):
        cluster_likelihood(np.array(labels), **kwargs)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-1, 6), min_size=1, max_size=80), st.sampled_from(["singleton", "group"]))
def test_likelihood_in_unit_interval_and_largest_is_one(labels, policy):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = cluster_likelihood(np.array(labels), noise_policy=policy)
    assert np.all(r.likelihood > 0) and np.all(r.likelihood <= 1)
    assert r.likelihood.max() == 1.0
    assert np.all(r.likelihood[r.cluster_size == r.largest_cluster_size] == 1.0)
    # samples in the same (non-noise) cluster share one likelihood
    for c in set(labels) - {-1}:
        assert len(set(r.likelihood[np.array(labels) == c])) == 1
