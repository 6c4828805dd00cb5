"""How a model does by appearance rarity: its metric per likelihood slice, with bootstrap intervals.

:func:`evaluate` joins a model's per-sample results (a correctness, a loss or a score per sample
id) to the samples' likelihoods (a bank, or a ``score`` table of new images placed in one) and
gives the metric over all samples, the rare tail (L below 0.5) against the rest, each rarity bin
(equal counts, rarest first) and, with ``by``, each class and its tail; with ``compare``, a second
run on the same ids (plain against weighted training) beside it, with the paired difference.
For a detector, :func:`evaluate_detections` gives each slice pycocotools' COCOeval AP on its images.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pandas as pd

from ._optional import require
from ._validation import check_positive_int
from .options import Option
from .weights import TAIL_BELOW

__all__ = ["EVALUATE_OPTIONS", "METRIC_COLUMNS", "evaluate", "evaluate_detections", "likelihood_table", "rarity_slices", "read_table"]

# The per-sample columns a results file may hold, in the order one is chosen when it holds several.
METRIC_COLUMNS = ("correct", "loss", "score")


def _check_tail(value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1:
        raise ValueError(f"tail must be a number in (0, 1), got {value!r}")


def _check_bootstrap(value) -> None:
    check_positive_int(value, "bootstrap", minimum=0)


EVALUATE_OPTIONS = (
    Option("predictions", None, "path", "the model's results: per sample, CSV, Parquet or JSON lines with sample_id and a "
           "correct, loss or score column (object banks: the object ids); with --ground-truth a COCO results JSON", parse=Path,
           required=True),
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
    Option("ground_truth", None, "path", "a COCO annotation file: --predictions (and --compare) are then COCO results files and "
           "each slice's metric is pycocotools' COCOeval AP on its images (pip install 'datasetequity[coco]')", parse=Path,
           default_text="none: per-sample results"),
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


def likelihood_table(likelihoods) -> pd.DataFrame:
    """The ``sample_id``/``likelihood`` table of a bank (object, folder or bank.parquet), a DataFrame
    or a table file (a ``score`` output), ids as text."""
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


def rarity_slices(table: pd.DataFrame, bins: int, tail: float, by: str | None) -> list[tuple[str, str, np.ndarray]]:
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
             tail: float = TAIL_BELOW, bootstrap: int = 1000, seed: int = 0, ground_truth=None) -> pd.DataFrame:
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

    With ``ground_truth`` (a COCO annotation file), ``predictions`` and ``compare`` are COCO
    results files and each slice's value is COCOeval's AP on its images:
    :func:`evaluate_detections`.
    """
    if ground_truth is not None:
        if metric is not None or by is not None:
            raise ValueError("with ground_truth the metric is COCO AP on the whole image set of each slice; metric= and by= "
                             "(per-class slices) are for per-sample results")
        return evaluate_detections(likelihoods, predictions, ground_truth, compare=compare, bins=bins, tail=tail)
    for option, value in zip(EVALUATE_OPTIONS[4:], (bins, tail, bootstrap, seed)):
        option.check_value(value)
    known = likelihood_table(likelihoods)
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
    for kind, name, mask in rarity_slices(table, bins, tail, by):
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


# -- detection: COCO AP per slice ------------------------------------------------------------------
# COCOeval takes each image once (it de-duplicates params.imgIds), so a slice's AP has no bootstrap
# interval here: a resample with repeats would be evaluated as the set of its distinct images.

def _coco(ground_truth):
    """A pycocotools COCO of ``ground_truth`` (a path or a COCO object), built quietly."""
    coco_module = require("pycocotools.coco", "coco")
    if isinstance(ground_truth, coco_module.COCO):
        return ground_truth
    path = Path(ground_truth)
    if not path.is_file():
        raise FileNotFoundError(f"no such COCO annotation file: {path}")
    with contextlib.redirect_stdout(io.StringIO()):
        return coco_module.COCO(str(path))


def _coco_results(coco, detections, name: str):
    """``detections`` (a COCO results file or list) loaded against ``coco``; ids it names that the
    ground truth lacks are refused by name."""
    if isinstance(detections, (str, Path)):
        path = Path(detections)
        if not path.is_file():
            raise FileNotFoundError(f"no such COCO results file: {path}")
        detections = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(detections, list) or not all(isinstance(d, dict) for d in detections):
        raise ValueError(f"{name}: expected a COCO results list of {{image_id, category_id, bbox, score}}")
    for position, detection in enumerate(detections):
        score = detection.get("score")
        if not isinstance(score, (int, float)) or not np.isfinite(score):
            raise ValueError(f"{name}[{position}]: score must be a finite number, got {score!r}")
    unknown = sorted({str(d.get("image_id")) for d in detections} - {str(i) for i in coco.getImgIds()})
    if unknown:
        raise ValueError(f"{name} names {len(unknown)} image id(s) that the ground truth does not hold, e.g. {unknown[:3]}")
    if not detections:
        return None
    with contextlib.redirect_stdout(io.StringIO()):
        return coco.loadRes(detections)


def _average_precision(coco, results, image_ids: list, iou_type: str) -> tuple[float, float]:
    """COCOeval's AP (IoU 0.50:0.95) and AP50 on ``image_ids``; nan where the slice has no ground truth."""
    from pycocotools.cocoeval import COCOeval

    if results is None:  # no detection at all: nothing found, AP 0 where there is something to find
        return (0.0, 0.0) if coco.getAnnIds(imgIds=image_ids) else (float("nan"), float("nan"))
    evaluator = COCOeval(coco, results, iou_type)
    evaluator.params.imgIds = image_ids
    with contextlib.redirect_stdout(io.StringIO()):
        evaluator.evaluate()
        evaluator.accumulate()
        evaluator.summarize()
    ap, ap50 = evaluator.stats[0], evaluator.stats[1]
    return (float("nan") if ap < 0 else float(ap)), (float("nan") if ap50 < 0 else float(ap50))


def evaluate_detections(likelihoods, detections, ground_truth, *, compare=None, bins: int = 10, tail: float = 0.5,
                        iou_type: str = "bbox") -> pd.DataFrame:
    """A detector's COCO AP per slice of appearance rarity.

    Parameters
    ----------
    likelihoods : a frame bank (folder, ``LikelihoodBank``) or table of the COCO images, its
        ``sample_id`` the COCO image id as text (what ``--dataset coco`` gives).
    detections : a COCO results file (JSON list of ``image_id, category_id, bbox, score``) or list.
    ground_truth : the COCO annotation file the detections are scored against (or a ``COCO``).
    compare : a second detector's results on the same ground truth (e.g. trained with the weights).
    bins, tail : as in :func:`~datasetequity.evaluation.evaluate`.
    iou_type : ``"bbox"`` or ``"segm"``, COCOeval's.

    Returns
    -------
    One row per slice: ``kind``, ``slice``, ``n`` (images), ``boxes`` (ground-truth boxes),
    ``value`` (AP at IoU 0.50:0.95, COCOeval's ``stats[0]``) and ``ap50``; with ``compare`` also
    ``compare``, ``compare_ap50`` and ``difference`` (compare minus value). Every ground-truth image
    needs a likelihood (one without is refused by name); ``attrs["without_results"]`` counts the
    likelihood rows the ground truth does not hold.
    """
    if iou_type not in ("bbox", "segm"):
        raise ValueError(f"iou_type must be 'bbox' or 'segm', got {iou_type!r}")
    for option, value in zip(EVALUATE_OPTIONS[4:6], (bins, tail)):
        option.check_value(value)
    known = likelihood_table(likelihoods)
    if known.attrs.get("unit") == "object":
        raise ValueError("these likelihoods are of objects (boxes); COCO AP by rarity slices images: evaluate it against a "
                         "frame bank of the same images (analyze without --unit object)")
    coco = _coco(ground_truth)
    image_ids = {str(i): i for i in coco.getImgIds()}
    missing = sorted(set(image_ids) - set(known["sample_id"]))
    if missing:
        raise ValueError(f"{len(missing)} ground-truth image id(s) have no likelihood, e.g. {missing[:3]}: the bank's sample ids "
                         "must be the COCO image ids (as --dataset coco names them); score those images against the bank first")
    table = known[known["sample_id"].isin(image_ids)].reset_index(drop=True)
    mine = _coco_results(coco, detections, "detections")
    theirs = _coco_results(coco, compare, "compare") if compare is not None else None
    rows = []
    for kind, name, mask in rarity_slices(table, bins, tail, None):
        ids = [image_ids[s] for s in table.loc[mask, "sample_id"]]
        row = {"kind": kind, "slice": name, "n": len(ids), "boxes": len(coco.getAnnIds(imgIds=ids)) if ids else 0}
        row["value"], row["ap50"] = _average_precision(coco, mine, ids, iou_type) if ids else (float("nan"), float("nan"))
        if compare is not None:
            row["compare"], row["compare_ap50"] = _average_precision(coco, theirs, ids, iou_type) if ids else (float("nan"),) * 2
            row["difference"] = row["compare"] - row["value"]
        rows.append(row)
    out = pd.DataFrame(rows)
    out.attrs.update(metric=f"COCO AP ({iou_type})", without_results=int(len(known) - len(table)), tail=tail)
    return out
