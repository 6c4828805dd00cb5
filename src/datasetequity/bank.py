"""The likelihood bank: one row per sample, keyed by a stable sample id.

On disk a bank is ``bank.parquet`` (the table) plus ``bank.json`` (every parameter that
produced it, package versions, counts, creation time). In code it is a
:class:`LikelihoodBank` holding a pandas table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ._io import atomic_path, write_json_atomic
from ._validation import check_probability_array
from .weights import generalized_focal_weight

__all__ = ["BANK_COLUMNS", "BANK_FORMAT_VERSION", "CORE_COLUMNS", "LikelihoodBank"]

BANK_FORMAT_VERSION = 1
BANK_FILE = "bank.parquet"
META_FILE = "bank.json"
BANK_COLUMNS = (
    "sample_id",
    "path",
    "cluster_id",
    "cluster_size",
    "largest_cluster_size",
    "likelihood",
    "probability",
    "x",
    "y",
    "z",
)
# Columns every bank row has (BANK_COLUMNS) plus those analyze adds; anything else is metadata.
CORE_COLUMNS = frozenset(BANK_COLUMNS) | {"is_noise", "fingerprint"}
_MISSING = object()


class LikelihoodBank:
    """Per-sample likelihoods keyed by sample id.

    Parameters
    ----------
    table : pandas.DataFrame
        At least the columns in ``BANK_COLUMNS``; any further columns (``is_noise``,
        dataset metadata) are kept.
    meta : dict, optional
        Parameters and provenance, written to ``bank.json``.

    Examples
    --------
    >>> import numpy as np
    >>> bank = LikelihoodBank.from_arrays(["a", "b", "c"], labels=np.array([0, 0, 1]))
    >>> bank.likelihood(["a", "c"]).tolist()
    [1.0, 0.5]
    >>> round(bank.weights("c", eta=1.0, gamma=5.0), 4)
    0.5156
    """

    def __init__(self, table: pd.DataFrame, meta: dict | None = None):
        missing = [c for c in BANK_COLUMNS if c not in table.columns]
        if missing:
            raise ValueError(f"bank table lacks column(s) {missing}; expected at least {list(BANK_COLUMNS)}")
        ids = table["sample_id"].astype(str)
        if ids.duplicated().any():
            raise ValueError(f"bank sample ids must be unique, {ids[ids.duplicated()].iloc[0]!r} appears more than once")
        likelihood = table["likelihood"].to_numpy(dtype=np.float64)
        check_probability_array(likelihood, "likelihood", ids.tolist())
        self._table = table.reset_index(drop=True)
        # One dtype for the id and path columns, whether built here or read back from Parquet.
        self._table["sample_id"] = pd.Series(ids.to_numpy(dtype=object), dtype=object)
        self._table["path"] = pd.Series(
            [None if pd.isna(p) else str(p) for p in self._table["path"]], dtype=object
        )
        self.meta = dict(meta or {})
        self._index: dict[str, int] | None = None

    # -- construction -----------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        sample_ids,
        *,
        labels=None,
        likelihood=None,
        paths=None,
        coordinates=None,
        noise_policy: str = "singleton",
        metadata: pd.DataFrame | None = None,
        meta: dict | None = None,
    ) -> "LikelihoodBank":
        """Build a bank from cluster labels (likelihood by eq. 3) or from given likelihoods."""
        from ._validation import check_sample_ids
        from .likelihood import cluster_likelihood

        if (labels is None) == (likelihood is None):
            raise ValueError("pass exactly one of labels= or likelihood=")
        n = len(labels) if labels is not None else len(likelihood)
        ids = check_sample_ids(sample_ids, n)
        table = pd.DataFrame({"sample_id": ids})
        table["path"] = pd.Series(list(paths) if paths is not None else [None] * n, dtype="object")
        if labels is not None:
            result = cluster_likelihood(np.asarray(labels), noise_policy, coordinates)
            table["cluster_id"] = result.cluster_id
            table["cluster_size"] = result.cluster_size
            table["largest_cluster_size"] = result.largest_cluster_size
            table["likelihood"] = result.likelihood
            table["probability"] = result.probability
            is_noise = result.is_noise
        else:
            likelihood = np.asarray(likelihood, dtype=np.float64)
            check_probability_array(likelihood, "likelihood", ids)
            table["cluster_id"] = -1
            table["cluster_size"] = pd.array([pd.NA] * n, dtype="Int64")
            table["largest_cluster_size"] = pd.array([pd.NA] * n, dtype="Int64")
            table["likelihood"] = likelihood
            table["probability"] = np.nan
            is_noise = np.zeros(n, dtype=bool)
        coords = np.full((n, 3), np.nan) if coordinates is None else np.asarray(coordinates, dtype=np.float64)
        for axis, name in enumerate("xyz"):
            table[name] = coords[:, axis] if coords.ndim == 2 and coords.shape[1] > axis else np.nan
        table["is_noise"] = is_noise
        if metadata is not None:
            for column in metadata.columns:
                if column not in table.columns:
                    table[column] = metadata[column].to_numpy()
        return cls(table, meta)

    @classmethod
    def load(cls, path) -> "LikelihoodBank":
        """Load a bank from its folder, its ``bank.parquet`` or its ``bank.json``."""
        path = Path(path)
        if path.is_dir():
            folder = path
        elif path.name in (BANK_FILE, META_FILE) or path.suffix in (".parquet", ".json"):
            folder = path.parent
        else:
            folder = path
        table_path, meta_path = folder / BANK_FILE, folder / META_FILE
        if not table_path.is_file():
            raise FileNotFoundError(f"no likelihood bank at {path}: expected {table_path}")
        meta: dict = {}
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as error:
                raise ValueError(f"{meta_path} is not valid JSON: {error}") from None
            version = meta.get("format_version")
            if version is not None and version > BANK_FORMAT_VERSION:
                raise ValueError(
                    f"{meta_path} has bank format version {version}; this datasetequity reads up to "
                    f"{BANK_FORMAT_VERSION}. Upgrade datasetequity."
                )
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(table_path).to_pandas()
        except Exception as error:  # pyarrow raises several types for a damaged file
            raise ValueError(f"{table_path} is not a readable Parquet bank: {error}") from None
        return cls(table, meta)

    def save(self, folder) -> Path:
        """Write ``bank.parquet`` and ``bank.json`` into ``folder`` atomically; return the folder."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        meta = dict(self.meta)
        meta["format_version"] = BANK_FORMAT_VERSION
        meta.setdefault("counts", {}).update(self.counts())
        with atomic_path(folder / BANK_FILE) as tmp:
            pq.write_table(pa.Table.from_pandas(self._table, preserve_index=False), tmp)
        write_json_atomic(folder / META_FILE, meta)
        self.meta = meta
        return folder

    # -- lookups ----------------------------------------------------------------------
    @property
    def sample_ids(self) -> list[str]:
        return self._table["sample_id"].tolist()

    def __len__(self) -> int:
        return len(self._table)

    def __contains__(self, sample_id) -> bool:
        return str(sample_id) in self._lookup()

    def __repr__(self) -> str:
        c = self.counts()
        return f"LikelihoodBank(samples={c['samples']}, clusters={c['clusters']}, noise={c['noise']})"

    def _lookup(self) -> dict[str, int]:
        if self._index is None:
            self._index = {s: i for i, s in enumerate(self._table["sample_id"].tolist())}
        return self._index

    def _rows(self, ids, default):
        index = self._lookup()
        scalar = isinstance(ids, (str, bytes, int, np.integer))
        keys = [ids] if scalar else list(ids)
        rows = np.empty(len(keys), dtype=np.int64)
        for k, key in enumerate(keys):
            row = index.get(str(key), -1)
            if row < 0 and default is _MISSING:
                raise KeyError(f"sample id {str(key)!r} is not in the bank ({len(self)} samples); pass default= to allow unknown ids")
            rows[k] = row
        return rows, scalar

    def likelihood(self, ids, default=_MISSING):
        """Likelihood in (0, 1] of each id (1 = most common appearance).

        ``ids`` may be one id (returns a float) or a sequence (returns an array). An
        unknown id raises KeyError naming it, unless ``default`` is given.
        """
        if default is not _MISSING:
            default = float(default)
            if not 0 <= default <= 1:
                raise ValueError(f"default likelihood must be in [0, 1], got {default!r}")
        rows, scalar = self._rows(ids, default)
        values = self._table["likelihood"].to_numpy(dtype=np.float64)
        out = np.where(rows >= 0, values[np.maximum(rows, 0)], default if default is not _MISSING else np.nan)
        return float(out[0]) if scalar else out

    def weights(self, ids, eta: float = 1.0, gamma: float = 5.0, default=_MISSING):
        """Generalized Focal Loss weight (eq. 4) of each id; see :func:`generalized_focal_weight`.

        ``default`` is a default *likelihood* for unknown ids (1.0 gives the lowest
        weight, as the authors' code did for samples outside the bank).
        """
        return generalized_focal_weight(self.likelihood(ids, default), eta=eta, gamma=gamma)

    # -- tables -------------------------------------------------------------------------
    def to_pandas(self) -> pd.DataFrame:
        """The bank as a pandas DataFrame (a copy)."""
        return self._table.copy()

    def to_arrow(self):
        import pyarrow as pa

        return pa.Table.from_pandas(self._table, preserve_index=False)

    def counts(self) -> dict:
        t = self._table
        clustered = t.loc[t["cluster_id"] >= 0, "cluster_id"]
        noise = int(t["is_noise"].sum()) if "is_noise" in t else int((t["cluster_id"] < 0).sum())
        return {"samples": int(len(t)), "clusters": int(clustered.nunique()), "noise": noise}

    def cluster_table(self) -> pd.DataFrame:
        """One row per cluster: id, size, likelihood, noise flag; rarest first."""
        t = self._table
        clustered = t[t["cluster_id"] >= 0]
        table = (
            clustered.groupby("cluster_id")
            .agg(size=("sample_id", "size"), likelihood=("likelihood", "first"))
            .reset_index()
            .sort_values(["size", "cluster_id"])
            .reset_index(drop=True)
        )
        return table
