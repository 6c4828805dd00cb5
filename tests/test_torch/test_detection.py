import pytest
import torch

from datasetequity.torch import broadcast_to_instances, weight_instance_loss, weight_loss_dict


def test_broadcast_and_instance_loss():
    w = torch.tensor([1.0, 0.5, 0.25])
    idx = torch.tensor([0, 0, 2, 1, 2])
    assert broadcast_to_instances(w, idx).tolist() == [1.0, 1.0, 0.25, 0.5, 0.25]
    loss = torch.tensor([1.0, 1.0, 4.0, 2.0, 4.0])
    assert float(weight_instance_loss(loss, w, idx, "sum")) == pytest.approx(1 + 1 + 1 + 1 + 1)
    assert float(weight_instance_loss(loss, w, idx, normalizer=2.0)) == pytest.approx(2.5)
    # Per-query layout (B, Q) flattened.
    queries = torch.ones(3, 4)
    flat_index = torch.arange(3).repeat_interleave(4)
    assert float(weight_instance_loss(queries.flatten(), w, flat_index, "sum")) == pytest.approx(4 * 1.75)
    with pytest.raises(ValueError, match=r"batch_index must lie in \[0, 2\]"):
        broadcast_to_instances(w, torch.tensor([3]))


def test_loss_dict_per_image():
    w = torch.tensor([1.0, 0.0])
    out = weight_loss_dict({"loss_cls": torch.tensor([2.0, 100.0]), "loss_box": torch.ones(2, 3)}, w)
    assert float(out["loss_cls"]) == pytest.approx(1.0) and float(out["loss_box"]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="loss 'loss_cls' is already reduced to a scalar"):
        weight_loss_dict({"loss_cls": torch.tensor(3.0)}, w)
