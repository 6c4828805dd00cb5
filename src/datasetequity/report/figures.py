"""Static figures of a bank (matplotlib): the paper's kinds, as PNG and PDF."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .._optional import require
from ..bank import LikelihoodBank
from ._data import ReportLimits, report_data
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA

__all__ = ["write_figures"]


def _colours(clusters: np.ndarray):
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    return [(0.55, 0.55, 0.55, 0.7) if c < 0 else cmap(int(c) % 20) for c in clusters]


def _projection_figure(plt, data: dict):
    """The projected points coloured by cluster (3-D where the bank has z)."""
    points = data["scatter"]["points"]
    xyz = np.array([[p[0], p[1], p[2] if p[2] is not None else 0.0] for p in points])
    clusters = np.array([p[3] for p in points])
    if data["scatter"]["three_d"]:
        fig = plt.figure(figsize=(6.4, 5.2))
        ax = fig.add_subplot(projection="3d")
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=_colours(clusters), s=6, depthshade=False)
    else:
        fig, ax = plt.subplots(figsize=(6.4, 5.2))
        ax.scatter(xyz[:, 0], xyz[:, 1], c=_colours(clusters), s=6)
    ax.set_title(f"Projection coloured by cluster ({data['scatter']['shown']} of {data['scatter']['total']} samples; grey: noise)", fontsize=9)
    return fig


def _gallery_figure(plt, data: dict):
    """Rows of the rarest and largest clusters' thumbnails, each with its likelihood."""
    import base64

    from PIL import Image

    rows = [(g, "rarest") for g in data["galleries"]["rarest"]] + [(g, "largest") for g in data["galleries"]["largest"]]
    columns = max([len(g["images"]) for g, _ in rows] + [1])
    fig, axes = plt.subplots(max(len(rows), 1), columns, figsize=(1.5 * columns, 1.35 * max(len(rows), 1)), squeeze=False)
    for r, (group, kind) in enumerate(rows):
        for c in range(columns):
            ax = axes[r][c]
            ax.axis("off")
            if c < len(group["images"]) and group["images"][c]["src"]:
                raw = base64.b64decode(group["images"][c]["src"].split(",", 1)[1])
                ax.imshow(Image.open(io.BytesIO(raw)))
                ax.set_title(f"L={group['images'][c]['likelihood']:.3f}", fontsize=6)
        axes[r][0].text(-0.1, 0.5, f"{kind}\ncluster {group['cluster']}\nn={group['size']}", fontsize=6, ha="right", va="center",
                        transform=axes[r][0].transAxes)
    return fig


def write_figures(bank: LikelihoodBank, out, *, folder=None, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA,
                  formats=("png", "pdf"), limits: ReportLimits | None = None) -> list[Path]:
    """Write ``projection``, ``likelihood_histogram``, ``cluster_sizes``, ``weight_curves`` and
    ``gallery`` figures into ``out``; return the files written.

    Kinds as in the paper: the t-SNE clusters (supp. Fig. S1), the likelihood histogram
    (Fig. 3), the weight curves (Fig. 4) and rows of the rarest and largest clusters
    (supp. Figs. S2-S5).
    """
    require("matplotlib", "report")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = report_data(bank, folder=Path(folder) if folder else None, limits=limits, eta=eta, gamma=gamma)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"the figures folder {str(out)!r} (--out) is a file; expected a folder to write the figures into")
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name):
        for fmt in formats:
            path = out / f"{name}.{fmt}"
            fig.savefig(path, dpi=130, bbox_inches="tight")
            written.append(path)
        plt.close(fig)

    save(_projection_figure(plt, data), "projection")

    hist = data["likelihood_histogram"]
    fig, ax = plt.subplots(figsize=(5.4, 3.2))
    edges = np.array(hist["edges"])
    ax.bar(edges[:-1], hist["counts"], width=np.diff(edges), align="edge", color="#3d7cb8", edgecolor="white")
    chosen = data["estimators"]["chosen"]
    ax.set_xlabel("likelihood L = |C_i| / max |C_j| (cluster)" if chosen == "cluster" else f"likelihood L ({chosen})")
    ax.set_ylabel("samples")
    ax.set_title("Likelihood of each sample", fontsize=10)
    save(fig, "likelihood_histogram")

    fig, ax = plt.subplots(figsize=(5.4, 3.2))
    sizes = np.array(data["cluster_sizes"]["sizes"])
    if sizes.size:
        ax.bar(np.arange(sizes.size), np.sort(sizes)[::-1], color="#3d7cb8")
        ax.set_yscale("log")
    ax.set_xlabel("cluster (largest first)")
    ax.set_ylabel("size")
    ax.set_title("Cluster sizes", fontsize=10)
    save(fig, "cluster_sizes")

    fig, ax = plt.subplots(figsize=(5.4, 3.4))
    for k, curve in enumerate(data["weights"]["curves"]):
        ax.plot(curve["p"], curve["w"], lw=2.4 if k == 0 else 1.3, label=f"η={curve['eta']}, γ={curve['gamma']}" + (" (chosen)" if k == 0 else ""))
    ax.set_xlabel("likelihood p")
    ax.set_ylabel("W(p, η, γ)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title("Generalized Focal Loss weight", fontsize=10)
    save(fig, "weight_curves")

    save(_gallery_figure(plt, data), "gallery")
    return written
