import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasetequity import generalized_focal_weight
from datasetequity.weights import weight_bounds


def paper_weight(p, eta, gamma):
    # Eq. 4 of the paper, written out independently of the library.
    return (eta + (1 - p) ** gamma) / (eta + 1)


@pytest.mark.parametrize("eta", [0.0, 0.3, 0.5, 1.0, 3.0])
@pytest.mark.parametrize("gamma", [0.0, 2.0, 5.0])
def test_matches_the_papers_formula(eta, gamma):
    p = np.linspace(0, 1, 21)
    expected = np.array([paper_weight(v, eta, gamma) for v in p])
    np.testing.assert_allclose(generalized_focal_weight(p, eta=eta, gamma=gamma), expected, rtol=1e-12)


def test_eta_zero_is_the_focal_form():
    p = np.array([0.1, 0.5, 0.9])
    np.testing.assert_allclose(generalized_focal_weight(p, eta=0.0, gamma=2.0), (1 - p) ** 2)


def test_scalar_in_scalar_out():
    assert isinstance(generalized_focal_weight(0.25), float)
    assert generalized_focal_weight(0.0) == 1.0
    assert generalized_focal_weight(1.0, eta=1.0) == 0.5


def test_torch_tensor_keeps_dtype_and_device():
    import torch
    for dtype in (torch.float16, torch.float32, torch.float64):
        p = torch.tensor([0.0, 0.5, 1.0], dtype=dtype)
        w = generalized_focal_weight(p, eta=1.0, gamma=5.0)
        assert isinstance(w, torch.Tensor) and w.dtype == dtype and w.device == p.device
        np.testing.assert_allclose(w.double().numpy(), paper_weight(np.array([0.0, 0.5, 1.0]), 1.0, 5.0), rtol=2e-3)


def test_torch_gradient_flows():
    import torch
    p = torch.tensor([0.2, 0.7], dtype=torch.float64, requires_grad=True)
    generalized_focal_weight(p, eta=0.5, gamma=2.0).sum().backward()
    np.testing.assert_allclose(p.grad.numpy(), -2 * (1 - p.detach().numpy()) / 1.5)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"p": 1.7}, ValueError, r"p must be in \[0, 1\], got 1.7"),
        ({"p": -0.1}, ValueError, r"p must be in \[0, 1\]"),
        ({"p": float("nan")}, ValueError, r"p must be in \[0, 1\], got nan"),
        ({"p": 0.5, "eta": -1}, ValueError, r"eta must be a finite number >= 0, got -1"),
        ({"p": 0.5, "gamma": -2}, ValueError, r"gamma must be a finite number >= 0"),
        ({"p": 0.5, "gamma": "5"}, TypeError, r"gamma must be a real number, got str"),
        ({"p": 0.5, "eta": float("inf")}, ValueError, r"eta must be a finite number"),
    ],
)
def test_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        generalized_focal_weight(**kwargs)


def test_bad_torch_values_named():
    import torch
    with pytest.raises(ValueError, match=r"got 2.0 for index 1"):
        generalized_focal_weight(torch.tensor([0.5, 2.0]))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(0, 1), min_size=2, max_size=50),
    st.floats(0, 10),
    st.floats(0, 10),
)
def test_weights_bounded_and_non_increasing(p, eta, gamma):
    p = np.sort(np.array(p))
    w = generalized_focal_weight(p, eta=eta, gamma=gamma)
    low, high = weight_bounds(eta)
    assert np.all(w >= low - 1e-12) and np.all(w <= high + 1e-12)
    assert np.all(np.diff(w) <= 1e-12)


# -- the data-chosen eta: the tail's share of the weight -------------------------------------------
from datasetequity.weights import EASIEST_ETA, eta_for_tail_share, tail_share  # noqa: E402


def _digit_likelihoods():
    """The default likelihood of real digits with 2% of them inverted (the weight-strength benchmark's task)."""
    from sklearn.datasets import load_digits

    from datasetequity.likelihood_estimators import neighbourhood_likelihoods
    from datasetequity.projection import fit_pca

    X, _ = load_digits(return_X_y=True)
    rare = np.random.default_rng(0).random(len(X)) < 0.02
    X = np.where(rare[:, None], 16.0 - X, X).astype(np.float32)
    _, space = fit_pca(X, 50, 0, True)
    return neighbourhood_likelihoods(space, seed=0).multiscale_groups, rare


def test_tail_share_is_the_tails_part_of_the_gfl_weight():
    p = np.array([0.1, 0.3, 0.9, 1.0])
    w = generalized_focal_weight(p, eta=0.5, gamma=3.0)
    assert tail_share(p, eta=0.5, gamma=3.0) == pytest.approx(w[:2].sum() / w.sum())
    assert tail_share([0.9, 1.0]) == 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=3, max_size=60), st.floats(0.05, 0.95), st.floats(0.5, 5))
def test_the_chosen_eta_reaches_the_share_or_a_bound(p, share, gamma):
    eta = eta_for_tail_share(p, share, gamma=gamma)
    assert EASIEST_ETA <= eta <= 0.1
    reached = tail_share(p, eta=eta, gamma=gamma)
    if EASIEST_ETA < eta < 0.1:
        assert reached == pytest.approx(share, abs=1e-9)
    elif eta == EASIEST_ETA:  # the share could not be reached: the weights are as steep as allowed
        assert reached <= share + 1e-9


def test_the_chosen_eta_gives_the_rare_digits_the_share_asked():
    likelihood, rare = _digit_likelihoods()
    shipped = tail_share(likelihood, eta=0.1, gamma=2.0)
    eta = eta_for_tail_share(likelihood, 0.25)
    assert shipped < 0.25 and eta < 0.1
    weights = generalized_focal_weight(likelihood, eta=eta, gamma=2.0)
    assert weights[rare].sum() / weights.sum() > 0.2  # the tail is the rare digits: they get what was asked
    assert weights[rare].sum() / weights.sum() > 2 * generalized_focal_weight(likelihood, 0.1, 2.0)[rare].sum() / \
        generalized_focal_weight(likelihood, 0.1, 2.0).sum()


def test_no_tail_or_an_already_heavy_tail_keeps_eta_max():
    assert eta_for_tail_share(np.linspace(0.6, 1, 50), 0.25) == 0.1
    assert eta_for_tail_share([0.1, 0.2, 1.0], 0.25) == 0.1  # the tail is most of the set: no minority to lift


@pytest.mark.parametrize("kwargs, match", [({"share": 0}, "share must be in"), ({"share": 1.5}, "share must be in"),
                                           ({"eta_min": 0.5}, "eta_min must not exceed"), ({"gamma": -1}, "gamma")])
def test_eta_for_tail_share_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        eta_for_tail_share([0.2, 0.9, 1.0], **kwargs)
    with pytest.raises(ValueError, match="p must be in"):
        eta_for_tail_share([1.5, 0.2])
