"""The fit options, defined once: :data:`FIT_OPTIONS`.

Each option's name, default, check, help text and command-line flag. From this table come
:class:`~datasetequity.DatasetEquity`'s parameters (:class:`FitParams`, which it inherits: the
``__init__``, its defaults and the docstring's parameter list), their validation
(:func:`check_fit_options`), the command line's flags (``cli/parser.py``), the TOML keys of
``--config`` files (the options' names) and ``docs/options.md`` (``cli/reference.py``), as every
other option table does (:mod:`datasetequity.options`).
"""

from __future__ import annotations

import argparse
import dataclasses
import textwrap
from numbers import Real

import numpy as np

from ._validation import check_positive_int
from .clustering import CLUSTER_METHODS, EPS_METHODS, HDBSCAN_BACKENDS
from .likelihood_estimators import LIKELIHOOD_ESTIMATORS, reads_clusters
from .knn import KNN_BACKENDS
from .options import Option
from .likelihood import DENSITY_K, NOISE_POLICIES
from .projection import (DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, PROJECTIONS, TSNE_BACKENDS, TSNE_DIMS, check_backend,
                         check_max_samples, check_theta, resolve_dof)

__all__ = ["CLUSTER_STAGES", "FIT_OPTIONS", "FitOption", "FitParams", "check_fit_options", "parameters_doc", "resolve_clusters"]


# The fit options are :class:`~datasetequity.options.Option` s, as every other option is.
FitOption = Option


def _auto_or(convert, expected: str):
    """An argparse type: "auto" or ``convert(text)`` (its range is checked with the other options)."""

    def parse(text: str):
        if text == "auto":
            return text
        try:
            return convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected 'auto' or {expected}, got {text!r}") from None

    return parse


def _dof_text(text: str):
    """--tsne-dof: "auto" or a number > 0."""
    value = _auto_or(float, "a number > 0")(text)
    if value != "auto" and not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a finite number > 0, got {text!r}")
    return value


def _gigabytes(text: str) -> int:
    """--max-dbscan-gb: a finite number of GB, as bytes (the range is checked with the other options)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number of GB > 0, got {text!r}")
    return int(value * 1e9)


# numpy's and scikit-learn's seeds are 32-bit: a larger one fails only when the first random step runs.
MAX_SEED = 2**32 - 1


def _check_seed(value) -> None:
    check_positive_int(value, "seed", minimum=0)
    if value > MAX_SEED:
        raise ValueError(f"seed must be at most {MAX_SEED} (2**32 - 1, numpy's seeds are 32-bit), got {value}")


def _is_real(value) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def _positive_int(name: str, minimum: int = 1, optional: bool = False):
    def check(value):
        if not (optional and value is None):
            check_positive_int(value, name, minimum=minimum)

    return check


def _positive_number(name: str, optional: bool = False):
    def check(value):
        if optional and value is None:
            return
        if not (_is_real(value) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")

    return check


def _check_quantile(value) -> None:
    if not (_is_real(value) and 0 < value <= 1):
        raise ValueError(f"eps_quantile must be a number in (0, 1], got {value!r}")


def _check_switch(value) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"normalize_embeddings must be True or False, got {value!r}")


# clusters: whether the t-SNE and the clustering run (auto: resolved by the caller, resolve_clusters).
CLUSTER_STAGES = ("auto", "fit", "skip")


def resolve_clusters(params: dict, *, report: bool | None = None) -> str:
    """"fit" or "skip" for ``params["clusters"]``: "auto" fits the t-SNE and the clusters only when
    something reads them, a likelihood made from them or a report (``report`` True: analyze, the
    CLI's report, ``fit_predict``); a plain fit of another likelihood skips them.

    >>> resolve_clusters({"clusters": "auto", "likelihood": "calibrated"})
    'skip'
    >>> resolve_clusters({"clusters": "auto", "likelihood": "calibrated"}, report=True)
    'fit'
    >>> resolve_clusters({"clusters": "auto", "likelihood": "cluster"}, report=False)
    'fit'
    """
    if params["clusters"] != "auto":
        return params["clusters"]
    return "fit" if report or reads_clusters(params["likelihood"]) else "skip"


def _check_max_samples(value) -> None:
    if value != "auto":
        check_max_samples(value)


def _check_theta(value) -> None:
    if value != "auto":
        check_theta(value)


FIT_OPTIONS: tuple[FitOption, ...] = (
    FitOption("projection", "tsne3d", "str", "tsne3d: PCA then 3-D t-SNE with PCA initialisation (the paper); tsne2d; pca: 3 "
              "principal components; none: the embeddings themselves", choices=PROJECTIONS),
    FitOption("pca_components", 50, "int", "PCA components before t-SNE, capped by the samples and dimensions",
              check=_positive_int("pca_components"), parse=int),
    FitOption("normalize_embeddings", True, "bool", "divide each embedding by its norm before PCA (cosine geometry; night "
              "photo crops found at AUROC 0.98 instead of 0.87, benchmarks/results/likelihoods.md); off keeps magnitudes, "
              "as the paper did and as raw-pixel features need, where brightness is the rare style (docs/method.md#defaults)",
              check=_check_switch),
    FitOption("perplexity", 30.0, "float", "t-SNE perplexity, capped at (n-1)/3", check=_positive_number("perplexity"), parse=float),
    FitOption("tsne_backend", "opentsne", "str", "opentsne: Barnes-Hut; sklearn: the reference", choices=TSNE_BACKENDS,
              check=check_backend),
    FitOption("tsne_max_samples", "auto", "int or 'auto'", "above this many samples t-SNE embeds a seeded random subset of "
              "this size, the subset is clustered, and every other sample takes the majority label of its 5 nearest subset "
              f"members (and the median of their coordinates); 0: embed all; auto: {DEFAULT_MAX_SAMPLES} when the likelihood "
              f"is cluster or combined, else {PICTURE_MAX_SAMPLES} (t-SNE then only draws the picture and fills the cluster "
              "column)", check=_check_max_samples, parse=_auto_or(int, "an integer >= 0")),
    FitOption("tsne_dof", "auto", "float or 'auto'", "degrees of freedom of t-SNE's output kernel; auto: scikit-learn's "
              "max(1, dims - 1), 2 in 3-D", parse=_dof_text),  # checked with projection and backend: check_fit_options
    FitOption("tsne_theta", "auto", "float or 'auto'", "Barnes-Hut opening angle in (0, 1] (opentsne, sklearn): larger is "
              "faster and coarser; auto: 0.5 when the likelihood is cluster or combined, else 0.8 (t-SNE then only draws the "
              "picture: the same planted clusters in about two thirds of the time, docs/performance.md)",
              check=_check_theta, parse=_auto_or(float, "a number in (0, 1]")),
    FitOption("cluster", "auto", "str", "clustering method; auto: HDBSCAN from 400 clustered points, DBSCAN below "
              "(docs/method.md#defaults; the paper: dbscan)", choices=CLUSTER_METHODS),
    FitOption("eps", None, "float or None", "DBSCAN radius in projected units", check=_positive_number("eps", optional=True),
              parse=float, default_text="chosen from the k-distance curve (eps_method) and recorded in bank.json"),
    FitOption("eps_method", "quantile", "str", "how eps is chosen when it is not given: a quantile of the k-distances, or "
              "their knee", choices=EPS_METHODS),
    FitOption("eps_quantile", 0.9, "float", "k-distance quantile for eps_method quantile", check=_check_quantile, parse=float),
    FitOption("min_samples", 5, "int", "DBSCAN/HDBSCAN min_samples, the point itself included",
              check=_positive_int("min_samples"), parse=int),
    FitOption("min_cluster_size", None, "int or None", "HDBSCAN min_cluster_size",
              check=_positive_int("min_cluster_size", minimum=2, optional=True), parse=int, default_text="max(2, min_samples)"),
    FitOption("hdbscan_backend", "auto", "str", "auto: fast_hdbscan when installed (pip install 'datasetequity[hdbscan]'), "
              "else scikit-learn", choices=HDBSCAN_BACKENDS),
    FitOption("noise_policy", "singleton", "str", "singleton: each noise sample is a cluster of one; group: all noise is one "
              "cluster (the authors' code); nearest: noise joins its nearest cluster", choices=NOISE_POLICIES),
    FitOption("likelihood", "calibrated", "str", "the estimator in the bank's likelihood column (every one gets a "
              "column of its own): cluster, the paper's |C_i|/max|C|; density, k-NN distance in the PCA space; multiscale, "
              "k-NN distance at several data-chosen scales; groups, the size of the sample's mutual-nearest-neighbour group; "
              "multiscale_groups, the lower of multiscale and groups; combined, the lower of cluster and multiscale; lof, "
              "min(1, 1/LOF); global, the distance to the K-th neighbour at a 0.15 share of the data; frequency, the look-alikes within "
              "the typical radius against a typical sample's; calibrated, multiscale_groups, lof and global ranked on one "
              "scale, valued as a frequency (docs/method.md)", choices=LIKELIHOOD_ESTIMATORS),
    FitOption("clusters", "auto", "str", "fit: run the t-SNE and the clustering (the cluster columns, the picture's "
              "coordinates, the cluster and combined likelihoods, the report); skip: neither, the PCA space only, for a "
              "likelihood not made from the clusters (faster; the bank's cluster columns are empty and the report refuses "
              "it); auto: fitted only when something reads them (a likelihood made from them, the report: analyze "
              "fits them unless --no-report), skipped by a plain DatasetEquity().fit", choices=CLUSTER_STAGES),
    FitOption("density_k", DENSITY_K, "int", "k of the density likelihood", check=_positive_int("density_k"), parse=int),
    FitOption("knn_backend", "auto", "str", "nearest neighbours for density, multiscale and groups: auto is faiss when "
              "installed (pip install 'datasetequity[density]'), else scikit-learn", choices=KNN_BACKENDS),
    FitOption("seed", 0, "int", "seed for every random step: the same inputs and seed give the same result",
              check=_check_seed, parse=int),
    FitOption("n_jobs", None, "int or None", "threads for t-SNE", check=_positive_int("n_jobs", optional=True), parse=int,
              flag="--jobs", default_text="all cores"),
    FitOption("max_dbscan_bytes", None, "int or None", "refuse a DBSCAN whose neighbourhoods are estimated to need more "
              "bytes of memory", check=_positive_int("max_dbscan_bytes", optional=True), parse=_gigabytes,
              flag="--max-dbscan-gb", flag_help="refuse a DBSCAN whose neighbourhoods are estimated above this many GB",
              default_text="8 GiB (8.6 GB)"),
)
OPTIONS_BY_NAME = {option.name: option for option in FIT_OPTIONS}

# The parameters of DatasetEquity, with the table's defaults: its __init__ (keyword-only, as
# scikit-learn asks: it sets each parameter and does nothing else) and get_params come from here.
FitParams = dataclasses.make_dataclass(
    "FitParams", [(o.name, o.kind, dataclasses.field(default=o.default)) for o in FIT_OPTIONS],
    kw_only=True, repr=False, eq=False)
FitParams.__module__ = __name__
FitParams.__doc__ = "The fit options of :data:`FIT_OPTIONS` as keyword-only parameters (the base of DatasetEquity)."


def check_fit_options(params: dict) -> None:
    """Check every fit option in ``params`` (a ValueError/TypeError naming it), then those that
    depend on each other: t-SNE starts from the first PCA components; dof with the backend."""
    for option in FIT_OPTIONS:
        option.check_value(params[option.name])
    dims = TSNE_DIMS.get(params["projection"])
    if dims is not None and params["pca_components"] < dims:
        raise ValueError(f"pca_components (--pca-components) must be at least {dims} for projection {params['projection']!r}: "
                         f"t-SNE starts from the first {dims} of those components (PCA initialisation); got {params['pca_components']}")
    resolve_dof(params["tsne_dof"], dims or 2, params["tsne_backend"])
    if params["clusters"] == "skip" and reads_clusters(params["likelihood"]):
        raise ValueError(f"clusters='skip' (--clusters skip) leaves likelihood {params['likelihood']!r} without the clusters it is "
                         "made from: choose another likelihood or clusters 'fit'")


def parameters_doc(indent: str = "    ") -> str:
    """The numpydoc ``Parameters`` entries of the fit options."""
    lines = []
    for option in FIT_OPTIONS:
        choices = "{" + ", ".join(f'"{c}"' for c in option.choices) + "}" if option.choices else option.kind
        lines.append(f"{indent}{option.name} : {choices}, default={option.default!r}")
        text = option.help + "."
        if option.default_text is not None:
            text += f" Default: {option.default_text}."
        lines += textwrap.wrap(text, 100, initial_indent=indent * 2, subsequent_indent=indent * 2)
    return "\n".join(lines)
