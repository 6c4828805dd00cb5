"""What is in the rare clusters: attribute shares per likelihood band."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .bank import CORE_COLUMNS, LikelihoodBank

__all__ = ["explain"]


def explain(bank: LikelihoodBank, by: str, edges=(0.1, 0.25, 0.5)) -> pd.DataFrame:
    """Share of each value of ``by`` per likelihood band (rarest band first).

    Parameters
    ----------
    bank : LikelihoodBank
    by : str
        A metadata column (``timeofday``, ``weather``, ``location`` ...). A categorical
        column gives the share of each value within each band; a numeric one (object
        counts) gives its mean per band.
    edges : sequence of float, default=(0.1, 0.25, 0.5)
        Band edges inside (0, 1): bands are ``L < e1``, ``e1 <= L < e2``, ..., ``L >= ek``.

    Returns
    -------
    pandas.DataFrame
        One row per band with ``samples`` and then the shares (rows sum to 1) or the mean.

    Examples
    --------
    >>> import numpy as np, pandas as pd
    >>> bank = LikelihoodBank.from_arrays(list("abcde"), labels=np.array([0, 0, 0, 0, -1]),
    ...     metadata=pd.DataFrame({"timeofday": ["day", "day", "day", "night", "night"]}))
    >>> explain(bank, "timeofday")["night"].round(2).tolist()
    [1.0, 0.25]
    """
    table = bank.to_pandas()
    if by not in table.columns:
        extra = [c for c in table.columns if c not in CORE_COLUMNS]
        raise KeyError(f"the bank has no column {by!r}; its metadata columns are {extra}")
    if table[by].map(lambda v: isinstance(v, (list, tuple, np.ndarray))).any():
        raise ValueError(f"column {by!r} holds lists (several values per sample), not one value per sample: explain needs "
                         "one value per sample")
    edges = sorted(float(e) for e in edges)
    if not edges:
        raise ValueError("band edges (--bands) must name at least one edge in (0, 1), got none")
    if any(not 0 < e < 1 for e in edges):
        raise ValueError(f"band edges must lie strictly between 0 and 1, got {edges}")
    bounds = [0.0, *edges, np.inf]
    names = [f"L < {edges[0]:g}"] + [f"{a:g} <= L < {b:g}" for a, b in zip(edges, edges[1:])] + [f"L >= {edges[-1]:g}"]
    band = pd.cut(table["likelihood"], bounds, right=False, labels=names)
    column = table[by]
    if pd.api.types.is_numeric_dtype(column) and not pd.api.types.is_bool_dtype(column):
        out = table.groupby(band, observed=False)[by].agg(["size", "mean"]).rename(columns={"size": "samples", "mean": f"mean {by}"})
    else:
        shares = pd.crosstab(band, column.astype("string").fillna("<missing>"), normalize="index")
        counts = band.value_counts().reindex(names).rename("samples")
        out = pd.concat([counts, shares.reindex(names)], axis=1)
    out = out.reindex(names)
    out.index.name = "likelihood band"
    out = out[out["samples"] > 0]
    return out
