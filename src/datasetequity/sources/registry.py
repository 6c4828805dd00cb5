"""Sources registered by name, so dataset adapters plug into ``--dataset NAME``."""

from __future__ import annotations

from pathlib import Path

from .._registry import Registry
from .._validation import flag_name
from .base import Source
from .objects import UNITS

# The options of ``--unit object`` beside the unit (see sources/objects.py), taken by every source with boxes.
OBJECT_OPTIONS = ("context_margin", "min_box_size")

__all__ = ["OBJECT_OPTIONS", "SOURCES", "available", "available_sources", "create_source", "register_source", "resolve_source",
           "source_options"]

SOURCES = Registry("dataset")


def register_source(name: str, *, replace: bool = False):
    """Class decorator: make a :class:`Source` available as ``create_source(name, ...)``."""
    return SOURCES.register(name, replace=replace)


def available_sources() -> list[str]:
    return SOURCES.available()


available = available_sources


def create_source(name: str, root, **options) -> Source:
    """Instantiate the source registered as ``name`` for ``root``."""
    factory = SOURCES.get_entry(name)
    from ..locations import is_url

    if is_url(str(root)) and not getattr(factory, "reads_urls", False):
        readers = ", ".join(n for n in available_sources() if getattr(SOURCES[n], "reads_urls", False))
        raise ValueError(f"{root}: the {name} source reads local files only (object storage: {readers}); copy the dataset "
                         "to a local disk first")
    unit = options.pop("unit", None) or "frame"
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    if unit == "object" and not hasattr(factory, "objects"):
        raise ValueError(f"--unit object reads the boxes of {', '.join(_with_boxes())}; the {name} source has none")
    accepted = source_options(name)
    unknown = [key for key in options if key not in accepted]
    if unknown:
        # An option the source would not read must not be dropped without a word.
        flags = ", ".join(_flag(key) for key in unknown)
        takes = ", ".join(_flag(key) for key in accepted) or "no options"
        raise ValueError(f"{flags} does not apply to the {name} source (it takes {takes})")
    chosen = {key: value for key in OBJECT_OPTIONS if (value := options.pop(key, None)) is not None}
    if unit == "frame":
        if chosen:
            raise ValueError(f"{', '.join(_flag(k) for k in chosen)} apply to objects only: add --unit object")
        return factory(root, **options)
    from .objects import ObjectSource

    return ObjectSource(factory(root, **options), **chosen)


def _with_boxes() -> list[str]:
    return [name for name in available_sources() if hasattr(SOURCES[name], "objects")]


def source_options(name: str) -> list[str]:
    """The options (keyword arguments besides ``root``) the source ``name`` takes; those
    whose frames have boxes (an ``objects`` method) take the object options too."""
    import inspect

    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    parameters = inspect.signature(SOURCES[name]).parameters
    own = [key for key, p in list(parameters.items())[1:] if p.kind in kinds]
    return own + ["unit", *OBJECT_OPTIONS] if hasattr(SOURCES[name], "objects") else own


def _flag(option: str) -> str:
    return flag_name(option)


def resolve_source(location, dataset: str | None = None, **options) -> Source:
    """Pick the source for a CLI argument: ``dataset`` if given, else folder or manifest."""
    if isinstance(location, Source):
        return location
    if dataset:
        return create_source(dataset, location, **options)
    from ..locations import is_url

    if is_url(str(location)):  # object storage: a manifest by its suffix, else a folder (prefix)
        manifest = str(location).lower().endswith((".csv", ".jsonl", ".json"))
        return create_source("manifest" if manifest else "folder", str(location), **options)
    path = Path(location)
    if path.is_dir():
        return create_source("folder", path, **options)
    if path.is_file() and path.suffix.lower() in (".csv", ".jsonl", ".json"):
        return create_source("manifest", path, **options)
    if not path.exists():
        raise FileNotFoundError(f"source {str(path)!r} does not exist: expected a folder of images or a CSV/JSONL manifest")
    raise ValueError(f"source {str(path)!r} is neither a folder nor a .csv/.jsonl manifest; pass --dataset NAME")
