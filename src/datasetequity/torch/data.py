"""Attach each sample's likelihood and weight to what a dataset returns, and collate them."""

from __future__ import annotations

from typing import Callable

import torch
from torch.utils.data import Dataset, default_collate

from .._validation import check_nonnegative
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight

__all__ = ["EquityDataset", "batch_weights", "equity_collate"]

LIKELIHOOD_KEY, WEIGHT_KEY = "sample_likelihood", "sample_weight"


class EquityDataset(Dataset):
    """Wrap a dataset so each item carries ``sample_likelihood`` and ``sample_weight``.

    Parameters
    ----------
    dataset : Dataset
        Items may be dicts (the keys are added) or tuples (the two values are appended).
    bank : LikelihoodBank
    sample_id : callable or sequence, optional
        ``sample_id(index, item) -> id``, or a sequence of ids indexed by position. By
        default a dict item's ``"sample_id"`` key is used. A position alone is never
        assumed to match the bank: that is how the authors' BDD100K/Waymo keys broke.
    eta, gamma : float
        Generalized Focal Loss parameters.
    default_likelihood : float, optional
        For ids missing from the bank (KeyError without it).
    scale : float, default=1.0
        Multiplies every weight (e.g. ``1 / mean weight`` to normalise).
    """

    def __init__(self, dataset, bank, sample_id: Callable | list | None = None, *, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA,
                 default_likelihood: float | None = None, scale: float = 1.0):
        self.dataset, self.bank = dataset, bank
        self.sample_id = sample_id
        self.eta, self.gamma, self.scale = eta, gamma, scale
        self.default_likelihood = default_likelihood
        check_nonnegative(eta, "eta"), check_nonnegative(gamma, "gamma")

    def __len__(self):
        return len(self.dataset)

    def _id(self, index, item):
        if callable(self.sample_id):
            return self.sample_id(index, item)
        if self.sample_id is not None:
            return self.sample_id[index]
        if isinstance(item, dict) and "sample_id" in item:
            return item["sample_id"]
        raise ValueError(
            "cannot tell this item's sample id: pass sample_id=(index, item) -> id, a list of ids, "
            "or return dict items with a 'sample_id' key"
        )

    def __getitem__(self, index):
        item = self.dataset[index]
        kwargs = {} if self.default_likelihood is None else {"default": self.default_likelihood}
        likelihood = float(self.bank.likelihood(self._id(index, item), **kwargs))
        weight = generalized_focal_weight(likelihood, eta=self.eta, gamma=self.gamma) * self.scale
        if isinstance(item, dict):
            return {**item, LIKELIHOOD_KEY: likelihood, WEIGHT_KEY: weight}
        if isinstance(item, tuple):
            return (*item, likelihood, weight)
        return (item, likelihood, weight)


def equity_collate(batch, collate: Callable = default_collate):
    """Collate a batch from :class:`EquityDataset`; likelihoods and weights become float32 tensors.

    Everything else goes through ``collate`` (``default_collate`` by default; pass
    ``lambda b: b`` for detectron2-style list-of-dict batches, whose dicts then keep
    their floats and :func:`batch_weights` gathers them).
    """
    first = batch[0]
    if isinstance(first, dict):
        rest = [{k: v for k, v in item.items() if k not in (LIKELIHOOD_KEY, WEIGHT_KEY)} for item in batch]
        out = collate(rest)
        extra = {
            LIKELIHOOD_KEY: torch.tensor([item[LIKELIHOOD_KEY] for item in batch], dtype=torch.float32),
            WEIGHT_KEY: torch.tensor([item[WEIGHT_KEY] for item in batch], dtype=torch.float32),
        }
        if isinstance(out, dict):
            return {**out, **extra}
        return out, extra
    rest = [item[:-2] for item in batch]
    likelihood = torch.tensor([item[-2] for item in batch], dtype=torch.float32)
    weight = torch.tensor([item[-1] for item in batch], dtype=torch.float32)
    out = collate(rest)
    return (*out, likelihood, weight) if isinstance(out, (tuple, list)) else (out, likelihood, weight)


def batch_weights(batch, key: str = WEIGHT_KEY) -> torch.Tensor:
    """The per-image weights of a batch: a collated dict, or a list of per-image dicts."""
    if isinstance(batch, dict):
        return torch.as_tensor(batch[key], dtype=torch.float32)
    if isinstance(batch, (list, tuple)) and batch and isinstance(batch[0], dict):
        return torch.tensor([float(item[key]) for item in batch], dtype=torch.float32)
    raise ValueError(f"expected a dict batch or a list of per-image dicts holding {key!r}")
