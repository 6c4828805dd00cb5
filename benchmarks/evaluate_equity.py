"""evaluate on the equity benchmark: the night-photos task's plain and weighted models by rarity.

Trains the equity benchmark's small CNN (benchmarks/equity/run.py) on the night-photos task (32x32
crops of six bundled photos, 3% of the training crops darkened) without weights and with the
shipped weights (GFL eta 0.1, gamma 8 on the default likelihood of EfficientNet-Lite0
embeddings), places every test crop in the fitted model (``DatasetEquity.place``: its likelihood,
no refit), and runs ``datasetequity.evaluate`` on the test crops' correctness, plain against
weighted, pooled over the seeds. Its ``kind=rare`` and ``kind=common`` slices must reproduce the
benchmark's own rare and common accuracy (the script checks it); the likelihood slices show what a
user without style labels sees. The bootstrap resamples pooled test crops, not seeds.

    python benchmarks/evaluate_equity.py [--seeds 5] [--epochs 20]

Writes benchmarks/results/evaluate_equity.md and .json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, markdown_table, write_results  # noqa: E402
from run import efficientnet_embeddings, photo_task, train_and_test  # noqa: E402

from datasetequity import DatasetEquity, evaluate  # noqa: E402
from datasetequity.weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight  # noqa: E402

RARE_SHARE = 0.03


def run_seed(seed: int, epochs: int) -> tuple[pd.DataFrame, dict]:
    task = photo_task(seed, RARE_SHARE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DatasetEquity(seed=seed).fit(efficientnet_embeddings(task["images"]))
    test_images = task["test"][0].numpy().transpose(0, 2, 3, 1).astype(np.float64)
    placed = model.place(efficientnet_embeddings(test_images))
    weights = generalized_focal_weight(model.likelihood_, eta=DEFAULT_ETA, gamma=DEFAULT_GAMMA)
    plain = train_and_test(task, "plain", None, seed, epochs, per_sample=True)
    weighted = train_and_test(task, "weighted", weights, seed, epochs, per_sample=True)
    ids = [f"s{seed}-{i:04d}" for i in range(len(placed))]
    table = pd.DataFrame({"sample_id": ids, "likelihood": placed["likelihood"].to_numpy(),
                          "kind": np.where(task["rare_test"], "rare", "common"),
                          "plain": plain["correct"], "weighted": weighted["correct"]})
    accuracy = {f"{run}_{kind}": run_result[kind] for run, run_result in (("plain", plain), ("weighted", weighted))
                for kind in ("rare", "common")}
    return table, accuracy


def render(result: pd.DataFrame, accuracy: dict, seeds: int, epochs: int, seconds: float, info: dict) -> str:
    fmt = lambda v: "-" if v != v else f"{v:.3f}"  # noqa: E731  (nan, an empty slice's or a one-crop interval: -)
    signed = lambda v: "-" if v != v else f"{v:+.3f}"  # noqa: E731
    rows = [[r["slice"], r["n"], f"{fmt(r['value'])} [{fmt(r['ci_low'])}, {fmt(r['ci_high'])}]",
             f"{fmt(r['compare'])} [{fmt(r['compare_ci_low'])}, {fmt(r['compare_ci_high'])}]",
             f"{signed(r['difference'])} [{signed(r['difference_ci_low'])}, {signed(r['difference_ci_high'])}]" if r["n"] else "-"]
            for r in result.to_dict("records")]
    lines = ["# evaluate on the equity benchmark's night photos: plain against the shipped weights, by rarity", "",
             f"Command: `python benchmarks/evaluate_equity.py --seeds {seeds} --epochs {epochs}` on {info['date']}, "
             f"{info['cpu_count']} cores; datasetequity {info['versions']['datasetequity']}. Time: {seconds:.0f} s.", "",
             f"The night-photos task ({RARE_SHARE:.0%} of the training crops darkened; test crops half night), {seeds} seeds pooled "
             f"({len(result) and result.iloc[0]['n']} test crops). The likelihood of each test crop is its place in the model fitted "
             "on the training crops (no refit); 'kind' is the style label the benchmark knows and a user does not. Accuracy with "
             "95% percentile-bootstrap intervals over the pooled test crops; the difference is weighted minus plain, paired.", "",
             markdown_table(["slice", "n", "plain", "weighted (GFL η 0.1 γ 8)", "difference"], rows), "",
             "The benchmark's own accuracies, averaged over the seeds (the kind slices above pool the crops, so they weigh the "
             "seeds by their test counts, equal here): " + ", ".join(f"{k} {v:.3f}" for k, v in accuracy.items()) + "."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from the stored JSON")
    args = parser.parse_args()
    if args.rewrite:
        import json

        from _common import RESULTS

        stored = json.loads((RESULTS / "evaluate_equity.json").read_text())
        settings = stored["settings"]
        (RESULTS / "evaluate_equity.md").write_text(render(pd.DataFrame(stored["evaluate"]), stored["accuracy"], settings["seeds"],
                                                           settings["epochs"], stored["seconds"], stored["machine"]))
        return
    import torch

    torch.set_num_threads(2)
    started = time.perf_counter()
    tables, accuracies = [], []
    for seed in range(args.seeds):
        table, accuracy = run_seed(seed, args.epochs)
        tables.append(table)
        accuracies.append(accuracy)
        print(f"seed {seed} done ({time.perf_counter() - started:.0f}s)", flush=True)
    pooled = pd.concat(tables, ignore_index=True)
    result = evaluate(pooled[["sample_id", "likelihood", "kind"]], pooled[["sample_id", "plain"]].rename(columns={"plain": "correct"}),
                      compare=pooled[["sample_id", "weighted"]].rename(columns={"weighted": "correct"}), by="kind")
    accuracy = {k: float(np.mean([a[k] for a in accuracies])) for k in accuracies[0]}
    by_slice = result.set_index("slice")
    # evaluate reproduces the benchmark's own figures on the kind slices (equal test counts per seed)
    for run, column in (("plain", "value"), ("weighted", "compare")):
        for kind in ("rare", "common"):
            assert abs(by_slice.loc[f"kind={kind}", column] - accuracy[f"{run}_{kind}"]) < 1e-9, (run, kind)
    info = machine()
    seconds = time.perf_counter() - started
    write_results("evaluate_equity", {"settings": vars(args), "machine": info, "seconds": seconds, "accuracy": accuracy,
                                      "evaluate": result.to_dict("records")},
                  render(result, accuracy, args.seeds, args.epochs, seconds, info))
    print(render(result, accuracy, args.seeds, args.epochs, seconds, info))


if __name__ == "__main__":
    main()
