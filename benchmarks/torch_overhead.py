"""What per-sample equity weighting adds to a training step (issue 4 target: < 1%).

A small CNN (ResNet-ish, 4 conv layers) on 96x96 images, batch 32, SGD, 2 threads. Three
variants, interleaved step by step so machine noise hits all alike:
  plain      CrossEntropyLoss(reduction="mean")
  weights    EquityWeightedLoss with the batch's sample_weight tensor (EquityDataset path)
  ids        EquityWeightedLoss looking the batch's ids up in a 50k-sample bank
Plus the data side: EquityDataset.__getitem__ against the wrapped dataset's.
Run: python benchmarks/torch_overhead.py [--steps N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402

from datasetequity import LikelihoodBank  # noqa: E402
from datasetequity.torch import EquityDataset, EquityWeightedLoss  # noqa: E402


def make_model():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(3, 32, 3, stride=2, padding=1), nn.BatchNorm2d(32), nn.ReLU(),
        nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.BatchNorm2d(64), nn.ReLU(),
        nn.Conv2d(64, 128, 3, stride=2, padding=1), nn.BatchNorm2d(128), nn.ReLU(),
        nn.Conv2d(128, 128, 3, stride=2, padding=1), nn.BatchNorm2d(128), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(128, 10),
    )


class Images(torch.utils.data.Dataset):
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"image": torch.zeros(3, 8, 8), "label": i % 10, "sample_id": f"s{i:06d}"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(2)
    n_bank = 50_000
    rng = np.random.default_rng(0)
    ids = [f"s{i:06d}" for i in range(n_bank)]
    bank = LikelihoodBank.from_arrays(ids, labels=rng.integers(-1, 40, n_bank))
    x = torch.randn(32, 3, 96, 96)
    y = torch.randint(0, 10, (32,))
    batch_ids = [ids[i] for i in rng.integers(0, n_bank, 32)]
    batch_w = torch.as_tensor(bank.weights(batch_ids), dtype=torch.float32)

    plain_loss = nn.CrossEntropyLoss()
    weighted = EquityWeightedLoss(nn.CrossEntropyLoss(reduction="none"), bank)
    variants = {
        "plain": lambda out: plain_loss(out, y),
        "weights": lambda out: weighted(out, y, weights=batch_w),
        "ids": lambda out: weighted(out, y, sample_ids=batch_ids),
    }
    models = {name: make_model() for name in variants}
    optims = {name: torch.optim.SGD(models[name].parameters(), lr=0.01) for name in variants}
    for name in variants:  # warm-up
        for _ in range(3):
            loss = variants[name](models[name](x))
            optims[name].zero_grad(); loss.backward(); optims[name].step()
    medians = {name: [] for name in variants}
    for _ in range(args.repeats):
        times = {name: [] for name in variants}
        for _ in range(args.steps):
            for name, fn in variants.items():
                start = time.perf_counter()
                loss = fn(models[name](x))
                optims[name].zero_grad(); loss.backward(); optims[name].step()
                times[name].append(time.perf_counter() - start)
        for name in variants:
            medians[name].append(float(np.median(times[name])))
    step = {name: float(np.median(v)) for name, v in medians.items()}

    # Data side: per-item cost of the wrapper.
    base, wrapped = Images(n_bank), EquityDataset(Images(n_bank), bank)
    def per_item(ds):
        idx = rng.integers(0, n_bank, 2000)
        start = time.perf_counter()
        for i in idx:
            ds[int(i)]
        return (time.perf_counter() - start) / len(idx)
    item_base = float(np.median([per_item(base) for _ in range(args.repeats)]))
    item_wrapped = float(np.median([per_item(wrapped) for _ in range(args.repeats)]))

    rows = [
        ["plain CrossEntropyLoss", step["plain"] * 1e3, 1.0, "-"],
        ["EquityWeightedLoss, weights from the batch", step["weights"] * 1e3, step["weights"] / step["plain"], f"{(step['weights'] / step['plain'] - 1) * 100:+.2f}%"],
        ["EquityWeightedLoss, ids looked up in a 50k bank", step["ids"] * 1e3, step["ids"] / step["plain"], f"{(step['ids'] / step['plain'] - 1) * 100:+.2f}%"],
    ]
    payload = {
        "machine": machine(),
        "setup": {"batch": 32, "image": [3, 96, 96], "steps": args.steps, "repeats": args.repeats, "threads": 2, "bank_samples": n_bank},
        "step_seconds_median": step,
        "ratio_weights": step["weights"] / step["plain"],
        "ratio_ids": step["ids"] / step["plain"],
        "dataset_item_seconds": {"base": item_base, "equity": item_wrapped, "added_per_item": item_wrapped - item_base},
    }
    md = (
        "# Training-step overhead of equity weighting\n\n"
        f"Small 4-conv CNN, batch 32 at 96x96, SGD, 2 threads; variants interleaved step by step; median of "
        f"{args.repeats} medians of {args.steps} steps. Command: `{payload['machine']['command']}` on "
        f"{payload['machine']['date']}.\n\n"
        + markdown_table(["variant", "step (ms)", "ratio to plain", "added"], rows)
        + f"\nEquityDataset adds {(item_wrapped - item_base) * 1e6:.1f} µs per item "
        f"({item_base * 1e6:.1f} → {item_wrapped * 1e6:.1f} µs for a dict item that does no I/O), "
        f"i.e. {(item_wrapped - item_base) * 32 * 1e3:.3f} ms per batch of 32, spent in DataLoader workers.\n"
    )
    write_results("torch_overhead", payload, md)
    print(md)


if __name__ == "__main__":
    main()
