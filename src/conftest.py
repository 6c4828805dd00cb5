"""Doctest collection of the package (pytest --doctest-modules reads src/): a module that needs an
optional extra is left out, with its reason, where that extra is not installed, so that
``python -m pytest`` collects without the dev extras."""

import importlib.util

collect_ignore = []
if importlib.util.find_spec("lightning") is None and importlib.util.find_spec("pytorch_lightning") is None:
    collect_ignore.append("datasetequity/torch/lightning.py")  # needs the lightning extra
