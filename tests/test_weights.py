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
    torch = pytest.importorskip("torch")
    for dtype in (torch.float16, torch.float32, torch.float64):
        p = torch.tensor([0.0, 0.5, 1.0], dtype=dtype)
        w = generalized_focal_weight(p, eta=1.0, gamma=5.0)
        assert isinstance(w, torch.Tensor) and w.dtype == dtype and w.device == p.device
        np.testing.assert_allclose(w.double().numpy(), paper_weight(np.array([0.0, 0.5, 1.0]), 1.0, 5.0), rtol=2e-3)


def test_torch_gradient_flows():
    torch = pytest.importorskip("torch")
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
    torch = pytest.importorskip("torch")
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
