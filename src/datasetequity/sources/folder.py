"""A folder of images, searched recursively; sample id = relative path without extension."""

from __future__ import annotations

import os
from pathlib import Path

from ..locations import StorageError, is_url, reaching, remember, url_filesystem
from .base import IMAGE_EXTENSIONS, Sample, Source, printable_name
from .registry import register_source

__all__ = ["FolderSource"]


@register_source("folder")
class FolderSource(Source):
    """Every image under ``root`` (jpg, jpeg, png, bmp, webp, tif, tiff; any case).

    Hidden files and folders are skipped. Symbolic links to files are followed; links to
    folders are not (so a link loop cannot trap the walk). Samples come sorted by id.
    Two files whose ids collide (``a/x.jpg`` and ``a/x.png``) are refused.
    """

    name = "folder"
    reads_urls = True

    def __init__(self, root, extensions=IMAGE_EXTENSIONS):
        super().__init__(root)
        self.extensions = tuple(e.lower() for e in extensions)
        if is_url(self.root):
            return  # listed (and its existence checked) in samples(): one request, not two
        if not self.root.exists():
            raise FileNotFoundError(f"image folder {str(self.root)!r} does not exist")
        if not self.root.is_dir():
            raise NotADirectoryError(f"expected a folder of images, got the file {str(self.root)!r}")

    def samples(self) -> list[Sample]:
        if is_url(self.root):
            return self._remote_samples()
        found: dict[str, Sample] = {}
        self.skipped = []

        def unlisted(error: OSError) -> None:
            # os.walk passes over a folder it cannot list unless told; say which and why.
            where = Path(error.filename) if error.filename else self.root
            try:
                relpath = printable_name(where.relative_to(self.root).as_posix())
            except ValueError:
                relpath = printable_name(str(where))
            if where == self.root:
                raise PermissionError(f"cannot list the image folder {str(self.root)!r}: {error.strerror or error}") from None
            self.skipped.append((relpath + "/", relpath + "/", "list", f"folder not listed: {error.strerror or error}"))

        for directory, subdirs, files in os.walk(self.root, followlinks=False, onerror=unlisted):
            subdirs[:] = [d for d in subdirs if not d.startswith(".")]
            for name in files:
                if name.startswith(".") or os.path.splitext(name)[1].lower() not in self.extensions:
                    continue
                path = Path(directory, name)
                relpath = printable_name(path.relative_to(self.root).as_posix())
                sample_id = relpath[: -len(os.path.splitext(name)[1])]
                if sample_id in found:
                    raise ValueError(
                        f"two images share the sample id {sample_id!r}: {found[sample_id].relpath!r} and {relpath!r}; "
                        "rename one or use a manifest with explicit ids"
                    )
                found[sample_id] = Sample(sample_id, path, relpath, {})
        return [found[k] for k in sorted(found)]

    def _remote_samples(self) -> list[Sample]:
        """The objects under the URL prefix: one listing, whose sizes and content tags also
        serve as the fingerprints (no object is downloaded to list or fingerprint it)."""
        self.skipped = []
        fs, prefix = url_filesystem(self.root)
        scheme = self.root.split("://", 1)[0]
        try:
            listed = fs.find(prefix, detail=True)
        except FileNotFoundError:
            raise FileNotFoundError(f"image folder {self.root!r} does not exist (no such bucket or prefix)") from None
        except PermissionError as error:
            raise PermissionError(f"cannot list the image folder {self.root!r}: access denied ({error})") from None
        except Exception as error:  # no network, no such host, a server error: botocore's are not OSErrors
            raise StorageError(f"cannot list the image folder {self.root!r}: {type(error).__name__}: {error}") from None
        with reaching(self.root, "list"):
            exists = bool(listed) or fs.exists(prefix)
        if not exists:
            raise FileNotFoundError(f"image folder {self.root!r} does not exist (no such bucket or prefix)")
        found: dict[str, Sample] = {}
        base = prefix.rstrip("/") + "/"
        for key, info in sorted(listed.items()):
            relpath = key[len(base):] if key.startswith(base) else key
            name = relpath.rsplit("/", 1)[-1]
            if info.get("type", "file") != "file" or any(part.startswith(".") for part in relpath.split("/")):
                continue
            if os.path.splitext(name)[1].lower() not in self.extensions:
                continue
            sample_id = relpath[: -len(os.path.splitext(name)[1])]
            if sample_id in found:
                raise ValueError(f"two images share the sample id {sample_id!r}: {found[sample_id].relpath!r} and {relpath!r}; "
                                 "rename one or use a manifest with explicit ids")
            url = f"{scheme}://{key}"
            remember(url, info)
            found[sample_id] = Sample(printable_name(sample_id), url, printable_name(relpath), {})
        return [found[k] for k in sorted(found)]
