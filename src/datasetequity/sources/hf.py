"""Hugging Face ``datasets`` saved locally: ``save_to_disk`` folders (Arrow files) or Parquet
shards, with an ``Image`` column (``struct<bytes, path>``). Read with pyarrow; nothing touches a hub."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from .base import ParquetImage, Sample, Source
from .registry import register_source

__all__ = ["HFSource", "hf_data_files"]


def _split_of(path: Path, root: Path) -> str | None:
    """The split a Parquet shard belongs to, by the Hub's naming: ``<split>-00000-of-00002.parquet``
    or a ``<split>/`` folder."""
    stem = path.name.split("-", 1)[0] if "-" in path.name else None
    parts = path.relative_to(root).parts[:-1]
    for name in (stem, *reversed(parts)):
        if name in ("train", "validation", "val", "test"):
            return name
    return None


def hf_data_files(root: Path, split: str | None) -> tuple[list[Path], str | None]:
    """The Arrow or Parquet files of ``split`` under ``root``, in order, and the split read."""
    root = Path(root)
    if root.is_file():
        return [root], split
    if (root / "dataset_dict.json").is_file():  # DatasetDict.save_to_disk: one folder per split
        splits = json.loads((root / "dataset_dict.json").read_text(encoding="utf-8")).get("splits", [])
        chosen = split or ("train" if "train" in splits else (splits[0] if splits else None))
        if chosen not in splits:
            raise ValueError(f"{root}: split {chosen!r} is not one of the saved splits {splits}")
        return hf_data_files(root / chosen, None)[0], chosen
    if (root / "state.json").is_file():  # Dataset.save_to_disk
        state = json.loads((root / "state.json").read_text(encoding="utf-8"))
        files = [root / entry["filename"] for entry in state.get("_data_files", [])]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"{root}/state.json names data files that do not exist: {', '.join(missing)}")
        return files, split
    shards = sorted(root.rglob("*.parquet"))
    if not shards:
        raise FileNotFoundError(f"not a saved Hugging Face dataset: {root} holds no state.json, dataset_dict.json or .parquet files")
    by_split: dict = {}
    for shard in shards:
        by_split.setdefault(_split_of(shard, root), []).append(shard)
    if split is not None:
        if split not in by_split:
            raise ValueError(f"{root}: no Parquet shards of split {split!r} (found: {sorted(str(s) for s in by_split)})")
        return by_split[split], split
    if len(by_split) == 1:
        return shards, next(iter(by_split))
    if "train" in by_split:
        return by_split["train"], "train"
    raise ValueError(f"{root} holds the splits {sorted(str(s) for s in by_split)}: pick one with --split")


def _open_table(path: Path, columns):
    """(table of ``columns``, row group of each row) of one data file."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    if path.suffix == ".arrow":
        table = pa.ipc.open_stream(pa.memory_map(str(path))).read_all()
        return table.select(columns), np.zeros(table.num_rows, dtype=np.int64), np.arange(table.num_rows)
    handle = pq.ParquetFile(path)
    sizes = [handle.metadata.row_group(g).num_rows for g in range(handle.num_row_groups)]
    groups = np.repeat(np.arange(len(sizes)), sizes)
    rows = np.concatenate([np.arange(s) for s in sizes]) if sizes else np.zeros(0, dtype=np.int64)
    return handle.read(columns=columns), groups, rows


def _schema(path: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if path.suffix == ".arrow":
        return pa.ipc.open_stream(pa.memory_map(str(path))).schema
    return pq.read_schema(path)


@register_source("hf")
class HFSource(Source):
    """The rows of a locally saved Hugging Face dataset; id = ``id_column``'s value.

    Without ``id_column`` the ``id`` column is used when there is one, else the row's
    position in the split (with a warning: positions change when the dataset is rebuilt or
    shuffled). Every other column of plain values (numbers, text, booleans, class labels)
    is carried into the bank as metadata. Images are read from their bytes in place, a row
    group at a time, never a whole file.
    """

    name = "hf"

    def __init__(self, root, image_column: str | None = None, id_column: str | None = None, split: str | None = None):
        super().__init__(root)
        if not self.root.exists():
            raise FileNotFoundError(f"Hugging Face dataset {str(self.root)!r} does not exist")
        self.files, self.split = hf_data_files(self.root, split)
        self.image_column = image_column or "image"
        schema = _schema(self.files[0])
        if self.image_column not in schema.names:
            raise ValueError(f"{self.files[0]}: no image column {self.image_column!r}; columns: {schema.names} (--image-column)")
        field = schema.field(self.image_column)
        import pyarrow as pa

        if not (pa.types.is_struct(field.type) and field.type.get_field_index("bytes") >= 0) and not pa.types.is_binary(field.type):
            raise ValueError(f"{self.files[0]}: column {self.image_column!r} is {field.type}, not an Image column (struct<bytes, path>)")
        if id_column is not None and id_column not in schema.names:
            raise ValueError(f"{self.files[0]}: no id column {id_column!r}; columns: {schema.names}")
        self.id_column = id_column or ("id" if "id" in schema.names else None)
        self.metadata_columns = [f.name for f in schema if f.name not in (self.image_column, self.id_column) and
                                 (pa.types.is_integer(f.type) or pa.types.is_floating(f.type) or pa.types.is_string(f.type)
                                  or pa.types.is_large_string(f.type) or pa.types.is_boolean(f.type))]

    def describe(self) -> dict:
        return super().describe() | {"split": self.split, "files": [str(f) for f in self.files], "image_column": self.image_column,
                                     "id_column": self.id_column}

    def samples(self) -> list[Sample]:
        if self.id_column is None:
            warnings.warn(f"{self.root}: no id column, so sample ids are row positions in the split; they change when the "
                          "dataset is rebuilt or shuffled. Pass --id-column NAME to key the bank by a stable id.", UserWarning,
                          stacklevel=2)
        samples, position = [], 0
        columns = ([self.id_column] if self.id_column else []) + self.metadata_columns
        for path in self.files:
            table, groups, rows = _open_table(path, columns)
            values = table.to_pydict()
            relpath = self._relpath(path)
            for i in range(table.num_rows):
                sample_id = str(values[self.id_column][i]) if self.id_column else str(position)
                metadata = {name: values[name][i] for name in self.metadata_columns}
                member = ParquetImage(int(groups[i]), int(rows[i]), self.image_column)
                samples.append(Sample(sample_id, path, relpath, metadata, member))
                position += 1
        seen: set = set()
        for sample in samples:
            if sample.sample_id in seen:
                raise ValueError(f"{self.root}: id {sample.sample_id!r} appears more than once in column {self.id_column!r}: "
                                 "sample ids must be unique (--id-column)")
            seen.add(sample.sample_id)
        return samples
