"""BDD100K: ``images/100k/<split>/*.jpg`` with weather, scene and time of day from the labels."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from .base import Sample, Source, read_json_list
from .objects import FrameObject
from .registry import register_source

__all__ = ["BDD100KSource"]

_SPLITS = ("train", "val", "test")
_CATEGORIES = ("car", "pedestrian", "rider", "truck", "bus", "train", "motorcycle", "bicycle", "traffic light", "traffic sign")
# The 2018 label files name three classes differently; the official toolkit's detection
# config (bdd100k/configs/det.toml, its name mapping) reads them as these.
_OLD_NAMES = {"person": "pedestrian", "bike": "bicycle", "motor": "motorcycle"}


@register_source("bdd100k")
class BDD100KSource(Source):
    """BDD100K images of one split; id = the file stem (``0000f77c-6257be58``).

    When ``labels/det_20/det_<split>.json`` (or the 2018
    ``labels/bdd100k_labels_images_<split>.json``) exists, the bank gains ``weather``,
    ``scene``, ``timeofday`` and object counts (``n_car``, ``n_pedestrian``, ...).
    """

    name = "bdd100k"

    def __init__(self, root, split: str = "train"):
        super().__init__(root)
        if split not in _SPLITS:
            raise ValueError(f"BDD100K split must be one of {_SPLITS}, got {split!r}")
        self.split = split
        self.images = self.root / "images" / "100k" / split
        if not self.images.is_dir():
            raise FileNotFoundError(f"not a BDD100K root: expected the folder {self.images}")

    def labels_file(self) -> Path | None:
        for path in (self.root / "labels" / "det_20" / f"det_{self.split}.json",
                     self.root / "labels" / f"bdd100k_labels_images_{self.split}.json"):
            if path.is_file():
                return path
        return None

    def describe(self) -> dict:
        labels = self.labels_file()
        return super().describe() | {"split": self.split, "labels": str(labels) if labels else None}

    def _label_frames(self, path) -> list:
        parsed = getattr(self, "_parsed", None)
        frames = parsed if parsed is not None else read_json_list(path, "frames")
        for position, frame in enumerate(frames):
            if not isinstance(frame, dict) or not isinstance(frame.get("name"), str):
                raise ValueError(f"{path}: frame {position} is not an object with a 'name' (got {str(frame)[:80]!r})")
        return frames


    def _attributes(self) -> dict[str, dict]:
        path = self.labels_file()
        if path is None:
            return {}
        out = {}
        unread: list = []  # the labels that are not a list of objects, counted for no class
        for frame in self._label_frames(path):
            stem = Path(frame["name"]).stem
            attributes = frame.get("attributes") if isinstance(frame.get("attributes"), dict) else {}
            categories = (label.get("category") for _, label in _labels(frame, path, unread))
            counts = Counter(_OLD_NAMES.get(c, c) for c in categories)
            out[stem] = {
                "weather": attributes.get("weather"),
                "scene": attributes.get("scene"),
                "timeofday": attributes.get("timeofday"),
                **{f"n_{c.replace(' ', '_')}": counts.get(c, 0) for c in _CATEGORIES},
            }
        if unread and getattr(self, "_parsed", None) is None:  # listing objects records each one instead
            import warnings

            warnings.warn(f"{len(unread)} label entries of {path} are not a list of label objects (the first: {unread[0][3]}); "
                          "they are counted for no class", UserWarning, stacklevel=3)
        return out

    def samples(self) -> list[Sample]:
        attributes = self._attributes()
        samples = []
        for path in sorted(p for p in self.images.iterdir() if p.suffix.lower() == ".jpg"):
            metadata = {"split": self.split, **attributes.get(path.stem, {})}
            samples.append(Sample(path.stem, path, self._relpath(path), metadata))
        return samples

    def objects(self) -> list[FrameObject]:
        """Every label with a ``box2d``; id ``<frame stem>:<label id>``. Flags: ``occluded``,
        ``truncated`` and ``crowd`` from the label's attributes. Labels without a box (the
        2018 files' lanes and drivable areas) are no objects and are recorded in ``skipped``,
        as are labels of frames whose image is not in the split's folder."""
        path = self.labels_file()
        if path is None:
            raise FileNotFoundError(f"--unit object needs BDD100K's boxes: expected {self.root / 'labels' / 'det_20' / f'det_{self.split}.json'}")
        self._parsed = read_json_list(path, "frames")  # parsed once for the frames' attributes and their boxes
        try:
            frames = {sample.sample_id: sample for sample in self.samples()}
            records = self._parsed
        finally:
            del self._parsed
        objects = []
        for frame_record in records:
            stem = Path(frame_record["name"]).stem
            frame = frames.get(stem)
            for position, label in _labels(frame_record, path, self.skipped):
                object_id = f"{stem}:{label.get('id', position)}"
                where = frame.relpath if frame is not None else frame_record["name"]
                box = label.get("box2d")
                if frame is None:
                    self.skipped.append((object_id, where, "objects", f"{path}: frame {frame_record['name']} is not in {self.images}"))
                elif not isinstance(box, dict) or not all(isinstance(box.get(k), (int, float)) for k in ("x1", "y1", "x2", "y2")):
                    self.skipped.append((object_id, where, "objects", f"{path}: label {label.get('id', position)} of "
                                         f"{frame_record['name']} ({label.get('category')}) has no box2d"))
                else:
                    attributes = label.get("attributes") if isinstance(label.get("attributes"), dict) else {}
                    flags = {name: bool(attributes.get(name, False)) for name in ("occluded", "truncated", "crowd")}
                    category = _OLD_NAMES.get(label.get("category"), label.get("category"))
                    objects.append(FrameObject(object_id, frame, str(category), (box["x1"], box["y1"], box["x2"], box["y2"]), flags))
        return objects


def _labels(frame: dict, path, skipped=None) -> list[tuple[int, dict]]:
    """A frame's labels as ``(position, label)``: ``labels`` must be a list (or null, no labels);
    a ``labels`` of another kind, and entries that are not objects, are no labels and, while
    objects are listed, are recorded in ``skipped``."""
    labels = frame.get("labels")
    if labels is None:
        return []
    stem = Path(frame["name"]).stem
    if not isinstance(labels, list):
        if skipped is not None:
            skipped.append((stem, frame["name"], "objects", f"{path}: the labels of {frame['name']} are a {type(labels).__name__}, "
                            "expected a list of labels; none of them read"))
        return []
    kept = []
    for position, label in enumerate(labels):
        if isinstance(label, dict):
            kept.append((position, label))
        elif skipped is not None:
            skipped.append((f"{stem}:{position}", frame["name"], "objects", f"{path}: label {position} of {frame['name']} is "
                            f"{'null' if label is None else 'a ' + type(label).__name__}, expected an object"))
    return kept
