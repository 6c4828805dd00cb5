"""Named sets of defaults: ``tuned`` (chosen by the benchmarks, the defaults) and ``paper`` (the paper's).

A preset only changes defaults: an option given explicitly (a flag, a config key, a keyword
argument) wins over it. On the command line: ``--defaults NAME``. ``docs/method.md#defaults`` gives the evidence for each value.
"""

from __future__ import annotations

from .weights import DEFAULT_ETA, DEFAULT_GAMMA, PAPER_ETA, PAPER_GAMMA

__all__ = ["PRESETS", "preset_options"]

PRESETS: dict[str, dict] = {
    # calibrated on normalised embeddings: the smallest worst gap to the best peer over eight
    # rare kinds at three shares (benchmarks/results/screen.md, peers.md); eta 0.1, gamma 8: the
    # training bar met on 4 of 5 tasks on that likelihood, gamma 2 on 2 of 5
    # (benchmarks/results/weight_strength_gfl.md).
    "tuned": {"likelihood": "calibrated", "normalize_embeddings": True, "eta": DEFAULT_ETA, "gamma": DEFAULT_GAMMA},
    # DatasetEquity (ICCV 2023 workshop): PCA -> 3-D t-SNE -> DBSCAN, L = |C_i| / max |C|,
    # GFL eta 1, gamma 5; the authors' code puts all noise in one cluster.
    "paper": {"likelihood": "cluster", "projection": "tsne3d", "cluster": "dbscan", "noise_policy": "group", "normalize_embeddings": False,
              "eta": PAPER_ETA, "gamma": PAPER_GAMMA},
}


def preset_options(name: str) -> dict:
    """The options of preset ``name`` (a copy), or a ValueError listing the presets."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {name!r}")
    return dict(PRESETS[name])
