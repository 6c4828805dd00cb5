"""What every source yields: samples with a stable id, a file to read, and metadata."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["IMAGE_EXTENSIONS", "Sample", "Source", "printable_name"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


def printable_name(name: str) -> str:
    """A file name as valid UTF-8: undecodable bytes become ``\\xNN`` escapes.

    Python hands non-UTF-8 file names over with lone surrogates, which no Parquet, JSON or
    CSV writer accepts; the escaped form is stable, so it can serve as a sample id.
    """
    try:
        name.encode("utf-8")
        return name
    except UnicodeEncodeError:
        return os.fsencode(name).decode("utf-8", "backslashreplace")


@dataclass(frozen=True)
class Sample:
    """One training image.

    Attributes
    ----------
    sample_id : str
        Stable id the training code already uses (a path stem, a dataset token).
    path : pathlib.Path
        The file to read.
    relpath : str
        ``path`` as recorded in the bank: relative to the source root when inside it.
    metadata : dict
        Whatever the source knows about the sample (split, scene, weather, ...).
    """

    sample_id: str
    path: Path
    relpath: str
    metadata: dict = field(default_factory=dict, compare=False, hash=False)


class Source:
    """A list of samples from somewhere. Subclasses set ``name`` and implement ``samples``."""

    name = "source"

    def __init__(self, root):
        self.root = Path(root)

    def samples(self) -> list[Sample]:  # pragma: no cover - abstract
        raise NotImplementedError

    def describe(self) -> dict:
        """What to record about this source in ``bank.json``."""
        return {"name": self.name, "root": str(self.root.resolve())}

    def _relpath(self, path: Path) -> str:
        try:
            return printable_name(path.relative_to(self.root).as_posix())
        except ValueError:
            return printable_name(str(path))
