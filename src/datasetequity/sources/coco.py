"""COCO-format detection sets: an annotation JSON (``images``, ``annotations``, ``categories``)
and a folder of the images it names."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

from .base import Sample, Source
from .objects import FrameObject
from .registry import register_source

__all__ = ["CocoSource", "category_column", "category_columns", "read_coco"]

# The columns every COCO sample has, and the bank's own: no category count may take their names.
_FIXED_COLUMNS = ("file_name", "width", "height", "n_objects", "n_crowd")


def category_column(name: str) -> str:
    """The bank column of a category's object count: ``n_`` + the name, non-alphanumerics as ``_``."""
    return "n_" + re.sub(r"[^0-9A-Za-z]+", "_", str(name)).strip("_").lower()


def category_columns(categories: dict) -> dict:
    """Category id -> its count column, unique and clear of the fixed and bank columns.

    A name whose column would be another's (``traffic light`` and ``traffic-light``) or a
    fixed one (a category named ``objects`` or ``crowd``) gets its category id appended
    (``n_traffic_light_10``), all of the colliding ones alike, so the name says which it is.
    """
    from ..bank import CORE_COLUMNS

    base = {cid: category_column(name) for cid, name in categories.items()}
    taken = Counter(base.values())
    reserved = set(_FIXED_COLUMNS) | set(CORE_COLUMNS)
    columns = {cid: f"{column}_{cid}" if taken[column] > 1 or column in reserved else column for cid, column in base.items()}
    if len(set(columns.values())) != len(columns) or reserved & set(columns.values()):  # an id-suffixed name met another
        columns = {cid: f"n_category_{cid}" for cid in base}
    return columns


def read_coco(path) -> dict:
    """The annotation file as a dict, checked for what the source and the export rely on."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"COCO annotation file {str(path)!r} does not exist")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"{path} is not UTF-8 JSON: {error}") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise ValueError(f"{path}: not a COCO annotation file (expected an object with an 'images' list)")
    seen: set = set()
    for position, image in enumerate(data["images"]):
        if not isinstance(image, dict) or "id" not in image or not isinstance(image.get("file_name"), str):
            raise ValueError(f"{path}: images[{position}] needs an 'id' and a 'file_name', got {str(image)[:120]}")
        if isinstance(image["id"], bool) or not isinstance(image["id"], (int, str)):
            raise ValueError(f"{path}: images[{position}] id must be an integer or a string, got {image['id']!r}")
        if str(image["id"]) in seen:
            raise ValueError(f"{path}: image id {image['id']!r} appears more than once in 'images'")
        seen.add(str(image["id"]))
    for key in ("annotations", "categories"):
        if not isinstance(data.get(key, []), list):
            raise ValueError(f"{path}: '{key}' must be a list, got {type(data[key]).__name__}")
    return data


@register_source("coco")
class CocoSource(Source):
    """The images of a COCO annotation file; id = the COCO image id (as text).

    ``root`` (SOURCE) is the folder the ``file_name`` entries are relative to, unless
    ``images`` names another. Metadata: ``file_name``, ``width``, ``height``, ``n_objects``
    (annotations, crowd ones included), ``n_crowd`` and one ``n_<category>`` count per
    category of the file (0 where an image has none), from the annotations. Column names are
    unique (:func:`category_columns`); ``bank.json`` records which column counts which
    category id (``source.category_columns``).
    """

    name = "coco"

    def __init__(self, root, annotations: str | None = None, images: str | None = None):
        super().__init__(root)
        if annotations is None:
            raise ValueError("the coco source needs its annotation file: --annotations instances_train.json")
        from ..locations import is_url

        for flag, value in (("--annotations", annotations), ("--images", images)):
            if is_url(value):
                raise ValueError(f"{flag} {value!r}: the coco source reads its annotation file and images from local disk only")
        if is_url(self.root):
            raise ValueError(f"{self.root!r}: the coco source reads its images from local disk only")
        self.annotations = Path(annotations)
        self.images = Path(images) if images is not None else self.root
        self.data = read_coco(self.annotations)
        if not self.images.is_dir():
            raise FileNotFoundError(f"COCO images folder {str(self.images)!r} does not exist")

    def describe(self) -> dict:
        return super().describe() | {"annotations": str(self.annotations.resolve()), "images": str(self.images.resolve()),
                                     "category_columns": {column: cid for cid, column in self._columns().items()}}

    def _columns(self) -> dict:
        categories = {c.get("id"): c.get("name", str(c.get("id"))) for c in self.data.get("categories", []) if isinstance(c, dict)}
        return category_columns(categories)

    def samples(self) -> list[Sample]:
        columns = self._columns()
        counts: dict[str, Counter] = {}
        crowd: Counter = Counter()
        known = {str(image["id"]) for image in self.data["images"]}
        unknown: Counter = Counter()
        stray: Counter = Counter()
        for annotation in self.data.get("annotations", []):
            if not isinstance(annotation, dict) or "image_id" not in annotation:
                continue
            key = str(annotation["image_id"])
            if key not in known:
                unknown[key] += 1
                continue
            counts.setdefault(key, Counter())[annotation.get("category_id")] += 1
            crowd[key] += int(bool(annotation.get("iscrowd", 0)))
            if annotation.get("category_id") not in columns:
                stray[str(annotation.get("category_id"))] += 1
        self._warn_of(unknown, "name image ids that are not in 'images'", "they are counted for no image")
        self._warn_of(stray, "have a category_id that is not among the 'categories'",
                      "they count in n_objects and in no category's column")
        samples = []
        folder = self.images.resolve()
        for image in self.data["images"]:
            key = str(image["id"])
            mine = counts.get(key, Counter())
            path = self.images / image["file_name"]
            if Path(image["file_name"]).is_absolute() or not path.resolve().is_relative_to(folder):
                raise ValueError(f"{self.annotations}: image {image['id']!r} has file_name {image['file_name']!r}, outside the "
                                 f"images folder {str(folder)!r} (--images); file names must be relative to it")
            metadata = {
                "file_name": image["file_name"], "width": image.get("width"), "height": image.get("height"),
                "n_objects": int(sum(mine.values())), "n_crowd": crowd.get(key, 0),
                **{column: int(mine.get(cid, 0)) for cid, column in columns.items()},
            }
            samples.append(Sample(key, path, self._relpath(path), metadata))
        return samples

    def _warn_of(self, counts: Counter, what: str, consequence: str) -> None:
        if counts:
            import warnings

            shown = ", ".join(list(counts)[:5]) + (f" and {len(counts) - 5} more" if len(counts) > 5 else "")
            warnings.warn(f"{self.annotations}: {sum(counts.values())} annotation(s) {what} ({shown}); {consequence}",
                          UserWarning, stacklevel=3)

    def objects(self) -> list[FrameObject]:
        """Every annotation with a box; id = the annotation id. ``bbox`` is ``[x, y, width,
        height]``; flags: ``crowd`` (``iscrowd``) and ``area``. An annotation without a
        usable ``bbox``, naming an image not in ``images`` or a ``category_id`` not in
        ``categories``, is recorded in ``skipped``."""
        frames = {sample.sample_id: sample for sample in self.samples()}
        names = {c.get("id"): str(c.get("name", c.get("id"))) for c in self.data.get("categories", []) if isinstance(c, dict)}
        objects = []
        for position, annotation in enumerate(self.data.get("annotations", [])):
            if not isinstance(annotation, dict) or "id" not in annotation:
                self.skipped.append((f"annotations[{position}]", str(self.annotations), "objects", "annotation without an 'id'"))
                continue
            object_id = str(annotation["id"])
            frame = frames.get(str(annotation.get("image_id")))
            if frame is None:
                self.skipped.append((object_id, str(self.annotations), "objects",
                                     f"annotation {object_id} names image id {annotation.get('image_id')!r}, not in 'images'"))
                continue
            bbox = annotation.get("bbox")
            if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, (int, float)) for v in bbox)):
                self.skipped.append((object_id, frame.relpath, "objects", f"annotation {object_id} has no [x, y, w, h] bbox: {bbox!r}"))
                continue
            x, y, width, height = (float(v) for v in bbox)
            category = annotation.get("category_id")
            if category not in names:
                self.skipped.append((object_id, frame.relpath, "objects", f"{self.annotations}: annotation {object_id} has category_id "
                                     f"{category!r}, which is not among the file's categories {sorted(names, key=str)[:20]}"))
                continue
            flags = {"crowd": bool(annotation.get("iscrowd", 0)), "area": float(annotation.get("area", width * height)),
                     "category_id": category}
            objects.append(FrameObject(object_id, frame, names.get(category, str(category)), (x, y, x + width, y + height), flags))
        return objects
