"""Checks shared by the public entry points, so every message reads the same."""

from __future__ import annotations

import math
from contextlib import contextmanager
from contextvars import ContextVar
from numbers import Real

import numpy as np

__all__ = [
    "InvalidOptionError",
    "check_embeddings",
    "checked_once",
    "finite_rows",
    "zero_rows",
    "flag_name",
    "check_nonnegative",
    "check_positive_int",
    "check_probability_array",
    "check_sample_ids",
    "sample_id_list",
]


class InvalidOptionError(ValueError, TypeError):
    """An option's value refused, the message naming the option and what it takes.

    A ValueError, and a TypeError too (as scikit-learn's ``InvalidParameterError`` is), so a
    wrong type and a wrong value are one error to catch, and code that caught either still does.
    """


def flag_name(option: str) -> str:
    """The command-line flag of an option's name: ``"batch_size"`` -> ``"--batch-size"``.

    >>> flag_name("tsne_max_samples")
    '--tsne-max-samples'
    """
    return "--" + option.replace("_", "-")


def check_nonnegative(value, name: str) -> float:
    """Return ``value`` as a float, or raise if it is not a finite number >= 0."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise InvalidOptionError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise InvalidOptionError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


def check_positive_int(value, name: str, minimum: int = 1, maximum: int | None = None) -> int:
    """Return ``value`` as an int, or raise :class:`InvalidOptionError` if it is not an integer in
    ``[minimum, maximum]`` (a bool is not an integer here): the one integer check of every option."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidOptionError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if value < minimum or (maximum is not None and value > maximum):
        bounds = f"in [{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
        raise InvalidOptionError(f"{name} must be an integer {bounds}, got {value}")
    return int(value)


def check_probability_array(p: np.ndarray, name: str = "p", ids=None) -> None:
    """Raise if any entry of ``p`` is outside [0, 1] or NaN, naming the first offender."""
    bad = ~((p >= 0) & (p <= 1))  # NaN compares False both ways, so it counts as bad
    if np.any(bad):
        where = int(np.flatnonzero(bad.ravel())[0])
        value = float(p.ravel()[where])
        label = f"sample {ids[where]!r}" if ids is not None else f"index {where}"
        raise ValueError(f"{name} must be in [0, 1], got {value!r} for {label}")


# Arrays already checked by the call in progress (checked_once): a fit checks its input once, at
# the boundary, and the stages under it do not scan the same matrix again.
_CHECKED: ContextVar[tuple] = ContextVar("checked_embeddings", default=())


@contextmanager
def checked_once(*arrays):
    """Within this block, :func:`check_embeddings` passes ``arrays`` (these very objects, already
    checked) without scanning them again; outside it every call checks."""
    token = _CHECKED.set(_CHECKED.get() + arrays)
    try:
        yield
    finally:
        _CHECKED.reset(token)


def check_embeddings(embeddings, name: str = "embeddings", ids=None) -> np.ndarray:
    """Return ``embeddings`` as a 2-D float array with finite values, or raise."""
    if any(embeddings is checked for checked in _CHECKED.get()):
        return embeddings
    array = np.asarray(embeddings)
    if array.ndim != 2:
        raise ValueError(f"Expected 2D {name} of shape (n_samples, n_features), got {array.ndim}D with shape {array.shape}")
    if array.shape[0] == 0:
        raise ValueError(f"Expected at least one sample in {name}, got shape {array.shape}")
    if array.shape[1] == 0:
        raise ValueError(f"Expected at least one feature in {name}, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise TypeError(f"Expected real-valued {name}, got dtype {array.dtype}")
    if isinstance(embeddings, np.memmap) and array.dtype in (np.float16, np.float32, np.float64):
        # A memory map is read as stored, block by block, where it is used: a float32 copy of a
        # 10,000,000 x 1280 float16 file would be 51 GB.
        array = embeddings
    else:
        array = array.astype(np.float32 if array.dtype == np.float16 else np.result_type(array.dtype, np.float32), copy=False)
    finite = finite_rows(array)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        label = f"sample {ids[row]!r}" if ids is not None else f"row {row}"
        raise ValueError(
            f"{name} must be finite; {int((~finite).sum())} row(s) hold NaN or inf, the first is {label}"
        )
    return array


def finite_rows(array: np.ndarray) -> np.ndarray:
    """Whether each row of ``array`` is finite, scanned in blocks: a boolean copy of a
    1,000,000 x 1280 (memory-mapped) matrix would be 1.3 GB."""
    return _row_test(array, lambda block: np.isfinite(block).all(axis=1))


def zero_rows(array: np.ndarray) -> np.ndarray:
    """Whether each row of ``array`` is all zeros, scanned in blocks as :func:`finite_rows`."""
    return _row_test(array, lambda block: ~np.any(block != 0, axis=1))


def _row_test(array: np.ndarray, test) -> np.ndarray:
    """``test`` (a block of rows -> one bool per row) over every row; the pages of a memory map
    are released as they are read (:func:`~datasetequity._io.release_pages`)."""
    from ._io import release_pages

    out = np.empty(array.shape[0], dtype=bool)
    for start in range(0, array.shape[0], 65536):
        block = array[start:start + 65536]
        out[start:start + len(block)] = test(block)
        release_pages(block)
    return out


def id_text(value, where: str) -> str:
    """One sample id as text: a null is refused (``where`` names its file and row), and an
    integral float keeps its integer form (``7.0`` -> ``"7"``, as the id was written)."""
    if value is None or (isinstance(value, float) and value != value):
        raise ValueError(f"{where}: the sample id is null; every sample needs an id")
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def sample_id_list(sample_ids, name: str = "sample_ids") -> list[str]:
    """The ids as text; a null id (None, NaN) is refused by its position, never turned into 'None'."""
    ids = []
    for position, value in enumerate(sample_ids):
        if value is None or (isinstance(value, (float, np.floating)) and value != value):
            raise ValueError(f"{name}[{position}] is {value!r}; every sample needs an id")
        ids.append(str(value))
    return ids


def check_sample_ids(sample_ids, n: int) -> list[str]:
    """Return the ids as a list of str, or raise on a null id, a wrong count or a duplicate."""
    ids = sample_id_list(sample_ids)
    if len(ids) != n:
        raise ValueError(f"Expected {n} sample ids (one per embedding row), got {len(ids)}")
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        duplicate = next(s for s in ids if s in seen or seen.add(s))
        raise ValueError(f"sample ids must be unique, {duplicate!r} appears more than once")
    return ids
