"""A manifest (CSV or JSON Lines) listing ``id`` and ``path`` for each sample."""

from __future__ import annotations

import csv
import io
import json
import posixpath
from pathlib import Path

from ..locations import is_url, read_bytes

from .base import Sample, Source
from .registry import register_source

__all__ = ["ManifestSource"]

_ID_COLUMNS = ("id", "sample_id")


@register_source("manifest")
class ManifestSource(Source):
    """Samples listed in a CSV (header row) or JSONL file with ``id`` (or ``sample_id``) and ``path``.

    Relative paths are resolved against the manifest's folder. A path that resolves
    outside that folder is refused unless ``allow_outside_root=True``. Other columns are
    kept as metadata. Duplicate ids are refused, naming the line.
    """

    name = "manifest"
    reads_urls = True

    def __init__(self, manifest, allow_outside_root: bool = False):
        self.allow_outside_root = allow_outside_root
        if is_url(manifest):  # a manifest in object storage: its paths resolve against its folder URL
            super().__init__(manifest.rsplit("/", 1)[0])
            self.manifest = manifest
            return
        manifest = Path(manifest)
        if not manifest.is_file():
            raise FileNotFoundError(f"manifest {str(manifest)!r} does not exist")
        super().__init__(manifest.parent)
        self.manifest = manifest

    def describe(self) -> dict:
        if is_url(self.manifest):
            return {"name": self.name, "root": self.root, "manifest": self.manifest}
        return {"name": self.name, "root": str(self.root.resolve()), "manifest": str(self.manifest.resolve())}

    def _text(self) -> str:
        try:
            return self._read_text()
        except UnicodeDecodeError as error:
            raise ValueError(f"manifest {str(self.manifest)!r} is not UTF-8 text (byte {error.start}: {error.reason}); "
                             "save it as UTF-8") from None

    def _read_text(self) -> str:
        if not is_url(self.manifest):
            with open(self.manifest, encoding="utf-8-sig", newline="") as handle:
                return handle.read()
        try:
            return read_bytes(self.manifest).decode("utf-8-sig")
        except FileNotFoundError:
            raise FileNotFoundError(f"manifest {self.manifest!r} does not exist (no such bucket or key)") from None
        except PermissionError as error:
            raise PermissionError(f"cannot read the manifest {self.manifest!r}: access denied ({error})") from None

    def _records(self):
        suffix = "." + str(self.manifest).rsplit(".", 1)[-1].lower()
        # utf-8-sig: a byte-order mark (Excel writes one) is not part of the first column's name.
        with io.StringIO(self._text(), newline="") as handle:
            if suffix == ".csv":
                reader = csv.reader(handle)
                header = next(reader, None)
                if header is None:
                    return
                header = [name.strip() for name in header]
                repeated = sorted({name for name in header if header.count(name) > 1})
                if repeated:
                    raise ValueError(f"{self.manifest}:1: column(s) {repeated} appear more than once in the header; "
                                     "which one holds the value would be a guess")
                for line, values in enumerate(reader, start=2):
                    if not values:
                        continue
                    if len(values) > len(header):
                        raise ValueError(f"{self.manifest}:{line}: {len(values)} fields, the header has {len(header)}")
                    yield line, dict(zip(header, values + [""] * (len(header) - len(values))))
            else:
                for line, text in enumerate(handle, start=1):
                    if not text.strip():
                        continue
                    try:
                        row = json.loads(text)
                    except json.JSONDecodeError as error:
                        raise ValueError(f"{self.manifest}:{line}: not a JSON object: {error}") from None
                    if not isinstance(row, dict):
                        raise ValueError(f"{self.manifest}:{line}: expected a JSON object, got {type(row).__name__}")
                    yield line, row

    def _remote_path(self, line: int, raw_path: str) -> str:
        """A manifest row's path, for a manifest in object storage: a URL, or relative to its folder."""
        if is_url(raw_path):
            path = raw_path
        else:
            scheme, rest = self.root.split("://", 1)
            path = f"{scheme}://{posixpath.normpath(rest + '/' + raw_path)}"
        if not self.allow_outside_root and not path.startswith(self.root.rstrip("/") + "/"):
            raise ValueError(f"{self.manifest}:{line}: path {raw_path!r} is outside the manifest's folder {self.root!r}; "
                             "pass allow_outside_root=True (--allow-outside-root) to allow it")
        return path

    def samples(self) -> list[Sample]:
        remote = is_url(self.root)
        root = None if remote else self.root.resolve()
        seen: dict[str, int] = {}
        samples = []
        for line, row in self._records():
            key = next((c for c in _ID_COLUMNS if c in row), None)
            if key is None or "path" not in row:
                raise ValueError(f"{self.manifest}:{line}: expected columns 'id' and 'path', got {sorted(row)}")
            for column in (key, "path"):
                value = row[column]
                if value is None or isinstance(value, (bool, float, list, dict)):
                    # JSON null would become the id "None", a float id "1.0": refuse, do not guess.
                    raise ValueError(f"{self.manifest}:{line}: {column!r} must be a non-empty string"
                                     f"{' or integer' if column == key else ''}, got {value!r}")
            sample_id, raw_path = str(row[key]).strip(), str(row["path"]).strip()
            if not sample_id or not raw_path:
                raise ValueError(f"{self.manifest}:{line}: empty {'id' if not sample_id else 'path'}")
            if sample_id in seen:
                raise ValueError(f"{self.manifest}:{line}: duplicate sample id {sample_id!r} (first on line {seen[sample_id]})")
            seen[sample_id] = line
            if remote:
                path = self._remote_path(line, raw_path)
                metadata = {k: v for k, v in row.items() if k not in (key, "path")}
                samples.append(Sample(sample_id, path, self._relpath(path), metadata))
                continue
            path = Path(raw_path)
            if not path.is_absolute():
                path = self.root / path
            resolved = Path(*path.parts).resolve(strict=False)
            if not self.allow_outside_root and not resolved.is_relative_to(root):
                raise ValueError(
                    f"{self.manifest}:{line}: path {raw_path!r} is outside the manifest's folder {str(root)!r}; "
                    "pass allow_outside_root=True (--allow-outside-root) to allow it"
                )
            metadata = {k: v for k, v in row.items() if k not in (key, "path")}
            samples.append(Sample(sample_id, path, self._relpath(path), metadata))
        if not samples:
            raise ValueError(f"manifest {str(self.manifest)!r} lists no samples (expected a header and one row per image)")
        return samples
