"""datasetequity: find appearance imbalance in image datasets and weight training by it.

The method of DatasetEquity (ICCV 2023 workshop): embed every image, project (PCA, then
3-D t-SNE), cluster, and give each sample the likelihood |C_i| / max_j |C_j| of its
cluster; training then weights each sample's loss by the Generalized Focal Loss weight
W(p, eta, gamma) = (eta + (1 - p)^gamma) / (eta + 1).

The default likelihood is not the paper's cluster size but ``multiscale_groups``, read from
neighbourhoods in the PCA space (no t-SNE or clustering needed): the lower of a multi-scale
k-NN density ratio and the size of the sample's group of mutual nearest neighbours
(``estimators.ESTIMATOR_MEANINGS`` says what each estimator's L means; the benchmarks chose
it). ``--defaults paper`` / ``DatasetEquity.from_preset("paper")`` gives the paper's pipeline.
"""

__version__ = "0.1.0"

import logging as _logging

# The library logs its stages, the defaults it chose and the inputs it skipped (logger
# "datasetequity"), silent unless the caller configures logging; the CLI's -v shows them.
_logging.getLogger(__name__).addHandler(_logging.NullHandler())

from .bank import LikelihoodBank
from .embed_config import EmbedConfig
from .clustering import auto_eps, cluster_points
from .likelihood import NOISE_POLICIES, cluster_likelihood
from .pipeline import AnalysisResult, DatasetEquity, analyze, embed_source, fit_bank
from .projection import project
from .weights import generalized_focal_weight

__all__ = [
    "NOISE_POLICIES",
    "AnalysisResult",
    "DatasetEquity",
    "EmbedConfig",
    "LikelihoodBank",
    "__version__",
    "analyze",
    "auto_eps",
    "cluster_likelihood",
    "cluster_points",
    "embed_source",
    "fit_bank",
    "generalized_focal_weight",
    "project",
]
