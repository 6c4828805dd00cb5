"""t-SNE to 2 or 3 dimensions with PCA initialisation (the paper's setting).

openTSNE's Barnes-Hut gradient is the default: it supports 3-D (its FFT method does not,
and its ``"auto"`` choice switches to FFT at 10k points and then fails in 3-D, so we
pass ``"bh"`` explicitly for 3-D). ``"fft"`` is our PyTorch FFT-interpolation gradient
(:mod:`.tsne_fft`, CPU or GPU); scikit-learn's TSNE is kept as a reference method.

Above ``max_samples`` points, t-SNE runs on a seeded random subset of that size (the
landmarks) and every other point is placed at the coordinate-wise median of its 5
nearest landmarks' coordinates (neighbours found in the input space). The pipeline then
clusters the landmarks alone and gives every other point the majority label of those 5
landmarks (:meth:`LandmarkLayout.spread_labels`); cluster sizes, and so likelihoods, are
counted over all points. The median keeps a point that sits between two groups inside the
majority group instead of on a bridge between them.

The output kernel's degrees of freedom default to scikit-learn's ``max(1, dims - 1)``
(2 in 3-D; openTSNE's own default is 1, the Cauchy kernel): see :func:`resolve_dof`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_MAX_SAMPLES", "TSNE_BACKENDS", "default_perplexity", "LandmarkLayout", "nearest_landmarks", "place_by_landmarks", "resolve_dof", "tsne"]

TSNE_BACKENDS = ("opentsne", "fft", "sklearn")
# benchmarks/tsne_scaling.py (planted clusters, 10k-200k): 5,000 landmarks found the clusters
# better than every point and kept a 200k bank near a minute. benchmarks/tsne_real_photos.py
# (8,000 real crops): every point was better (ARI 0.95 against a median 0.86 over 2 seeds, one
# seed 0.76) at twice the time; 2,500 landmarks 0.80. A speed/quality trade; 0 embeds all.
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
    dof: float | str = "auto",
    return_layout: bool = False,
) -> tuple:
    """Embed ``points`` with t-SNE; return the coordinates and the parameters used.

    ``max_samples``: above this many points, embed a seeded random subset and place the
    rest by :func:`place_by_landmarks`; ``None`` or 0 embeds every point.
    ``dof``: the output kernel's degrees of freedom, see :func:`resolve_dof`.
    ``return_layout``: also return the :class:`LandmarkLayout` (``None`` when every point
    was embedded), so that clustering can run on the landmarks and spread its labels.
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
                                     n_jobs=n_jobs, backend=backend, n_iter=n_iter, max_samples=None, dof=dof)
        layout = nearest_landmarks(points, landmarks, n_jobs=n_jobs)
        used.update({"tsne_landmarks": int(max_samples), "placement": f"median of {PLACEMENT_NEIGHBOURS} nearest landmarks"})
        return (layout.place(landmark_coords), used) + ((layout,) if return_layout else ())
    coords, used = _tsne_every_point(points, n_components, perplexity, seed, n_jobs, backend, n_iter, dof)
    return (coords, used) + ((None,) if return_layout else ())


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
    if not value > 0:
        raise ValueError(f"dof must be 'auto' or a positive number, got {dof!r}")
    if backend == "fft" and value != 1:
        raise ValueError(f"the fft backend supports dof 1 only (the Cauchy kernel), got {dof!r}")
    if backend == "sklearn" and value != sklearn_dof:
        raise ValueError(f"scikit-learn's TSNE fixes dof at max(1, n_components - 1) = {sklearn_dof:g}, got {dof!r}")
    return value


@dataclass(frozen=True)
class LandmarkLayout:
    """Which points were t-SNE landmarks, and each other point's nearest landmarks.

    Attributes
    ----------
    landmarks : ndarray of int
        Indices of the embedded points, sorted.
    others : ndarray of int
        Indices of every other point, sorted.
    nearest : ndarray of int, shape (len(others), k)
        For each of ``others``, positions in ``landmarks`` of its ``k`` nearest landmarks
        (in the input space), nearest first.
    """

    landmarks: np.ndarray
    others: np.ndarray
    nearest: np.ndarray

    @property
    def n_samples(self) -> int:
        return len(self.landmarks) + len(self.others)

    def place(self, landmark_coords: np.ndarray) -> np.ndarray:
        """Coordinates for every point: landmarks keep theirs, the others get the
        coordinate-wise median of their nearest landmarks' coordinates."""
        coords = np.empty((self.n_samples, landmark_coords.shape[1]), dtype=np.float32)
        coords[self.landmarks] = landmark_coords
        for start in range(0, len(self.others), 65536):
            rows = slice(start, start + 65536)
            coords[self.others[rows]] = np.median(landmark_coords[self.nearest[rows]], axis=1)
        return coords

    def spread_labels(self, landmark_labels: np.ndarray) -> np.ndarray:
        """Labels for every point: landmarks keep theirs, the others take the label most
        common among their nearest landmarks (a tie goes to the nearer landmark's label;
        -1, noise, is a label like any other)."""
        landmark_labels = np.asarray(landmark_labels)
        labels = np.empty(self.n_samples, dtype=landmark_labels.dtype)
        labels[self.landmarks] = landmark_labels
        votes = landmark_labels[self.nearest]
        counts = np.stack([(votes == votes[:, [j]]).sum(axis=1) for j in range(votes.shape[1])], axis=1)
        labels[self.others] = votes[np.arange(len(votes)), counts.argmax(axis=1)]
        return labels


def nearest_landmarks(points: np.ndarray, landmarks: np.ndarray, *, k: int = PLACEMENT_NEIGHBOURS,
                      n_jobs: int | None = None) -> LandmarkLayout:
    """Find every non-landmark point's ``k`` nearest landmarks in ``points``' space."""
    from sklearn.neighbors import NearestNeighbors

    landmarks = np.sort(np.asarray(landmarks))
    others = np.setdiff1d(np.arange(points.shape[0]), landmarks, assume_unique=True)
    k = min(k, len(landmarks))
    nearest = np.empty((len(others), k), dtype=np.int64)
    index = NearestNeighbors(n_neighbors=k, n_jobs=n_jobs).fit(points[landmarks])
    for start in range(0, len(others), 65536):
        chunk = others[start:start + 65536]
        nearest[start:start + len(chunk)] = index.kneighbors(points[chunk], return_distance=False)
    return LandmarkLayout(landmarks, others, nearest)


def place_by_landmarks(points: np.ndarray, landmarks: np.ndarray, landmark_coords: np.ndarray, *,
                       k: int = PLACEMENT_NEIGHBOURS, n_jobs: int | None = None) -> np.ndarray:
    """Coordinates for every point: landmarks keep theirs, the others get the coordinate-wise
    median of their ``k`` nearest landmarks' coordinates (neighbours in ``points``' space).
    """
    return nearest_landmarks(points, landmarks, k=k, n_jobs=n_jobs).place(landmark_coords)
