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


def _object_bank():
    import pandas as pd

    from datasetequity import LikelihoodBank

    ids = ["000007:0", "000007:2", "000007:3", "000009:0"]
    metadata = pd.DataFrame({"frame_id": ["000007", "000007", "000007", "000009"], "class": ["Car", "Car", "Cyclist", "Car"],
                             "likelihood_in_class": [0.9, 0.2, 1.0, 0.5]})
    return LikelihoodBank.from_arrays(ids, likelihood=[1.0, 0.25, 0.1, 0.5], metadata=metadata)


def test_each_box_takes_its_own_weight_from_an_object_bank():
    from datasetequity import generalized_focal_weight
    from datasetequity.torch import box_weights, weight_box_loss

    bank = _object_bank()
    # The batch's ground-truth boxes in the order of the per-box losses: frame 7's line 3, 0, 2.
    boxes = ["000007:3", "000007:0", "000007:2"]
    weights = box_weights(bank, boxes, eta=0.1, gamma=2.0)
    expected = generalized_focal_weight([0.1, 1.0, 0.25], eta=0.1, gamma=2.0)
    torch.testing.assert_close(weights, torch.tensor(expected, dtype=torch.float32))
    in_class = box_weights(bank, boxes, column="likelihood_in_class")
    torch.testing.assert_close(in_class, torch.tensor(generalized_focal_weight([1.0, 0.9, 0.2]), dtype=torch.float32))
    # A head's per-box terms: classification (M,) and box regression (M, 4), divided by its positives.
    cls_loss, box_loss = torch.tensor([2.0, 1.0, 3.0]), torch.ones(3, 4)
    assert float(weight_box_loss(cls_loss, weights, "sum")) == pytest.approx(float((cls_loss * weights).sum()))
    assert float(weight_box_loss(box_loss, weights, normalizer=3)) == pytest.approx(4 * float(weights.sum()) / 3)
    with pytest.raises(KeyError, match="'000007:1' is not in the bank"):
        box_weights(bank, ["000007:1"])  # a box refused as too small is not weighed silently
    assert float(box_weights(bank, ["000007:1"], default=1.0)) == pytest.approx(float(generalized_focal_weight(1.0)))
    with pytest.raises(KeyError, match="no likelihood column 'class'"):
        box_weights(bank, boxes, column="class")


def test_per_box_weights_move_a_heads_gradient_to_the_rare_box():
    from datasetequity.torch import box_weights, weight_box_loss

    bank = _object_bank()
    torch.manual_seed(0)
    head = torch.nn.Linear(5, 3)
    features, labels = torch.randn(2, 5), torch.tensor([0, 1])
    boxes = ["000007:0", "000007:3"]  # a common car and a rare cyclist in the same frame
    for ids in (boxes, boxes[::-1]):
        head.zero_grad()
        per_box = torch.nn.functional.cross_entropy(head(features), labels, reduction="none")
        weight_box_loss(per_box, box_weights(bank, ids)).backward()
        gradient = head.weight.grad.clone()
        # The same loss by hand: each box's cross-entropy times its own weight.
        head.zero_grad()
        w = box_weights(bank, ids)
        (torch.nn.functional.cross_entropy(head(features), labels, reduction="none") * w).mean().backward()
        torch.testing.assert_close(gradient, head.weight.grad)
    assert float(box_weights(bank, ["000007:3"])) > 5 * float(box_weights(bank, ["000007:0"]))
