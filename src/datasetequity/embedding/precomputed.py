"""Precomputed embeddings: a Parquet file (sample_id + embedding list) or an .npy with ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._validation import check_embeddings, check_sample_ids

__all__ = ["load_precomputed"]


def load_precomputed(path, ids=None, *, allow_pickle: bool = False) -> tuple[list[str], np.ndarray]:
    """Read precomputed embeddings.

    Parameters
    ----------
    path : path
        ``.parquet`` with a ``sample_id`` column and an ``embedding`` list column, or
        ``.npy`` holding an (n_samples, n_features) matrix.
    ids : path or sequence of str, optional
        For ``.npy``: a text file with one id per line, or the ids themselves. Without
        them the ids are the row numbers.
    allow_pickle : bool, default=False
        Passed to ``numpy.load``; an object array needs it, and pickles can run code.

    Returns
    -------
    sample_ids : list of str
    embeddings : ndarray of shape (n_samples, n_features)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"embeddings file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(path)
        except Exception as error:  # pyarrow raises several types for a damaged file
            raise ValueError(f"{path} is not a readable Parquet file: {error}") from None
        for column in ("sample_id", "embedding"):
            if column not in table.column_names:
                raise ValueError(f"{path}: expected columns 'sample_id' and 'embedding', got {table.column_names}")
        from .._validation import id_text

        sample_ids = [id_text(s, f"{path} row {row} (column 'sample_id')") for row, s in enumerate(table.column("sample_id").to_pylist())]
        kind = table.schema.field("embedding").type
        lists = pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind)
        if not lists or not (pa.types.is_floating(kind.value_type) or pa.types.is_integer(kind.value_type)):
            raise TypeError(f"{path}: the 'embedding' column must hold lists of numbers (one vector per row), got {kind}")
        column = table.column("embedding").combine_chunks()
        if column.null_count:
            row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
            raise ValueError(f"{path}: {column.null_count} row(s) have no embedding (a null value), the first is sample "
                             f"{sample_ids[row]!r} (row {row}); every row needs a vector")
        lengths = np.asarray(column.value_lengths() if hasattr(column, "value_lengths") else [len(v) for v in column.to_pylist()])
        if len(column) and (lengths != lengths[0]).any():
            row = int(np.flatnonzero(lengths != lengths[0])[0])
            raise ValueError(f"{path}: embeddings differ in length: {sample_ids[0]!r} has {lengths[0]}, {sample_ids[row]!r} has {lengths[row]}")
        matrix = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1) if len(column) else np.empty((0, 0))
    elif suffix == ".npy":
        try:
            matrix = _load_npy(path, allow_pickle)
        except PermissionError:
            raise  # an input that cannot be read, said as such (not as a bad matrix)
        except (ValueError, OSError, EOFError) as error:
            raise ValueError(f"{path} is not a readable .npy matrix of numbers: {error}") from None
        if not isinstance(matrix, np.ndarray) or matrix.ndim != 2:
            raise ValueError(f"{path}: expected a 2-D (n_samples, n_features) matrix, got shape {getattr(matrix, 'shape', None)}")
        if not np.issubdtype(matrix.dtype, np.number) or np.issubdtype(matrix.dtype, np.complexfloating):
            raise TypeError(f"{path}: expected real numbers, got dtype {matrix.dtype}")
        if ids is None:
            sample_ids = [str(i) for i in range(len(matrix))]
        elif isinstance(ids, (str, Path)):
            ids_path = Path(ids)
            if not ids_path.is_file():
                raise FileNotFoundError(f"ids file {str(ids_path)!r} does not exist")
            sample_ids = [line.strip() for line in ids_path.read_text(encoding="utf-8").splitlines() if line.strip()]
        else:
            sample_ids = [str(s) for s in ids]
    else:
        raise ValueError(f"{path}: expected a .parquet or .npy file of embeddings, got {suffix or 'no extension'!r}")
    matrix = check_embeddings(matrix, f"embeddings in {path.name}", ids=sample_ids if len(sample_ids) == len(matrix) else None)
    sample_ids = check_sample_ids(sample_ids, matrix.shape[0])
    return sample_ids, matrix


def _load_npy(path: Path, allow_pickle: bool):
    """The matrix of an .npy file, memory-mapped where its dtype allows (a 10,000,000 x 1280
    float16 matrix is 25 GB: the fit reads it in blocks, never whole); an object array (which
    needs ``allow_pickle``) is read into memory."""
    try:
        return np.load(path, mmap_mode="r", allow_pickle=allow_pickle)
    except ValueError as error:
        if "memory-mapped" not in str(error) and "memmap" not in str(error):
            raise
        return np.load(path, allow_pickle=allow_pickle)
