"""t-SNE to 2 or 3 dimensions with PCA initialisation (the paper's setting).

openTSNE's Barnes-Hut gradient is the default: it supports 3-D (its FFT method does not,
and its ``"auto"`` choice switches to FFT at 10k points and then fails in 3-D, so we
pass ``"bh"`` explicitly for 3-D). ``"fft"`` is our PyTorch FFT-interpolation gradient
(:mod:`.tsne_fft`, CPU or GPU); scikit-learn's TSNE is kept as a reference method.

t-SNE on a subset of landmarks, for large inputs, is :mod:`.landmarks`.

The output kernel's degrees of freedom default to scikit-learn's ``max(1, dims - 1)``
(2 in 3-D; openTSNE's own default is 1, the Cauchy kernel): see :func:`resolve_dof`.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["TSNE_BACKENDS", "default_perplexity", "resolve_dof", "tsne"]

TSNE_BACKENDS = ("opentsne", "fft", "sklearn")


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
    dof: float | str = "auto",
) -> tuple[np.ndarray, dict]:
    """Embed every one of ``points`` with t-SNE; return the coordinates and the parameters used.

    ``dof``: the output kernel's degrees of freedom, see :func:`resolve_dof`.
    """
    if backend not in TSNE_BACKENDS:
        raise ValueError(f"t-SNE backend must be one of {TSNE_BACKENDS}, got {backend!r}")
    return _tsne_every_point(points, n_components, perplexity, seed, n_jobs or os.cpu_count() or 1, backend, n_iter, dof)


def _tsne_every_point(points, n_components, perplexity, seed, n_jobs, backend, n_iter, dof) -> tuple[np.ndarray, dict]:
    n = points.shape[0]
    dof = resolve_dof(dof, n_components, backend)
    used = {
        "tsne_backend": backend,
        "perplexity": default_perplexity(n, perplexity),
        "n_components": n_components,
        "initialization": "pca",
        "n_iter": n_iter,
        "dof": dof,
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
            dof=dof,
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


def resolve_dof(dof: float | str, n_components: int, backend: str) -> float:
    """The Student-t kernel's degrees of freedom.

    ``"auto"``: ``max(1, n_components - 1)``, what scikit-learn's TSNE (the paper's
    implementation) always uses, so 2 in 3-D; 1 (the Cauchy kernel) for our FFT gradient,
    which interpolates that kernel only.
    """
    sklearn_dof = float(max(1, n_components - 1))
    if dof == "auto":
        return 1.0 if backend == "fft" else sklearn_dof
    try:
        value = float(dof)
    except (TypeError, ValueError):
        raise ValueError(f"dof must be 'auto' or a positive number, got {dof!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"dof must be 'auto' or a finite number > 0, got {dof!r}")
    if backend == "fft" and value != 1:
        raise ValueError(f"the fft backend supports dof 1 only (the Cauchy kernel), got {dof!r}")
    if backend == "sklearn" and value != sklearn_dof:
        raise ValueError(f"scikit-learn's TSNE fixes dof at max(1, n_components - 1) = {sklearn_dof:g}, got {dof!r}")
    return value


