"""Deprecated name of :mod:`datasetequity.likelihood_estimators` (the likelihood estimators), kept
for one release: it sat beside ``pipeline/estimator.py`` (``DatasetEquity``) under a near-same name."""

import warnings

from .likelihood_estimators import *  # noqa: F401,F403
from .likelihood_estimators import __all__  # noqa: F401

warnings.warn("datasetequity.estimators is now datasetequity.likelihood_estimators; the old name goes in the next release",
              DeprecationWarning, stacklevel=2)
