"""t-SNE to 2 or 3 dimensions with PCA initialisation (the paper's setting).

openTSNE's Barnes-Hut gradient is the default: it supports 3-D (its FFT method does not,
and its ``"auto"`` choice switches to FFT at 10k points and then fails in 3-D, so we
pass ``"bh"`` explicitly for 3-D); scikit-learn's TSNE is kept as a reference method. (A PyTorch
FFT-interpolation backend was removed: slower than Barnes-Hut on a CPU in 3-D in every
measurement, docs/performance.md.)

t-SNE on a subset of landmarks, for large inputs, is :mod:`.landmarks`.

The output kernel's degrees of freedom default to scikit-learn's ``max(1, dims - 1)``
(2 in 3-D; openTSNE's own default is 1, the Cauchy kernel): see :func:`resolve_dof`.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["DEFAULT_THETA", "PICTURE_THETA", "TSNE_BACKENDS", "check_backend", "check_theta", "default_perplexity", "resolve_dof", "tsne"]

TSNE_BACKENDS = ("opentsne", "sklearn")
# Barnes-Hut's opening angle: openTSNE's and scikit-learn's default, kept wherever the
# t-SNE's clusters make the likelihood. When t-SNE only draws the picture the pipeline
# passes PICTURE_THETA: at 5,000 points (1,000 landmarks, 3 seeds) the default fit took 7.1 s
# instead of 9.0 s on planted clusters, with the same ARI (benchmarks/results/bank_speed.md,
# docs/performance.md).
DEFAULT_THETA = 0.5
PICTURE_THETA = 0.8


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
    theta: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Embed every one of ``points`` with t-SNE; return the coordinates and the parameters used.

    ``dof``: the output kernel's degrees of freedom, see :func:`resolve_dof`. ``theta``: the
    Barnes-Hut opening angle (openTSNE's ``theta``, scikit-learn's ``angle``), see
    :func:`check_theta`; None: 0.5, both libraries' default.
    """
    check_backend(backend)
    theta = check_theta(theta)
    return _tsne_every_point(points, n_components, perplexity, seed, n_jobs or os.cpu_count() or 1, backend, n_iter, dof, theta)


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`TSNE_BACKENDS`, else a ValueError that names it."""
    if backend == "fft":
        raise ValueError("the fft t-SNE backend was removed: it was slower than Barnes-Hut on a CPU in 3-D in every "
                         f"measurement (docs/performance.md); use one of {TSNE_BACKENDS}")
    if backend not in TSNE_BACKENDS:
        raise ValueError(f"t-SNE backend must be one of {TSNE_BACKENDS}, got {backend!r}")
    return backend


def check_theta(theta) -> float:
    """The Barnes-Hut opening angle to use: a number in (0, 1] (None: 0.5, openTSNE's and
    scikit-learn's default)."""
    if theta is None:
        return DEFAULT_THETA
    if isinstance(theta, bool) or not isinstance(theta, (int, float, np.integer, np.floating)) or not 0 < theta <= 1:
        raise ValueError(f"tsne_theta must be 'auto' or a number in (0, 1], got {theta!r}")
    return float(theta)


def _tsne_every_point(points, n_components, perplexity, seed, n_jobs, backend, n_iter, dof, theta) -> tuple[np.ndarray, dict]:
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
    if points.shape[1] < n_components:
        # Fewer features than output dimensions: PCA initialisation needs as many components as
        # t-SNE has dimensions; columns of zeros change no distance, so no affinity, and give the
        # missing initial coordinates 0.
        points = np.hstack([points, np.zeros((n, n_components - points.shape[1]), dtype=points.dtype)])
        used["padded_features"] = n_components
    if backend == "opentsne":
        import openTSNE

        gradient = "bh" if n_components > 2 else "auto"
        used["negative_gradient_method"] = gradient
        if gradient == "bh" or n < 10_000:  # openTSNE's "auto" takes Barnes-Hut below 10,000 points
            used["tsne_theta"] = theta
        result = openTSNE.TSNE(
            n_components=n_components,
            perplexity=used["perplexity"],
            initialization="pca",
            negative_gradient_method=gradient,
            n_iter=n_iter,
            n_jobs=n_jobs,
            random_state=seed,
            dof=dof,
            theta=theta,
            verbose=False,
        ).fit(np.ascontiguousarray(points, dtype=np.float64))
        return np.asarray(result, dtype=np.float32), used
    from sklearn.manifold import TSNE

    used["tsne_theta"] = theta

    result = TSNE(
        n_components=n_components,
        perplexity=used["perplexity"],
        init="pca",
        random_state=seed,
        n_jobs=n_jobs,
        angle=theta,
        max_iter=max(n_iter + 250, 250),
    ).fit_transform(points)
    return np.asarray(result, dtype=np.float32), used


def resolve_dof(dof: float | str, n_components: int, backend: str) -> float:
    """The Student-t kernel's degrees of freedom.

    ``"auto"``: ``max(1, n_components - 1)``, what scikit-learn's TSNE (the paper's
    implementation) always uses, so 2 in 3-D.
    """
    sklearn_dof = float(max(1, n_components - 1))
    if dof == "auto":
        return sklearn_dof
    try:
        value = float(dof)
    except (TypeError, ValueError):
        raise ValueError(f"dof must be 'auto' or a positive number, got {dof!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"dof must be 'auto' or a finite number > 0, got {dof!r}")
    if backend == "sklearn" and value != sklearn_dof:
        raise ValueError(f"scikit-learn's TSNE fixes dof at max(1, n_components - 1) = {sklearn_dof:g}, got {dof!r}")
    return value


