import os

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from datasetequity.torch import DistributedEquitySampler, EquitySampler


def test_seeded_and_proportional():
    weights = np.array([1.0, 2.0, 3.0, 0.0, 4.0])
    sampler = EquitySampler(weights, num_samples=40_000, seed=3)
    first, again = list(sampler), list(sampler)
    assert first == again and len(first) == 40_000
    sampler.set_epoch(1)
    assert list(sampler) != first
    counts = np.bincount(first, minlength=5) / 40_000
    p = weights / weights.sum()
    assert counts[3] == 0
    assert np.all(np.abs(counts - p) < 4 * np.sqrt(p * (1 - p) / 40_000) + 1e-12)


def test_bad_weights():
    for bad, match in [([], "non-empty 1D"), ([1.0, -1.0], ">= 0"), ([0.0, 0.0], "all be zero"), ([np.nan], "finite")]:
        with pytest.raises(ValueError, match=match):
            EquitySampler(bad)
    with pytest.raises(ValueError, match=r"rank must be in \[0, 1\]"):
        DistributedEquitySampler([1.0], num_replicas=2, rank=2)
    with pytest.raises(ValueError, match="initialise torch.distributed"):
        DistributedEquitySampler([1.0])


def test_shares_partition_one_draw_without_processes():
    weights = np.linspace(0.1, 1.0, 11)
    shares = [list(DistributedEquitySampler(weights, num_replicas=3, rank=r, seed=5)) for r in range(3)]
    assert [len(s) for s in shares] == [4, 4, 4]
    whole = EquitySampler(weights, num_samples=12, seed=5)
    interleaved = [shares[i % 3][i // 3] for i in range(12)]
    assert interleaved == list(whole)


def _rank_main(rank, world, init_file, out_dir, weights):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    sampler = DistributedEquitySampler(weights, num_samples=30_000, seed=11)
    draws = {}
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        draws[epoch] = torch.tensor(list(sampler))
    # Equal lengths let every rank reach the same collective: an all_gather would hang otherwise.
    gathered = [torch.zeros_like(draws[0]) for _ in range(world)]
    dist.all_gather(gathered, draws[0])
    torch.save({"draws": draws, "gathered": gathered}, os.path.join(out_dir, f"rank{rank}.pt"))
    dist.destroy_process_group()


def test_two_real_processes_gloo(tmp_path):
    weights = np.array([5.0, 1.0, 1.0, 3.0, 0.5, 2.0])
    mp.spawn(_rank_main, args=(2, str(tmp_path / "init"), str(tmp_path), weights), nprocs=2, join=True)
    results = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]
    r0, r1 = results[0]["draws"], results[1]["draws"]
    assert len(r0[0]) == len(r1[0]) == 15_000
    # Disjoint shares of one draw: interleaving them gives the single-process draw.
    whole = torch.tensor(list(EquitySampler(weights, num_samples=30_000, seed=11)))
    interleaved = torch.stack([r0[0], r1[0]], dim=1).flatten()
    assert torch.equal(interleaved, whole)
    assert torch.equal(results[0]["gathered"][1], r1[0])
    assert not torch.equal(r0[0], r0[1])  # a new draw each epoch
    counts = np.bincount(torch.cat([r0[0], r1[0]]).numpy(), minlength=6) / 30_000
    p = weights / weights.sum()
    assert np.all(np.abs(counts - p) < 4 * np.sqrt(p * (1 - p) / 30_000))
