"""Hugging Face ``datasets`` saved locally: ``save_to_disk`` folders (Arrow files) or Parquet
shards, with an ``Image`` column (``struct<bytes, path>``). Read with pyarrow; nothing touches a hub."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from .base import ParquetImage, Sample, Source
from .registry import register_source

__all__ = ["HFSource", "hf_data_files"]


# The split names ``datasets`` recognises in file and folder names (``data_files.SPLIT_KEYWORDS``),
# and the characters that may stand around them there (``NON_WORDS_CHARS``).
SPLIT_KEYWORDS = {"train": ("train", "training"), "validation": ("validation", "valid", "dev", "val"),
                  "test": ("test", "testing", "eval", "evaluation")}
_SEP = r"[-._ 0-9]"


def canonical_split(name: str) -> str:
    """A split name as ``datasets`` names it: ``training`` -> ``train``, ``val``/``valid``/``dev``
    -> ``validation``, ``testing``/``eval`` -> ``test``; other names unchanged."""
    for split, keywords in SPLIT_KEYWORDS.items():
        if name in keywords:
            return split
    return name


def _named_split(name: str, *, folder: bool) -> str | None:
    """The split a file or folder name stands for by ``datasets``' patterns: a file name
    ``{keyword}<sep>...`` or ``...<sep>{keyword}<sep>...``; a folder name the same, or ending
    in the keyword (``<sep>`` one of ``-._ `` or a digit)."""
    import re

    end = f"(?:{_SEP}|$)" if folder else _SEP
    for split, keywords in SPLIT_KEYWORDS.items():
        if any(re.search(f"(?:^|{_SEP}){re.escape(k)}{end}", name) for k in keywords):
            return split
    return None


def _splits_of(shards: list[Path], root: Path) -> dict:
    """split -> its shards, as ``datasets`` assigns files: by folder names when any folder is
    named for a split, else by file names, else every file is ``train``. Files that name no
    split while others do are under ``None``."""
    by_folder = {shard: next((s for s in (_named_split(d, folder=True) for d in shard.relative_to(root).parts[:-1]) if s), None)
                 for shard in shards}
    named = by_folder if any(by_folder.values()) else {shard: _named_split(shard.name, folder=False) for shard in shards}
    if not any(named.values()):
        return {"train": list(shards)}
    by_split: dict = {}
    for shard in shards:
        by_split.setdefault(named[shard], []).append(shard)
    return by_split


def hf_data_files(root: Path, split: str | None) -> tuple[list[Path], str | None]:
    """The Arrow or Parquet files of ``split`` under ``root``, in order, and the split read.

    Several splits are never mixed: without ``split`` the training split is read (with a
    warning naming the others), and a folder whose splits include no ``train`` is refused.
    """
    root = Path(root)
    wanted = canonical_split(split) if split is not None else None
    if root.is_file():
        return [root], split
    if (root / "dataset_dict.json").is_file():  # DatasetDict.save_to_disk: one folder per split
        splits = json.loads((root / "dataset_dict.json").read_text(encoding="utf-8")).get("splits", [])
        chosen = split if split in splits else next((s for s in splits if canonical_split(s) == wanted), split)
        if chosen is None:
            chosen = next((s for s in splits if canonical_split(s) == "train"), splits[0] if len(splits) == 1 else None)
            if chosen is None:
                raise ValueError(f"{root} holds the splits {splits} and none is train: pick one with --split")
            if len(splits) > 1:
                warnings.warn(f"{root} holds the splits {splits}; reading {chosen!r} only (--split picks another)", UserWarning, stacklevel=3)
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
    by_split = _splits_of(shards, root)
    found = sorted(str(s) for s in by_split if s is not None)
    unnamed = by_split.pop(None, [])
    if unnamed:
        raise ValueError(f"{root}: {len(unnamed)} Parquet file(s) name no split ({', '.join(str(p.relative_to(root)) for p in unnamed[:3])}) "
                         f"beside files of the splits {found}: move them into a split's folder or name them <split>-*.parquet, "
                         "so that splits are not mixed")
    if wanted is not None:
        if wanted not in by_split:
            raise ValueError(f"{root}: no Parquet files of split {split!r} (found the splits {found}; split names are "
                             "read from file and folder names as datasets reads them)")
        return by_split[wanted], wanted
    if len(by_split) == 1:
        return next(iter(by_split.values())), next(iter(by_split))
    if "train" in by_split:
        warnings.warn(f"{root} holds the splits {found}; reading 'train' only ({len(by_split['train'])} file(s); --split picks another)",
                      UserWarning, stacklevel=3)
        return by_split["train"], "train"
    raise ValueError(f"{root} holds the splits {found} and none is train: pick one with --split")


def _null_images(path: Path, column: str):
    """Per row of one data file: whether the Image value's ``bytes`` is null, and its ``path``
    (``datasets`` stores ``{bytes: None, path: ...}`` for images cast from file paths). Reads
    the ``path`` field and, only in row groups whose statistics show null bytes, the bytes'
    validity; never the image bytes of a row group without nulls."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    if path.suffix == ".arrow":
        values = pa.ipc.open_stream(pa.memory_map(str(path))).read_all().column(column).combine_chunks()
        if not pa.types.is_struct(values.type) or values.type.get_field_index("path") < 0:
            return np.zeros(len(values), dtype=bool), [None] * len(values)
        nulls = values.field("bytes").is_null().to_numpy(zero_copy_only=False) | values.is_null().to_numpy(zero_copy_only=False)
        return nulls, values.field("path").to_pylist()
    handle = pq.ParquetFile(path)
    field = handle.schema_arrow.field(column)
    if not pa.types.is_struct(field.type) or field.type.get_field_index("path") < 0:
        n = handle.metadata.num_rows
        return np.zeros(n, dtype=bool), [None] * n
    index = [handle.metadata.row_group(0).column(i).path_in_schema for i in range(handle.metadata.num_columns)].index(f"{column}.bytes") \
        if handle.num_row_groups else None
    nulls, paths = [], []
    for group in range(handle.num_row_groups):
        meta = handle.metadata.row_group(group)
        stats = meta.column(index).statistics
        if stats is not None and stats.has_null_count and stats.null_count == 0:
            nulls.append(np.zeros(meta.num_rows, dtype=bool))
            paths.extend([None] * meta.num_rows)
            continue
        values = handle.read_row_group(group, columns=[f"{column}.bytes", f"{column}.path"]).column(0).combine_chunks()
        nulls.append(values.field("bytes").is_null().to_numpy(zero_copy_only=False) | values.is_null().to_numpy(zero_copy_only=False))
        paths.extend(values.field("path").to_pylist())
    return (np.concatenate(nulls) if nulls else np.zeros(0, dtype=bool)), paths


def _id_text(value, path: Path, row: int, column: str) -> str:
    from .._validation import id_text

    return id_text(value, f"{path} row {row} (id column {column!r}, --id-column)")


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
    group at a time, never a whole file; a value whose bytes are null and whose ``path`` is
    set (what ``datasets`` writes for images cast from file paths) is read from that file,
    relative to the dataset's folder and inside it unless ``allow_outside_root``. A null id
    is refused by its row.

    Splits are read from names as ``datasets`` reads them (``SPLIT_KEYWORDS``): a
    ``DatasetDict`` folder's splits; else folders named for a split (``train/``,
    ``data/validation/``), else file names (``train.parquet``, ``train-00000-of-00002.parquet``,
    ``my_test_1.parquet``); ``training`` is ``train``, ``val``/``valid``/``dev`` are
    ``validation``, ``testing``/``eval``/``evaluation`` are ``test``. Without ``split`` the
    training split is read, with a warning when there are others; files of several splits
    are never mixed.
    """

    name = "hf"

    def __init__(self, root, image_column: str | None = None, id_column: str | None = None, split: str | None = None,
                 allow_outside_root: bool = False):
        super().__init__(root)
        self.allow_outside_root = bool(allow_outside_root)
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

    def _read(self, path: Path, columns: list):
        """One data file's columns, with errors that name it: a file of another schema than the
        split's first, or one that cannot be read (truncated, not Parquet/Arrow)."""
        try:
            schema = _schema(path)
        except Exception as error:  # pyarrow raises several types for a damaged file
            raise ValueError(f"{path} is not a readable {'Arrow' if path.suffix == '.arrow' else 'Parquet'} file: {error}") from None
        missing = [c for c in [*columns, self.image_column] if c not in schema.names]
        if missing:
            raise ValueError(f"{path} has no column(s) {missing}, which {self.files[0]} has: the files of one split must share "
                             f"one schema (its columns: {schema.names})")
        try:
            return (*_open_table(path, columns), *_null_images(path, self.image_column))
        except Exception as error:
            raise ValueError(f"{path} cannot be read: {type(error).__name__}: {error}") from None

    def _image_file(self, data_file: Path, row: int, text: str) -> Path:
        """An Image value's ``path`` (its bytes null): absolute, or relative to the dataset's folder
        or, where no such file is there, to the working folder (where ``datasets`` itself opens a
        relative path: what ``Dataset.cast_column("image", Image())`` writes for paths given
        relative to it); inside that folder unless ``allow_outside_root``, as manifests are. A
        file in neither place is a FileNotFoundError naming both (the row is recorded as skipped)."""
        from ..locations import is_url

        folder, working = self._bases
        if is_url(text):
            raise ValueError(f"{data_file} row {row}: image path {text!r} is a URL; only local image files are read from "
                             "Hugging Face datasets (store the bytes in the dataset instead)")
        path = Path(text)
        bases = [folder] if path.is_absolute() else [folder, working]
        candidates = [((path if path.is_absolute() else base / path).resolve(), base) for base in bases]
        resolved, base = next((c for c in candidates if c[0].is_file()), candidates[0])
        if not self.allow_outside_root and not resolved.is_relative_to(base):
            raise ValueError(f"{data_file} row {row}: image path {text!r} is outside the dataset's folder {str(folder)!r}; "
                             "pass allow_outside_root=True (--allow-outside-root) to allow it")
        if not resolved.is_file() and len(candidates) > 1:
            raise FileNotFoundError(f"{data_file} row {row}: image path {text!r} is neither in the dataset's folder "
                                    f"({candidates[0][0]}) nor in the working folder ({candidates[1][0]}), where datasets "
                                    "would open it")
        return resolved

    def describe(self) -> dict:
        return super().describe() | {"split": self.split, "files": [str(f) for f in self.files], "image_column": self.image_column,
                                     "id_column": self.id_column}

    def samples(self) -> list[Sample]:
        if self.id_column is None:
            warnings.warn(f"{self.root}: no id column, so sample ids are row positions in the split; they change when the "
                          "dataset is rebuilt or shuffled. Pass --id-column NAME to key the bank by a stable id.", UserWarning,
                          stacklevel=2)
        samples, position = [], 0
        # Where relative image paths are looked for, resolved once for the listing (not per row).
        self._bases = ((self.root if self.root.is_dir() else self.root.parent).resolve(), Path.cwd().resolve())
        columns = ([self.id_column] if self.id_column else []) + self.metadata_columns
        for path in self.files:
            table, groups, rows, nulls, image_paths = self._read(path, columns)
            values = table.to_pydict()
            relpath = self._relpath(path)
            for i in range(table.num_rows):
                sample_id = _id_text(values[self.id_column][i], path, i, self.id_column) if self.id_column else str(position)
                metadata = {name: values[name][i] for name in self.metadata_columns}
                if nulls[i] and image_paths[i] is not None:  # an image stored by its path, as datasets does for file paths
                    try:
                        image = self._image_file(path, i, image_paths[i])
                    except FileNotFoundError as error:
                        self.skipped.append((sample_id, image_paths[i], "read", str(error)))
                        position += 1
                        continue
                    samples.append(Sample(sample_id, image, self._relpath(image), metadata))
                else:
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
