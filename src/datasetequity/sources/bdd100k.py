"""BDD100K: ``images/100k/<split>/*.jpg`` with weather, scene and time of day from the labels."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from .base import Sample, Source, read_json_list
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

    def _attributes(self) -> dict[str, dict]:
        path = self.labels_file()
        if path is None:
            return {}
        frames = read_json_list(path, "frames")
        out = {}
        for frame in frames:
            stem = Path(frame["name"]).stem
            attributes = frame.get("attributes") or {}
            categories = (label.get("category") for label in frame.get("labels") or [])
            counts = Counter(_OLD_NAMES.get(c, c) for c in categories)
            out[stem] = {
                "weather": attributes.get("weather"),
                "scene": attributes.get("scene"),
                "timeofday": attributes.get("timeofday"),
                **{f"n_{c.replace(' ', '_')}": counts.get(c, 0) for c in _CATEGORIES},
            }
        return out

    def samples(self) -> list[Sample]:
        attributes = self._attributes()
        samples = []
        for path in sorted(p for p in self.images.iterdir() if p.suffix.lower() == ".jpg"):
            metadata = {"split": self.split, **attributes.get(path.stem, {})}
            samples.append(Sample(path.stem, path, self._relpath(path), metadata))
        return samples
