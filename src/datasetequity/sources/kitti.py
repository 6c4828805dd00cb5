"""KITTI 3D object detection: ``training/image_2`` with the 3DOP/MV3D split files."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from .base import Sample, Source, read_split_file, read_text
from .objects import FrameObject
from .registry import register_source

__all__ = ["KITTI_CLASSES", "KittiSource"]

KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")
_SPLITS = ("train", "val", "trainval", "test")


def _label_counts(label_file: Path) -> dict:
    counts: Counter = Counter()
    for line in read_text(label_file, "KITTI label file").splitlines():
        fields = line.split()
        if len(fields) >= 15 and fields[0] != "DontCare":
            counts[fields[0]] += 1
    return {f"n_{name.lower()}": counts.get(name, 0) for name in KITTI_CLASSES} | {"n_objects": sum(counts.values())}


@register_source("kitti")
class KittiSource(Source):
    """KITTI 3D object detection images of one split; id = the 6-digit frame id.

    Parameters
    ----------
    root : path
        The ``KITTI3D`` folder holding ``training/`` (and ``testing/``).
    split : {"train", "val", "trainval", "test"}, default="train"
        Read from ``ImageSets/<split>.txt`` (mmdetection3d) or, failing that,
        ``mv3d_kitti_splits/<split>.txt`` (DD3D); both hold the same 3DOP split.
        ``test`` images come from ``testing/image_2``.
    split_file : path, optional
        Any other list of ids, one per line.

    The bank gains ``split`` and, where ``label_2`` exists, per-class object counts
    (``n_car``, ``n_pedestrian``, ``n_cyclist``, ..., ``n_objects``; DontCare excluded).
    """

    name = "kitti"

    def __init__(self, root, split: str = "train", split_file=None):
        super().__init__(root)
        if split not in _SPLITS and split_file is None:
            raise ValueError(f"KITTI split must be one of {_SPLITS}, got {split!r} (or pass split_file)")
        self.split, self.split_file = split, split_file
        folder = "testing" if split == "test" else "training"
        self.images = self.root / folder / "image_2"
        if not self.images.is_dir():
            raise FileNotFoundError(f"not a KITTI root: expected the folder {self.images}")

    def _split_path(self) -> Path:
        if self.split_file is not None:
            return Path(self.split_file)
        candidates = [self.root / "ImageSets" / f"{self.split}.txt", self.root / "mv3d_kitti_splits" / f"{self.split}.txt"]
        for path in candidates:
            if path.is_file():
                return path
        raise FileNotFoundError(f"KITTI split {self.split!r} not found: expected {candidates[0]} or {candidates[1]}")

    def describe(self) -> dict:
        return super().describe() | {"split": self.split, "split_file": str(self._split_path())}

    def samples(self) -> list[Sample]:
        ids = read_split_file(self._split_path(), "KITTI split")
        labels = self.images.parent / "label_2"
        samples, unreadable = [], []
        for frame in ids:
            if not frame.isdigit():
                raise ValueError(f"{self._split_path()}: expected 6-digit frame ids, got {frame!r}")
            frame = f"{int(frame):06d}"
            path = self.images / f"{frame}.png"
            metadata = {"split": self.split}
            label_file = labels / f"{frame}.txt"
            if label_file.is_file():
                try:
                    metadata |= _label_counts(label_file)
                except ValueError as error:
                    unreadable.append(str(error))
            samples.append(Sample(frame, path, self._relpath(path), metadata))
        if unreadable:
            import warnings

            warnings.warn(f"{len(unreadable)} KITTI label file(s) could not be read, their frames have no object counts: "
                          f"{unreadable[0]}", UserWarning, stacklevel=2)
        return samples

    def objects(self) -> list[FrameObject]:
        """Every box of ``label_2`` for the split's frames; id ``<frame>:<line>``, the line
        0-based with every line counted. DontCare lines are no objects; a line that is not
        15 (or 16, with a score) fields is recorded in ``skipped``."""
        labels = self.images.parent / "label_2"
        if not labels.is_dir():
            raise FileNotFoundError(f"--unit object needs KITTI's boxes: expected the folder {labels}")
        objects = []
        for frame in self.samples():
            label_file = labels / f"{frame.sample_id}.txt"
            if not label_file.is_file():
                self.skipped.append((frame.sample_id, frame.relpath, "objects", f"{label_file}: no label file for this frame"))
                continue
            try:
                text = read_text(label_file, "KITTI label file")
            except ValueError as error:
                self.skipped.append((frame.sample_id, frame.relpath, "objects", f"{error}; none of its boxes read"))
                continue
            for line_number, line in enumerate(text.splitlines()):
                fields = line.split()
                object_id = f"{frame.sample_id}:{line_number}"
                if not fields or fields[0] == "DontCare":
                    continue
                try:
                    if len(fields) not in (15, 16):
                        raise ValueError(f"{len(fields)} fields")
                    truncated, occluded, alpha = float(fields[1]), int(float(fields[2])), float(fields[3])
                    box = tuple(float(v) for v in fields[4:8])
                except ValueError as error:
                    self.skipped.append((object_id, frame.relpath, "objects", f"{label_file} line {line_number}: not a KITTI label "
                                         f"line (type trunc occ alpha x1 y1 x2 y2 h w l x y z rot_y): {error}"))
                    continue
                flags = {"truncated": truncated, "occluded": occluded, "alpha": alpha}
                objects.append(FrameObject(object_id, frame, fields[0], box, flags))
        return objects
