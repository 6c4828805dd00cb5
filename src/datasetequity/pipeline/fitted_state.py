"""The fitted state beside a bank (``fitted.npz``): what ``DatasetEquity.load`` needs to place new
samples, bound to its bank by content (the rows' ids and the fitted parameters)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..bank import FITTED_FILE, LikelihoodBank, file_digest as _file_digest
from ..likelihood_estimators import LIKELIHOOD_ESTIMATORS, every_likelihood, reads_clusters
from ..projection import PCAFit

__all__ = ["CLUSTER_ATTRIBUTES", "check_measured_alike", "fitted_arrays", "forget_clusters", "keep_clusters", "load_estimator"]

# What the t-SNE and the clustering make: absent after a fit that skipped them, and refused by name.
CLUSTER_ATTRIBUTES = ("coordinates_", "labels_", "is_noise_", "cluster_size_", "largest_cluster_size_", "probability_",
                      "eps_", "n_clusters_", "noise_fraction_")


def keep_clusters(model, *, labels, cluster_id, is_noise, cluster_size, largest_cluster_size, probability, eps, n_clusters,
                  noise_fraction) -> None:
    """The one writer of the cluster attributes (:data:`CLUSTER_ATTRIBUTES` and ``cluster_id_``):
    a fit sets them from its clustering, :func:`load_estimator` from the bank's columns."""
    model._clusters_skipped = False
    model.labels_, model.cluster_id_, model.is_noise_ = labels, cluster_id, is_noise
    model.cluster_size_, model.largest_cluster_size_, model.probability_ = cluster_size, largest_cluster_size, probability
    model.eps_, model.n_clusters_, model.noise_fraction_ = eps, n_clusters, noise_fraction


def forget_clusters(model) -> None:
    """Drop what a previous fit's clustering left on ``model`` and mark the clusters skipped."""
    for name in CLUSTER_ATTRIBUTES:
        model.__dict__.pop(name, None)
    model._clusters_skipped = True


def fitted_arrays(model) -> dict:
    """The fitted state ``DatasetEquity.load`` needs beyond the bank's own columns (plain arrays)."""
    arrays = {"space": np.ascontiguousarray(model.space_, dtype=np.float32)}
    if model.pca_ is not None:
        arrays.update(pca_mean=model.pca_.mean, pca_components=model.pca_.components)
    # What binds the state to its bank by content: the rows' ids, in the order of "space",
    # and the parameters it was fitted with (load() checks both against the bank).
    if model.sample_ids_ is not None:
        arrays["sample_ids"] = np.asarray(model.sample_ids_, dtype=str)
    arrays["parameters"] = np.asarray(_canonical_json(model.params_))
    return arrays


def load_estimator(cls, folder):
    """The fitted ``cls`` (a DatasetEquity) behind a saved bank: see ``DatasetEquity.load``."""
    from ..bank import resolve_bank_folder

    folder = resolve_bank_folder(folder)
    bank = LikelihoodBank.load(folder)
    fitted = folder / FITTED_FILE
    if not fitted.is_file():
        raise FileNotFoundError(
            f"{folder} has no {FITTED_FILE}: the bank was made before datasetequity kept its fitted model. Run analyze "
            "on the same folder again (its embeddings are reused from the store) to write it")
    digest = bank.meta.get("files", {}).get(FITTED_FILE)
    if digest is not None and _file_digest(fitted) != digest:
        raise ValueError(f"{fitted} does not belong to the bank beside it (a run was stopped between writing them?); "
                         "run the command that made the bank again")
    try:
        with np.load(fitted, allow_pickle=False) as arrays:
            arrays = {key: arrays[key] for key in arrays.files}
    except Exception as error:
        raise ValueError(f"{fitted} is not a readable fitted model: {error}") from None
    arrays = _bound_to_bank(arrays, bank, fitted, checked_by_digest=digest is not None)
    params = bank.meta.get("parameters", {})
    names = cls().get_params().keys()
    model = cls(**{k: v for k, v in params.items() if k in names and k not in ("eps",)})
    table = bank.to_pandas()
    if len(arrays["space"]) != len(table):
        raise ValueError(f"{fitted} holds {len(arrays['space'])} samples, the bank {len(table)}: they do not belong together")
    model.sample_ids_ = table["sample_id"].tolist()
    model.n_features_in_ = int(arrays["pca_mean"].shape[0] if "pca_mean" in arrays else arrays["space"].shape[1])
    dims = 3 if params.get("projection") in ("tsne3d", "pca") else 2 if params.get("projection") == "tsne2d" else 0
    clustered = bank.has_clusters
    if not clustered:
        forget_clusters(model)
    if clustered or params.get("projection") in ("pca", "none"):  # else the t-SNE was skipped: no coordinates
        model.coordinates_ = table[["x", "y", "z"][:dims]].to_numpy(dtype=np.float32) if dims else arrays["space"]
    model.space_ = arrays["space"]
    # Banks made before normalisation existed recorded no "normalize_embeddings": they were not normalised.
    normalized = bool(params.get("normalize_embeddings", False))
    model.pca_ = PCAFit(arrays["pca_mean"], arrays["pca_components"], normalized) if "pca_mean" in arrays else None
    model.cluster_id_ = table["cluster_id"].to_numpy(dtype=np.int64)
    if clustered:
        is_noise = table["is_noise"].to_numpy(dtype=bool)
        counts = bank.meta.get("counts", {})
        keep_clusters(model, labels=np.where(is_noise, -1, model.cluster_id_), cluster_id=model.cluster_id_, is_noise=is_noise,
                      cluster_size=table["cluster_size"].to_numpy(dtype=np.int64),
                      largest_cluster_size=int(table["largest_cluster_size"].max()),
                      probability=table["probability"].to_numpy(dtype=np.float64), eps=params.get("eps"),
                      n_clusters=counts.get("clusters", bank.counts()["clusters"]),
                      noise_fraction=counts.get("noise_fraction", float(is_noise.mean())))
    model.likelihood_ = table["likelihood"].to_numpy(dtype=np.float64)
    model.normalize_embeddings = normalized
    model.likelihoods_ = {name: table[f"likelihood_{name}"].to_numpy(dtype=np.float64) for name in LIKELIHOOD_ESTIMATORS
                          if f"likelihood_{name}" in table}
    if clustered and "likelihood_cluster" not in table:  # banks of format 1: the cluster likelihood only
        model.likelihoods_["cluster"] = (model.cluster_size_ / model.largest_cluster_size_).astype(np.float64)
    missing = [name for name in LIKELIHOOD_ESTIMATORS if name not in model.likelihoods_ and (clustered or not reads_clusters(name))]
    if missing:  # a bank older than some estimator: compute it from the fitted space, as fit() would have
        neighbourhood = model.neighbourhoods(model.space_)
        every = every_likelihood(model.likelihoods_.get("cluster"), neighbourhood)
        model.likelihoods_.update({name: every[name] for name in missing})
    model.params_ = dict(params)
    return model


# What each neighbourhood estimator was told (its scales, shares, neighbour counts, terms), not
# what it measured (median distances, counts): these must match for new samples to be measured on
# the fitted samples' scale.
_SETTINGS = ("k", "share", "scale", "scales", "min_group", "terms", "discounts", "tie_break")


def _settings(record: dict) -> dict:
    """An estimator record's settings, one spelling for all: ``share`` as ``shares``, a number as a list."""
    out = {}
    for key, value in record.items():
        if key in _SETTINGS or key == "shares":
            out["shares" if key == "share" else key] = value if isinstance(value, (list, tuple, dict)) else [value]
    return {key: list(value) if isinstance(value, tuple) else value for key, value in out.items()}


def check_measured_alike(recorded: dict | None, measured: dict) -> None:
    """Refuse to measure new samples with other estimator settings than the fitted ones had.

    ``recorded``: ``params_["likelihood_estimators"]`` of the fit (None for a bank older than
    that record: nothing to compare); ``measured``: the settings the new samples were just measured
    with. A bank fitted by a release whose estimators read other scales (frequency at 30% only,
    before the lowest over several) would otherwise give new images likelihoods on another scale
    than its own samples'.
    """
    if not recorded:
        return
    for name, settings in measured.items():
        if not isinstance(settings, dict) or not isinstance(recorded.get(name), dict):
            continue
        then, now = _settings(recorded[name]), _settings(settings)
        if then != now:
            raise ValueError(f"the bank's {name} likelihood was measured with {then}, this release of datasetequity measures it "
                             f"with {now}: new samples would get values on another scale than the bank's. Run analyze on the "
                             "bank's folder again (its embeddings are reused from the store) to score against it")


def _canonical_json(value) -> str:
    from .._io import json_default

    return json.dumps(json.loads(json.dumps(value, default=json_default)), sort_keys=True)


def _bound_to_bank(arrays: dict, bank: LikelihoodBank, fitted: Path, *, checked_by_digest: bool) -> dict:
    """The fitted arrays in the bank's row order, after checking that they are this bank's.

    The state records the ids of its rows and its parameters; a bank whose rows were reordered
    (re-saved through the API) gets the rows realigned by id, and one with other samples, or a
    bank.json whose parameters were edited, is refused. State written before it recorded them
    is trusted only while bank.json's digest of it holds.
    """
    ids = np.asarray(bank.sample_ids, dtype=str)
    if "sample_ids" not in arrays:
        if not checked_by_digest:
            raise ValueError(f"{fitted} cannot be shown to belong to the bank beside it (bank.json records no digest of it, "
                             "and it predates the ids it now records): run analyze on the folder again to rewrite it")
        return arrays
    fitted_ids = arrays["sample_ids"].astype(str)
    if len(fitted_ids) != len(ids) or not np.array_equal(np.sort(fitted_ids), np.sort(ids)):
        extra = sorted(set(ids) - set(fitted_ids))[:3]
        raise ValueError(f"{fitted} was fitted on other samples than bank.parquet holds ({len(fitted_ids)} against {len(ids)}"
                         + (f"; e.g. {extra} are not in it" if extra else "") + "): run the command that made the bank again")
    if "parameters" in arrays:
        recorded = json.loads(str(arrays["parameters"]))
        stated = json.loads(_canonical_json(bank.meta.get("parameters", {})))
        changed = sorted(k for k in set(recorded) | set(stated) if recorded.get(k) != stated.get(k))
        if changed:
            raise ValueError(f"bank.json's parameters are not those the fitted state beside it was fitted with ({', '.join(changed)} "
                             f"differ: fitted with {', '.join(f'{k}={recorded.get(k)!r}' for k in changed[:3])}); was bank.json "
                             "edited? Refit (analyze or cluster) to change parameters")
    if not np.array_equal(fitted_ids, ids):  # the same samples in another order: follow the bank's
        order = {sample_id: row for row, sample_id in enumerate(fitted_ids)}
        rows = np.fromiter((order[i] for i in ids), dtype=np.int64, count=len(ids))
        arrays = {**arrays, "space": arrays["space"][rows], "sample_ids": fitted_ids[rows]}
    return arrays
