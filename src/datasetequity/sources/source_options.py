"""How a source is read, declared once: :data:`SOURCE_OPTIONS`.

The same options for ``analyze``, ``embed`` and ``score`` (which defaults them to the bank's
source); each is passed to the source it applies to, and refused by a source that does not take
it. Not given, a flag leaves the option to the source (or the bank) to choose.
"""

from __future__ import annotations

from ..options import Option
from .objects import DEFAULT_CONTEXT_MARGIN, DEFAULT_MIN_BOX_SIZE, UNITS
from .registry import available_sources

__all__ = ["SOURCE_FLAGS", "SOURCE_OPTIONS"]

SOURCE_OPTIONS: tuple[Option, ...] = (
    Option("dataset", None, "str", "how to read SOURCE", choices=tuple(available_sources()),
           default_text="folder for a directory, manifest for a .csv/.jsonl file"),
    Option("allow_outside_root", None, "bool", "manifest, hf: let image paths point outside the manifest's (dataset's) folder",
           switch="on", default_text="off"),
    Option("split", None, "str", "dataset split: kitti train|val|trainval|test; nuscenes train|val|test|mini_train|mini_val|all; "
           "waymo training|validation|testing; bdd100k train|val|test; hf train|validation|test (and the names datasets reads "
           "as them: training, valid, val, dev, testing, eval)", default_text="the training split"),
    Option("split_file", None, "str", "kitti: a file of frame ids; nuscenes: a file of scene names (one per line)"),
    Option("dataset_version", None, "str", "nuscenes table version, e.g. v1.0-trainval, v1.0-mini", flag="--version",
           default_text="v1.0-trainval"),
    Option("cameras", None, "str", "comma-separated cameras: nuscenes CAM_FRONT,CAM_BACK,...; waymo FRONT,SIDE_LEFT,...",
           default_text="nuscenes CAM_FRONT, waymo FRONT"),
    Option("annotations", None, "str", "coco: the annotation file (instances_train2017.json)"),
    Option("images", None, "str", "coco: the folder its file_name entries are relative to", default_text="SOURCE"),
    Option("image_column", None, "str", "hf: the column holding the images", default_text="image"),
    Option("id_column", None, "str", "hf: the column holding the sample ids",
           default_text="id when there is one, else the row index, with a warning"),
    Option("image_key", None, "str", "webdataset: the member suffix that is each sample's image when samples hold several "
           "(left.jpg, rgb.png; 'jpg;png' takes the first present)", default_text="the sample's one image member"),
    Option("unit", None, "str", "what a sample is: a frame, or each annotated box of bdd100k, coco, kitti, nuscenes and waymo, "
           "cropped from its frame (ids say where: kitti <frame>:<line>, coco the annotation id, bdd100k <frame>:<label id>, "
           "nuscenes <annotation>:<camera>, waymo <frame>:<object id>)", choices=UNITS, default_text="frame"),
    Option("context_margin", None, "float", "--unit object: share of a box's width (height) added on each side before "
           "cropping", parse=float, default_text=f"{DEFAULT_CONTEXT_MARGIN:g}"),
    Option("min_box_size", None, "float", "--unit object: boxes narrower or lower than this many pixels are recorded in "
           "errors.csv, not embedded", parse=float, default_text=f"{DEFAULT_MIN_BOX_SIZE:g}"),
)

# Each option's name -> the source's own keyword (the nuScenes table version is the source's "version").
SOURCE_FLAGS = tuple((option.name, "version" if option.name == "dataset_version" else option.name)
                     for option in SOURCE_OPTIONS if option.name != "dataset")
