"""Deprecated name of :mod:`datasetequity.object_likelihoods` (each object among its class, the
frame summary), kept for one release: it sat beside ``sources/objects.py`` (reading the boxes)."""

import warnings

from .object_likelihoods import *  # noqa: F401,F403
from .object_likelihoods import __all__  # noqa: F401

warnings.warn("datasetequity.objects is now datasetequity.object_likelihoods; the old name goes in the next release",
              DeprecationWarning, stacklevel=2)
