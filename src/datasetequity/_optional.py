"""Optional dependencies: imported where needed, with an error that names the extra to install."""

from __future__ import annotations

import importlib

__all__ = ["require"]


def require(module: str, extra: str, *, alternatives: tuple[str, ...] = ()):
    """Import ``module`` (or the first importable of ``alternatives``) or raise an ImportError naming the extra."""
    problems = []
    for name in (module, *alternatives):
        try:
            return importlib.import_module(name)
        except Exception as error:  # a package that installs but fails to import (torchvision beside another torch)
            problems.append(f"{name}: {type(error).__name__}: {error}" if not isinstance(error, ModuleNotFoundError) else f"{name} is not installed")
    raise ImportError(f"{'; '.join(problems)}. Install it with: pip install 'datasetequity[{extra}]' (see docs/backends.md)")
