"""t-SNE to 2 or 3 dimensions with PCA initialisation (the paper's setting).

openTSNE's Barnes-Hut gradient is the default: it supports 3-D (its FFT method does not,
and its ``"auto"`` choice switches to FFT at 10k points and then fails in 3-D, so we
pass ``"bh"`` explicitly for 3-D). scikit-learn's TSNE is kept as a reference method.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["TSNE_BACKENDS", "default_perplexity", "tsne"]

TSNE_BACKENDS = ("opentsne", "sklearn")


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
) -> tuple[np.ndarray, dict]:
    """Embed ``points`` with t-SNE; return the coordinates and the parameters used."""
    if backend not in TSNE_BACKENDS:
        raise ValueError(f"t-SNE backend must be one of {TSNE_BACKENDS}, got {backend!r}")
    n = points.shape[0]
    n_jobs = n_jobs or os.cpu_count() or 1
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
