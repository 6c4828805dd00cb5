"""Evidence for ``select``: which pool images to label next, judged by training on them.

A base training set of scikit-learn digits holds a rare kind (inverted, night, blurred; the equity
benchmark's styles) on 1% of its images; an unlabeled pool drawn from the same digits holds it on
5%. Each method picks a budget of pool images (1%, 5% and 10% of the base); the equity benchmark's
small CNN is trained on base + picks (plain cross-entropy, 20 epochs) and tested on held-out digits,
half of them in the rare kind. Methods:

- ``select`` (this library, the default bank fitted on the base, the pool placed in it), and
  ``select, radius q99`` with the radius at the bank's novelty threshold (its first default);
- ``random``;
- ``k-center`` greedy coreset on the same space (Lightly's method: each pick the pool image
  farthest from the base and the picks so far);
- ``uniqueness`` (FiftyOne Brain's idea): the pool images farthest from their nearest base or pool
  neighbours, top of the list;
- ``oracle``: rare-kind pool images chosen by their labels (random among them).

Features: EfficientNet-Lite0 embeddings and the raw pixels. Reported per kind, feature space and
budget: rare and common test accuracy (means over seeds, with the seed-to-seed standard deviation),
the rare kind's share of the picks, and ``evaluate``'s accuracy on the test images that the bank
calls rare (L < 0.5 when placed). ``--timing`` also times ``select`` of 1,000 from 100,000 embedded
images (1,280 features, a bank of 10,000), the issue's bound being 60 s.

    python benchmarks/selection.py [--seeds 5] [--epochs 20] [--kinds invert night blur] [--timing]
    python benchmarks/selection.py --timing-only   # then, alone on the cores: adds the timing to the file

Writes benchmarks/results/selection.md and .json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import RESULTS, machine, markdown_table, write_results  # noqa: E402
from run import _digits_variants, digits_embeddings, train_and_test  # noqa: E402

from datasetequity import DatasetEquity, evaluate, select  # noqa: E402
from datasetequity.selection import pick_spread  # noqa: E402

KINDS = ("invert", "night", "blur")
BUDGETS = (0.01, 0.05, 0.10)
METHODS = ("select", "select, radius q99", "random", "k-center", "uniqueness", "oracle")
BASE_SHARE, POOL_SHARE = 0.01, 0.05


def split(kind: str, seed: int) -> dict:
    """Base, pool and test index sets of the digits with the rare kind's masks."""
    from sklearn.model_selection import train_test_split

    y = _digits_variants(kind)["y"]
    rng = np.random.default_rng(seed)
    world, test = train_test_split(np.arange(len(y)), test_size=0.3, stratify=y, random_state=seed)
    base, pool = train_test_split(world, test_size=0.5, stratify=y[world], random_state=seed)
    return {"base": base, "pool": pool, "test": test, "rare_base": rng.random(len(base)) < BASE_SHARE,
            "rare_pool": rng.random(len(pool)) < POOL_SHARE, "rare_test": rng.permutation(len(test)) < len(test) // 2}


def features(kind: str, space: str, index: np.ndarray, rare: np.ndarray) -> np.ndarray:
    variants = _digits_variants(kind)
    if space == "embeddings":
        plain, styled = digits_embeddings(kind, "plain"), digits_embeddings(kind, "styled")
    else:
        plain, styled = variants["plain"].reshape(len(variants["y"]), -1), variants["styled"].reshape(len(variants["y"]), -1)
    return np.where(rare[:, None], styled[index], plain[index])


def k_center(space_base: np.ndarray, space_pool: np.ndarray, budget: int) -> np.ndarray:
    """Greedy k-center (Sener & Savarese's coreset, Lightly's CORESET): the pool image farthest from
    the base and the picks so far, one at a time."""
    from sklearn.metrics import pairwise_distances

    nearest = pairwise_distances(space_pool, space_base).min(axis=1)
    picks = []
    for _ in range(budget):
        best = int(np.argmax(nearest))
        picks.append(best)
        nearest = np.minimum(nearest, pairwise_distances(space_pool, space_pool[best:best + 1])[:, 0])
        nearest[picks] = -1
    return np.array(picks)


def uniqueness(space_base: np.ndarray, space_pool: np.ndarray, budget: int, k: int = 3) -> np.ndarray:
    """FiftyOne Brain's uniqueness, as its docs describe it: a sample's distance to its nearest
    neighbours among all samples (here the mean over k = 3), the most unique first."""
    from sklearn.neighbors import NearestNeighbors

    everything = np.vstack([space_base, space_pool])
    distances, _ = NearestNeighbors(n_neighbors=k + 1).fit(everything).kneighbors(space_pool)
    return np.argsort(-distances[:, 1:].mean(axis=1), kind="stable")[:budget]


def choose(method: str, fitted, base_x, pool_x, rare_pool, budget: int, rng) -> np.ndarray:
    if method == "select":
        picks = select(fitted, pool_x, budget)
        return picks["sample_id"].astype(int).to_numpy()
    if method == "select, radius q99":  # the first default radius, the bank's novelty threshold
        threshold = select(fitted, pool_x, 1).attrs["novelty_threshold"]
        return select(fitted, pool_x, budget, radius=threshold)["sample_id"].astype(int).to_numpy()
    if method == "random":
        return rng.choice(len(pool_x), budget, replace=False)
    if method == "oracle":
        rare = np.flatnonzero(rare_pool)
        chosen = rng.choice(rare, min(budget, len(rare)), replace=False)
        rest = rng.choice(np.flatnonzero(~rare_pool), budget - len(chosen), replace=False)
        return np.r_[chosen, rest]
    space_base, space_pool = fitted.space_, fitted.space_of(pool_x)
    return k_center(space_base, space_pool, budget) if method == "k-center" else uniqueness(space_base, space_pool, budget)


def training_task(kind: str, parts: dict, picked: np.ndarray) -> dict:
    import torch

    variants = _digits_variants(kind)
    y = variants["y"]
    index = np.r_[parts["base"], parts["pool"][picked]]
    rare = np.r_[parts["rare_base"], parts["rare_pool"][picked]]
    images = np.where(rare[:, None, None], variants["styled"][index], variants["plain"][index])
    test = parts["test"]
    test_images = np.where(parts["rare_test"][:, None, None], variants["styled"][test], variants["plain"][test])
    to_tensor = lambda a: torch.tensor(a[:, None] / 16.0, dtype=torch.float32)  # noqa: E731
    return {"train": (to_tensor(images), torch.tensor(y[index])), "test": (to_tensor(test_images), torch.tensor(y[test])),
            "rare_test": parts["rare_test"], "n_classes": 10}


def run_cell(kind: str, space: str, seed: int, epochs: int) -> list[dict]:
    parts = split(kind, seed)
    base_x = features(kind, space, parts["base"], parts["rare_base"])
    pool_x = features(kind, space, parts["pool"], parts["rare_pool"])
    test_x = features(kind, space, parts["test"], parts["rare_test"])
    fitted = DatasetEquity(seed=seed).fit(base_x)
    test_placed = fitted.place(test_x, sample_ids=[str(i) for i in range(len(test_x))])
    rows = []
    for share in BUDGETS:
        budget = max(1, round(share * len(parts["base"])))
        for method in METHODS:
            rng = np.random.default_rng(seed * 1000 + int(share * 100))
            started = time.perf_counter()
            picked = choose(method, fitted, base_x, pool_x, parts["rare_pool"], budget, rng)
            choose_s = time.perf_counter() - started
            result = train_and_test(training_task(kind, parts, picked), method, None, seed, epochs, per_sample=True)
            predictions = {"sample_id": [str(i) for i in range(len(test_x))], "correct": result["correct"]}
            sliced = evaluate(test_placed, pd.DataFrame(predictions), bootstrap=0).set_index("slice")
            rows.append({"kind": kind, "space": space, "seed": seed, "budget_share": share, "budget": budget, "method": method,
                         "common": result["common"], "rare": result["rare"], "rare_picked": float(parts["rare_pool"][picked].mean()),
                         "tail_accuracy": float(sliced.loc["L < 0.5", "value"]), "tail_n": int(sliced.loc["L < 0.5", "n"]),
                         "choose_s": choose_s})
    return rows


def timing(repeats: int = 3) -> dict:
    """select of 1,000 from 100,000 embeddings (1,280 features) against a bank of 10,000, end to end
    (placing the pool in the bank, then picking), median of ``repeats``."""
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 1280)).astype(np.float32)

    def draw(n):
        return (centres[rng.integers(0, 40, n)] + rng.normal(scale=0.6, size=(n, 1280))).astype(np.float32)

    fitted = DatasetEquity(seed=0).fit(draw(10_000))
    pool = draw(100_000)
    ids = [str(i) for i in range(len(pool))]
    times, pick_times = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        picks = select(fitted, pool, 1000, sample_ids=ids)
        times.append(time.perf_counter() - started)
        space = fitted.space_of(pool)
        started = time.perf_counter()
        pick_spread(space, np.ones(len(space)), 1000, float(picks.attrs["radius"]))
        pick_times.append(time.perf_counter() - started)
    return {"bank": 10_000, "pool": 100_000, "budget": 1000, "features": 1280, "seconds": times, "median_s": float(np.median(times)),
            "pick_only_median_s": float(np.median(pick_times))}


def summarise(rows: list[dict]) -> list[dict]:
    keys = sorted({(r["kind"], r["space"], r["budget_share"], r["method"]) for r in rows},
                  key=lambda k: (KINDS.index(k[0]) if k[0] in KINDS else 99, k[1], k[2], METHODS.index(k[3])))
    out = []
    for kind, space, share, method in keys:
        mine = [r for r in rows if (r["kind"], r["space"], r["budget_share"], r["method"]) == (kind, space, share, method)]
        entry = {"kind": kind, "space": space, "budget_share": share, "method": method, "budget": mine[0]["budget"], "seeds": len(mine)}
        for metric in ("common", "rare", "rare_picked", "tail_accuracy", "choose_s"):
            values = np.array([r[metric] for r in mine], dtype=float)
            entry[metric], entry[f"{metric}_sd"] = float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0
        out.append(entry)
    return out


def verdicts(summary: list[dict], rows: list[dict]) -> list[dict]:
    """Per kind, space and budget: does select beat random and k-center on rare accuracy by more
    than their seed-to-seed spread (the larger of the two standard deviations), at <= 1 point of
    common accuracy against random? Beside it the paired reading: the per-seed difference (the
    same base, pool and test split in both) and its standard deviation."""
    out = []
    for entry in (e for e in summary if e["method"] == "select"):
        cell = (entry["kind"], entry["space"], entry["budget_share"])
        same = {e["method"]: e for e in summary if (e["kind"], e["space"], e["budget_share"]) == cell}
        mine = {r["seed"]: r["rare"] for r in rows if (r["kind"], r["space"], r["budget_share"]) == cell and r["method"] == "select"}
        margins = {m: entry["rare"] - same[m]["rare"] for m in ("random", "k-center")}
        spread = {m: max(entry["rare_sd"], same[m]["rare_sd"]) for m in ("random", "k-center")}
        paired = {}
        for m in ("random", "k-center"):
            theirs = {r["seed"]: r["rare"] for r in rows if (r["kind"], r["space"], r["budget_share"]) == cell and r["method"] == m}
            differences = np.array([mine[s] - theirs[s] for s in sorted(mine) if s in theirs])
            paired[m] = float(differences.std(ddof=1)) if len(differences) > 1 else float("nan")
        common_cost = same["random"]["common"] - entry["common"]
        beats = all(margins[m] > spread[m] for m in margins) and common_cost <= 0.01
        beats_paired = all(margins[m] > paired[m] for m in margins) and common_cost <= 0.01
        out.append({"kind": entry["kind"], "space": entry["space"], "budget_share": entry["budget_share"],
                    "margin_random": margins["random"], "margin_kcenter": margins["k-center"],
                    "spread_random": spread["random"], "spread_kcenter": spread["k-center"],
                    "paired_sd_random": paired["random"], "paired_sd_kcenter": paired["k-center"],
                    "common_cost": common_cost, "beats": beats, "beats_paired": beats_paired})
    return out


def write(rows, seconds, args, timed) -> None:
    summary = summarise(rows)
    verdict = verdicts(summary, rows)
    seeds = sorted({r["seed"] for r in rows})
    lines = ["# Selection: which pool images to label next, judged by training on them", "",
             f"Command: `python benchmarks/selection.py --seeds {args.seeds} --epochs {args.epochs} --kinds {' '.join(args.kinds)}"
             f"{' --timing' if args.timing and not (timed or {}).get('alone') else ''}`"
             f"{', then `--timing-only` alone on the cores' if (timed or {}).get('alone') else ''} on {machine()['date']}, 2 cores. "
             f"Time: {seconds:.0f} s.", "",
             f"Scikit-learn digits: a base set with the rare kind on {BASE_SHARE:.0%} of its images, an unlabeled pool from the same "
             f"digits with it on {POOL_SHARE:.0%}; each method picks a budget of pool images ({', '.join(f'{b:.0%}' for b in BUDGETS)} "
             "of the base), the equity benchmark's CNN is trained on base + picks (plain CE, "
             f"{args.epochs} epochs) and tested on held-out digits, half in the rare kind. Seeds {seeds}. 'rare picked': the rare "
             "kind's share of the picks; 'tail acc.': evaluate's accuracy on the test images the base bank calls rare (L < 0.5 "
             "when placed). ± the seed-to-seed standard deviation. select: the library's default bank on the base, its default "
             "radius (the bank's spacing); 'select, radius q99': the radius at the bank's novelty threshold instead; k-center: greedy coreset on the same PCA space (Lightly); uniqueness: mean distance to the 3 nearest "
             "base or pool images, highest first (FiftyOne Brain's idea); oracle: rare-kind images by their labels.", ""]
    for kind in args.kinds:
        for space in ("embeddings", "pixels"):
            cell = [e for e in summary if e["kind"] == kind and e["space"] == space]
            if not cell:
                continue
            lines += [f"## {kind}, {space}", ""]
            table = [[f"{e['budget_share']:.0%} ({e['budget']})", e["method"], f"{e['rare']:.3f} ± {e['rare_sd']:.3f}",
                      f"{e['common']:.3f} ± {e['common_sd']:.3f}", f"{e['rare_picked']:.0%}", f"{e['tail_accuracy']:.3f}"] for e in cell]
            lines += [markdown_table(["budget", "method", "rare acc.", "common acc.", "rare picked", "tail acc."], table)]
    lines += ["## Does select beat random and k-center?", "",
              "The issue's bar: rare accuracy ahead by more than the seed-to-seed spread (the larger standard deviation of the "
              "two methods' results), at <= 1 point of common accuracy against random. 'paired sd': the standard deviation of "
              "the per-seed difference (both methods on the same base, pool and test split), the spread of the comparison "
              "itself; 'beats (paired)' reads the bar with it.", ""]
    table = [[v["kind"], v["space"], f"{v['budget_share']:.0%}", f"{v['margin_random']:+.3f} ({v['spread_random']:.3f}; "
              f"{v['paired_sd_random']:.3f})", f"{v['margin_kcenter']:+.3f} ({v['spread_kcenter']:.3f}; {v['paired_sd_kcenter']:.3f})",
              f"{-v['common_cost'] * 100:+.1f}", "✓" if v["beats"] else "✗", "✓" if v["beats_paired"] else "✗"] for v in verdict]
    lines += [markdown_table(["kind", "space", "budget", "rare vs random (spread; paired sd)", "rare vs k-center (spread; paired sd)",
                              "common vs random (points)", "beats both", "beats both (paired)"], table)]
    lines += [f"select beats both in {sum(v['beats'] for v in verdict)} of {len(verdict)} cells by the issue's bar, in "
              f"{sum(v['beats_paired'] for v in verdict)} by the paired reading; it is ahead of random in "
              f"{sum(v['margin_random'] > 0 for v in verdict)} and of k-center in {sum(v['margin_kcenter'] > 0 for v in verdict)}.", ""]
    if timed:
        lines += ["## Speed", "", f"select of {timed['budget']:,} from {timed['pool']:,} embeddings ({timed['features']:,} features) "
                  f"against a bank of {timed['bank']:,}, end to end (placing the pool, then picking): median "
                  f"{timed['median_s']:.1f} s of {len(timed['seconds'])} runs ({', '.join(f'{s:.1f}' for s in timed['seconds'])}); the "
                  f"picking alone {timed['pick_only_median_s']:.1f} s. The issue's bound: 60 s.", ""]
    write_results("selection", {"machine": machine(), "args": {"seeds": args.seeds, "epochs": args.epochs, "kinds": list(args.kinds)},
                                "rows": rows, "summary": summary, "verdicts": verdict, "timing": timed,
                                "seconds": seconds}, "\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--kinds", nargs="+", default=list(KINDS))
    parser.add_argument("--spaces", nargs="+", default=["embeddings", "pixels"])
    parser.add_argument("--timing", action="store_true", help="also time select of 1,000 from 100,000")
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: write the Markdown again from the JSON")
    parser.add_argument("--timing-only", action="store_true",
                        help="time select alone (run it with nothing else on the cores) and add it to the results file's rows")
    args = parser.parse_args()
    started = time.perf_counter()
    if args.rewrite:
        import json

        kept = json.loads((RESULTS / "selection.json").read_text())
        args.seeds, args.epochs, args.kinds = kept["args"]["seeds"], kept["args"]["epochs"], kept["args"]["kinds"]
        args.timing = kept["timing"] is not None
        write(kept["rows"], kept["seconds"], args, kept["timing"])
        return
    if args.timing_only:
        import json

        kept = json.loads((RESULTS / "selection.json").read_text())
        args.seeds, args.epochs, args.kinds, args.timing = kept["args"]["seeds"], kept["args"]["epochs"], kept["args"]["kinds"], True
        write(kept["rows"], kept["seconds"], args, {**timing(), "alone": True})
        return
    timed = timing() if args.timing else None
    if timed:
        print(f"timing: median {timed['median_s']:.1f} s", flush=True)
    rows = []
    for kind in args.kinds:
        for space in args.spaces:
            for seed in range(args.seeds):
                rows += run_cell(kind, space, seed, args.epochs)
                print(f"{kind} {space} seed {seed} done ({time.perf_counter() - started:.0f} s)", flush=True)
                write(rows, time.perf_counter() - started, args, timed)
    write(rows, time.perf_counter() - started, args, timed)


if __name__ == "__main__":
    main()
