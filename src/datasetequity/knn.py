"""All-k-nearest-neighbours in the PCA space, for the density likelihoods.

``faiss`` (``pip install 'datasetequity[density]'``) when installed: its flat index is exact
and a BLAS brute force; above ``APPROXIMATE_ABOVE`` samples its HNSW graph, approximate, with
the recall measured in ``benchmarks/results/knn_backends.md``. Without faiss, scikit-learn's
exact search. The backend used is recorded in the bank's parameters.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KNN_BACKENDS", "APPROXIMATE_ABOVE", "drop_own", "knn"]

KNN_BACKENDS = ("auto", "faiss", "faiss-hnsw", "sklearn")
# Exact brute force costs N^2 * d: at 200,000 x 50 about 2e12 flops, still seconds with BLAS.
APPROXIMATE_ABOVE = 250_000


def _faiss_available() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(backend: str, n: int) -> str:
    if backend not in KNN_BACKENDS:
        raise ValueError(f"knn backend must be one of {KNN_BACKENDS}, got {backend!r}")
    if backend == "auto":
        if not _faiss_available():
            return "sklearn"
        return "faiss-hnsw" if n > APPROXIMATE_ABOVE else "faiss"
    if backend.startswith("faiss") and not _faiss_available():
        from ._optional import require

        require("faiss", "density")
    return backend


def knn(points: np.ndarray, k: int, *, backend: str = "auto", queries: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Distances and indices of each query's ``k`` nearest points, nearest first.

    Without ``queries`` the points query themselves and each point's own entry is left out
    (an exact duplicate still counts as a neighbour at distance 0). Returns
    ``(distances (m, k) float32 Euclidean, indices (m, k) int64, backend used)``.
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    n = points.shape[0]
    self_query = queries is None
    queries = points if self_query else np.ascontiguousarray(queries, dtype=np.float32)
    wanted = min(k + (1 if self_query else 0), n)
    used = resolve_backend(backend, n)
    if used == "sklearn":
        from sklearn.neighbors import NearestNeighbors

        _, indices = NearestNeighbors(n_neighbors=wanted).fit(points).kneighbors(queries)
    else:
        import faiss

        if used == "faiss":
            index = faiss.IndexFlatL2(points.shape[1])
        else:
            index = faiss.IndexHNSWFlat(points.shape[1], 32)
            index.hnsw.efConstruction = 80
            index.hnsw.efSearch = max(64, 2 * wanted)
        index.add(points)
        _, indices = index.search(queries, wanted)
    # Both searches compute |q|^2 + |p|^2 - 2 q.p: for equal rows that leaves round-off of about
    # 1e-7 |q|^2, not 0, and copies of one image got unequal likelihoods. The found neighbours'
    # distances are recomputed from the differences, and each row re-sorted.
    distances, indices = _exact_distances(queries, points, np.asarray(indices, np.int64))
    if self_query:
        distances, indices = drop_own(distances, indices, np.arange(len(queries)))
    return distances, indices, used


def _exact_distances(queries: np.ndarray, points: np.ndarray, indices: np.ndarray, rows: int = 128):
    """Euclidean distances from each query to its found neighbours, from the differences
    (exactly 0 for equal rows), each row re-sorted nearest first. In blocks of ``rows`` queries:
    blocks of 1,024 made temporaries of tens of MB, and on a VM slow to fault in fresh pages the
    first pass over 5,000 samples took 4.2 s instead of 0.45 s (the same values to the bit)."""
    distances = np.empty(indices.shape, np.float32)
    for start in range(0, len(indices), rows):
        block = indices[start:start + rows]
        found = np.where(block >= 0, block, 0)  # -1: fewer neighbours than asked (approximate search)
        difference = points[found] - queries[start:start + rows, None, :]
        distances[start:start + rows] = np.where(block >= 0, np.sqrt(np.einsum("ijk,ijk->ij", difference, difference)), np.inf)
    order = np.argsort(distances, axis=1, kind="stable")
    return np.take_along_axis(distances, order, axis=1), np.take_along_axis(indices, order, axis=1)


def drop_own(distances: np.ndarray, indices: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leave each query's own entry out of its neighbours (``own[i]`` is query i's index among
    the points, -1 for none). It is not always first when it has exact duplicates; where it was
    not found (approximate search, or no own entry) the farthest neighbour is dropped instead,
    so every row keeps one column fewer."""
    is_own = indices == np.asarray(own)[:, None]
    keep = ~is_own
    keep[is_own.sum(axis=1) == 0, -1] = False
    rows, columns = indices.shape
    return distances[keep].reshape(rows, columns - 1), indices[keep].reshape(rows, columns - 1)
