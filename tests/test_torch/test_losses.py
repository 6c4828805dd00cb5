import numpy as np
import pytest
import torch
from torch import nn

from datasetequity import LikelihoodBank, generalized_focal_weight
from datasetequity.torch import EquityWeightedLoss, weighted_reduce


@pytest.fixture
def bank():
    ids = [f"img{i}" for i in range(8)]
    return LikelihoodBank.from_arrays(ids, labels=np.array([0, 0, 0, 0, 1, 1, 2, -1]))


def test_gradient_is_the_weighted_sum_of_per_sample_gradients(bank):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(6, 5), nn.Tanh(), nn.Linear(5, 3))
    x, y = torch.randn(8, 6), torch.randint(0, 3, (8,))
    ids = bank.sample_ids
    loss_fn = EquityWeightedLoss(nn.CrossEntropyLoss(reduction="none"), bank, eta=0.5, gamma=2.0, reduction="sum")
    model.zero_grad()
    loss_fn(model(x), y, sample_ids=ids).backward()
    wrapped = [p.grad.clone() for p in model.parameters()]

    weights = generalized_focal_weight(bank.likelihood(ids), eta=0.5, gamma=2.0)
    expected = [torch.zeros_like(p) for p in model.parameters()]
    for i in range(8):  # one explicit backward pass per sample
        model.zero_grad()
        nn.functional.cross_entropy(model(x[i : i + 1]), y[i : i + 1]).backward()
        for acc, p in zip(expected, model.parameters()):
            acc += float(weights[i]) * p.grad
    for got, want in zip(wrapped, expected):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_reductions_and_the_papers_mean(bank):
    loss = torch.tensor([1.0, 2.0, 3.0, 4.0])
    w = torch.tensor([1.0, 0.5, 0.5, 1.0])
    assert float(weighted_reduce(loss, w, "mean")) == pytest.approx((1 + 1 + 1.5 + 4) / 4)
    assert float(weighted_reduce(loss, w, "sum")) == pytest.approx(7.5)
    assert float(weighted_reduce(loss, w, "weighted_mean")) == pytest.approx(7.5 / 3)
    assert weighted_reduce(loss, w, "none").tolist() == [1.0, 1.0, 1.5, 4.0]
    per_pixel = torch.ones(4, 2, 3)
    assert float(weighted_reduce(per_pixel, w, "mean")) == pytest.approx(3.0 / 4)


def test_normalize_makes_the_training_mean_weight_one(bank):
    loss_fn = EquityWeightedLoss(nn.MSELoss(reduction="none"), bank, normalize=True)
    w = loss_fn.weights_for(bank.sample_ids)
    assert float(w.mean()) == pytest.approx(1.0, rel=1e-6)
    plain = EquityWeightedLoss(nn.MSELoss(reduction="none"), bank)
    np.testing.assert_allclose(plain.weights_for(bank.sample_ids).numpy(), bank.weights(bank.sample_ids), rtol=1e-6)


def test_weights_likelihood_or_ids_agree(bank):
    loss_fn = EquityWeightedLoss(nn.L1Loss(reduction="none"), bank)  # the defaults, as bank.weights' below
    pred, target = torch.randn(8, 2), torch.randn(8, 2)
    ids = bank.sample_ids
    a = loss_fn(pred, target, sample_ids=ids)
    b = loss_fn(pred, target, likelihood=bank.likelihood(ids))
    c = loss_fn(pred, target, weights=torch.as_tensor(bank.weights(ids), dtype=torch.float32))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, c)


def test_unknown_ids(bank):
    loss_fn = EquityWeightedLoss(nn.L1Loss(reduction="none"), bank)
    with pytest.raises(KeyError, match="'new' is not in the bank"):
        loss_fn(torch.zeros(1), torch.zeros(1), sample_ids=["new"])
    lenient = EquityWeightedLoss(nn.L1Loss(reduction="none"), bank, default_likelihood=1.0)
    # likelihood 1 is the weight floor, eta / (eta + 1): 0.1 / 1.1 at the default eta
    assert float(lenient(torch.ones(1), torch.zeros(1), sample_ids=["new"])) == pytest.approx(0.1 / 1.1)


def test_bad_arguments(bank):
    with pytest.raises(ValueError, match=r"reduction='none'\), got reduction='mean'; build it as CrossEntropyLoss\(reduction='none'\)"):
        EquityWeightedLoss(nn.CrossEntropyLoss())
    with pytest.raises(ValueError, match="reduction must be one of"):
        EquityWeightedLoss(nn.L1Loss(reduction="none"), reduction="avg")
    with pytest.raises(ValueError, match="eta must be"):
        EquityWeightedLoss(nn.L1Loss(reduction="none"), eta=-1)
    with pytest.raises(ValueError, match="normalize=True needs the bank"):
        EquityWeightedLoss(nn.L1Loss(reduction="none"), normalize=True)
    loss_fn = EquityWeightedLoss(nn.L1Loss(reduction="none"))
    with pytest.raises(ValueError, match="exactly one of"):
        loss_fn(torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match="build the loss with a bank"):
        loss_fn(torch.zeros(2), torch.zeros(2), sample_ids=["a", "b"])
    with pytest.raises(ValueError, match=r"one weight per sample, shape \(2,\), got \(3,\)"):
        loss_fn(torch.zeros(2), torch.zeros(2), weights=torch.ones(3))
