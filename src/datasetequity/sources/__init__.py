"""Where samples come from: folders, manifests, and dataset adapters, registered by name."""

from .base import IMAGE_EXTENSIONS, ParquetImage, Sample, Source
from .registry import SOURCES, available, available_sources, create_source, register_source, resolve_source
from .folder import FolderSource
from .manifest import ManifestSource
from .kitti import KittiSource
from .nuscenes import NuScenesSource, devkit_splits
from .waymo import WaymoSource
from .bdd100k import BDD100KSource
from .coco import CocoSource
from .hf import HFSource
from .webdataset import WebDatasetSource

__all__ = [
    "IMAGE_EXTENSIONS",
    "SOURCES",
    "BDD100KSource",
    "CocoSource",
    "FolderSource",
    "HFSource",
    "KittiSource",
    "ManifestSource",
    "NuScenesSource",
    "ParquetImage",
    "Sample",
    "Source",
    "WaymoSource",
    "WebDatasetSource",
    "available",
    "available_sources",
    "create_source",
    "devkit_splits",
    "register_source",
    "resolve_source",
]
