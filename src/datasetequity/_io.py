"""Atomic file writes: a reader (or a resumed run) sees the old file or the new one, never half."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "file_blake2b", "json_default", "release_pages", "write_json_atomic", "write_text_atomic"]


def file_blake2b(path) -> str:
    """BLAKE2b-128 of a file's bytes, as hex, read 1 MiB at a time."""
    import hashlib

    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def release_pages(block) -> None:
    """Drop the pages of a memory-mapped file that ``block`` (a view of it) covers from this
    process's resident set, once they have been read; anything else is left alone.

    A pass over a memory-mapped matrix maps every page it reads, and the process's resident set
    grows to the file's size (25 GB for 10,000,000 x 1280 float16) though the pages are clean
    copies of the file. ``MADV_DONTNEED`` unmaps them; a later read maps them again from the page
    cache or the disk, so nothing is lost. A copy-on-write map (``mmap_mode="c"``) is skipped:
    there the call would discard the caller's changes.
    """
    import mmap

    advice = getattr(mmap, "MADV_DONTNEED", None)
    mapped, modes = getattr(block, "base", None), []
    while mapped is not None and not isinstance(mapped, mmap.mmap):
        modes.append(getattr(mapped, "mode", None))
        mapped = getattr(mapped, "base", None)
    modes.append(getattr(block, "mode", None))
    if advice is None or mapped is None or "c" in modes or getattr(block, "nbytes", 0) == 0:
        return
    import numpy as np

    start = np.frombuffer(mapped, dtype=np.uint8, count=1).ctypes.data
    offset = block.ctypes.data - start
    aligned = offset - offset % mmap.PAGESIZE
    length = min(offset + block.nbytes, len(mapped)) - aligned
    with contextlib.suppress(OSError, ValueError):
        mapped.madvise(advice, aligned, length)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; on success fsync it and rename it over ``path``.

    A failure to write (a folder where the file should be, a read-only folder, a full disk) is
    raised naming ``path``, the file the user asked for, never the temporary file.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder; expected the path of a file to write", str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as error:
        raise _naming(error, path) from None
    # mkstemp creates 0600; an output must be readable as any file the user makes (umask).
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(error, OSError) and error.filename in (tmp, str(tmp)):
            raise _naming(error, path) from None
        raise


def _naming(error: OSError, path: Path) -> OSError:
    """The same error, naming the file the user asked for."""
    return type(error)(error.errno, error.strerror or str(error), str(path))


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")


def write_json_atomic(path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=json_default) + "\n")


def json_default(value):
    """JSON for the values a bank records: numpy scalars and arrays, paths."""
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")
