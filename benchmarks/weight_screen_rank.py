"""Screening a rank floor under the default's weights, by training: GFL of min(L, q / q0).

The default ranks the 3% night photos well (AUROC 0.98) but values them near common (L 0.82-0.96,
weight_screen.md), so the shipped GFL (eta 0.1, gamma 8), which only lifts samples near L = 0, gives
them nothing. Here the weight reads the rank as well: q is the share of the training samples ranked
at least as rare (the calibrated likelihood orders the samples exactly as its rank), and the GFL
weight is taken of min(L, q / q0): the rarest q0 of the set is lifted however common its value,
more the rarer it ranks, and a sample the value already calls rare keeps its weight. Trained side by
side with the shipped weights on weight_screen.py's tasks (the night photos, the digits where the
oracle gains, two where it does not), 5 seeds, from cached embeddings.

    python benchmarks/weight_screen_rank.py [--seeds 5] [--epochs 20] [--tasks photos/night@0.03 ...]

Writes benchmarks/results/weight_screen_rank.md and .json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, write_results  # noqa: E402
from run import train_and_test  # noqa: E402
from weight_screen import ETA, TASKS, render, summarise, trained_baselines  # noqa: E402

from datasetequity.weights import DEFAULT_GAMMA, generalized_focal_weight  # noqa: E402

# (q0, gamma): None is the shipped weight of L alone.
CANDIDATES = ((None, DEFAULT_GAMMA), (0.1, DEFAULT_GAMMA), (0.2, DEFAULT_GAMMA), (0.1, 4.0))


def rank_share(likelihood: np.ndarray) -> np.ndarray:
    """q: each sample's share of the samples with a likelihood at most its own (ties share the top)."""
    ordered = np.sort(likelihood)
    return np.searchsorted(ordered, likelihood, side="right") / len(likelihood)


def label(q0, gamma) -> str:
    return f"L alone, GFL γ={gamma:g} (shipped)" if q0 is None else f"min(L, q/{q0:g}), GFL γ={gamma:g}"


def run_task(name: str, seed: int, epochs: int) -> list[dict]:
    task, model, base, rows = trained_baselines(name, seed, epochs)
    rare = task["rare_train"]
    likelihood = model.likelihood_
    q = rank_share(likelihood)
    for q0, gamma in CANDIDATES:
        value = likelihood if q0 is None else np.minimum(likelihood, q / q0)
        weights = generalized_focal_weight(value, eta=ETA, gamma=gamma)
        method = label(q0, gamma)
        rows.append({**base, "method": method, "q0": q0, "gamma": gamma, "rare_weight_share": float(weights[rare].sum() / weights.sum()),
                     "median_l_rare": float(np.median(value[rare])), "rare_below_half": float((value[rare] < 0.5).mean()),
                     "common_below_half": float((value[~rare] < 0.5).mean()), **train_and_test(task, method, weights, seed, epochs)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    args = parser.parse_args()
    import torch

    torch.set_num_threads(2)
    command = ("python benchmarks/weight_screen_rank.py " + " ".join(sys.argv[1:])).strip()
    about = ("The likelihood is the default (calibrated) on EfficientNet-Lite0 embeddings; each row's weight is GFL (η 0.1) of "
             "the value named: L alone (shipped), or min(L, q / q0) with q the share of the training samples ranked at least "
             "as rare (the rarest q0 lifted whatever their value); 'L rare' and 'common < 0.5' are of that value. ")
    started, rows = time.perf_counter(), []
    for name in args.tasks:
        for seed in range(args.seeds):
            rows += run_task(name, seed, args.epochs)
            print(f"{name} seed {seed} done ({time.perf_counter() - started:.0f}s)", flush=True)
            summary = summarise(rows)
            markdown = render(summary, command, time.perf_counter() - started, args.epochs,
                              title="Weight screen: a rank floor under the default's weights, by training", about_values=about)
            write_results("weight_screen_rank", {"settings": {"seeds": args.seeds, "epochs": args.epochs, "tasks": args.tasks,
                                                              "eta": ETA, "candidates": CANDIDATES}, "machine": machine(),
                                                 "command": command, "seconds": time.perf_counter() - started, "rows": rows,
                                                 "summary": summary}, markdown)


if __name__ == "__main__":
    main()
