"""Waymo Open Dataset v2: camera images inside ``<split>/camera_image/*.parquet``.

Read with pyarrow alone. Only the key columns are read to list samples; the JPEG bytes
are read one row group at a time while embedding, never a whole file. The id is
``{segment_context_name}_{frame_timestamp_micros}_{camera_name}``, since Waymo has no
stable per-image id of its own.
"""

from __future__ import annotations


from .base import ParquetImage, Sample, Source
from .registry import register_source

__all__ = ["WAYMO_CAMERAS", "WaymoSource"]

WAYMO_CAMERAS = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
_SPLITS = ("training", "validation", "testing")
_KEYS = ("key.segment_context_name", "key.frame_timestamp_micros", "key.camera_name")
IMAGE_COLUMN = "[CameraImageComponent].image"
_STATS = {"time_of_day": "[StatsComponent].time_of_day", "weather": "[StatsComponent].weather", "location": "[StatsComponent].location"}


@register_source("waymo")
class WaymoSource(Source):
    """Camera images of one Waymo v2 split.

    Parameters
    ----------
    root : path
        The folder holding ``training/``, ``validation/``, ``testing/``.
    split : {"training", "validation", "testing"} or {"train", "val", "test"}, default="training"
    cameras : sequence of str, default=("FRONT",)
        Names from ``WAYMO_CAMERAS``; each camera's images are samples of their own.

    When ``<split>/stats/<segment>.parquet`` exists, the bank gains ``time_of_day``,
    ``weather`` and ``location`` per frame.
    """

    name = "waymo"

    def __init__(self, root, split: str = "training", cameras=("FRONT",)):
        super().__init__(root)
        split = {"train": "training", "val": "validation", "test": "testing"}.get(split, split)
        if split not in _SPLITS:
            raise ValueError(f"Waymo split must be one of {_SPLITS}, got {split!r}")
        if isinstance(cameras, str):
            cameras = [c.strip() for c in cameras.split(",") if c.strip()]
        unknown = [c for c in cameras if c not in WAYMO_CAMERAS]
        if unknown or not cameras:
            raise ValueError(f"unknown Waymo camera(s) {unknown or cameras}; expected some of {sorted(WAYMO_CAMERAS)}")
        self.split, self.cameras = split, tuple(cameras)
        self.folder = self.root / split / "camera_image"
        if not self.folder.is_dir():
            raise FileNotFoundError(f"not a Waymo v2 root: expected the folder {self.folder}")

    def describe(self) -> dict:
        return super().describe() | {"split": self.split, "cameras": list(self.cameras)}

    def _stats(self, segment: str) -> dict:
        import pyarrow.parquet as pq

        path = self.root / self.split / "stats" / f"{segment}.parquet"
        if not path.is_file():
            return {}
        schema = pq.read_schema(path)
        columns = [c for c in _STATS.values() if c in schema.names]
        table = pq.read_table(path, columns=["key.frame_timestamp_micros", *columns]).to_pydict()
        out = {}
        for row, timestamp in enumerate(table["key.frame_timestamp_micros"]):
            out[int(timestamp)] = {name: table[column][row] for name, column in _STATS.items() if column in table}
        return out

    def samples(self) -> list[Sample]:
        import pyarrow.parquet as pq

        wanted = {WAYMO_CAMERAS[c] for c in self.cameras}
        names = {v: k for k, v in WAYMO_CAMERAS.items()}
        samples = []
        files = sorted(self.folder.glob("*.parquet"))
        if not files:
            raise FileNotFoundError(f"no camera_image Parquet files in {self.folder}")
        for path in files:
            try:
                handle = pq.ParquetFile(path)
            except Exception as error:
                raise ValueError(f"{path} is not a readable Parquet file: {error}") from None
            with handle:
                missing = [c for c in (*_KEYS, IMAGE_COLUMN) if c not in handle.schema_arrow.names]
                if missing:
                    raise ValueError(f"{path}: not a Waymo v2 camera_image file, it lacks the column(s) {missing}")
                stats = None
                for group in range(handle.num_row_groups):
                    keys = handle.read_row_group(group, columns=list(_KEYS)).to_pydict()
                    for row, (segment, timestamp, camera) in enumerate(zip(*(keys[k] for k in _KEYS))):
                        camera = _camera_number(camera, path)
                        if camera not in wanted:
                            continue
                        if stats is None:
                            stats = self._stats(segment)
                        sample_id = f"{segment}_{int(timestamp)}_{camera}"
                        # Where the image sits is typed columns (row_group, row), not a "file#g:r" string.
                        metadata = {"segment": segment, "timestamp": int(timestamp), "camera": names.get(camera, str(camera)),
                                    **stats.get(int(timestamp), {}), "row_group": group, "row": row}
                        member = ParquetImage(group, row, IMAGE_COLUMN)
                        samples.append(Sample(sample_id, path, self._relpath(path), metadata, member=member))
        return sorted(samples, key=lambda s: s.sample_id)


def _camera_number(value, path) -> int:
    """``key.camera_name`` as Waymo's camera number: an integer (the v2 schema), or the same
    stored as text (``"1"``) or as the camera's name (``"FRONT"``)."""
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{path}: key.camera_name must be a camera number 1-5 or name, got {value!r}")
    if isinstance(value, str):
        text = value.strip()
        if text.upper() in WAYMO_CAMERAS:
            return WAYMO_CAMERAS[text.upper()]
        if text.isdigit():
            return int(text)
        raise ValueError(f"{path}: key.camera_name {value!r} is neither a camera number 1-5 nor one of {sorted(WAYMO_CAMERAS)}")
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: key.camera_name must be a camera number 1-5 or name, got {value!r}") from None
