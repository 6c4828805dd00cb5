"""t-SNE to 2 or 3 dimensions with PCA initialisation (the paper's setting).

openTSNE's Barnes-Hut gradient is the default: it supports 3-D (its FFT method does not,
and its ``"auto"`` choice switches to FFT at 10k points and then fails in 3-D, so we
pass ``"bh"`` explicitly for 3-D). ``"fft"`` is our PyTorch FFT-interpolation gradient
(:mod:`.tsne_fft`, CPU or GPU); scikit-learn's TSNE is kept as a reference method.

Above ``max_samples`` points, t-SNE runs on a seeded random subset of that size (the
landmarks) and every other point is placed at the coordinate-wise median of its 5
nearest landmarks' coordinates (neighbours found in the input space). Cluster sizes,
and so likelihoods, are then counted over all points. The median keeps a point that
sits between two groups inside the majority group instead of on a bridge between them.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["DEFAULT_MAX_SAMPLES", "TSNE_BACKENDS", "default_perplexity", "place_by_landmarks", "tsne"]

TSNE_BACKENDS = ("opentsne", "fft", "sklearn")
# benchmarks/tsne_scaling.py, planted clusters at 20k: 5,000 landmarks found them better than
# t-SNE on every point (ARI 0.83 vs 0.55, rarest clusters' likelihood error 0.006 vs 0.033) in a
# seventh of the time; 10,000 and 20,000 landmarks over-fragmented more. 2,500 was as good and
# faster still on these blobs; the default keeps twice that as a margin for finer groups than
# planted blobs have (a choice, not a measurement). Below it, every point is embedded (the paper).
DEFAULT_MAX_SAMPLES = 5000
PLACEMENT_NEIGHBOURS = 5


def default_perplexity(n_samples: int, perplexity: float = 30.0) -> float:
    """Perplexity capped so that every point has ``3 * perplexity`` neighbours to use."""
    return float(max(1.0, min(perplexity, (n_samples - 1) / 3.0)))


def tsne(
    points: np.ndarray,
    n_components: int = 3,
    *,
    perplexity: float = 30.0,
    seed: int = 0,
    n_jobs: int | None = None,
    backend: str = "opentsne",
    n_iter: int = 750,
    max_samples: int | None = DEFAULT_MAX_SAMPLES,
) -> tuple[np.ndarray, dict]:
    """Embed ``points`` with t-SNE; return the coordinates and the parameters used.

    ``max_samples``: above this many points, embed a seeded random subset and place the
    rest by :func:`place_by_landmarks`; ``None`` or 0 embeds every point.
    """
    if backend not in TSNE_BACKENDS:
        raise ValueError(f"t-SNE backend must be one of {TSNE_BACKENDS}, got {backend!r}")
    n = points.shape[0]
    n_jobs = n_jobs or os.cpu_count() or 1
    if max_samples and n > max_samples:
        if max_samples < 4 * PLACEMENT_NEIGHBOURS:
            raise ValueError(f"max_samples must be 0 (off) or at least {4 * PLACEMENT_NEIGHBOURS}, got {max_samples!r}")
        landmarks = np.sort(np.random.default_rng(seed).choice(n, size=max_samples, replace=False))
        landmark_coords, used = tsne(points[landmarks], n_components, perplexity=perplexity, seed=seed,
                                     n_jobs=n_jobs, backend=backend, n_iter=n_iter, max_samples=None)
        coords = place_by_landmarks(points, landmarks, landmark_coords, n_jobs=n_jobs)
        used.update({"tsne_landmarks": int(max_samples), "placement": f"median of {PLACEMENT_NEIGHBOURS} nearest landmarks"})
        return coords, used
    used = {
        "tsne_backend": backend,
        "perplexity": default_perplexity(n, perplexity),
        "n_components": n_components,
        "initialization": "pca",
        "n_iter": n_iter,
    }
    if n < 4:
        # t-SNE needs neighbours; with so few points their PCA coordinates say as much.
        coords = np.zeros((n, n_components), dtype=np.float32)
        k = min(n_components, points.shape[1])
        coords[:, :k] = points[:, :k]
        used["skipped"] = f"only {n} samples"
        return coords, used
    if backend == "opentsne":
        import openTSNE

        gradient = "bh" if n_components > 2 else "auto"
        used["negative_gradient_method"] = gradient
        result = openTSNE.TSNE(
            n_components=n_components,
            perplexity=used["perplexity"],
            initialization="pca",
            negative_gradient_method=gradient,
            n_iter=n_iter,
            n_jobs=n_jobs,
            random_state=seed,
            verbose=False,
        ).fit(np.ascontiguousarray(points, dtype=np.float64))
        return np.asarray(result, dtype=np.float32), used
    if backend == "fft":
        from .tsne_fft import fft_tsne

        coords, info = fft_tsne(points, n_components, perplexity=used["perplexity"], seed=seed, n_jobs=n_jobs, n_iter=n_iter)
        used.update({"kl_divergence": info["kl_divergence"], "device": info["device"], "max_grid_side": info["max_grid_side"]})
        return coords, used
    from sklearn.manifold import TSNE

    result = TSNE(
        n_components=n_components,
        perplexity=used["perplexity"],
        init="pca",
        random_state=seed,
        n_jobs=n_jobs,
        max_iter=max(n_iter + 250, 250),
    ).fit_transform(points)
    return np.asarray(result, dtype=np.float32), used


def place_by_landmarks(points: np.ndarray, landmarks: np.ndarray, landmark_coords: np.ndarray, *,
                       k: int = PLACEMENT_NEIGHBOURS, n_jobs: int | None = None) -> np.ndarray:
    """Coordinates for every point: landmarks keep theirs, the others get the coordinate-wise
    median of their ``k`` nearest landmarks' coordinates (neighbours in ``points``' space).
    """
    from sklearn.neighbors import NearestNeighbors

    n = points.shape[0]
    coords = np.empty((n, landmark_coords.shape[1]), dtype=np.float32)
    coords[landmarks] = landmark_coords
    others = np.setdiff1d(np.arange(n), landmarks, assume_unique=True)
    index = NearestNeighbors(n_neighbors=min(k, len(landmarks)), n_jobs=n_jobs).fit(points[landmarks])
    for start in range(0, len(others), 65536):
        chunk = others[start:start + 65536]
        _, nearest = index.kneighbors(points[chunk])
        coords[chunk] = np.median(landmark_coords[nearest], axis=1)
    return coords
