"""Waymo Open Dataset v2: camera images inside ``<split>/camera_image/*.parquet``.

Read with pyarrow alone. Only the key columns are read to list samples; the JPEG bytes
are read one row group at a time while embedding, never a whole file. The id is
``{segment_context_name}_{frame_timestamp_micros}_{camera_name}``, since Waymo has no
stable per-image id of its own.
"""

from __future__ import annotations

from collections import Counter

from .base import ParquetImage, Sample, Source
from .objects import FrameObject
from .registry import register_source

__all__ = ["WAYMO_BOX_TYPES", "WAYMO_CAMERAS", "WaymoSource"]

WAYMO_CAMERAS = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
_SPLITS = ("training", "validation", "testing")
# label.proto's Type enum, as camera_box's ``[CameraBoxComponent].type`` holds it.
WAYMO_BOX_TYPES = {0: "TYPE_UNKNOWN", 1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}
_BOX = "[CameraBoxComponent]."
_BOX_COLUMNS = ("key.camera_object_id", _BOX + "box.center.x", _BOX + "box.center.y", _BOX + "box.size.x", _BOX + "box.size.y",
                _BOX + "type")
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

    def objects(self) -> list[FrameObject]:
        """Every box of ``<split>/camera_box/*.parquet`` in the chosen cameras' images; id
        ``<frame id>:<camera object id>``. Boxes are ``center`` and ``size`` in pixels; flags:
        ``type_id`` and, where present, the detection ``difficulty``. A box whose image is not
        in ``camera_image``, and a segment of ``camera_image`` with no ``camera_box`` file, are
        recorded in ``skipped``."""
        return _objects(self)


def _objects(source: WaymoSource) -> list[FrameObject]:
    import pyarrow.parquet as pq

    folder = source.root / source.split / "camera_box"
    if not folder.is_dir():
        raise FileNotFoundError(f"--unit object needs Waymo's camera boxes: expected the folder {folder}")
    frames = {sample.sample_id: sample for sample in source.samples()}
    wanted = {WAYMO_CAMERAS[c] for c in source.cameras}
    objects = []
    boxed = {path.name for path in folder.glob("*.parquet")}
    images_per_file = Counter(frame.path for frame in frames.values())  # once, not a pass over the frames per file
    for path in sorted(source.folder.glob("*.parquet")):
        if path.name not in boxed:
            count = images_per_file[path]
            source.skipped.append((path.stem, source._relpath(path), "objects", f"no camera_box file {folder / path.name} for this "
                                   f"segment: the boxes of its {count} camera image(s) are not in the bank"))
    for path in sorted(folder.glob("*.parquet")):
        names = pq.read_schema(path).names
        missing = [c for c in (*_KEYS, *_BOX_COLUMNS) if c not in names]
        if missing:
            raise ValueError(f"{path}: not a Waymo v2 camera_box file, it lacks the column(s) {missing}")
        difficulty = _BOX + "difficulty_level.detection"
        columns = [*_KEYS, *_BOX_COLUMNS] + ([difficulty] if difficulty in names else [])
        table = pq.read_table(path, columns=columns).to_pydict()
        for row in range(len(table["key.camera_object_id"])):
            camera = _camera_number(table["key.camera_name"][row], path)
            if camera not in wanted:
                continue
            frame_id = f"{table['key.segment_context_name'][row]}_{int(table['key.frame_timestamp_micros'][row])}_{camera}"
            object_id = f"{frame_id}:{table['key.camera_object_id'][row]}"
            frame = frames.get(frame_id)
            if frame is None:
                source.skipped.append((object_id, source._relpath(path), "objects", f"{path} row {row}: no camera image "
                                       f"{frame_id} in {source.folder} for this box"))
                continue
            cx, cy, width, height = (float(table[_BOX + k][row]) for k in ("box.center.x", "box.center.y", "box.size.x", "box.size.y"))
            kind = table[_BOX + "type"][row]
            flags = {"type_id": kind} | ({"difficulty": table[difficulty][row]} if difficulty in table else {})
            objects.append(FrameObject(object_id, frame, WAYMO_BOX_TYPES.get(kind, str(kind)),
                                       (cx - width / 2, cy - height / 2, cx + width / 2, cy + height / 2), flags))
    return objects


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
