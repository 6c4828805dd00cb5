"""Objects as samples: every annotated box of a detection set, cropped with a context margin.

A frame source that knows its boxes (KITTI, COCO, BDD100K, nuScenes, Waymo) lists them with
``objects()``, one :class:`FrameObject` per box; :class:`ObjectSource` turns each into a
:class:`~datasetequity.sources.base.Sample` whose image is a :class:`Crop` of its frame. The
crop is part of the image's fingerprint, so a moved box or another margin is another
embedding, and a rerun embeds only the boxes it has not seen.

Ids say where the object is: KITTI ``<frame>:<line>`` (0-based line of ``label_2``), COCO the
annotation id, BDD100K ``<frame>:<label id>``, nuScenes ``<annotation token>:<camera>``, Waymo
``<frame id>:<camera object id>`` (the frame id holds segment, timestamp and camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .base import Crop, Sample, Source

__all__ = ["DEFAULT_CONTEXT_MARGIN", "DEFAULT_MIN_BOX_SIZE", "OBJECT_COLUMNS", "UNITS", "Crop", "FrameObject", "ObjectSource",
           "crop_window"]

UNITS = ("frame", "object")
# Each side of a box may grow by a share of the box's width (height) before cropping: 0.2 gives
# a 100-pixel car 20 pixels of road on the left and on the right. The default is none: in
# benchmarks/results/object_weights.md the rare objects' likelihood tells them from the common
# ones at AUROC 0.99+ with the box alone and falls as the margin grows (0.05, 0.1, 0.2: the
# context is scene, and the scene is common), so context is what a user asks for.
DEFAULT_CONTEXT_MARGIN = 0.0
# Boxes whose width or height is under this many pixels are recorded, not embedded: at 224
# pixels a 4-pixel crop is one blurred colour.
DEFAULT_MIN_BOX_SIZE = 8.0
# The columns every object sample has (the dataset's own flags come beside them).
OBJECT_COLUMNS = ("frame_id", "frame_path", "class", "x1", "y1", "x2", "y2")


def crop_window(box, margin: float, width: int, height: int) -> tuple[int, int, int, int]:
    """The pixel window ``(left, top, right, bottom)`` a crop takes from a ``width`` x
    ``height`` frame: the box grown by ``margin`` of its size on each side, clipped to the
    frame. Raises ValueError when nothing of it lies inside the frame."""
    x1, y1, x2, y2 = box
    grow_x, grow_y = margin * (x2 - x1), margin * (y2 - y1)
    left, top = max(0, math.floor(x1 - grow_x)), max(0, math.floor(y1 - grow_y))
    right, bottom = min(width, math.ceil(x2 + grow_x)), min(height, math.ceil(y2 + grow_y))
    if right <= left or bottom <= top:
        raise ValueError(f"box {x1:.1f},{y1:.1f},{x2:.1f},{y2:.1f} lies outside the {width}x{height} image")
    return left, top, right, bottom


@dataclass(frozen=True)
class FrameObject:
    """One annotated box: its id, its frame, its class, the box and the dataset's flags."""

    object_id: str
    frame: Sample
    category: str
    box: tuple
    flags: dict = field(default_factory=dict, compare=False, hash=False)
    # The frame's image when the box is in one of several (a nuScenes camera); else the frame's own.
    image: tuple | None = None


class ObjectSource(Source):
    """Every box of a frame source as a sample of its own (``--unit object``).

    Parameters
    ----------
    frames : Source
        A source whose ``objects()`` lists its boxes.
    context_margin : float, default=0
        Share of the box's width (height) added on each side before cropping (0: the box alone).
    min_box_size : float, default=8
        Boxes narrower or lower than this (pixels) are recorded in ``errors.csv`` with the
        reason, not embedded.

    Each sample's metadata: ``frame_id``, ``frame_path``, ``class``, the box (``x1``, ``y1``,
    ``x2``, ``y2``, pixels), the dataset's flags (``truncated``, ``occluded``, ``crowd``, ...)
    and its frame's metadata (the frame's object counts left out).
    """

    def __init__(self, frames: Source, context_margin: float = DEFAULT_CONTEXT_MARGIN, min_box_size: float = DEFAULT_MIN_BOX_SIZE):
        if not hasattr(frames, "objects"):
            raise ValueError(f"the {frames.name} source has no boxes to make objects of; --unit object reads "
                             "bdd100k, coco, kitti, nuscenes and waymo")
        if not (isinstance(context_margin, (int, float)) and 0 <= context_margin <= 4):
            raise ValueError(f"context_margin must be a share of the box in [0, 4], got {context_margin!r}")
        if isinstance(min_box_size, bool) or not (isinstance(min_box_size, (int, float)) and math.isfinite(min_box_size)
                                                   and min_box_size >= 0):
            raise ValueError(f"min_box_size must be a finite number of pixels >= 0, got {min_box_size!r}")
        super().__init__(frames.root)
        self.frames, self.context_margin, self.min_box_size = frames, float(context_margin), float(min_box_size)
        self.name = frames.name

    def nothing_listed(self, errors_path, unlisted: int) -> str:
        """Why there is no object to embed: every box refused (with the most telling reason), or
        annotations with no boxes."""
        refused = [row for row in self.skipped if row[2] == "objects"]
        if not refused:
            return f"the {self.name} annotations of {self.root} hold no boxes to embed as objects (--unit object)"
        small = sum("(--min-box-size)" in row[3] for row in refused)
        why = f"{small} under --min-box-size {self.min_box_size:g} px; " if small else ""
        return (f"no object of {self.root} can be embedded: {len(refused)} box(es) or label(s) were refused ({why}the first: "
                f"{refused[0][3]}), each with its reason in {errors_path}")

    def describe(self) -> dict:
        return self.frames.describe() | {"unit": "object", "context_margin": self.context_margin, "min_box_size": self.min_box_size}

    def samples(self) -> list[Sample]:
        samples, seen = [], set()
        for obj in self.frames.objects():
            if obj.object_id in seen:
                raise ValueError(f"the {self.name} annotations name the object {obj.object_id!r} twice; object ids must be unique")
            seen.add(obj.object_id)
            path, member = obj.image if obj.image is not None else (obj.frame.path, obj.frame.member)
            relpath = self._relpath(path) if obj.image is not None else obj.frame.relpath
            reason = self._refusal(obj.box)
            if reason:
                self.skipped.append((obj.object_id, relpath, "objects", reason))
                continue
            frame_metadata = {k: v for k, v in obj.frame.metadata.items() if not k.startswith("n_")}
            x1, y1, x2, y2 = (float(v) for v in obj.box)
            metadata = {**frame_metadata, "frame_id": obj.frame.sample_id, "frame_path": relpath, "class": obj.category,
                        "x1": x1, "y1": y1, "x2": x2, "y2": y2, **obj.flags}
            crop = Crop((x1, y1, x2, y2), self.context_margin, member)
            samples.append(Sample(obj.object_id, path, relpath, metadata, member=crop))
        self.skipped[:0] = self.frames.skipped
        return samples

    def _refusal(self, box) -> str | None:
        if len(box) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in box):
            return f"box {box!r} is not four finite numbers"
        x1, y1, x2, y2 = box
        width, height = x2 - x1, y2 - y1
        if width <= 0 or height <= 0:
            return f"box {x1:g},{y1:g},{x2:g},{y2:g} has no area"
        if min(width, height) < self.min_box_size:
            return f"box {width:.1f}x{height:.1f} px is under the minimum size of {self.min_box_size:g} px (--min-box-size)"
        return None
