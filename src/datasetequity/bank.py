"""The likelihood bank: one row per sample, keyed by a stable sample id.

On disk a bank is ``bank.parquet`` (the table) plus ``bank.json`` (every parameter that
produced it, package versions, counts, creation time). In code it is a
:class:`LikelihoodBank` holding a pandas table.
"""

from __future__ import annotations

import copy
import json
from collections.abc import MutableMapping
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd

from ._io import atomic_path, file_blake2b, write_json_atomic
from ._validation import check_probability_array
from .likelihood_estimators import ESTIMATOR_COLUMNS
from .weights import DEFAULT_ETA, DEFAULT_GAMMA, TAIL_BELOW, eta_for_tail_share, generalized_focal_weight, tail_share

__all__ = ["BANK_COLUMNS", "BANK_FORMAT_VERSION", "CORE_COLUMNS", "BankMeta", "LikelihoodBank", "resolve_bank_folder"]

# 2: fingerprints as a list column, Waymo rows as row_group/row columns, the files' digests in
# bank.json, fitted.npz beside the bank.
BANK_FORMAT_VERSION = 2
BANK_FILE = "bank.parquet"
META_FILE = "bank.json"
FITTED_FILE = "fitted.npz"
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
CORE_COLUMNS = frozenset(BANK_COLUMNS) | {"is_noise", "fingerprint", "row_group", "row"} | set(ESTIMATOR_COLUMNS)
_MISSING = object()


@dataclass
class BankMeta(MutableMapping):
    """What ``bank.json`` holds, as typed fields; also a mapping (``meta["parameters"]``,
    ``meta.get("model", {})``) over the fields that are set plus ``extra``.

    Attributes
    ----------
    parameters : dict
        Every fit parameter used (projection, clustering, chosen eps, noise policy, seed).
    counts : dict
        samples, clusters, noise (and noise_fraction).
    model : dict
        The embedding model: id, config, and what rebuilds it (``embed``).
    source : dict
        Where the samples came from.
    versions, created, skipped_inputs, warnings
        Provenance.
    files : dict
        BLAKE2b of ``bank.parquet`` and ``fitted.npz``, checked on reading.
    format_version : int
    extra : dict
        Anything else a writer recorded (``embeddings`` of a ``cluster`` run, ...).
    """

    parameters: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    model: dict | None = None
    source: dict | None = None
    versions: dict | None = None
    created: str | None = None
    skipped_inputs: int | None = None
    warnings: list | None = None
    files: dict | None = None
    format_version: int | None = None
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data) -> "BankMeta":
        if isinstance(data, BankMeta):
            return BankMeta(**{f.name: copy.deepcopy(getattr(data, f.name)) for f in fields(BankMeta)})
        meta = cls()
        for key, value in dict(data or {}).items():
            meta[key] = value
        return meta

    def to_dict(self) -> dict:
        return {key: self[key] for key in self}

    def _names(self):
        return [f.name for f in fields(self) if f.name != "extra"]

    def __getitem__(self, key):
        if key in self._names():
            value = getattr(self, key)
            if value is None:
                raise KeyError(key)
            return value
        return self.extra[key]

    def __setitem__(self, key, value):
        if key in self._names():
            setattr(self, key, value)
        else:
            self.extra[key] = value

    def __delitem__(self, key):
        if key in self._names():
            if getattr(self, key) is None:
                raise KeyError(key)
            setattr(self, key, {} if key in ("parameters", "counts") else None)
        else:
            del self.extra[key]

    def __iter__(self):
        for name in self._names():
            if getattr(self, name) is not None:
                yield name
        yield from self.extra

    def __len__(self):
        return sum(1 for _ in self)


def file_digest(path) -> str:
    """BLAKE2b-128 of a file's bytes, as hex (what ``bank.json`` records of the files beside it)."""
    return file_blake2b(path)


def resolve_bank_folder(path) -> Path:
    """The folder of a bank given as the folder itself, its ``bank.parquet`` or its
    ``bank.json``: every command that takes a BANK reads it the same way."""
    path = Path(path)
    if path.is_dir():
        folder = path
    elif path.name in (BANK_FILE, META_FILE) or (path.suffix in (".parquet", ".json") and path.parent.joinpath(BANK_FILE).is_file()):
        folder = path.parent
    elif not path.exists():
        raise FileNotFoundError(f"no likelihood bank at {path}: expected a run folder or its {BANK_FILE}")
    else:
        raise ValueError(f"{path} is not a likelihood bank: expected a run folder or its {BANK_FILE}")
    if not (folder / BANK_FILE).is_file():
        raise FileNotFoundError(f"no likelihood bank at {path}: expected {folder / BANK_FILE}")
    return folder


def _check_chosen_column(table: pd.DataFrame, meta: dict, table_path: Path) -> None:
    """bank.json's ``parameters.likelihood`` must name the estimator whose column is the table's
    ``likelihood``: weights and exports read the column, score the parameter."""
    name = (meta.get("parameters") or {}).get("likelihood")
    column = f"likelihood_{name}"
    if name is None or column not in table or "likelihood" not in table:
        return
    chosen = table["likelihood"].to_numpy(dtype=np.float64)
    if not np.allclose(chosen, table[column].to_numpy(dtype=np.float64), rtol=0, atol=1e-12, equal_nan=True):
        raise ValueError(f"{table_path.parent / META_FILE} says the likelihood is {name!r}, but the table's likelihood column is "
                         f"not its {column}: was bank.json edited? Refit to choose another estimator")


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
        self.meta = BankMeta.from_dict(meta)
        self._index: dict[str, int] | None = None

    # -- construction -----------------------------------------------------------------
    @classmethod
    def from_columns(
        cls,
        sample_ids,
        *,
        cluster_id,
        cluster_size,
        largest_cluster_size,
        likelihood,
        probability,
        is_noise,
        coordinates=None,
        paths=None,
        metadata: pd.DataFrame | None = None,
        meta: dict | None = None,
    ) -> "LikelihoodBank":
        """The one place a bank's table is built: every constructor ends here.

        ``cluster_size``/``largest_cluster_size`` may be None (a bank of given likelihoods);
        ``coordinates`` has 1-3 columns (missing axes are NaN); ``metadata`` columns are
        added unless they would replace a core column.
        """
        from ._validation import check_sample_ids

        likelihood = np.asarray(likelihood, dtype=np.float64)
        n = likelihood.shape[0]
        ids = check_sample_ids(sample_ids, n)
        table = pd.DataFrame({"sample_id": pd.Series(ids, dtype=object)})
        table["path"] = pd.Series(list(paths) if paths is not None else [None] * n, dtype="object")
        table["cluster_id"] = np.asarray(cluster_id, dtype=np.int64) if cluster_id is not None else np.full(n, -1, np.int64)
        if cluster_size is None:
            table["cluster_size"] = pd.array([pd.NA] * n, dtype="Int64")
            table["largest_cluster_size"] = pd.array([pd.NA] * n, dtype="Int64")
        else:
            table["cluster_size"] = np.asarray(cluster_size, dtype=np.int64)
            table["largest_cluster_size"] = np.broadcast_to(np.asarray(largest_cluster_size, dtype=np.int64), (n,)).copy()
        table["likelihood"] = likelihood
        table["probability"] = np.asarray(probability, dtype=np.float64) if probability is not None else np.nan
        coords = None if coordinates is None else np.asarray(coordinates, dtype=np.float64)
        for axis, name in enumerate("xyz"):
            table[name] = coords[:, axis] if coords is not None and coords.ndim == 2 and coords.shape[1] > axis else np.nan
        table["is_noise"] = np.asarray(is_noise, dtype=bool) if is_noise is not None else np.zeros(n, dtype=bool)
        if metadata is not None:
            for column in metadata.columns:
                if column not in table.columns:
                    table[column] = metadata[column].to_numpy()
        # a new bank says what a row is; an object bank is made by fit_bank, which says "object"
        return cls(table, {"unit": "frame", **(meta or {})})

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
        from .likelihood import cluster_likelihood

        if (labels is None) == (likelihood is None):
            raise ValueError("pass exactly one of labels= or likelihood=")
        common = {"coordinates": coordinates, "paths": paths, "metadata": metadata, "meta": meta}
        if labels is not None:
            result = cluster_likelihood(np.asarray(labels), noise_policy, coordinates)
            return cls.from_columns(
                sample_ids, cluster_id=result.cluster_id, cluster_size=result.cluster_size,
                largest_cluster_size=result.largest_cluster_size, likelihood=result.likelihood,
                probability=result.probability, is_noise=result.is_noise, **common)
        likelihood = np.asarray(likelihood, dtype=np.float64)
        check_probability_array(likelihood, "likelihood", [str(s) for s in sample_ids])
        return cls.from_columns(sample_ids, cluster_id=None, cluster_size=None, largest_cluster_size=None,
                                likelihood=likelihood, probability=None, is_noise=None, **common)

    @classmethod
    def load(cls, path) -> "LikelihoodBank":
        """Load a bank from its folder, its ``bank.parquet`` or its ``bank.json``.

        The table must be the one ``bank.json`` was written with: a pair left mismatched
        (a run stopped between writing them) is refused, not read with the wrong parameters.
        """
        folder = resolve_bank_folder(path)
        table_path, meta_path = folder / BANK_FILE, folder / META_FILE
        meta: dict = {}
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError) as error:
                raise ValueError(f"{meta_path} is not valid JSON: {error}") from None
            if not isinstance(meta, dict):
                raise ValueError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
            version = meta.get("format_version")
            if version is not None and (isinstance(version, bool) or not isinstance(version, int)):
                raise ValueError(f"{meta_path}: format_version must be an integer, got {version!r}")
            if version is not None and version > BANK_FORMAT_VERSION:
                raise ValueError(
                    f"{meta_path} has bank format version {version}; this datasetequity reads up to "
                    f"{BANK_FORMAT_VERSION}. Upgrade datasetequity."
                )
            expected = (meta.get("files") or {}).get(BANK_FILE)
            if expected is not None and file_digest(table_path) != expected:
                raise ValueError(
                    f"{table_path} is not the table {meta_path} describes (a run was stopped between writing them?); "
                    "run the command that made the bank again")
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(table_path).to_pandas()
        except Exception as error:  # pyarrow raises several types for a damaged file
            raise ValueError(f"{table_path} is not a readable Parquet bank: {error}") from None
        _check_chosen_column(table, meta, table_path)
        if "fingerprint" in table:
            # Format 1 joined a sample's fingerprints with spaces; 2 keeps a list.
            table["fingerprint"] = [value.split() if isinstance(value, str) else list(value) if value is not None else []
                                    for value in table["fingerprint"]]
        return cls(table, meta)

    def save(self, folder, *, fitted: dict | None = None, companions: dict | None = None) -> Path:
        """Write ``bank.parquet`` and ``bank.json`` (and ``fitted.npz``, the arrays
        :meth:`DatasetEquity.load` needs, when given) into ``folder``; return the folder.

        Each file is written atomically, and ``bank.json`` last, holding the digests of the
        others: a reader detects a table or fitted model that does not go with it.
        ``companions`` (name -> path of a file already written beside it, such as the run's
        ``errors.csv``) have their digests recorded too.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        meta = BankMeta.from_dict(self.meta)
        meta["format_version"] = BANK_FORMAT_VERSION
        meta.setdefault("counts", {}).update(self.counts())
        files = {}
        if fitted is not None:
            with atomic_path(folder / FITTED_FILE) as tmp:
                with open(tmp, "wb") as handle:
                    np.savez(handle, **fitted)
            files[FITTED_FILE] = file_digest(folder / FITTED_FILE)
        with atomic_path(folder / BANK_FILE) as tmp:
            pq.write_table(pa.Table.from_pandas(self._table, preserve_index=False), tmp)
            files[BANK_FILE] = file_digest(tmp)
        for name, path in (companions or {}).items():
            files[name] = file_digest(path)
        meta["files"] = files
        write_json_atomic(folder / META_FILE, meta.to_dict())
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

    def likelihood(self, ids, default=_MISSING, column: str = "likelihood"):
        """Likelihood in (0, 1] of each id (1 = most common appearance).

        ``ids`` may be one id (returns a float) or a sequence (returns an array). An
        unknown id raises KeyError naming it, unless ``default`` is given. ``column`` picks
        another likelihood column of the bank (``likelihood_in_class`` of an object bank,
        ``likelihood_<estimator>``).
        """
        if column != "likelihood" and (not str(column).startswith("likelihood_") or column not in self._table.columns):
            present = [c for c in self._table.columns if c == "likelihood" or str(c).startswith("likelihood_")]
            raise KeyError(f"the bank has no likelihood column {column!r}; it has {present}")
        if default is not _MISSING:
            default = float(default)
            if not 0 <= default <= 1:
                raise ValueError(f"default likelihood must be in [0, 1], got {default!r}")
        rows, scalar = self._rows(ids, default)
        values = self._table[column].to_numpy(dtype=np.float64)
        out = np.where(rows >= 0, values[np.maximum(rows, 0)], default if default is not _MISSING else np.nan)
        return float(out[0]) if scalar else out

    def weights(self, ids, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, default=_MISSING, column: str = "likelihood"):
        """Generalized Focal Loss weight (eq. 4) of each id; see :func:`generalized_focal_weight`.

        ``default`` is a default *likelihood* for unknown ids (1.0 gives the lowest
        weight, as the authors' code did for samples outside the bank); ``column`` as in
        :meth:`likelihood`.
        """
        return generalized_focal_weight(self.likelihood(ids, default, column=column), eta=eta, gamma=gamma)

    def tail_share(self, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, below: float = TAIL_BELOW) -> float:
        """Share of the bank's total weight that its samples with likelihood below ``below`` hold
        (see :func:`datasetequity.weights.tail_share`)."""
        return tail_share(self._table["likelihood"].to_numpy(dtype=np.float64), eta=eta, gamma=gamma, below=below)

    def eta_for_tail_share(self, share: float, gamma: float = DEFAULT_GAMMA, eta_max: float = DEFAULT_ETA) -> float:
        """The η at which the bank's samples with likelihood below 0.5 hold ``share`` of its total
        weight, never above ``eta_max`` (see :func:`datasetequity.weights.eta_for_tail_share`).

        One η for the whole training set: pass it as ``eta`` to :meth:`weights`, ``score``,
        ``export`` and the torch wrappers so every sample, also those scored later, is weighed
        on the same curve.
        """
        return eta_for_tail_share(self._table["likelihood"].to_numpy(dtype=np.float64), share, gamma=gamma, eta_max=eta_max)

    # -- tables -------------------------------------------------------------------------
    def to_pandas(self) -> pd.DataFrame:
        """The bank as a pandas DataFrame (a copy); ``attrs["unit"]`` says what a row is (:attr:`unit`)."""
        table = self._table.copy()
        table.attrs["unit"] = self.unit
        return table

    @property
    def unit(self) -> str:
        """What one row is: ``"frame"`` (an image or a multi-camera sample) or ``"object"`` (a box),
        as bank.json's ``unit`` says. Banks written before it said: ``"object"`` when the rows
        carry a ``frame_id`` and a ``class``, as those releases decided."""
        recorded = self.meta.get("unit")
        if recorded is not None:
            return recorded
        return "object" if {"frame_id", "class"} <= set(self._table.columns) else "frame"

    def to_arrow(self):
        import pyarrow as pa

        return pa.Table.from_pandas(self._table, preserve_index=False)

    @property
    def has_clusters(self) -> bool:
        """Whether the fit that made this bank clustered it (False after ``clusters="skip"``: empty
        cluster columns); banks from before the option always were."""
        return (self.meta.get("parameters") or {}).get("clusters", "fit") != "skip"

    def counts(self) -> dict:
        t = self._table
        clustered = t.loc[t["cluster_id"] >= 0, "cluster_id"]
        noise = int(t["is_noise"].sum()) if "is_noise" in t else int((t["cluster_id"] < 0).sum())
        return {"samples": int(len(t)), "clusters": int(clustered.nunique()), "noise": noise}

    def cluster_table(self) -> pd.DataFrame:
        """One row per cluster: id, size, its cluster-size likelihood (eq. 3); rarest first."""
        t = self._table
        clustered = t[t["cluster_id"] >= 0]
        column = "likelihood_cluster" if "likelihood_cluster" in t else "likelihood"
        table = (
            clustered.groupby("cluster_id")
            .agg(size=("sample_id", "size"), likelihood=(column, "first"))
            .reset_index()
            .sort_values(["size", "cluster_id"])
            .reset_index(drop=True)
        )
        return table
