"""What to label next: pool images that fill a bank's rare regions, spread out.

:func:`select` places an unlabeled pool in a fitted bank (as ``score`` does, no refit) and picks
``budget`` of its images greedily. A candidate's *priority* is how rare its appearance is in
the bank, 1 - L (its likelihood as placed), or its novelty where that is higher (how far past the
bank's novelty threshold its nearest training sample lies: :func:`pick_priority`); its *gain* is
the priority times min(1, d / radius), d its distance in the fitted PCA space to the nearest
image picked so far. So the first pick is the rarest image, and a second image of the same rare
scene, closer than ``radius`` to the first, counts for less in proportion: the picks cover rare
regions instead of repeating one (a rarity-weighted farthest-point selection). A small floor on the priority lets the
last picks of a large budget spread over the common regions instead of stopping.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._validation import check_positive_int, check_sample_ids, finite_rows
from .options import Option
from .weights import TAIL_BELOW

__all__ = ["PRIORITY_FLOOR", "SELECT_OPTIONS", "class_budgets", "pick_priority", "pick_spread", "select"]

# The priority every candidate keeps, however common: once the rare regions are covered, a large
# budget goes on spreading (farthest-point) rather than picking arbitrary typical images.
PRIORITY_FLOOR = 0.01


def _check_radius(value) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0):
        raise ValueError(f"radius must be a positive number (a distance in the fitted PCA space), got {value!r}")


SELECT_OPTIONS = (
    Option("budget", None, "int", "how many pool images to pick", parse=int, required=True,
           check=lambda value: check_positive_int(value, "budget (--budget)")),
    Option("radius", None, "float", "near-duplicate distance in the fitted PCA space: a candidate closer than this to an "
           "earlier pick counts for that share of its rarity", parse=float, check=_check_radius,
           default_text="the bank's spacing, the median of its samples' nearest-neighbour distances"),
    Option("per_class", None, "str", "pick within each class, the budget split in proportion to the classes' counts in the "
           "pool: the pool samples' metadata column holding the class (class, for the boxes of an object bank)",
           default_text="one budget over the whole pool"),
)


def pick_spread(space, priority, budget: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy rarity-weighted farthest-point selection.

    Parameters
    ----------
    space : (n, d) array, the candidates' coordinates.
    priority : (n,) array of non-negative values, how much a candidate is wanted on its own.
    budget : how many to pick, at most n.
    radius : distance below which a candidate's gain shrinks in proportion to its distance to
        the nearest pick (gain = priority * min(1, distance / radius)).

    Returns
    -------
    order : (budget,) indices into ``space``, in the order picked.
    spacing : (budget,) each pick's distance to the nearest earlier pick (inf for the first).
    nearest_pick : (budget,) the position in ``order`` of that earlier pick (-1 for the first).
    """
    space = np.ascontiguousarray(space, dtype=np.float32)
    priority = np.asarray(priority, dtype=np.float64)
    n = len(space)
    check_positive_int(budget, "budget", maximum=n)
    if priority.shape != (n,) or not np.all(np.isfinite(priority)) or np.any(priority < 0):
        raise ValueError(f"priority must be {n} finite values >= 0, one per candidate")
    # Squared norms once; each pick's distances to all candidates in one matrix-vector product.
    norms = np.einsum("ij,ij->i", space, space)
    nearest = np.full(n, np.inf)
    owner = np.full(n, -1)
    taken = np.zeros(n, dtype=bool)
    order, spacing, nearest_pick = np.empty(budget, dtype=np.int64), np.empty(budget), np.empty(budget, dtype=np.int64)
    for step in range(budget):
        gain = priority * np.minimum(1.0, nearest / radius)
        gain[taken] = -1.0
        best = int(np.argmax(gain))  # ties: the lowest index, so the same inputs give the same picks
        order[step], spacing[step], nearest_pick[step] = best, nearest[best], owner[best]
        taken[best] = True
        distance = np.sqrt(np.maximum(norms + norms[best] - 2.0 * (space @ space[best]), 0.0))
        closer = distance < nearest
        nearest[closer], owner[closer] = distance[closer], step
    return order, spacing, nearest_pick


def _reasons(table: pd.DataFrame, threshold: float, tail: float) -> list[str]:
    out = []
    for row in table.itertuples(index=False):
        parts = []
        if row.likelihood < tail:
            parts.append(f"rare region: L {row.likelihood:.3f}, beside training sample {row.nearest_id}")
        if row.novel:
            parts.append(f"novel: its nearest training sample {row.nearest_id} is {row.nn_distance / threshold:.2f}x the bank's "
                         "novelty threshold away")
        if not parts:
            parts.append(f"spread: L {row.likelihood:.3f} (not rare), far from the earlier picks")
        if row.nearest_pick_id:
            parts.append(f"{row.pick_spacing / row.radius:.2f}x the radius from pick {row.nearest_pick_id}")
        out.append("; ".join(parts))
    return out


def pick_priority(likelihood, nn_distance, novelty_threshold: float) -> np.ndarray:
    """How much each candidate is wanted on its own, in [PRIORITY_FLOOR, 1]: its rarity 1 - L, or
    its novelty when that is higher, nn_distance / novelty_threshold - 1 (0 at the threshold, 1 at
    twice it: an image twice as far from the training data as the bank's own outliers counts as the
    rarest). Graded rather than a flag, so that the 1% of a pool just past the threshold (the
    threshold is a quantile) does not outrank every rare image."""
    rarity = 1.0 - np.asarray(likelihood, dtype=np.float64)
    novelty = np.clip(np.asarray(nn_distance, dtype=np.float64) / novelty_threshold - 1.0, 0.0, 1.0)
    return np.maximum(np.maximum(rarity, novelty), PRIORITY_FLOOR)


def class_budgets(classes, budget: int) -> dict:
    """``budget`` split over the classes in proportion to their counts (largest remainders first,
    ties to the larger class, then the name), none given more than it holds.

    >>> class_budgets(["car"] * 6 + ["person"] * 3 + ["bike"], 5)
    {'bike': 0, 'car': 3, 'person': 2}
    """
    values, counts = np.unique(np.asarray(classes, dtype=str), return_counts=True)
    exact = budget * counts / counts.sum()
    given = np.minimum(np.floor(exact).astype(int), counts)
    for i in sorted(range(len(values)), key=lambda i: (-(exact[i] - given[i]), -counts[i], values[i])):
        if given.sum() >= budget:
            break
        if given[i] < counts[i]:
            given[i] += 1
    while given.sum() < budget:  # a class full before its share: the rest go to those with room
        room = np.flatnonzero(given < counts)
        given[room[np.argmax(counts[room] - given[room])]] += 1
    return {str(v): int(g) for v, g in zip(values, given)}


def _read_pool(bank, pool, sample_ids, paths, per_class, k, novelty_quantile, score_options):
    """(placed table, embeddings, fitted estimator, classes or None) of the pool."""
    from .pipeline import DatasetEquity

    if isinstance(pool, (str, bytes)) or hasattr(pool, "__fspath__") or not hasattr(pool, "__len__"):
        from .score import place_source

        if isinstance(bank, DatasetEquity):
            raise TypeError("selecting from a source needs the bank's run folder (its model and store), not a fitted estimator")
        if per_class is not None and not isinstance(per_class, str):
            raise TypeError("with a pool read from a source, per_class names a metadata column of its samples (e.g. 'class')")
        placed, embeddings, fitted, samples = place_source(bank, pool, k=k, novelty_quantile=novelty_quantile, **score_options)
        classes = None
        if per_class is not None:
            lacking = [s.sample_id for s in samples if per_class not in s.metadata]
            if lacking:
                raise ValueError(f"{len(lacking)} pool sample(s) have no {per_class!r} to select per class by, e.g. {lacking[:3]} "
                                 f"(their metadata: {sorted(samples[0].metadata)})")
            classes = np.array([str(s.metadata[per_class]) for s in samples], dtype=object)
        return placed, embeddings, fitted, classes
    if score_options:
        raise TypeError(f"{sorted(score_options)} read a source; the pool given is embeddings")
    fitted = bank if isinstance(bank, DatasetEquity) else DatasetEquity.load(bank)
    embeddings = np.asarray(pool)
    ids = [str(i) for i in range(len(embeddings))] if sample_ids is None else check_sample_ids(sample_ids, len(embeddings))
    placed = fitted.place(embeddings, k=k, novelty_quantile=novelty_quantile, sample_ids=ids)
    for name, values in (("path", paths), ("class", per_class)):
        if values is None:
            continue
        if isinstance(values, str):
            raise TypeError("with a pool of embeddings, per_class is a sequence of each row's class (a name reads a source's metadata)")
        values = list(values)
        if len(values) != len(placed):
            raise ValueError(f"select() got {len(values)} {'paths' if name == 'path' else 'classes'} for {len(placed)} pool "
                             "embeddings: one per row")
        if name == "path":
            placed.insert(1, "path", [str(v) for v in values])
    classes = None if per_class is None else np.array([str(v) for v in per_class], dtype=object)
    return placed, embeddings, fitted, classes


def select(bank, pool, budget: int, *, sample_ids=None, paths=None, per_class=None, radius: float | None = None, k: int = 5,
           novelty_quantile: float = 0.99, tail: float = TAIL_BELOW, **score_options) -> pd.DataFrame:
    """Pick ``budget`` pool images to label next: rare in the bank, novel, and not near each other.

    Parameters
    ----------
    bank : a run folder written by ``analyze`` (or its ``bank.parquet``), or a fitted
        :class:`~datasetequity.DatasetEquity`.
    pool : an (n, d) array of the pool's embeddings, made with the bank's model (``sample_ids``
        names its rows, ``paths`` optionally gives each row's file), or a source (a folder of
        images, a manifest, a dataset root), which is embedded with the bank's own model and
        placed as :func:`~datasetequity.score.score` does (``score_options``: its options).
    budget : how many to pick, at most the pool's size.
    per_class : pick within each class, the budget split in proportion to the classes' counts
        in the pool (:func:`class_budgets`): for a source, the metadata column that holds the
        class (``"class"`` for the boxes of an object bank); for embeddings, each row's class.
    radius : the near-duplicate distance in the fitted PCA space (default: the bank's spacing, the
        median of its samples' nearest-neighbour distances).
    k, novelty_quantile : as in :meth:`~datasetequity.DatasetEquity.place`.
    tail : a pick below this likelihood is said to fill a rare region.

    Returns
    -------
    The picks in the order chosen (with ``per_class``, by gain across the classes): ``pick``
    (1 = first), ``sample_id``, ``path`` (when known), ``class`` (with ``per_class``),
    ``likelihood``, ``novel``, ``nearest_id`` and ``nn_distance`` (its nearest training sample),
    ``priority``, ``gain`` (the priority it was picked at), ``nearest_pick_id`` and
    ``pick_spacing`` (the nearest earlier pick, of its class with ``per_class``, and its
    distance), ``radius`` and ``reason`` (in words). ``attrs``: ``pool_size``, ``radius``,
    ``novelty_threshold``, ``fitted_spacing``, and ``class_budgets`` with ``per_class``.
    """
    check_positive_int(budget, "budget (--budget)")
    _check_radius(radius)
    placed, embeddings, fitted, classes = _read_pool(bank, pool, sample_ids, paths, per_class, k, novelty_quantile, score_options)
    if budget > len(placed):
        raise ValueError(f"budget {budget} is more than the pool's {len(placed)} images")
    space = fitted.space_of(embeddings)
    if not finite_rows(space).all():
        raise ValueError("the pool's embeddings give non-finite coordinates in the bank's PCA space")
    threshold = float(placed.attrs["novelty_threshold"])
    if radius is None:
        # Closer than the bank's own samples typically lie to their nearest: a near-duplicate at the
        # bank's density. The novelty threshold (a 99th percentile) as the radius cut the rare picks of
        # a compact rare kind (night or blurred digits, a 5% budget) to about half (selection.md).
        radius = float(placed.attrs["fitted_spacing"]) or threshold
    radius = float(radius)
    priority = pick_priority(placed["likelihood"], placed["nn_distance"], threshold)
    groups = {"": np.arange(len(placed))} if classes is None else {c: np.flatnonzero(classes == c) for c in np.unique(classes)}
    shares = {"": budget} if classes is None else class_budgets(classes, budget)
    order, spacing, nearest = [], [], []
    for name, members in groups.items():
        if shares[name]:
            mine, gaps, earlier = pick_spread(space[members], priority[members], shares[name], radius)
            order += list(members[mine])
            spacing += list(gaps)
            nearest += [members[mine][j] if j >= 0 else -1 for j in earlier]
    order, spacing, nearest = np.array(order), np.array(spacing), np.array(nearest)
    gain = priority[order] * np.minimum(1.0, spacing / radius)
    ranked = np.argsort(-gain, kind="stable") if classes is not None else np.arange(len(order))
    order, spacing, nearest, gain = order[ranked], spacing[ranked], nearest[ranked], gain[ranked]
    ids = placed["sample_id"].to_numpy(dtype=object)
    picks = placed.iloc[order][[c for c in ("sample_id", "path", "likelihood", "novel", "nearest_id", "nn_distance") if c in placed]]
    picks = picks.reset_index(drop=True)
    picks.insert(0, "pick", np.arange(1, budget + 1))
    if classes is not None:
        picks.insert(3 if "path" in picks else 2, "class", classes[order])
    picks["priority"] = priority[order]
    picks["gain"] = gain
    picks["nearest_pick_id"] = [ids[j] if j >= 0 else "" for j in nearest]
    picks["pick_spacing"] = spacing
    picks["radius"] = radius
    picks["reason"] = _reasons(picks, threshold, tail)
    picks.attrs.update(pool_size=len(placed), radius=radius, novelty_threshold=threshold, fitted_spacing=placed.attrs["fitted_spacing"])
    if classes is not None:
        picks.attrs["class_budgets"] = shares
    return picks
