"""What every source yields: samples with a stable id, a file to read, and metadata."""

from __future__ import annotations

import abc
import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["IMAGE_EXTENSIONS", "Crop", "ParquetImage", "Sample", "Source", "TarMember", "decode_member", "encode_member", "printable_name",
           "read_json_list", "read_split_file"]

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
    path : pathlib.Path or str
        The file to read: a local path, or an object-storage URL (``s3://...``).
    relpath : str
        ``path`` as recorded in the bank: relative to the source root when inside it.
    metadata : dict
        Whatever the source knows about the sample (split, scene, weather, ...).
    member : ParquetImage or TarMember, optional
        Set when the image is not a file of its own but a value inside ``path`` (Waymo v2
        keeps JPEG bytes in Parquet rows, WebDataset in tar shards).
    views : tuple of Path
        Further images of the same sample (other cameras); their embeddings are combined
        with the first's (see ``view_combine`` in :func:`datasetequity.analyze`).
    """

    sample_id: str
    path: Path
    relpath: str
    metadata: dict = field(default_factory=dict, compare=False, hash=False)
    member: "ParquetImage | None" = None
    views: tuple = ()

    def images(self) -> list:
        """Every image of the sample: ``(path, member)`` pairs, the main image first."""
        return [(self.path, self.member)] + [(view, None) for view in self.views]


@dataclass(frozen=True)
class ParquetImage:
    """Where an image's bytes sit inside a Parquet (or Arrow) file: row group, row in it, column."""

    row_group: int
    row: int
    column: str

    def position(self) -> str:
        """What names the image inside its file, for its fingerprint (the file's plus this)."""
        return f"{self.row_group}:{self.row}:{self.column}"

    def describe(self) -> str:
        return f"row group {self.row_group}, row {self.row}"

    def order(self) -> tuple:
        return (self.row_group, self.row)


@dataclass(frozen=True)
class TarMember:
    """An image inside a tar file (a WebDataset shard): the member's name and where its data is."""

    name: str
    offset: int
    size: int

    def position(self) -> str:
        return f"tar:{self.offset}:{self.size}:{self.name}"

    def describe(self) -> str:
        return f"member {self.name}"

    def order(self) -> tuple:
        return (self.offset, 0)


@dataclass(frozen=True)
class Crop:
    """A box of an image, with a context margin: what an object sample's embedding sees.

    ``box`` is ``(x1, y1, x2, y2)`` in the frame's pixels; ``image`` is where the frame
    sits inside its file when it is not a file of its own (a Waymo Parquet row).
    """

    box: tuple
    margin: float
    image: object = None

    def position(self) -> str:
        x1, y1, x2, y2 = self.box
        inner = f"|{self.image.position()}" if self.image is not None else ""
        return f"crop:{x1:.3f},{y1:.3f},{x2:.3f},{y2:.3f}:m{self.margin:g}{inner}"

    def describe(self) -> str:
        x1, y1, x2, y2 = self.box
        inner = f" of {self.image.describe()}" if self.image is not None else ""
        return f"box {x1:.1f},{y1:.1f},{x2:.1f},{y2:.1f}{inner}"

    def order(self) -> tuple:
        return self.image.order() if self.image is not None else (0, 0)


def encode_member(member) -> str:
    """A member as text (for engines that ship items as plain rows), ``""`` for none."""
    import json

    return "" if member is None else json.dumps(_member_fields(member))


def _member_fields(member):
    if member is None:
        return None
    if isinstance(member, Crop):
        return ["crop", list(member.box), member.margin, _member_fields(member.image)]
    kind = "parquet" if isinstance(member, ParquetImage) else "tar"
    return [kind, *vars(member).values()]


def decode_member(text: str):
    import json

    return _member_from_fields(json.loads(text)) if text else None


def _member_from_fields(fields):
    if fields is None:
        return None
    kind, *rest = fields
    if kind == "crop":
        box, margin, image = rest
        return Crop(tuple(box), margin, _member_from_fields(image))
    return ParquetImage(*rest) if kind == "parquet" else TarMember(*rest)


def read_text(path, what: str = "text file") -> str:
    """A UTF-8 text file's text; a file that is not UTF-8 is a ValueError naming it and the byte."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{what} {path} is not UTF-8 text (byte {error.start}: {error.reason})") from None


def read_split_file(path, what: str = "split") -> list[str]:
    """Ids (or names) from a text file, one per line; blank lines and ``#`` comments skipped."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file {str(path)!r} does not exist")
    lines = (line.split("#", 1)[0].strip() for line in read_text(path, f"{what} file").splitlines())
    return [line for line in lines if line]


def read_json_list(path, what: str = "records") -> list:
    """A JSON file that must hold a list, with errors naming the file."""
    import json

    path = Path(path)
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"{path} is not UTF-8 text (byte {error.start}: {error.reason}); JSON files are UTF-8") from None
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a list of {what}, got {type(rows).__name__}")
    return rows


class Source(abc.ABC):
    """A list of samples from somewhere. Subclasses set ``name`` and implement ``samples``.

    What a source could not list (a folder it may not read, a name over the OS limit) goes
    into ``skipped`` as ``(id, path, stage, reason)`` rows while ``samples`` runs; the
    pipeline writes them to ``errors.csv`` and counts them, so nothing is left out unsaid.
    """

    name = "source"
    # Whether ``root`` may be an object-storage URL; the others read local files only.
    reads_urls = False

    def __init__(self, root):
        from ..locations import is_url

        # An object-storage URL stays text (Path would fold "s3://" into "s3:/").
        self.root = root if is_url(root) else Path(root)
        self.skipped: list[tuple[str, str, str, str]] = []

    @abc.abstractmethod
    def samples(self) -> list[Sample]:
        """Every sample of the source, in a stable order."""

    def describe(self) -> dict:
        """What to record about this source in ``bank.json``."""
        return {"name": self.name, "root": self.root if isinstance(self.root, str) else str(self.root.resolve())}

    def nothing_listed(self, errors_path, unlisted: int) -> str:
        """Why the source listed no sample, for the error that says so (``unlisted``: the inputs
        recorded as not listable, in ``errors_path``)."""
        looked = f" (looked for {', '.join(self.extensions)})" if getattr(self, "extensions", None) else ""
        why = f"; {unlisted} input(s) could not be listed, see {errors_path}" if unlisted else ""
        return f"no images found in {self.root}{looked}{why}"

    def _relpath(self, path) -> str:
        if isinstance(self.root, str):  # a URL: relative to the root's prefix when under it
            prefix = self.root.rstrip("/") + "/"
            return printable_name(path[len(prefix):] if str(path).startswith(prefix) else str(path))
        try:
            return printable_name(path.relative_to(self.root).as_posix())
        except ValueError:
            return printable_name(str(path))
