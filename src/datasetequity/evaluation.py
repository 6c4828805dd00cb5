"""How a model does by appearance rarity: its metric per likelihood slice, with bootstrap intervals.

:func:`evaluate` joins a model's per-sample results (a correctness, a loss or a score per sample
id) to the samples' likelihoods (a bank, or a ``score`` table of new images placed in one) and
gives the metric over all samples, the rare tail (L below 0.5) against the rest, each rarity bin
(equal counts, rarest first) and, with ``by``, each class and its tail; with ``compare``, a second
run on the same ids (plain against weighted training) beside it, with the paired difference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ._validation import check_positive_int
from .options import Option
from .weights import TAIL_BELOW

__all__ = ["EVALUATE_OPTIONS", "METRIC_COLUMNS", "evaluate", "read_table"]

# The per-sample columns a results file may hold, in the order one is chosen when it holds several.
METRIC_COLUMNS = ("correct", "loss", "score")


def _check_tail(value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1:
        raise ValueError(f"tail must be a number in (0, 1), got {value!r}")


def _check_bootstrap(value) -> None:
    check_positive_int(value, "bootstrap", minimum=0)


EVALUATE_OPTIONS = (
    Option("predictions", None, "path", "the model's per-sample results: CSV, Parquet or JSON lines with sample_id and a "
           "correct, loss or score column (object banks: the object ids)", parse=Path, required=True),
    Option("compare", None, "path", "a second run's results on the same ids (e.g. trained with the weights): shown beside the "
           "first, with the difference (compare minus predictions) per slice", parse=Path, default_text="none"),
    Option("metric", None, "str", "the results column to average", default_text="the first of correct, loss, score present"),
    Option("by", None, "str", "also slice by this column (of the results file, else of the likelihoods' table), e.g. the class",
           default_text="no class slices"),
    Option("bins", 10, "int", "rarity bins of equal counts, rarest first", parse=int,
           check=lambda value: check_positive_int(value, "bins")),
    Option("tail", TAIL_BELOW, "float", "the rare tail: samples with likelihood below this", parse=float, check=_check_tail),
    Option("bootstrap", 1000, "int", "bootstrap resamples for the 95% intervals (0: none)", parse=int, check=_check_bootstrap),
    Option("seed", 0, "int", "seed of the bootstrap", parse=int, check=lambda value: check_positive_int(value, "seed", minimum=0)),
)


def read_table(path) -> pd.DataFrame:
    """A results or likelihood table from CSV, Parquet or JSON lines (by its suffix)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        table = pd.read_parquet(path)
    elif suffix in (".jsonl", ".json"):
        table = pd.read_json(path, lines=suffix == ".jsonl")
    elif suffix == ".csv":
        table = pd.read_csv(path, dtype={"sample_id": str})
    else:
        raise ValueError(f"{path}: expected a .csv, .parquet, .json or .jsonl file")
    if "sample_id" not in table.columns:
        raise ValueError(f"{path} has no sample_id column; its columns: {list(table.columns)}")
    table["sample_id"] = table["sample_id"].astype(str)
    return table


def _likelihood_table(likelihoods) -> pd.DataFrame:
    from .bank import LikelihoodBank

    if isinstance(likelihoods, LikelihoodBank):
        return likelihoods.to_pandas()
    if isinstance(likelihoods, pd.DataFrame):
        table = likelihoods.copy()
    else:
        path = Path(likelihoods)
        table = LikelihoodBank.load(path).to_pandas() if path.is_dir() or path.name == "bank.parquet" else read_table(path)
    for column in ("sample_id", "likelihood"):
        if column not in table.columns:
            raise ValueError(f"the likelihoods have no {column} column (a bank, or a score table, has both); got {list(table.columns)}")
    table["sample_id"] = table["sample_id"].astype(str)
    return table


def _results(predictions, name: str, metric: str | None) -> tuple[pd.DataFrame, str]:
    table = predictions.copy() if isinstance(predictions, pd.DataFrame) else read_table(predictions)
    table["sample_id"] = table["sample_id"].astype(str)
    if metric is None:
        metric = next((c for c in METRIC_COLUMNS if c in table.columns), None)
        if metric is None:
            raise ValueError(f"{name} has none of the columns {list(METRIC_COLUMNS)}; name the one to average (metric=)")
    if metric not in table.columns:
        raise ValueError(f"{name} has no column {metric!r}; its columns: {list(table.columns)}")
    values = pd.to_numeric(table[metric], errors="coerce")
    bad = table.loc[values.isna() | ~np.isfinite(values.fillna(0.0)), "sample_id"].tolist()
    if bad:
        raise ValueError(f"{name}: {len(bad)} sample(s) have no finite {metric}, e.g. {bad[:3]}")
    repeated = table.loc[table["sample_id"].duplicated(), "sample_id"].tolist()
    if repeated:
        raise ValueError(f"{name} gives {len(repeated)} sample id(s) twice, e.g. {repeated[:3]}")
    table[metric] = values.astype(np.float64)
    return table, metric


def _interval(values: np.ndarray, resamples: int, rng: np.random.Generator) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval of the mean of ``values`` (nan without resamples)."""
    if resamples == 0 or len(values) < 2:
        return float("nan"), float("nan")
    picks = rng.integers(0, len(values), size=(resamples, len(values)))
    means = values[picks].mean(axis=1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def _slices(table: pd.DataFrame, bins: int, tail: float, by: str | None) -> list[tuple[str, str, np.ndarray]]:
    """(kind, name, row mask) for every slice: all, the tail and the rest, the rarity bins, each class."""
    likelihood = table["likelihood"].to_numpy(dtype=np.float64)
    rank = np.argsort(np.argsort(likelihood, kind="stable"), kind="stable")  # rarest first
    edges = np.linspace(0, len(table), min(bins, len(table)) + 1).round().astype(int)
    out = [("all", "all", np.ones(len(table), dtype=bool)),
           ("tail", f"L < {tail:g}", likelihood < tail), ("tail", f"L >= {tail:g}", likelihood >= tail)]
    for number, (low, high) in enumerate(zip(edges[:-1], edges[1:]), start=1):
        mask = (rank >= low) & (rank < high)
        if mask.any():
            out.append(("bin", f"bin {number} of {len(edges) - 1} (L {likelihood[mask].min():.3g}-{likelihood[mask].max():.3g})", mask))
    if by is not None:
        for value in sorted(table[by].astype(str).unique()):
            mine = table[by].astype(str).to_numpy() == value
            out += [("class", f"{by}={value}", mine), ("class", f"{by}={value}, L < {tail:g}", mine & (likelihood < tail))]
    return out


def evaluate(likelihoods, predictions, *, compare=None, metric: str | None = None, by: str | None = None, bins: int = 10,
             tail: float = TAIL_BELOW, bootstrap: int = 1000, seed: int = 0) -> pd.DataFrame:
    """A model's metric per slice of appearance rarity.

    Parameters
    ----------
    likelihoods : LikelihoodBank, a bank folder, or a table (DataFrame, CSV/Parquet file) with
        ``sample_id`` and ``likelihood``, such as the one ``score`` writes for a test set.
    predictions : DataFrame or file (CSV, Parquet, JSON lines) of the model's results, one row
        per sample id, with a ``correct`` (0/1), ``loss`` or ``score`` column (``metric`` names it).
        Every id must have a likelihood: one that has none is refused by name, never dropped.
    compare : a second run's results on exactly the same ids (e.g. trained with the weights).
    by : a column (of the results, else of the likelihoods' table) to slice by as well.
    bins, tail, bootstrap, seed : rarity bins of equal counts (rarest first); the tail's bound
        on L; bootstrap resamples of each slice's 95% interval (paired for the difference).

    Returns
    -------
    One row per slice: ``kind`` (all, tail, bin, class), ``slice``, ``n``, ``value`` (the mean
    of the metric) and its ``ci_low``/``ci_high``; with ``compare`` also ``compare`` and its
    interval, and ``difference`` (compare minus value) with its paired interval.
    ``attrs``: the metric, and ``without_results``, the number of likelihood rows no result names.
    """
    for option, value in zip(EVALUATE_OPTIONS[4:], (bins, tail, bootstrap, seed)):
        option.check_value(value)
    known = _likelihood_table(likelihoods)
    results, metric = _results(predictions, "predictions", metric)
    unknown = sorted(set(results["sample_id"]) - set(known["sample_id"]))
    if unknown:
        raise ValueError(f"{len(unknown)} sample id(s) of the predictions have no likelihood, e.g. {unknown[:3]}: score those "
                         "images against the bank first (datasetequity score), or evaluate against the table that holds them")
    table = results.merge(known[[c for c in known.columns if c not in results.columns or c == "sample_id"]], on="sample_id")
    if compare is not None:
        other, _ = _results(compare, "compare", metric)
        mine, theirs = set(results["sample_id"]), set(other["sample_id"])
        if mine != theirs:
            only = sorted(mine ^ theirs)
            raise ValueError(f"predictions and compare hold other ids ({len(only)} in one only, e.g. {only[:3]}): a paired "
                             "comparison needs the same samples")
        table = table.merge(other[["sample_id", metric]].rename(columns={metric: "_compare"}), on="sample_id")
    if by is not None and by not in table.columns:
        raise ValueError(f"no column {by!r} in the predictions or the likelihoods; columns: {sorted(table.columns)}")
    rng = np.random.default_rng(seed)
    rows = []
    for kind, name, mask in _slices(table, bins, tail, by):
        values = table.loc[mask, metric].to_numpy(dtype=np.float64)
        row = {"kind": kind, "slice": name, "n": int(mask.sum()), "value": float(values.mean()) if len(values) else float("nan")}
        row["ci_low"], row["ci_high"] = _interval(values, bootstrap, rng)
        if compare is not None:
            theirs = table.loc[mask, "_compare"].to_numpy(dtype=np.float64)
            row["compare"] = float(theirs.mean()) if len(theirs) else float("nan")
            row["compare_ci_low"], row["compare_ci_high"] = _interval(theirs, bootstrap, rng)
            row["difference"] = row["compare"] - row["value"]
            row["difference_ci_low"], row["difference_ci_high"] = _interval(theirs - values, bootstrap, rng)
        rows.append(row)
    out = pd.DataFrame(rows)
    out.attrs.update(metric=metric, without_results=int(len(known) - len(table)), tail=tail)
    return out
