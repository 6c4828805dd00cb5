"""datasetequity: find appearance imbalance in image datasets and weight training by it.

The method of DatasetEquity (ICCV 2023 workshop): embed every image, project (PCA, then
3-D t-SNE), cluster, and give each sample the likelihood |C_i| / max_j |C_j| of its
cluster; training then weights each sample's loss by the Generalized Focal Loss weight
W(p, eta, gamma) = (eta + (1 - p)^gamma) / (eta + 1).
"""

__version__ = "0.1.0"

from .bank import LikelihoodBank
from .config import EmbedConfig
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
