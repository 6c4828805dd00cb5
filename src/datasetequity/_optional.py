"""Optional dependencies: imported where needed, with an error that names the extra to install."""

from __future__ import annotations

import importlib

__all__ = ["require"]


def require(module: str, extra: str, *, alternatives: tuple[str, ...] = ()):
    """Import ``module`` (or the first importable of ``alternatives``) or raise an ImportError naming the extra."""
    for name in (module, *alternatives):
        try:
            return importlib.import_module(name)
        except ImportError:
            continue
    raise ImportError(f"{module} is not installed; install it with: pip install 'datasetequity[{extra}]'")
