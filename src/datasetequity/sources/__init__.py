"""Where samples come from: folders, manifests, and dataset adapters, registered by name."""

from .base import IMAGE_EXTENSIONS, Sample, Source
from .registry import available_sources, create_source, register_source, resolve_source
from .folder import FolderSource
from .manifest import ManifestSource

__all__ = [
    "IMAGE_EXTENSIONS",
    "FolderSource",
    "ManifestSource",
    "Sample",
    "Source",
    "available_sources",
    "create_source",
    "register_source",
    "resolve_source",
]
