"""Where a file lives: a local path, or an object-storage URL (``s3://``, ``gs://``, ...) read
through fsspec (``pip install 'datasetequity[remote]'``: fsspec, s3fs, gcsfs).

Credentials come the way each library takes them (for S3: ``AWS_ACCESS_KEY_ID`` and friends,
``AWS_PROFILE``, ``~/.aws``; ``AWS_ENDPOINT_URL`` for an S3-compatible server). A remote file's
fingerprint is its server-side content tag (ETag, md5) and size, so nothing is downloaded twice.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["StorageError", "is_url", "join", "read_bytes", "read_range", "remote_fingerprint", "remember", "url_filesystem"]

_LOCAL_SCHEMES = ("file://", "local://")
# Per-process cache of what a listing already told us about each URL (its info dict), so that
# fingerprinting 10,000 listed objects costs no further request.
_KNOWN: dict[str, dict] = {}


class StorageError(OSError):
    """Object storage could not be reached (network, server): the run stops, what it embedded
    is kept, and the same command resumes."""


def is_url(location) -> bool:
    """True for ``scheme://...`` locations other than local files."""
    return isinstance(location, str) and "://" in location and not location.startswith(_LOCAL_SCHEMES)


def url_filesystem(url: str):
    """``(filesystem, path)`` for ``url``; the error names the extra when the backend is missing."""
    from ._optional import require

    require("fsspec", "remote")
    import fsspec

    scheme = url.split("://", 1)[0]
    try:
        return fsspec.core.url_to_fs(url, **_options(scheme))
    except ImportError as error:
        package = {"s3": "s3fs", "gs": "gcsfs", "gcs": "gcsfs"}.get(scheme, f"the fsspec backend for {scheme}://")
        raise ImportError(f"reading {scheme}:// needs {package}: pip install 'datasetequity[remote]' ({error})") from None
    except ValueError as error:
        raise ValueError(f"{url}: not a URL fsspec knows ({error})") from None


def _options(scheme: str) -> dict:
    # AWS_ENDPOINT_URL (an S3-compatible server: MinIO, moto, a cloud's S3 API) is read by recent
    # botocore itself; passing it explicitly also covers the versions that ignore it.
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if scheme in ("s3", "s3a") and endpoint:
        return {"client_kwargs": {"endpoint_url": endpoint}}
    return {}


def join(base: str, relative: str) -> str:
    """``relative`` resolved against the folder URL ``base`` (an absolute URL is kept)."""
    if is_url(relative):
        return relative
    return base.rstrip("/") + "/" + relative.lstrip("/")


class reaching:
    """``with reaching(url, "list"):`` around a call to object storage: a missing object or a
    denied access stays what it is (the caller names it), anything else (no network, no such
    host, a server error: botocore's and aiohttp's exceptions are not OSErrors) becomes a
    :class:`StorageError` naming the URL, which the CLI reports with exit 3, not a traceback."""

    def __init__(self, url: str, doing: str = "reach"):
        self.url, self.doing = url, doing

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        if error is None or isinstance(error, (FileNotFoundError, PermissionError, IsADirectoryError, StorageError,
                                               ValueError, TypeError, ImportError, KeyboardInterrupt)):
            return False
        if isinstance(error, Exception):
            raise StorageError(f"{self.url}: could not {self.doing} the storage: {type(error).__name__}: {error}") from None
        return False


def remember(url: str, info: dict) -> None:
    """Keep a listing's info of ``url`` for :func:`remote_fingerprint`."""
    _KNOWN[url] = info


def _info(url: str) -> dict:
    if url in _KNOWN:
        return _KNOWN[url]
    fs, path = url_filesystem(url)
    try:
        info = fs.info(path)
    except (FileNotFoundError, PermissionError):
        raise  # this object only: recorded and skipped by the caller
    except Exception as error:
        raise StorageError(f"{url}: could not reach the storage: {type(error).__name__}: {error}") from None
    _KNOWN[url] = info
    return info


def remote_fingerprint(url: str) -> str:
    """BLAKE2b-128 of the object's URL-independent content tag (ETag, md5 or crc32c) and size."""
    info = _info(url)
    if info.get("type", "file") != "file":
        raise IsADirectoryError(f"{url}: not a file")
    tag = next((str(info[k]).strip('"') for k in ("ETag", "etag", "md5Hash", "crc32c", "checksum") if info.get(k)), None)
    if tag is None:  # no content tag: the modification time stands in, as the local cache's stat does
        tag = "mtime:" + str(info.get("LastModified") or info.get("mtime") or info.get("updated"))
    return hashlib.blake2b(f"remote:{tag}:{info.get('size')}".encode(), digest_size=16).hexdigest()


def _read(url: str, start=None, end=None) -> bytes:
    fs, path = url_filesystem(url)
    try:
        return fs.cat_file(path, start=start, end=end)
    except (FileNotFoundError, PermissionError, IsADirectoryError):
        raise  # this object only: recorded and skipped
    except Exception as error:
        raise StorageError(f"{url}: reading failed: {type(error).__name__}: {error}") from None


def read_bytes(location) -> bytes:
    """The whole file at ``location`` (a path or URL)."""
    if is_url(location):
        return _read(location)
    return Path(location).read_bytes()


def read_range(location, offset: int, size: int) -> bytes:
    """``size`` bytes from ``offset`` of the file at ``location`` (a tar member's data)."""
    if is_url(location):
        data = _read(location, offset, offset + size)
    else:
        with open(location, "rb") as handle:
            handle.seek(offset)
            data = handle.read(size)
    if len(data) != size:
        raise EOFError(f"{location}: expected {size} bytes at offset {offset}, got {len(data)} (truncated file?)")
    return data
