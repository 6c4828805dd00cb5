"""datasetequity: find appearance imbalance in image datasets and weight training by it.

The method of DatasetEquity (ICCV 2023 workshop): embed every image, project (PCA, then
3-D t-SNE), cluster, and give each sample the likelihood |C_i| / max_j |C_j| of its
cluster; training then weights each sample's loss by the Generalized Focal Loss weight
W(p, eta, gamma) = (eta + (1 - p)^gamma) / (eta + 1).

The default likelihood is not the paper's cluster size but ``calibrated``, read from
neighbourhoods in the PCA space (no t-SNE or clustering needed): samples ranked by the rarest of
three terms (multi-scale density and mutual-neighbour groups, the local outlier factor, the
distance to most of the data), each as a tail probability, and valued by how many samples look
alike (``estimators.ESTIMATOR_MEANINGS`` says what each estimator's L means; the benchmarks chose
it). ``--defaults paper`` / ``DatasetEquity.from_preset("paper")`` gives the paper's pipeline.
"""

__version__ = "0.1.0"

import logging as _logging

# The library logs its stages, the defaults it chose and the inputs it skipped (logger
# "datasetequity"), silent unless the caller configures logging; the CLI's -v shows them.
_logging.getLogger(__name__).addHandler(_logging.NullHandler())

# The public names load on first use (PEP 562), so that ``import datasetequity`` and the command
# line's start cost nothing until something is asked for (the CLI holds Ctrl-C while it imports).
_EXPORTS = {
    "NOISE_POLICIES": ".likelihood",
    "AnalysisResult": ".pipeline",
    "DatasetEquity": ".pipeline",
    "EmbedConfig": ".embed_config",
    "InvalidOptionError": "._validation",
    "LikelihoodBank": ".bank",
    "analyze": ".pipeline",
    "auto_eps": ".clustering",
    "cluster_likelihood": ".likelihood",
    "cluster_points": ".clustering",
    "embed_source": ".pipeline",
    "evaluate": ".evaluation",
    "export_bank": ".export",
    "fit_bank": ".pipeline",
    "generalized_focal_weight": ".weights",
    "project": ".projection",
    "select": ".selection",
    "write_report": ".report",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
