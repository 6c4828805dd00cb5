"""Object banks: likelihoods within each class, and what the objects say about their frames.

An object bank (``analyze --unit object``, see :mod:`datasetequity.sources.objects`) has one
row per annotated box, with ``frame_id`` and ``class`` columns. Over all objects, a common
class makes every one of its members common; :func:`class_likelihoods` measures each object
among the objects of its own class too (``likelihood_in_class``), with the same estimator and
settings, so that a rare-looking car is rare among cars. :func:`frame_summary` turns the
objects back into one row per frame (its rarest object), for training that weights frames.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

__all__ = ["MIN_CLASS_OBJECTS", "class_likelihoods", "frame_summary", "has_object_columns", "is_object_bank"]

# A class with fewer objects is not measured on its own (its objects keep their likelihood
# among all objects): a handful of samples has no neighbourhood structure to measure.
MIN_CLASS_OBJECTS = 10


def is_object_bank(table: pd.DataFrame) -> bool:
    """Whether a bank's table holds objects: as its bank says (``attrs["unit"]``, set by
    ``LikelihoodBank.to_pandas`` from bank.json); a table from elsewhere, by its ``frame_id`` and
    ``class`` columns. A frame-level bank with columns of those names is not taken for objects."""
    unit = table.attrs.get("unit")
    if unit is not None:
        return unit == "object"
    return has_object_columns(table)


def has_object_columns(table: pd.DataFrame) -> bool:
    """Whether ``table`` has what an object bank's rows carry: a ``frame_id`` and a ``class``."""
    return "frame_id" in table.columns and "class" in table.columns


def class_likelihoods(estimator, embeddings: np.ndarray, classes, overall: np.ndarray,
                      min_objects: int = MIN_CLASS_OBJECTS) -> tuple[np.ndarray, dict]:
    """Each object's likelihood among the objects of its class.

    ``estimator`` is the fitted :class:`~datasetequity.DatasetEquity` of all objects; a copy
    with its parameters is fitted on each class's embeddings. Classes with fewer than
    ``min_objects`` objects keep ``overall`` (their likelihood among all objects), with a
    warning naming them. Returns the values (in the rows' order) and a record for
    ``bank.json``: which classes were measured on their own, with how many objects.
    """
    from sklearn.base import clone

    from .likelihood_estimators import reads_clusters

    # Only each class's likelihood is kept: its t-SNE and clusters are fitted only where the likelihood is made from them.
    per_class = clone(estimator) if reads_clusters(estimator.likelihood) else clone(estimator).set_params(clusters="skip")
    classes = np.asarray([str(c) for c in classes], dtype=object)
    values = np.asarray(overall, dtype=np.float64).copy()
    measured, too_small = {}, {}
    for name in sorted(set(classes)):
        rows = np.flatnonzero(classes == name)
        if len(rows) < min_objects:
            too_small[name] = int(len(rows))
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the whole fit's warnings were said once already
            values[rows] = clone(per_class).fit(embeddings[rows]).likelihood_
        measured[name] = int(len(rows))
    if too_small:
        shown = ", ".join(f"{name} ({count})" for name, count in sorted(too_small.items()))
        warnings.warn(f"classes with fewer than {min_objects} objects keep their likelihood among all objects as "
                      f"likelihood_in_class: {shown}", UserWarning, stacklevel=2)
    return values, {"estimator": estimator.likelihood, "min_objects": int(min_objects), "measured": measured, "too_small": too_small}


def frame_summary(table: pd.DataFrame) -> pd.DataFrame:
    """One row per frame of an object bank: how many objects it has and its rarest one.

    Columns: ``frame_id``, ``n_objects``, ``likelihood`` (the lowest object likelihood of the
    frame: a frame is as rare as its rarest object), ``rarest_object``, ``rarest_class``, and,
    where the bank has it, ``likelihood_in_class`` (the lowest within-class likelihood) with
    ``rarest_in_class_object``. Frames are in order of first appearance in the bank; frames
    whose every box was refused (too small) are not in it: they have no object likelihood.
    """
    if not has_object_columns(table):
        raise ValueError("not an object bank: frame summaries need the frame_id and class columns of analyze --unit object")
    order = table.reset_index(drop=True)
    groups = order.groupby("frame_id", sort=False)
    rarest = order.loc[groups["likelihood"].idxmin()]
    summary = pd.DataFrame({
        "frame_id": rarest["frame_id"].to_numpy(),
        "n_objects": groups.size().loc[rarest["frame_id"]].to_numpy(),
        "likelihood": rarest["likelihood"].to_numpy(dtype=np.float64),
        "rarest_object": rarest["sample_id"].to_numpy(),
        "rarest_class": rarest["class"].to_numpy(),
    })
    if "frame_path" in order.columns:
        summary.insert(1, "path", rarest["frame_path"].to_numpy())
    if "likelihood_in_class" in order.columns:
        in_class = order.loc[groups["likelihood_in_class"].idxmin()].set_index("frame_id").loc[summary["frame_id"]]
        summary["likelihood_in_class"] = in_class["likelihood_in_class"].to_numpy(dtype=np.float64)
        summary["rarest_in_class_object"] = in_class["sample_id"].to_numpy()
    return summary
