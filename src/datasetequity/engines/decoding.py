"""Item decoding shared by the engines: one image (a file, or bytes in a Parquet row) ->
the backend's input array, or the reason it could not be used."""

from __future__ import annotations

from ..decode import DecodeError, decode_image
from ..locations import StorageError, is_url, read_bytes, read_range
from ..sources.base import TarMember

__all__ = ["DecodeItems"]


class _ParquetBytes:
    """Reads image bytes out of Parquet row groups, keeping the last row group per worker.

    Items arrive in file and row-group order, so each worker reads a row group once for
    the run of items it holds, and never a whole file.
    """

    def __init__(self):
        self._key = None
        self._values = None

    def read(self, path, member) -> bytes:
        import pyarrow.parquet as pq

        key = (str(path), member.row_group, member.column)
        if key != self._key:
            if is_url(path):
                raise DecodeError(f"{path}: Parquet and Arrow files are read from local disk only")
            if str(path).endswith(".arrow"):  # a Hugging Face save_to_disk file: an Arrow stream, memory-mapped
                import pyarrow as pa

                self._values = pa.ipc.open_stream(pa.memory_map(str(path))).read_all().column(member.column)
            else:
                with pq.ParquetFile(path) as handle:
                    self._values = handle.read_row_group(member.row_group, columns=[member.column]).column(0)
            self._key = key
        value = self._values[member.row].as_py()
        if isinstance(value, dict):  # a Hugging Face Image value: {"bytes": ..., "path": ...}
            value = value.get("bytes")
        if value is None:
            raise DecodeError(f"{path} row group {member.row_group} row {member.row}: the image value is null")
        return value


class DecodeItems:
    """A map-style dataset over items ``(name, (path, member or None), fingerprint)``.

    ``items[k]`` is ``(k, array, None)`` for a usable image and ``(k, None, reason)`` for a
    bad one: one file's failure never ends a run.
    """

    def __init__(self, items, preprocess, max_pixels):
        self.items = items
        self.preprocess = preprocess
        self.max_pixels = max_pixels
        self._parquet = _ParquetBytes()

    def __len__(self):
        return len(self.items)

    def __getitem__(self, index):
        name, (path, member), _ = self.items[index]
        try:
            if isinstance(member, TarMember):
                source = read_range(path, member.offset, member.size)
            elif member is not None:
                source = self._parquet.read(path, member)
            else:
                source = read_bytes(path) if is_url(path) else path
            image = decode_image(source, max_pixels=self.max_pixels, draft_size=self.preprocess.draft_size, name=name)
            return index, self.preprocess(image), None
        except StorageError:
            raise  # the storage is out of reach: the run stops, keeps what it embedded, and resumes
        except DecodeError as error:
            return index, None, str(error)
        except Exception as error:  # any other failure of one file must not end the run
            return index, None, f"{path}: {type(error).__name__}: {error}"
