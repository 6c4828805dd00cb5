"""Sharded, resumable embedding store, keyed by content fingerprint and model id.

Layout under the run's output folder::

    store/fingerprints.parquet          path, size, mtime_ns, ctime_ns, inode -> fingerprint (saves re-hashing)
    store/<model_id>/store.json         model config, dim, dtype, format version
    store/<model_id>/shard-*.parquet    sample_id, fingerprint, embedding (fixed-size list)

Each shard is written to a temporary file, fsynced and renamed, so a killed run leaves
only whole shards; the next run reuses them and embeds what is missing. An embedding is
found by the image's content fingerprint, so an unchanged image is never embedded twice
by the same model, whatever its path.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np

from ._io import atomic_path, file_blake2b, write_json_atomic

__all__ = ["STORE_FORMAT_VERSION", "EmbeddingStore", "FingerprintCache", "file_fingerprint"]

STORE_FORMAT_VERSION = 1
_DTYPES = ("float32", "float16")
# Above this, :meth:`EmbeddingStore.combined` makes its matrix a memory-mapped file beside the
# shards (10,000,000 x 1280 float32 is 51 GB): the fit reads it in blocks.
IN_MEMORY_MAX_BYTES = 2 * 2**30


def file_fingerprint(path) -> str:
    """BLAKE2b-128 of the file's bytes, as hex."""
    return file_blake2b(path)


class FingerprintCache:
    """Remembers each file's fingerprint with its stat, as git's index does.

    A file whose path, size, modification time, status-change time and inode are all
    unchanged is not read again. The status-change time (ctime) is what makes this safe:
    writing a file sets it, and no user call can set it back, so a file rewritten with new
    content of the same size and its old mtime restored (``touch -d``, ``os.utime``,
    ``rsync -t``) is hashed again. A cache written before ctime was kept is not trusted.
    """

    def __init__(self, path):
        self.path = Path(path)
        self._entries: dict[str, tuple[int, int, int, int, str]] = {}
        self._dirty = False
        if self.path.is_file():
            import pyarrow.parquet as pq

            try:
                table = pq.read_table(self.path).to_pydict()
                self._entries = {
                    p: (s, m, c, i, f) for p, s, m, c, i, f in
                    zip(table["path"], table["size"], table["mtime_ns"], table["ctime_ns"], table["inode"], table["fingerprint"])
                }
            except Exception:
                # A damaged (or older, ctime-less) cache only costs re-hashing.
                self._entries = {}

    def fingerprint(self, path) -> str:
        """Fingerprint of ``path``; raises OSError if the file cannot be read."""
        import stat as stat_kind

        key = os.path.abspath(os.fsdecode(path))
        stat = os.stat(path)
        if not stat_kind.S_ISREG(stat.st_mode):
            # A FIFO or device would block or never end; a folder is not an image.
            raise OSError(f"not a regular file ({'directory' if stat_kind.S_ISDIR(stat.st_mode) else 'special file'})")
        cached = self._entries.get(key)
        current = (stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino)
        if cached and cached[:4] == current:
            return cached[4]
        value = file_fingerprint(path)
        self._entries[key] = (*current, value)
        self._dirty = True
        return value

    def save(self) -> None:
        if not self._dirty:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        paths = list(self._entries)
        table = pa.table(
            {
                "path": [p.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace") for p in paths],
                "size": pa.array([self._entries[p][0] for p in paths], pa.int64()),
                "mtime_ns": pa.array([self._entries[p][1] for p in paths], pa.int64()),
                "ctime_ns": pa.array([self._entries[p][2] for p in paths], pa.int64()),
                "inode": pa.array([self._entries[p][3] for p in paths], pa.uint64()),
                "fingerprint": [self._entries[p][4] for p in paths],
            }
        )
        with atomic_path(self.path) as tmp:
            pq.write_table(table, tmp)
        self._dirty = False


class EmbeddingStore:
    """Embeddings of one model, in shards under ``root / model_id``.

    Parameters
    ----------
    root : path
        The store folder (``<out>/store``).
    model_id : str
        Id of model + preprocessing (``EmbeddingBackend.model_id``).
    dim : int
        Embedding size.
    config : dict, optional
        The model's config, recorded in ``store.json`` and checked on reopening.
    dtype : {"float32", "float16"}, default="float32"
        Storage type; float16 halves the disk at ~1e-3 relative error per value, which moves the
        default likelihood by more than 1e-3 for about a third of the samples (its discrete
        groups split; benchmarks/results/bank_scale.md): float32 is the default.
    shard_size : int, default=1024
        Embeddings per shard: the most work a kill can lose.
    """

    def __init__(self, root, model_id: str, dim: int, *, config: dict | None = None, dtype: str = "float32", shard_size: int = 1024):
        if dtype not in _DTYPES:
            raise ValueError(f"store dtype must be one of {_DTYPES}, got {dtype!r}")
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        self.folder = Path(root) / model_id
        self.model_id, self.dim, self.dtype, self.shard_size = model_id, int(dim), dtype, int(shard_size)
        self.folder.mkdir(parents=True, exist_ok=True)
        meta_path = self.folder / "store.json"
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as error:
                raise ValueError(f"{meta_path} is damaged ({error}); delete {self.folder} to rebuild the store") from None
            if meta.get("format_version", 0) > STORE_FORMAT_VERSION:
                raise ValueError(f"{meta_path} has store format {meta['format_version']}; this datasetequity reads up to {STORE_FORMAT_VERSION}")
            if meta.get("model_id") != model_id or int(meta.get("dim", -1)) != self.dim:
                raise ValueError(
                    f"{meta_path} belongs to model {meta.get('model_id')!r} (dim {meta.get('dim')}), "
                    f"not {model_id!r} (dim {self.dim})"
                )
            self.dtype = meta.get("dtype", self.dtype)
        else:
            write_json_atomic(
                meta_path,
                {"format_version": STORE_FORMAT_VERSION, "model_id": model_id, "dim": self.dim, "dtype": dtype, "config": config or {}},
            )
        self._index: dict[str, tuple[Path, int]] | None = None
        self._pending_ids: list[str] = []
        self._pending_fps: list[str] = []
        self._pending_rows: list[np.ndarray] = []

    # -- reading ------------------------------------------------------------------------
    def shards(self) -> list[Path]:
        return sorted(self.folder.glob("shard-*.parquet"))

    def _load_index(self) -> dict[str, tuple[Path, int]]:
        if self._index is None:
            import pyarrow.parquet as pq

            index: dict[str, tuple[Path, int]] = {}
            for shard in self.shards():
                try:
                    fingerprints = pq.read_table(shard, columns=["fingerprint"]).column(0).to_pylist()
                except Exception as error:
                    raise ValueError(f"embedding shard {shard} is damaged ({error}); delete it and rerun to re-embed its images") from None
                for row, fp in enumerate(fingerprints):
                    index.setdefault(fp, (shard, row))
            self._index = index
        return self._index

    def __contains__(self, fingerprint: str) -> bool:
        return fingerprint in self._load_index()

    def __len__(self) -> int:
        return len(self._load_index())

    def get(self, fingerprints, out: np.ndarray | None = None) -> np.ndarray:
        """Embeddings (float32, shape (n, dim)) in the order of ``fingerprints``; KeyError if one is missing.

        ``out``: an (n, dim) array (a memory map) to fill instead, one shard at a time, each
        shard's written rows released from memory once written (so a matrix larger than memory
        can be made).
        """
        import pyarrow.parquet as pq

        from ._io import release_pages

        index = self._load_index()
        given = out is not None
        out = out if given else np.empty((len(fingerprints), self.dim), dtype=np.float32)
        by_shard: dict[Path, list[tuple[int, int]]] = {}
        for position, fp in enumerate(fingerprints):
            try:
                shard, row = index[fp]
            except KeyError:
                raise KeyError(f"no stored embedding for fingerprint {fp!r} under model {self.model_id!r}") from None
            by_shard.setdefault(shard, []).append((position, row))
        for shard, wanted in by_shard.items():
            column = pq.read_table(shard, columns=["embedding"]).column(0).combine_chunks()
            matrix = column.values.to_numpy(zero_copy_only=False).reshape(-1, self.dim)
            positions, rows = zip(*wanted)
            out[list(positions)] = matrix[list(rows)]
            if given:
                release_pages(out[min(positions):max(positions) + 1])
        return out

    # -- writing ------------------------------------------------------------------------
    def add(self, sample_ids, fingerprints, embeddings: np.ndarray) -> None:
        """Queue embeddings; a shard is written each time ``shard_size`` are queued."""
        embeddings = np.asarray(embeddings)
        if embeddings.ndim != 2 or embeddings.shape[1] != self.dim:
            raise ValueError(f"Expected embeddings of shape (n, {self.dim}), got {embeddings.shape}")
        self._pending_ids.extend(sample_ids)
        self._pending_fps.extend(fingerprints)
        self._pending_rows.extend(embeddings)
        while len(self._pending_ids) >= self.shard_size:
            self._write(self.shard_size)

    def flush(self) -> None:
        """Write whatever is queued as a (possibly short) shard."""
        if self._pending_ids:
            self._write(len(self._pending_ids))

    def _write(self, count: int) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        ids, fps = self._pending_ids[:count], self._pending_fps[:count]
        matrix = np.stack(self._pending_rows[:count]).astype(self.dtype)
        del self._pending_ids[:count], self._pending_fps[:count], self._pending_rows[:count]
        value_type = pa.float16() if self.dtype == "float16" else pa.float32()
        embedding = pa.FixedSizeListArray.from_arrays(pa.array(matrix.ravel(), type=value_type), self.dim)
        table = pa.table({"sample_id": pa.array(ids, pa.string()), "fingerprint": pa.array(fps, pa.string()), "embedding": embedding})
        # Time-ordered name plus a random part: two writers never collide.
        shard = self.folder / f"shard-{len(self.shards()):06d}-{uuid.uuid4().hex[:8]}.parquet"
        with atomic_path(shard) as tmp:
            pq.write_table(table, tmp)
        if self._index is not None:
            for row, fp in enumerate(fps):
                self._index.setdefault(fp, (shard, row))

    def combined(self, fingerprints: list[list[str]], how: str = "mean") -> np.ndarray:
        """One embedding per sample from its images' (one list of fingerprints per sample):
        the single image's, their mean, or their concatenation (``how="concat"``)."""
        if how not in ("mean", "concat"):
            raise ValueError(f"view_combine must be 'mean' or 'concat', got {how!r}")
        if not fingerprints:
            return np.empty((0, self.dim), np.float32)
        views = len(fingerprints[0])
        if any(len(fps) != views for fps in fingerprints):
            raise ValueError("every sample must have the same number of images to combine their embeddings")
        width = self.dim * (views if how == "concat" else 1)
        if len(fingerprints) * width * 4 > IN_MEMORY_MAX_BYTES:
            return self._combined_on_disk(fingerprints, how, views, width)
        # One pass over the shards for every view of every sample: (n, views, dim).
        stacked = self.get([fp for fps in fingerprints for fp in fps]).reshape(len(fingerprints), views, self.dim)
        if views == 1:
            return stacked[:, 0]
        if how == "mean":
            return stacked.mean(axis=1, dtype=np.float64).astype(np.float32)
        return stacked.reshape(len(fingerprints), views * self.dim)

    def _combined_on_disk(self, fingerprints: list[list[str]], how: str, views: int, width: int) -> np.ndarray:
        """:meth:`combined`'s matrix, too large for memory, as a memory-mapped ``.npy`` under
        ``matrices/`` beside the shards, filled one shard at a time and read by the fit in blocks.

        It is named by a digest of everything its values depend on (the fingerprints in order, how
        the views combine, the store's dtype), so a rerun on the same samples reuses it and any
        other sample list gets its own; it is written under a temporary name and renamed whole.
        Single-view float16 stores keep float16 (their values exactly); a mean of views is float32,
        as :meth:`combined` computes it in memory.
        """
        import hashlib

        digest = hashlib.blake2b(digest_size=16)
        digest.update(f"{how}|{self.dtype}|{views}\n".encode())
        for fps in fingerprints:
            digest.update(("\t".join(fps) + "\n").encode())
        dtype = np.float16 if self.dtype == "float16" and views == 1 else np.float32
        every_view = [fp for fps in fingerprints for fp in fps]
        stored_rows = len(every_view) if how == "concat" else len(fingerprints)  # concat: each view a row, in order

        def as_samples(matrix: np.ndarray) -> np.ndarray:
            return matrix.reshape(len(fingerprints), width) if how == "concat" else matrix

        path = self.folder / "matrices" / f"{digest.hexdigest()}.npy"
        if path.is_file():
            try:
                matrix = np.load(path, mmap_mode="r")
            except (ValueError, OSError, EOFError):  # damaged: made again below
                matrix = None
            if matrix is not None and matrix.shape == (stored_rows, self.dim) and matrix.dtype == dtype:
                return as_samples(matrix)
        path.parent.mkdir(exist_ok=True)
        for stale in path.parent.glob("[!.]*.npy"):  # another sample list's: one matrix kept, the disk bounded
            stale.unlink(missing_ok=True)  # (a name starting with "." is another process's, being written)
        partial = path.with_name(f".{path.stem}-{uuid.uuid4().hex[:8]}.npy")
        try:
            if views == 1 or how == "concat":  # a sample's views side by side are its rows' bytes in order
                matrix = np.lib.format.open_memmap(partial, mode="w+", dtype=dtype, shape=(stored_rows, self.dim))
                self.get(every_view, out=matrix)
            else:
                matrix = self._mean_of_views_on_disk(every_view, views, partial)
            matrix.flush()
            del matrix
            os.replace(partial, path)
        finally:
            partial.unlink(missing_ok=True)
        return as_samples(np.load(path, mmap_mode="r"))

    def _mean_of_views_on_disk(self, every_view: list[str], views: int, path: Path) -> np.ndarray:
        """Each sample's mean view (float32, as in memory), from a scratch map of every view."""
        from ._io import release_pages

        scratch = path.with_name(path.stem + "-views.npy")
        try:
            rows = np.lib.format.open_memmap(scratch, mode="w+", dtype=np.float32, shape=(len(every_view), self.dim))
            self.get(every_view, out=rows)
            n = len(every_view) // views
            mean = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, self.dim))
            for start in range(0, n, 16384):
                block = rows[start * views:(start + 16384) * views]
                mean[start:start + 16384] = block.reshape(-1, views, self.dim).mean(axis=1, dtype=np.float64).astype(np.float32)
                release_pages(block)
                release_pages(mean[start:start + 16384])
            del rows
            return mean
        finally:
            scratch.unlink(missing_ok=True)
