"""WebDataset tar shards, local or in object storage: members streamed, never extracted."""

from __future__ import annotations

import json
import re
import tarfile
from pathlib import Path, PurePosixPath

from ..locations import is_url, remember, url_filesystem
from .base import IMAGE_EXTENSIONS, Sample, Source, TarMember, printable_name
from .registry import register_source

__all__ = ["WebDatasetSource", "expand_braces"]

_BRACE = re.compile(r"\{([^{}]*)\}")
_METADATA_BYTES = 65536  # .json / .cls members up to this size are read into the bank's metadata


def expand_braces(pattern: str) -> list[str]:
    """Every name a brace pattern stands for, in order: ``{000..002}`` (zero-padded ranges,
    as WebDataset writes them) and ``{a,b}`` lists, nested or several per pattern."""
    match = _BRACE.search(pattern)
    if match is None:
        return [pattern]
    body, head, tail = match.group(1), pattern[: match.start()], pattern[match.end():]
    if ".." in body and "," not in body:
        low, high = body.split("..", 1)
        if not (low.isdigit() and high.isdigit()) or int(high) < int(low):
            raise ValueError(f"brace range {{{body}}} in {pattern!r}: expected {{first..last}} with first <= last, both digits")
        width = len(low)
        choices = [str(n).zfill(width) for n in range(int(low), int(high) + 1)]
    else:
        choices = body.split(",")
    return [name for choice in choices for name in expand_braces(head + choice + tail)]


def _key_and_extension(name: str) -> tuple[str, str]:
    """WebDataset's grouping: the key is the member path up to the first dot of its base name."""
    path = PurePosixPath(name)
    base, _, extension = path.name.partition(".")
    return str(path.parent / base) if str(path.parent) != "." else base, extension.lower()


@register_source("webdataset")
class WebDatasetSource(Source):
    """The samples of WebDataset tar shards; id = the sample key (``dir/000123``).

    ``root`` is a shard, a brace pattern (``shards/train-{000000..000099}.tar``), a folder of
    ``.tar`` files, or the same as an ``s3://``/``gs://`` URL. Each shard is read once, in a
    stream, to list its members (name, data offset, size); images are then read straight from
    those byte ranges (from object storage, one ranged request per batch of members of a
    shard, not one per image). The first image member of a key (jpg, jpeg, png, webp, bmp, tif, tiff)
    is its image; ``.cls`` and ``.json`` members (up to 64 KB; a JSON object's plain values)
    become metadata, with ``shard``. Recorded and skipped: a truncated shard's incomplete
    members, a key with no image, a shard that cannot be opened; a member that is not an image
    fails at decoding and is recorded there.
    """

    name = "webdataset"

    def __init__(self, root):
        self.pattern = str(root)
        self.skipped = []
        self.root = self.pattern if is_url(self.pattern) else Path(self.pattern)
        self.shards = self._shards()

    def _shards(self) -> list:
        if is_url(self.pattern):
            fs, _ = url_filesystem(self.pattern)
            scheme = self.pattern.split("://", 1)[0]
            if "{" not in self.pattern and not self.pattern.endswith(".tar"):
                listed = fs.find(self.pattern.split("://", 1)[1], detail=True)
                shards = []
                for path, info in sorted(listed.items()):
                    if path.endswith(".tar"):
                        remember(f"{scheme}://{path}", info)
                        shards.append(f"{scheme}://{path}")
            else:
                shards = expand_braces(self.pattern)
        else:
            path = Path(self.pattern)
            shards = sorted(path.glob("*.tar")) if path.is_dir() else [Path(p) for p in expand_braces(self.pattern)]
            missing = [str(p) for p in shards if not Path(p).is_file()]
            if missing:
                raise FileNotFoundError(f"WebDataset shard(s) not found: {', '.join(missing[:5])}"
                                        + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
        if not shards:
            raise FileNotFoundError(f"no .tar shards at {self.pattern!r}")
        return shards

    def describe(self) -> dict:
        return {"name": self.name, "root": self.pattern if is_url(self.pattern) else str(Path(self.pattern).resolve()),
                "shards": len(self.shards)}

    def _relpath(self, shard) -> str:
        return printable_name(str(shard) if is_url(str(shard)) else Path(shard).name)

    def _open(self, shard):
        if is_url(str(shard)):
            fs, path = url_filesystem(str(shard))
            info = fs.info(path)
            remember(str(shard), info)
            return fs.open(path, "rb", block_size=8 * 2**20, cache_type="readahead"), int(info["size"])
        return open(shard, "rb"), Path(shard).stat().st_size

    def _list_shard(self, shard) -> dict[str, dict]:
        """key -> {"image": TarMember, "metadata": {...}, "members": [extensions]} of one shard."""
        keys: dict[str, dict] = {}
        handle, size = self._open(shard)
        relpath = self._relpath(shard)
        try:
            with handle, tarfile.open(fileobj=handle, mode="r|") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    if info.offset_data + info.size > size:
                        self.skipped.append((relpath + ":" + info.name, relpath, "list",
                                             f"truncated shard: member {info.name} ends past the end of the file"))
                        break
                    key, extension = _key_and_extension(info.name)
                    entry = keys.setdefault(key, {"image": None, "metadata": {}, "members": []})
                    entry["members"].append(extension)
                    if entry["image"] is None and "." + extension in IMAGE_EXTENSIONS:
                        entry["image"] = TarMember(info.name, int(info.offset_data), int(info.size))
                    elif extension in ("cls", "json") and info.size <= _METADATA_BYTES:
                        entry["metadata"].update(_metadata(extension, tar.extractfile(info).read()))
        except (tarfile.ReadError, EOFError) as error:
            self.skipped.append((relpath, relpath, "list", f"shard unreadable past this point ({error}); members listed before it are kept"))
        except (FileNotFoundError, PermissionError) as error:
            self.skipped.append((relpath, relpath, "list", f"shard not readable: {error}"))
        return keys

    def samples(self) -> list[Sample]:
        self.skipped = []
        samples: dict[str, Sample] = {}
        for shard in self.shards:
            relpath = self._relpath(shard)
            for key, entry in self._list_shard(shard).items():
                if entry["image"] is None:
                    self.skipped.append((key, relpath, "list", f"no image member (has: {', '.join('.' + e for e in entry['members'])})"))
                    continue
                if key in samples:
                    raise ValueError(f"sample key {key!r} appears in two shards, {samples[key].relpath} and {relpath}: keys must be unique")
                metadata = {"shard": relpath, **entry["metadata"]}
                samples[key] = Sample(printable_name(key), shard, relpath, metadata, entry["image"])
        return list(samples.values())


def _metadata(extension: str, data: bytes) -> dict:
    text = data.decode("utf-8", "replace").strip()
    if extension == "cls":
        return {"cls": int(text) if text.lstrip("-").isdigit() else text}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return {}
    if not isinstance(value, dict):
        return {}
    return {k: v for k, v in value.items() if isinstance(v, (str, int, float, bool)) and k not in ("shard",)}
