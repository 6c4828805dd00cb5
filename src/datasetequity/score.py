"""Scoring new images against an existing bank, without refitting.

New samples are placed by their nearest training embeddings: the cluster is a
distance-weighted vote of the k nearest training samples, the likelihood is that
cluster's (for a noise neighbourhood, the nearest noise sample's), the coordinates come
from openTSNE's ``transform`` when the bank used t-SNE (PCA otherwise), and a sample is
flagged *novel* when its nearest training neighbour is farther than
``novelty_quantile`` of the training samples' own nearest-neighbour distances.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ._validation import check_embeddings
from .bank import LikelihoodBank
from .weights import generalized_focal_weight

__all__ = ["bank_embeddings", "knn_agreement", "place_embeddings", "score"]


def bank_embeddings(bank: LikelihoodBank, folder) -> np.ndarray:
    """The training embeddings behind a bank made by ``analyze``, from its store, in bank order."""
    from .pipeline import _combine_views
    from .store import EmbeddingStore

    table = bank.to_pandas()
    if "fingerprint" not in table:
        raise ValueError("this bank has no 'fingerprint' column (it was not made by analyze), so its embeddings cannot be found")
    model = bank.meta.get("model") or {}
    store = EmbeddingStore(Path(folder) / "store", model["id"], model["dim"])
    fingerprints = [str(f).split() for f in table["fingerprint"]]
    return _combine_views(fingerprints, store, model["dim"], model.get("view_combine", "mean"))


def _coordinates(bank: LikelihoodBank, train: np.ndarray, new: np.ndarray) -> np.ndarray | None:
    params = bank.meta.get("parameters", {})
    projection, seed = params.get("projection"), int(params.get("seed", 0))
    table = bank.to_pandas()
    if projection in (None, "none"):
        return None
    from sklearn.decomposition import PCA

    n, d = train.shape
    k = params.get("pca_components", min(50, n, d)) if projection != "pca" else min(3, n, d)
    solver = "full" if min(n, d) <= 1000 else "randomized"
    pca = PCA(n_components=k, svd_solver=solver, random_state=seed).fit(train)
    if projection == "pca":
        return pca.transform(new).astype(np.float32)
    if params.get("tsne_backend", "opentsne") not in ("opentsne", "fft") or "skipped" in params:
        return None
    import openTSNE

    dims = 3 if projection == "tsne3d" else 2
    coords = table[["x", "y", "z"][:dims]].to_numpy(dtype=np.float64)
    affinities = openTSNE.affinity.PerplexityBasedNN(
        pca.transform(train).astype(np.float64), perplexity=params.get("perplexity", 30.0), random_state=seed, verbose=False)
    embedding = openTSNE.TSNEEmbedding(coords.copy(), affinities, negative_gradient_method="bh" if dims == 3 else "fft", random_state=seed)
    # transform() re-centres the training embedding on its bounding box; shift the result back.
    offset = (coords.max(axis=0) + coords.min(axis=0)) / 2
    placed = embedding.transform(pca.transform(new).astype(np.float64), k=min(25, n - 1))
    return (np.asarray(placed) + offset).astype(np.float32)


def place_embeddings(bank: LikelihoodBank, train_embeddings, new_embeddings, *, k: int = 5,
                     novelty_quantile: float = 0.99, new_ids=None, coordinates: bool = True) -> pd.DataFrame:
    """Place new embeddings into ``bank`` (whose rows match ``train_embeddings``).

    Returns one row per new sample: ``sample_id, nearest_id, nn_distance, novel,
    cluster_id, likelihood, x, y, z``; ``bank.meta['novelty_threshold']`` is not changed,
    the threshold is in ``DataFrame.attrs['novelty_threshold']``.
    """
    from sklearn.neighbors import NearestNeighbors

    train = check_embeddings(train_embeddings, "training embeddings")
    new = check_embeddings(new_embeddings, "new embeddings")
    table = bank.to_pandas()
    if train.shape[0] != len(table):
        raise ValueError(f"Expected {len(table)} training embeddings (one per bank row), got {train.shape[0]}")
    if new.shape[1] != train.shape[1]:
        raise ValueError(f"new embeddings have {new.shape[1]} features, the bank's have {train.shape[1]}: not the same model")
    if not 0 < novelty_quantile <= 1:
        raise ValueError(f"novelty_quantile must be in (0, 1], got {novelty_quantile!r}")
    k = max(1, min(int(k), len(table)))
    index = NearestNeighbors(n_neighbors=min(k + 1, len(table))).fit(train)
    if len(table) > 1:
        own, _ = index.kneighbors(train, n_neighbors=2)
        threshold = float(np.quantile(own[:, 1], novelty_quantile))
    else:
        threshold = 0.0
    distances, neighbours = index.kneighbors(new, n_neighbors=k)
    cluster = table["cluster_id"].to_numpy()
    likelihood = table["likelihood"].to_numpy(dtype=np.float64)
    ids = table["sample_id"].to_numpy()
    scale = float(np.median(distances[:, -1])) or 1.0
    out_cluster, out_likelihood = [], []
    for dist, nbr in zip(distances, neighbours):
        # Distance-weighted vote; an exact duplicate of a training sample decides alone.
        weight = 1.0 / (dist + 1e-9 * scale)
        votes: dict[int, float] = {}
        for c, w in zip(cluster[nbr], weight):
            votes[int(c)] = votes.get(int(c), 0.0) + float(w)
        best = max(votes, key=lambda c: (votes[c], -min(d for d, cc in zip(dist, cluster[nbr]) if cc == c)))
        members = nbr[cluster[nbr] == best]
        out_cluster.append(best)
        out_likelihood.append(float(likelihood[members[0]]))
    result = pd.DataFrame({
        "sample_id": list(new_ids) if new_ids is not None else [str(i) for i in range(new.shape[0])],
        "nearest_id": ids[neighbours[:, 0]],
        "nn_distance": distances[:, 0],
        "novel": distances[:, 0] > threshold,
        "cluster_id": np.asarray(out_cluster, dtype=np.int64),
        "likelihood": np.asarray(out_likelihood),
    })
    coords = _coordinates(bank, train, new) if coordinates else None
    for axis, name in enumerate("xyz"):
        result[name] = coords[:, axis].astype(np.float64) if coords is not None and coords.shape[1] > axis else np.nan
    result.attrs["novelty_threshold"] = threshold
    return result


def score(bank_folder, source, out=None, *, k: int = 5, novelty_quantile: float = 0.99, eta: float = 1.0, gamma: float = 5.0,
          batch_size: int | None = None, workers=None, device: str = "cpu", progress: bool = True, dataset_options: dict | None = None,
          model: str | None = None) -> pd.DataFrame:
    """Embed ``source`` with the bank's own model and place every image in the bank.

    The new images' embeddings go into the bank folder's store (so scoring again is
    cheap); images that cannot be used are listed in ``score_errors.csv`` there. ``model``, if given, must be the bank's model: a mismatch is refused. Returns
    the table also written to ``out`` (Parquet) when given, with ``weight`` added.
    """
    from .embedding import Preprocess, create_embedding
    from .pipeline import embed_source

    bank_folder = Path(bank_folder)
    bank = LikelihoodBank.load(bank_folder)
    info = bank.meta.get("model") or {}
    if not info.get("id"):
        raise ValueError(f"{bank_folder / 'bank.json'} records no embedding model; only banks made by analyze can score images")
    if model is not None and model != info.get("model"):
        raise ValueError(f"the bank was embedded with {info.get('model')!r}; scoring with {model!r} would compare different spaces")
    preprocess = info.get("preprocess", {})
    stored = Preprocess(**{k_: (tuple(v) if isinstance(v, list) else v) for k_, v in preprocess.items()})
    rebuilt = create_embedding(info["model"], preprocess=stored)
    if rebuilt.model_id != info["id"]:
        raise ValueError(f"this datasetequity builds model id {rebuilt.model_id!r} for the bank's settings, but the bank has {info['id']!r}")
    train = bank_embeddings(bank, bank_folder)
    samples, new, result = embed_source(
        source, bank_folder, model=info["model"], device=device, batch_size=batch_size, workers=workers,
        progress=progress, dataset_options=dataset_options, view_combine=info.get("view_combine", "mean"),
        errors_file="score_errors.csv", model_options={"preprocess": stored},
    )
    if not samples:
        raise ValueError(f"no new image could be embedded; see {bank_folder / 'score_errors.csv'}")
    table = place_embeddings(bank, train, new, k=k, novelty_quantile=novelty_quantile, new_ids=[s.sample_id for s in samples])
    table.insert(1, "path", [s.relpath for s in samples])
    table["weight"] = generalized_focal_weight(table["likelihood"].to_numpy(), eta=eta, gamma=gamma)
    if out is not None:
        from ._io import atomic_path

        with atomic_path(out) as tmp:
            table.to_parquet(tmp, index=False)
    return table


def knn_agreement(embeddings, labels, k: int = 10) -> dict:
    """How well embedding neighbourhoods agree with a metadata column.

    Returns the mean share of each sample's k nearest neighbours that share its label,
    the share expected by chance (sum of squared label shares), and their ratio ("lift").
    A backend whose neighbourhoods follow time of day or weather finds those rare
    appearances; compare backends on the same bank metadata.
    """
    from sklearn.neighbors import NearestNeighbors

    X = check_embeddings(embeddings)
    labels = pd.Series(labels).astype("string").fillna("<missing>").to_numpy()
    if len(labels) != X.shape[0]:
        raise ValueError(f"Expected {X.shape[0]} labels, got {len(labels)}")
    k = max(1, min(int(k), X.shape[0] - 1))
    _, neighbours = NearestNeighbors(n_neighbors=k + 1).fit(X).kneighbors(X)
    agreement = float(np.mean(labels[neighbours[:, 1:]] == labels[:, None]))
    _, counts = np.unique(labels, return_counts=True)
    chance = float(np.sum((counts / counts.sum()) ** 2))
    return {"k": k, "agreement": agreement, "chance": chance, "lift": agreement / chance if chance else float("nan")}
