"""WebDataset tar shards, local or in object storage: members streamed, never extracted."""

from __future__ import annotations

import contextlib
import json
import re
import tarfile
from pathlib import Path

from ..locations import is_url, reaching, remember, url_filesystem
from .base import IMAGE_EXTENSIONS, Sample, Source, TarMember, printable_name
from .registry import register_source

__all__ = ["WebDatasetSource", "expand_braces"]

_METADATA_BYTES = 65536  # .json / .cls members up to this size are read into the bank's metadata
_GZIP_MAGIC = b"\x1f\x8b"
_COMPRESSED = (".tar.gz", ".tgz", ".tar.bz2", ".tar.xz", ".tar.zst")


def expand_braces(pattern: str) -> list[str]:
    """Every name a brace pattern stands for, in order, exactly as ``braceexpand`` (what
    WebDataset itself uses) expands it: ``{000..002}`` (padded to the wider end), ``{a,b}``,
    nested lists, steps (``{0..10..2}``), descending and letter ranges, ``\\{`` escapes."""
    from braceexpand import UnbalancedBracesError, braceexpand

    try:
        return list(braceexpand(pattern))
    except UnbalancedBracesError as error:
        raise ValueError(f"brace pattern {pattern!r}: {error}") from None


def _key_and_suffix(name: str) -> tuple[str | None, str]:
    """WebDataset's grouping (``tariterators.base_plus_ext``): the key is the member path up to
    the first dot of its base name, the suffix everything after it (``a/b/c0.0004.jpg`` ->
    ``a/b/c0``, ``0004.jpg``). A base name without a dot has no key (WebDataset skips it)."""
    match = re.match(r"^((?:.*/|)[^.]+)[.]([^/]*)$", name)
    if not match:
        return None, ""
    return match.group(1), match.group(2).lower()


def _kind(suffix: str) -> str:
    """What a member holds, as WebDataset's decoders decide it: the suffix's last dot-component."""
    return suffix.rsplit(".", 1)[-1]


def _is_image(suffix: str) -> bool:
    return "." + _kind(suffix) in IMAGE_EXTENSIONS


def _image_keys(image_key) -> tuple[str, ...] | None:
    """``--image-key``: a member suffix (``left.jpg``), or several separated by ``;`` (the first
    present wins, as in WebDataset's ``to_tuple("jpg;png")``)."""
    if image_key is None:
        return None
    keys = tuple(k.strip().lower().lstrip(".") for k in str(image_key).split(";") if k.strip())
    if not keys:
        raise ValueError(f"image_key (--image-key) must name a member suffix such as 'jpg' or 'left.jpg', got {image_key!r}")
    return keys


@register_source("webdataset")
class WebDatasetSource(Source):
    """The samples of WebDataset tar shards; id = the sample key (``dir/000123``).

    ``root`` is a shard, a brace pattern (``shards/train-{000000..000099}.tar``, expanded as
    ``braceexpand`` does), a folder of ``.tar`` files, or the same as an ``s3://``/``gs://`` URL.
    Members are grouped into samples as WebDataset groups them: the key is the member path up
    to the first dot of its base name, the rest is the suffix (``c0.0004.jpg``: key ``c0``,
    suffix ``0004.jpg``; ``x.left.jpg``: key ``x``, suffix ``left.jpg``), and a member is an
    image when its suffix's last dot-component is an image type (jpg, jpeg, png, webp, bmp,
    tif, tiff). A sample's image is its one image member; when samples hold several (stereo
    ``left.jpg``/``right.jpg``, ``rgb.png``/``seg.png``), ``image_key`` (``--image-key``) names
    the suffix that is the image (``left.jpg``; ``"jpg;png"`` takes the first present), and
    without it the run is refused naming the members. ``.cls`` and ``.json`` members (up to
    64 KB; a JSON object's plain values) become metadata, with ``shard``.

    Each shard is read once, in a stream, to list its members (name, data offset, size);
    images are then read straight from those byte ranges (from object storage, one ranged
    request per batch of members of a shard, not one per image). Byte ranges do not exist
    inside a compressed stream, so gzip/bz2/xz shards (``.tar.gz``, or gzip data under a
    ``.tar`` name) are refused with that reason. Recorded and skipped: a truncated shard's
    incomplete members, a key with no image (or without the ``image_key`` member), a second
    member of the same key and suffix in one shard (the first is kept, as the later one
    would replace it unseen), a shard that cannot be opened; a member that is not an image
    fails at decoding and is recorded there.
    """

    name = "webdataset"
    reads_urls = True

    def __init__(self, root, image_key: str | None = None):
        self.pattern = str(root)
        self.skipped = []
        self.image_key = _image_keys(image_key)
        self.root = self.pattern if is_url(self.pattern) else Path(self.pattern)
        self.shards = self._shards()

    def _shards(self) -> list:
        if is_url(self.pattern):
            fs, _ = url_filesystem(self.pattern)
            scheme = self.pattern.split("://", 1)[0]
            if "{" not in self.pattern and not self.pattern.endswith(".tar"):
                with reaching(self.pattern, "list"):
                    listed = fs.find(self.pattern.split("://", 1)[1], detail=True)
                shards, compressed = [], []
                for path, info in sorted(listed.items()):
                    if path.endswith(".tar"):
                        remember(f"{scheme}://{path}", info)
                        shards.append(f"{scheme}://{path}")
                    elif path.endswith(_COMPRESSED):
                        compressed.append(f"{scheme}://{path}")
                _refuse_compressed(compressed)
            else:
                shards = expand_braces(self.pattern)
        else:
            path = Path(self.pattern)
            if path.is_dir():
                shards = sorted(path.glob("*.tar"))
                _refuse_compressed(sorted(str(p) for p in path.iterdir() if p.name.endswith(_COMPRESSED)))
            else:
                shards = [Path(p) for p in expand_braces(self.pattern)]
            missing = [str(p) for p in shards if not Path(p).is_file()]
            if missing:
                raise FileNotFoundError(f"WebDataset shard(s) not found: {', '.join(missing[:5])}"
                                        + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
        if not shards:
            raise FileNotFoundError(f"no .tar shards at {self.pattern!r}")
        _refuse_compressed([str(s) for s in shards if str(s).endswith(_COMPRESSED)])
        return shards

    def describe(self) -> dict:
        return {"name": self.name, "root": self.pattern if is_url(self.pattern) else str(Path(self.pattern).resolve()),
                "shards": len(self.shards), "image_key": ";".join(self.image_key) if self.image_key else None}

    def _relpath(self, shard) -> str:
        return printable_name(str(shard) if is_url(str(shard)) else Path(shard).name)

    def _open(self, shard):
        if is_url(str(shard)):
            fs, path = url_filesystem(str(shard))
            with reaching(str(shard), "read"):
                try:
                    info = fs.info(path)
                except FileNotFoundError:
                    raise FileNotFoundError(f"WebDataset shard not found: {shard} (named by the pattern {self.pattern!r})") from None
                remember(str(shard), info)
                return fs.open(path, "rb", block_size=8 * 2**20, cache_type="readahead"), int(info["size"])
        return open(shard, "rb"), Path(shard).stat().st_size

    def _list_shard(self, shard) -> dict[str, dict]:
        """key -> {"images": {suffix: TarMember}, "metadata": {...}, "members": [suffixes]} of one shard."""
        keys: dict[str, dict] = {}
        handle, size = self._open(shard)
        relpath = self._relpath(shard)
        # A remote shard read as a stream: a lost connection is a StorageError naming it (exit 3).
        with reaching(str(shard), "read") if is_url(str(shard)) else contextlib.nullcontext():
            self._read_members(shard, handle, size, relpath, keys)
        return keys

    def _read_members(self, shard, handle, size: int, relpath: str, keys: dict) -> None:
        try:
            with handle:
                head = handle.read(2)
                handle.seek(0)
                if head == _GZIP_MAGIC:
                    _refuse_compressed([str(shard)], named_tar=True)
                with tarfile.open(fileobj=handle, mode="r|") as tar:
                    for info in tar:
                        if info.issym() or info.islnk():
                            # webdataset reads regular members only; a link is no sample's data, but it is said.
                            kind = "a symbolic link" if info.issym() else "a hard link"
                            self.skipped.append((printable_name(_key_and_suffix(info.name)[0] or info.name), relpath, "list",
                                                 f"member {printable_name(info.name)} is {kind} (to {printable_name(info.linkname)}), "
                                                 "not a file: WebDataset reads regular members only"))
                            continue
                        if not info.isfile():
                            continue
                        if info.offset_data + info.size > size:
                            # Recorded under its sample's key, the id training code knows it by.
                            cut_key = _key_and_suffix(info.name)[0] or info.name
                            self.skipped.append((printable_name(cut_key), relpath, "list",
                                                 f"truncated shard: member {printable_name(info.name)} ends past the end of the file"))
                            break
                        key, suffix = _key_and_suffix(info.name)
                        if key is None:  # no dot in the base name: no sample's member (WebDataset skips it too)
                            self.skipped.append((printable_name(info.name), relpath, "list",
                                                 "member has no suffix after its key, so it belongs to no sample"))
                            continue
                        entry = keys.setdefault(key, {"images": {}, "metadata": {}, "members": []})
                        if suffix in entry["members"]:
                            self.skipped.append((printable_name(key), relpath, "list",
                                                 f"member {printable_name(info.name)} appears twice in the shard (key "
                                                 f"{printable_name(key)!r}, suffix {suffix!r}); the first is kept"))
                            continue
                        entry["members"].append(suffix)
                        if _is_image(suffix):
                            entry["images"][suffix] = TarMember(info.name, int(info.offset_data), int(info.size))
                        elif _kind(suffix) in ("cls", "json") and info.size <= _METADATA_BYTES:
                            entry["metadata"].update(_metadata(_kind(suffix), tar.extractfile(info).read()))
        except (tarfile.ReadError, EOFError) as error:
            self.skipped.append((relpath, relpath, "list", f"shard unreadable past this point ({error}); members listed before it are kept"))
        except (FileNotFoundError, PermissionError) as error:
            self.skipped.append((relpath, relpath, "list", f"shard not readable: {error}"))

    def _image_of(self, key: str, entry: dict, relpath: str):
        """The member that is the sample's image, or None (recorded in ``skipped``)."""
        images = entry["images"]
        has = ", ".join("." + e for e in entry["members"])
        if self.image_key is not None:
            for wanted in self.image_key:
                if wanted in images:
                    return images[wanted]
            self.skipped.append((printable_name(key), relpath, "list",
                                 f"no image member {' or '.join('.' + k for k in self.image_key)} (--image-key; has: {has})"))
            return None
        if not images:
            self.skipped.append((printable_name(key), relpath, "list", f"no image member (has: {has})"))
            return None
        if len(images) > 1:
            names = ", ".join(sorted(images))
            raise ValueError(f"WebDataset sample {printable_name(key)!r} in {relpath} has {len(images)} image members ({names}): "
                             f"pass --image-key (image_key=) with the one that is the sample's image, e.g. --image-key "
                             f"{sorted(images)[0]}")
        return next(iter(images.values()))

    def samples(self) -> list[Sample]:
        self.skipped = []
        samples: dict[str, Sample] = {}
        for shard in self.shards:
            relpath = self._relpath(shard)
            for key, entry in self._list_shard(shard).items():
                image = self._image_of(key, entry, relpath)
                if image is None:
                    continue
                if key in samples:
                    raise ValueError(f"sample key {key!r} appears in two shards, {samples[key].relpath} and {relpath}: keys must be unique")
                metadata = {"shard": relpath, **entry["metadata"]}
                samples[key] = Sample(printable_name(key), shard, relpath, metadata, image)
        return list(samples.values())


def _refuse_compressed(paths, named_tar: bool = False) -> None:
    if not paths:
        return
    shown = ", ".join(printable_name(str(p)) for p in paths[:3]) + (f" and {len(paths) - 3} more" if len(paths) > 3 else "")
    what = "holds gzip-compressed data under a .tar name" if named_tar else "is a compressed shard"
    raise ValueError(f"{shown} {what}: compressed WebDataset shards are not supported, because images are read by byte "
                     "range straight from the shard and a compressed stream has no byte ranges. Decompress the shards "
                     "(gunzip -k shard.tar.gz) or write them uncompressed (webdataset.TarWriter('shard.tar'))")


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
