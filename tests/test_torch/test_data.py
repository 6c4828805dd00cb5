import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from datasetequity import LikelihoodBank, generalized_focal_weight
from datasetequity.torch import EquityDataset, batch_weights, equity_collate


class Dicts(Dataset):
    def __init__(self, ids):
        self.ids = ids

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, i):
        return {"image": torch.full((3, 4, 4), float(i)), "sample_id": self.ids[i], "label": i % 2}


class Tuples(Dicts):
    def __getitem__(self, i):
        return torch.full((2,), float(i)), i % 2


@pytest.fixture
def bank():
    return LikelihoodBank.from_arrays(["a", "b", "c", "d"], labels=np.array([0, 0, 0, 1]))


def test_dict_items_carry_likelihood_and_weight(bank):
    data = EquityDataset(Dicts(["d", "a", "b", "c"]), bank, eta=1.0, gamma=5.0)
    item = data[0]
    assert item["sample_likelihood"] == pytest.approx(1 / 3)
    assert item["sample_weight"] == pytest.approx(generalized_focal_weight(1 / 3, eta=1.0, gamma=5.0))
    batch = next(iter(DataLoader(data, batch_size=4, collate_fn=equity_collate)))
    assert batch["image"].shape == (4, 3, 4, 4)
    assert batch["sample_weight"].dtype == torch.float32
    np.testing.assert_allclose(batch["sample_likelihood"].numpy(), [1 / 3, 1, 1, 1], rtol=1e-6)
    torch.testing.assert_close(batch_weights(batch), batch["sample_weight"])


def test_tuple_items_and_id_by_position(bank):
    data = EquityDataset(Tuples(["x"] * 4), bank, sample_id=["c", "d", "a", "b"], eta=0.0, gamma=1.0)
    x, y, likelihood, weight = next(iter(DataLoader(data, batch_size=4, collate_fn=equity_collate)))
    assert x.shape == (4, 2) and y.tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(weight.numpy(), [0, 2 / 3, 0, 0], atol=1e-6)


def test_detectron2_style_list_batches(bank):
    data = EquityDataset(Dicts(["a", "d"]), bank)
    batch = next(iter(DataLoader(data, batch_size=2, collate_fn=lambda b: b)))
    assert isinstance(batch, list) and batch_weights(batch).shape == (2,)


def test_id_function_and_errors(bank):
    data = EquityDataset(Tuples(["?"] * 4), bank, sample_id=lambda index, item: "abcd"[index])
    assert data[3][-2] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="cannot tell this item's sample id"):
        EquityDataset(Tuples(["?"]), bank)[0]
    with pytest.raises(KeyError, match="'zzz' is not in the bank"):
        EquityDataset(Dicts(["zzz"]), bank)[0]
    assert EquityDataset(Dicts(["zzz"]), bank, default_likelihood=1.0)[0]["sample_weight"] == pytest.approx(0.1 / 1.1)  # the floor
    with pytest.raises(ValueError, match="expected a dict batch"):
        batch_weights([1, 2])
