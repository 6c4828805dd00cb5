"""Exports of a bank in the forms training code reads, and import of the authors' pickle.

Pickles can run code when loaded: reading one (``bevformer`` infos, the authors' cluster
pickle) needs ``trust_pickle=True``; writing one (``dd3d``) is harmless.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd

from ._io import atomic_path, write_json_atomic
from .bank import LikelihoodBank

__all__ = ["EXPORT_FORMATS", "cluster_info", "export_bank", "import_authors_pickle"]

EXPORT_FORMATS = ("dd3d", "bevformer", "csv", "json", "parquet")


def cluster_info(bank: LikelihoodBank) -> dict:
    """``{sample_id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}`` with Python ints.

    The authors' forks read ``cluster_size / largest_cluster_size``, which equals the
    bank's likelihood for every sample.
    """
    table = bank.to_pandas()
    if table["cluster_size"].isna().any():
        raise ValueError("this bank holds likelihoods without cluster sizes; the dd3d/bevformer formats need cluster sizes")
    return {
        sid: {"cluster_id": int(cid), "cluster_size": int(size), "largest_cluster_size": int(largest)}
        for sid, cid, size, largest in zip(table["sample_id"], table["cluster_id"], table["cluster_size"], table["largest_cluster_size"])
    }


def _untrusted(path: Path, trust_pickle: bool):
    if not trust_pickle:
        raise ValueError(
            f"refusing to open the pickle {path}: unpickling can run arbitrary code. "
            "Pass trust_pickle=True (--trust-pickle) if you made this file or trust its source."
        )
    if not path.is_file():
        raise FileNotFoundError(f"pickle {str(path)!r} does not exist")
    with open(path, "rb") as handle:
        return pickle.load(handle)  # noqa: S301 - the caller vouched for the file


def export_bank(bank: LikelihoodBank, fmt: str, out, *, infos=None, trust_pickle: bool = False) -> dict:
    """Write ``bank`` as ``fmt`` to ``out``; return a summary of what was written.

    Formats
    -------
    dd3d
        ``{id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}`` pickle, as the
        DD3D fork reads ``<KITTI3D root>/kitti_training_cluster_info.pkl``.
    bevformer
        A copy of the mmdetection3d/BEVFormer info pickle ``infos`` in which every info
        whose ``token`` is in the bank carries ``info['cluster_info']``; the others are
        left without it (the fork then uses likelihood 1.0), and counted.
    csv, parquet
        The bank table.
    json
        ``{id: {likelihood, probability, cluster_id, cluster_size, largest_cluster_size}}``.
    """
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format must be one of {EXPORT_FORMATS}, got {fmt!r}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = bank.to_pandas()
    if fmt == "dd3d":
        info = cluster_info(bank)
        with atomic_path(out) as tmp, open(tmp, "wb") as handle:
            pickle.dump(info, handle, protocol=4)
        return {"format": fmt, "samples": len(info), "out": str(out)}
    if fmt == "bevformer":
        if infos is None:
            raise ValueError("the bevformer export needs the info pickle to annotate (--infos FILE.pkl)")
        data = _untrusted(Path(infos), trust_pickle)
        entries = data["infos"] if isinstance(data, dict) and "infos" in data else data
        if not isinstance(entries, list) or not all(isinstance(e, dict) and "token" in e for e in entries):
            raise ValueError(f"{infos}: expected dict(infos=[...]) or a list of info dicts, each with a 'token'")
        info = cluster_info(bank)
        annotated = 0
        for entry in entries:
            if entry["token"] in info:
                entry["cluster_info"] = dict(info[entry["token"]])
                annotated += 1
        with atomic_path(out) as tmp, open(tmp, "wb") as handle:
            pickle.dump(data, handle, protocol=4)
        return {"format": fmt, "infos": len(entries), "annotated": annotated, "not_in_bank": len(entries) - annotated, "out": str(out)}
    if fmt == "csv":
        with atomic_path(out) as tmp:
            table.to_csv(tmp, index=False)
    elif fmt == "parquet":
        import pyarrow.parquet as pq

        with atomic_path(out) as tmp:
            pq.write_table(bank.to_arrow(), tmp)
    else:
        records = {}
        for row in table.itertuples(index=False):
            size = getattr(row, "cluster_size")
            records[row.sample_id] = {
                "likelihood": float(row.likelihood),
                "probability": None if pd.isna(row.probability) else float(row.probability),
                "cluster_id": int(row.cluster_id),
                "cluster_size": None if pd.isna(size) else int(size),
                "largest_cluster_size": None if pd.isna(row.largest_cluster_size) else int(row.largest_cluster_size),
            }
        write_json_atomic(out, records)
    return {"format": fmt, "samples": len(table), "out": str(out)}


def import_authors_pickle(path, *, trust_pickle: bool = False) -> LikelihoodBank:
    """A bank from the authors' cluster pickle ``{id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}``."""
    path = Path(path)
    data = _untrusted(path, trust_pickle)
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: expected a non-empty dict of sample id -> cluster info, got {type(data).__name__}")
    ids, cids, sizes, largest = [], [], [], []
    for key, value in data.items():
        try:
            ids.append(str(key))
            cids.append(int(value["cluster_id"]))
            sizes.append(int(value["cluster_size"]))
            largest.append(int(value["largest_cluster_size"]))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: entry {key!r} lacks integer 'cluster_id', 'cluster_size', 'largest_cluster_size'") from None
    sizes_a, largest_a = np.asarray(sizes), np.asarray(largest)
    if (sizes_a < 1).any() or (sizes_a > largest_a).any():
        row = int(np.flatnonzero((sizes_a < 1) | (sizes_a > largest_a))[0])
        raise ValueError(f"{path}: entry {ids[row]!r} has cluster_size {sizes[row]} outside [1, largest_cluster_size={largest[row]}]")
    table = pd.DataFrame({
        "sample_id": ids, "path": pd.Series([None] * len(ids), dtype=object), "cluster_id": cids, "cluster_size": sizes,
        "largest_cluster_size": largest, "likelihood": sizes_a / largest_a, "probability": sizes_a / len(ids),
        "x": np.nan, "y": np.nan, "z": np.nan, "is_noise": np.asarray(cids) < 0,
    })
    return LikelihoodBank(table, {"source": {"name": "authors-pickle", "file": str(path)}})
