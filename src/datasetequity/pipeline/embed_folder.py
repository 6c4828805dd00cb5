"""The ``embed`` command's output folder: the sample list beside the store, written and read by
the library (the CLI only parses flags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["export_embeddings", "read_embed_folder", "write_embed_folder"]


def write_embed_folder(out: Path, samples, result) -> None:
    """An ``embed`` run's list beside its store: ``samples.parquet`` (each sample's id, path and
    image fingerprints) and ``embedding.json`` (the model and the source), what ``cluster`` reads."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .._io import atomic_path, write_json_atomic

    table = pa.table({
        "sample_id": [s.sample_id for s in samples],
        "path": [s.relpath for s in samples],
        "fingerprint": pa.array([list(result.image_fingerprints[s.sample_id]) for s in samples], pa.list_(pa.string())),
    })
    with atomic_path(out / "samples.parquet") as tmp:
        pq.write_table(table, tmp)
    write_json_atomic(out / "embedding.json", {"model_id": result.model_id, "model": result.model, "source": result.source})


def export_embeddings(path: Path, samples, embeddings) -> None:
    """``embed --export FILE``: a Parquet of sample_id, path and each sample's embedding (a fixed-size list)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .._io import atomic_path

    values = pa.array(np.ascontiguousarray(embeddings, dtype=np.float32).ravel())
    table = pa.table({
        "sample_id": [s.sample_id for s in samples],
        "path": [s.relpath for s in samples],
        "embedding": pa.FixedSizeListArray.from_arrays(values, embeddings.shape[1]),
    })
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_embed_folder(folder: Path):
    """What ``cluster`` fits from an ``embed`` folder: (ids, embeddings, paths, meta, fingerprints)."""
    import json

    import pyarrow.parquet as pq

    from ..store import EmbeddingStore

    info_path, list_path = folder / "embedding.json", folder / "samples.parquet"
    if not (info_path.is_file() and list_path.is_file()):
        raise ValueError(f"{folder} is not an 'embed' output folder: expected {info_path.name} and {list_path.name}")
    info = json.loads(info_path.read_text(encoding="utf-8"))
    table = pq.read_table(list_path).to_pydict()
    model = {"id": info["model_id"], **info["model"]}
    store = EmbeddingStore(folder / "store", model["id"], model["dim"])
    # The fingerprints of each sample's images, as embed stored them (several for multi-camera samples;
    # folders written before the list column joined them with spaces).
    fingerprints = [f.split() if isinstance(f, str) else list(f) for f in table["fingerprint"]]
    embeddings = store.combined(fingerprints, model.get("view_combine", "mean"))
    return table["sample_id"], embeddings, table["path"], {"model": model, "source": info["source"]}, fingerprints
