"""t-SNE in 1-3 dimensions with the FFT-accelerated interpolation gradient, in PyTorch.

The repulsive half of the t-SNE gradient needs, for every point ``i``, sums over all
points ``j`` of the kernel ``K(y_i, y_j) = (1 + |y_i - y_j|^2)^-2`` times the charges
``1``, ``y_j`` and ``|y_j|^2`` (the normalisation ``Z = sum K^(1/2)`` follows from the
same sums, since ``(1 + d^2) K = K^(1/2)``). FIt-SNE (Linderman et al., 2019) computes
them by polynomial interpolation on an equispaced grid: each point spreads its charges
onto the ``p`` Lagrange nodes of its grid interval in every dimension, the grid is
convolved with the kernel by FFT (between equispaced nodes the kernel is a Toeplitz
matrix), and the potentials are interpolated back with the same weights. FIt-SNE and
openTSNE implement this in 1-2 dimensions; written here for any dimension, so 3-D
costs ``O(N p^3 + G^3 log G)`` per iteration for a grid of ``G`` nodes per side, in
PyTorch, so that the same code runs on a GPU.

The affinities (perplexity-calibrated, kNN-sparse, symmetrised) and the PCA
initialisation come from openTSNE, and the optimiser repeats openTSNE's (momentum, gains,
step clipping, early exaggeration, ``learning_rate = N / exaggeration``), so that with the
same affinities and start this method and openTSNE's Barnes-Hut differ only in how the
repulsive forces are approximated.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

__all__ = ["FFT_GRID_DEFAULTS", "fft_tsne", "repulsive_forces", "exact_repulsive_forces"]

# Interval width 1 (in embedding units) with 3 nodes per interval is FIt-SNE's default in
# 2-D. A 3-D grid grows with the cube of the embedding's extent; widening the intervals
# instead loses the accuracy that keeps the optimisation stable (measured: at 3 units per
# interval Z collapses and the points fly apart), so past ``max_intervals`` (by default
# 64 in 3-D, 512 in 2-D, 4096 in 1-D: grids of about the same size) it refuses.
FFT_GRID_DEFAULTS = {"interval": 1.0, "n_nodes": 3, "min_intervals": 10, "max_intervals": None}
_MAX_INTERVALS_BY_DIMS = {1: 4096, 2: 512, 3: 64}


def _smooth_size(n: int) -> int:
    """Smallest integer >= n whose only prime factors are 2, 3 and 5 (fast FFT sizes)."""
    while True:
        m = n
        for f in (2, 3, 5):
            while m % f == 0:
                m //= f
        if m == 1:
            return n
        n += 1


def _grid(y, interval: float, n_nodes: int, min_intervals: int, max_intervals: int | None):
    """The cubic grid over ``y``: lower corner, interval width, intervals per side."""
    lo = float(y.min())
    width = max(float(y.max()) - lo, 1e-6) * (1 + 1e-6)
    n_intervals = max(min_intervals, math.ceil(width / interval))
    max_intervals = max_intervals or _MAX_INTERVALS_BY_DIMS[y.shape[1]]
    if n_intervals > max_intervals:
        raise RuntimeError(
            f"t-SNE (fft): the embedding spans {width:.1f} units, which needs {n_intervals} grid intervals per side "
            f"(> max_intervals={max_intervals}; the 3-D grid costs their cube). Use the Barnes-Hut backend "
            "(--tsne-backend opentsne) for data that spreads this far.")
    n_intervals = _smooth_size(n_intervals)
    return lo, width / n_intervals, n_intervals


def _lagrange_weights(y, lo: float, box: float, n_intervals: int, n_nodes: int):
    """Per point and dimension: the grid nodes of its interval and their Lagrange weights.

    Returns node indices (long, shape ``(n, dims, n_nodes)``) and weights of ``y``'s dtype.
    """
    import torch

    scaled = (y - lo) / box
    interval = scaled.floor().clamp_(0, n_intervals - 1)
    t = scaled - interval
    nodes = (torch.arange(n_nodes, device=y.device, dtype=y.dtype) + 0.5) / n_nodes
    weights = torch.ones(y.shape + (n_nodes,), device=y.device, dtype=y.dtype)
    for k in range(n_nodes):
        for m in range(n_nodes):
            if m != k:
                weights[..., k] *= (t - nodes[m]) / (nodes[k] - nodes[m])
    index = interval.long().unsqueeze(-1) * n_nodes + torch.arange(n_nodes, device=y.device)
    return index, weights


def _tensor_product(index, weights, side: int):
    """Flat grid indices and weights of the ``n_nodes**dims`` nodes around each point."""
    n, dims, n_nodes = index.shape
    flat = index[:, 0]
    weight = weights[:, 0]
    for d in range(1, dims):
        flat = (flat.unsqueeze(-1) * side + index[:, d].unsqueeze(1)).reshape(n, -1)
        weight = (weight.unsqueeze(-1) * weights[:, d].unsqueeze(1)).reshape(n, -1)
    return flat, weight


def _kernel_spectrum(side: int, spacing: float, dims: int, device, dtype):
    """FFT of (1 + r^2)^-2 sampled at the node offsets, laid out circularly in 2*side."""
    import torch

    offsets = torch.arange(2 * side, device=device, dtype=dtype)
    offsets = torch.where(offsets < side, offsets, offsets - 2 * side) * spacing
    r2 = torch.zeros((2 * side,) * dims, device=device, dtype=dtype)
    for d in range(dims):
        r2 = r2 + (offsets**2).reshape((1,) * d + (-1,) + (1,) * (dims - d - 1))
    return torch.fft.rfftn((1 + r2) ** -2, dim=tuple(range(dims)))


def repulsive_forces(y, *, interval: float = FFT_GRID_DEFAULTS["interval"], n_nodes: int = FFT_GRID_DEFAULTS["n_nodes"],
                     min_intervals: int = FFT_GRID_DEFAULTS["min_intervals"],
                     max_intervals: int | None = FFT_GRID_DEFAULTS["max_intervals"]):
    """Interpolated repulsive t-SNE forces ``sum_j q_ij^2 Z (y_i - y_j)`` and ``Z``.

    ``y`` is a float tensor of shape ``(n, dims)``; returns ``(forces, Z, grid_side)``
    where ``Z = sum_{i != j} (1 + |y_i - y_j|^2)^-1`` and ``grid_side`` is the number of
    nodes per grid side used.
    """
    import torch

    n, dims = y.shape
    y = y - (y.amax(0) + y.amin(0)) / 2  # centred: the |y|^2 charges then cancel less
    lo, box, n_intervals = _grid(y, interval, n_nodes, min_intervals, max_intervals)
    side = n_intervals * n_nodes
    index, weights = _lagrange_weights(y, lo, box, n_intervals, n_nodes)
    flat, weight = _tensor_product(index, weights, side)
    sq = (y * y).sum(1, keepdim=True)
    charges = torch.cat([torch.ones_like(sq), y, sq], dim=1)  # (n, dims + 2)
    channels = charges.shape[1]
    grid = torch.zeros((side**dims, channels), device=y.device, dtype=y.dtype)
    grid.index_add_(0, flat.reshape(-1), (weight.unsqueeze(-1) * charges.unsqueeze(1)).reshape(-1, channels))
    grid = grid.T.reshape((channels,) + (side,) * dims)
    spectrum = torch.fft.rfftn(grid, s=(2 * side,) * dims, dim=tuple(range(1, dims + 1)))
    spectrum *= _kernel_spectrum(side, box / n_nodes, dims, y.device, y.dtype)
    potential = torch.fft.irfftn(spectrum, s=(2 * side,) * dims, dim=tuple(range(1, dims + 1)))
    potential = potential[(slice(None),) + (slice(0, side),) * dims].reshape(channels, -1).T
    phi = (potential[flat] * weight.unsqueeze(-1)).sum(1)  # (n, channels)
    phi0, phi_y, phi_sq = phi[:, :1], phi[:, 1:1 + dims], phi[:, -1:]
    z = ((1 + sq) * phi0 - 2 * (y * phi_y).sum(1, keepdim=True) + phi_sq).sum() - n
    z = z.clamp_min(torch.finfo(y.dtype).tiny)
    return (y * phi0 - phi_y) / z, z, side


def exact_repulsive_forces(y, chunk: int = 2048):
    """The same forces and ``Z`` by direct summation, ``O(n^2)``: the tests' reference."""
    import torch

    forces = torch.zeros_like(y)
    z = torch.zeros((), dtype=y.dtype, device=y.device)
    for start in range(0, y.shape[0], chunk):
        diff = y[start:start + chunk, None, :] - y[None, :, :]
        k1 = 1 / (1 + (diff * diff).sum(-1))
        z = z + k1.sum()
        forces[start:start + chunk] = ((k1 * k1).unsqueeze(-1) * diff).sum(1)
    z = z - y.shape[0]
    return forces / z, z


def _attractive_forces(y, rows, cols, p):
    """``sum_j p_ij (y_i - y_j) / (1 + |y_i - y_j|^2)`` over the sparse affinities."""
    diff = y[rows] - y[cols]
    w = p / (1 + (diff * diff).sum(1))
    out = y.new_zeros(y.shape)
    out.index_add_(0, rows, w.unsqueeze(1) * diff)
    return out


def _kl_divergence(y, rows, cols, p, z) -> float:
    """KL(P || Q) with Q the Student-t similarities of ``y`` normalised by ``z``."""
    diff = y[rows] - y[cols]
    d2 = (diff * diff).sum(1)
    keep = p > 0
    return float((p[keep] * (p[keep].log() + d2[keep].log1p())).sum() + math.log(float(z)) * float(p.sum()))


def fft_tsne(
    points: np.ndarray,
    n_components: int = 3,
    *,
    perplexity: float = 30.0,
    seed: int = 0,
    n_jobs: int | None = None,
    n_iter: int = 750,
    early_exaggeration_iter: int = 250,
    early_exaggeration: float = 12.0,
    momentum: float = 0.8,
    max_step_norm: float = 5.0,
    min_gain: float = 0.01,
    device: str | None = None,
    affinities=None,
    initialization: np.ndarray | None = None,
    progress: bool = False,
    **grid,
) -> tuple[np.ndarray, dict]:
    """t-SNE of ``points`` with interpolated (FFT) repulsive forces; see the module docstring.

    Parameters
    ----------
    points : ndarray of shape (n_samples, n_features)
    n_components : {1, 2, 3}, default=3
    perplexity : float, default=30.0
    seed : int, default=0
        Seeds the kNN index of the affinities and the PCA initialisation's jitter.
    n_jobs : int, optional
        Threads (affinities and, on CPU, PyTorch); all cores by default.
    n_iter, early_exaggeration_iter, early_exaggeration, momentum, max_step_norm, min_gain
        openTSNE's optimiser settings and defaults (``n_iter`` counts the iterations after
        early exaggeration, as openTSNE's does).
    device : str, optional
        PyTorch device; ``"cuda"`` when one is available, else ``"cpu"``.
    affinities : scipy sparse matrix, optional
        Precomputed symmetric affinities summing to 1 (openTSNE's ``P``).
    initialization : ndarray of shape (n_samples, n_components), optional
        Defaults to openTSNE's PCA initialisation (first component's std 1e-4).
    progress : bool, default=False
        Show a tqdm bar over the iterations.
    **grid
        ``interval``, ``n_nodes``, ``min_intervals``, ``max_intervals`` (see
        ``FFT_GRID_DEFAULTS``).

    Returns
    -------
    coords : ndarray of float32, shape (n_samples, n_components)
    info : dict
        ``kl_divergence``, ``max_grid_side``, ``device``, seconds for ``affinity_s`` and
        ``optimize_s``.
    """
    import openTSNE
    import torch

    unknown = set(grid) - set(FFT_GRID_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown grid settings {sorted(unknown)}; expected some of {sorted(FFT_GRID_DEFAULTS)}")
    if n_components not in (1, 2, 3):
        raise ValueError(f"n_components must be 1, 2 or 3 for the FFT gradient, got {n_components!r}")
    grid = {**FFT_GRID_DEFAULTS, **grid}
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = points.shape[0]
    n_jobs = n_jobs or os.cpu_count() or 1
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    started = time.perf_counter()
    if affinities is None:
        affinities = openTSNE.affinity.PerplexityBasedNN(
            points, perplexity=perplexity, n_jobs=n_jobs, random_state=seed, verbose=False).P
    if initialization is None:
        initialization = openTSNE.initialization.pca(points, n_components=n_components, random_state=seed)
    affinity_s = time.perf_counter() - started
    coo = affinities.tocoo()
    previous_threads = torch.get_num_threads()
    if device == "cpu":
        torch.set_num_threads(n_jobs)
    try:
        with torch.no_grad():
            dtype = torch.float32
            rows = torch.as_tensor(coo.row, dtype=torch.long, device=device)
            cols = torch.as_tensor(coo.col, dtype=torch.long, device=device)
            p = torch.as_tensor(coo.data, dtype=dtype, device=device)
            y = torch.as_tensor(np.asarray(initialization), dtype=dtype, device=device).clone()
            update, gains = torch.zeros_like(y), torch.ones_like(y)
            phases = [(early_exaggeration_iter, early_exaggeration), (n_iter, 1.0)]
            bar = None
            if progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=early_exaggeration_iter + n_iter, desc="t-SNE (fft)", unit="it")
            max_side = 0
            for steps, exaggeration in phases:
                learning_rate = n / exaggeration  # openTSNE's "auto"
                for _ in range(steps):
                    repulsion, z, side = repulsive_forces(y, **grid)
                    max_side = max(max_side, side)
                    gradient = exaggeration * _attractive_forces(y, rows, cols, p) - repulsion
                    flipped = torch.sign(update) != torch.sign(gradient)
                    gains = torch.where(flipped, gains + 0.2, gains * 0.8 + min_gain)
                    update = momentum * update - learning_rate * gains * gradient
                    norms = update.norm(dim=1, keepdim=True)
                    update = torch.where(norms > max_step_norm, update * (max_step_norm / norms), update)
                    y += update
                    if bar is not None:
                        bar.update()
            if bar is not None:
                bar.close()
            _, z, _ = repulsive_forces(y, **grid)
            kl = _kl_divergence(y, rows, cols, p, z)
            coords = y.cpu().numpy().astype(np.float32)
    finally:
        torch.set_num_threads(previous_threads)
    info = {"kl_divergence": kl, "max_grid_side": int(max_side), "device": str(device),
            "affinity_s": round(affinity_s, 3), "optimize_s": round(time.perf_counter() - started - affinity_s, 3),
            "fft_grid": grid}
    return coords, info
