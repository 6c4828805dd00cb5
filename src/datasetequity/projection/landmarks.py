"""t-SNE on landmarks: for large inputs, embed a seeded subset and place the rest.

Above ``max_samples`` points, t-SNE runs on a seeded random subset of that size (the
landmarks) and every other point is placed at the coordinate-wise median of its 5
nearest landmarks' coordinates (neighbours found in the input space). The pipeline then
clusters the landmarks alone and gives every other point the majority label of those 5
landmarks (:meth:`LandmarkLayout.spread_labels`); cluster sizes, and so likelihoods, are
counted over all points. The median keeps a point that sits between two groups inside the
majority group instead of on a bridge between them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tsne import tsne

__all__ = ["DEFAULT_MAX_SAMPLES", "PLACEMENT_NEIGHBOURS", "LandmarkLayout", "landmark_tsne", "nearest_landmarks"]

# benchmarks/tsne_scaling.py (planted clusters, 10k-200k): 5,000 landmarks found the clusters
# better than every point and kept a 200k bank near a minute. benchmarks/tsne_real_photos.py
# (8,000 real crops): every point was better (ARI 0.95 against a median 0.86 over 2 seeds, one
# seed 0.76) at twice the time; 2,500 landmarks 0.80. A speed/quality trade; 0 embeds all.
DEFAULT_MAX_SAMPLES = 5000
# When the chosen likelihood needs no clusters (density, multiscale) t-SNE only draws the picture
# (and fills the cluster column): on 5,000 planted points the fit took 17.5 s with 1,000
# landmarks, 39 s with 2,000 and 125-214 s with every point (benchmarks/results/bank_speed.md).
PICTURE_MAX_SAMPLES = 1000
PLACEMENT_NEIGHBOURS = 5


def check_max_samples(max_samples) -> int:
    """``max_samples`` as an int: 0 (off) or at least 4 x the placement neighbours."""
    if max_samples is None:
        return 0
    if isinstance(max_samples, bool) or not isinstance(max_samples, (int, np.integer)) or max_samples < 0:
        raise ValueError(f"tsne_max_samples must be an integer >= 0 (0: embed every point), got {max_samples!r}")
    if 0 < max_samples < 4 * PLACEMENT_NEIGHBOURS:
        raise ValueError(f"tsne_max_samples must be 0 (off) or at least {4 * PLACEMENT_NEIGHBOURS}, got {max_samples!r}")
    return int(max_samples)


def landmark_tsne(points: np.ndarray, n_components: int, max_samples: int, *, seed: int = 0, n_jobs: int | None = None,
                  **tsne_options) -> tuple[np.ndarray, dict, "LandmarkLayout"]:
    """t-SNE on ``max_samples`` seeded landmarks; every other point at the median of its
    nearest landmarks' coordinates. Returns coordinates, parameters and the layout."""
    max_samples = check_max_samples(max_samples)
    n = points.shape[0]
    if not 0 < max_samples < n:
        raise ValueError(f"landmark t-SNE needs 0 < max_samples < n_samples, got {max_samples} for {n} samples")
    landmarks = np.sort(np.random.default_rng(seed).choice(n, size=max_samples, replace=False))
    landmark_coords, used = tsne(points[landmarks], n_components, seed=seed, n_jobs=n_jobs, **tsne_options)
    layout = nearest_landmarks(points, landmarks, n_jobs=n_jobs)
    used.update({"tsne_landmarks": int(max_samples), "placement": f"median of {PLACEMENT_NEIGHBOURS} nearest landmarks"})
    return layout.place(landmark_coords), used, layout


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
