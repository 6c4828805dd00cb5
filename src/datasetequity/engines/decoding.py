"""Item decoding shared by the engines: one image (a file, or bytes in a Parquet row) ->
the backend's input array, or the reason it could not be used."""

from __future__ import annotations

from ..image_decode import DecodeError, decode_image
from ..locations import StorageError, is_url, read_bytes, read_range
from ..sources.base import Crop, TarMember
from ..sources.objects import crop_window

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


class _TarBytes:
    """Reads members of tar shards; from object storage, one ranged request per run of items.

    A run is the loader's batch (items ``[k * run, (k + 1) * run)``); its items arrive in shard
    and offset order, so the members of a run that lie in one remote shard are fetched as one
    byte range, up to ``_MAX_SPAN`` bytes, instead of one request per image: a request's
    latency, not the bandwidth, bounds the rate of small images from S3. Local shards are read
    member by member (the page cache does the rest).
    """

    _MAX_SPAN = 64 * 2**20

    def __init__(self, items, run_length: int):
        self.items = items
        self.run_length = max(1, int(run_length))
        self._path, self._start, self._data = None, 0, b""

    def read(self, index: int, path, member) -> bytes:
        if not is_url(path):
            return read_range(path, member.offset, member.size)
        start = member.offset - self._start
        if path != self._path or start < 0 or start + member.size > len(self._data):
            self._fetch(index, path, member)
            start = 0
        return self._data[start:start + member.size]

    def _fetch(self, index: int, path, member) -> None:
        end = member.offset + member.size
        stop = min(len(self.items), (index // self.run_length + 1) * self.run_length)
        for _, (other_path, other), _ in self.items[index + 1:stop]:
            other_end = other.offset + other.size if isinstance(other, TarMember) else -1
            if other_path != path or other_end < end or other_end - member.offset > self._MAX_SPAN:
                break
            end = other_end
        self._path, self._data = None, b""
        try:
            data = read_range(path, member.offset, end - member.offset)
        except EOFError:
            if end == member.offset + member.size:
                raise
            # The shard is shorter than its listing said (replaced since?): this member alone.
            data = read_range(path, member.offset, member.size)
        self._path, self._start, self._data = path, member.offset, data


class DecodeItems:
    """A map-style dataset over items ``(name, (path, member or None), fingerprint)``.

    ``items[k]`` is ``(k, array, None)`` for a usable image and ``(k, None, reason)`` for a
    bad one: one file's failure never ends a run. ``run_length`` is how many consecutive items
    one reader takes at a time (the loader's batch size): tar members in object storage are
    fetched a run at a time.
    """

    def __init__(self, items, preprocess, max_pixels, run_length: int = 1):
        self.items = items
        self.preprocess = preprocess
        self.max_pixels = max_pixels
        self._parquet = _ParquetBytes()
        self._tar = _TarBytes(items, run_length)
        self._frame_key, self._frame = None, None

    def __len__(self):
        return len(self.items)

    def __getitem__(self, index):
        name, (path, member), _ = self.items[index]
        try:
            if isinstance(member, Crop):
                return index, self.preprocess(self._crop(index, name, path, member)), None
            image = decode_image(self._bytes(index, path, member), max_pixels=self.max_pixels,
                                 draft_size=self.preprocess.draft_size, name=name)
            return index, self.preprocess(image), None
        except StorageError:
            raise  # the storage is out of reach: the run stops, keeps what it embedded, and resumes
        except DecodeError as error:
            return index, None, str(error)
        except Exception as error:  # any other failure of one file must not end the run
            return index, None, f"{path}: {type(error).__name__}: {error}"

    def _bytes(self, index, path, member):
        if isinstance(member, TarMember):
            return self._tar.read(index, path, member)
        if member is not None:
            return self._parquet.read(path, member)
        return read_bytes(path) if is_url(path) else path

    def _crop(self, index, name, path, crop: Crop):
        """The crop's window of its frame. The frame is decoded in full (a box needs its own
        pixels, not a downscaled frame's) and kept for the next item: a frame's boxes are
        consecutive items, so each frame is decoded once per reader."""
        key = (str(path), crop.image.position() if crop.image is not None else "")
        if key != self._frame_key:
            self._frame_key, self._frame = None, None
            self._frame = decode_image(self._bytes(index, path, crop.image), max_pixels=self.max_pixels, name=name)
            self._frame_key = key
        try:
            window = crop_window(crop.box, crop.margin, *self._frame.size)
        except ValueError as error:
            raise DecodeError(f"{name}: {error}") from None
        return self._frame.crop(window)
