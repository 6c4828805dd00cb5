"""Helpers shared by the benchmark scripts: machine description and result files."""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy is imported where the helpers need it
    import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    from datasetequity.pipeline import package_versions

    return {
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "versions": package_versions(),
    }


def write_results(name: str, payload: dict, markdown: str) -> tuple[Path, Path]:
    RESULTS.mkdir(parents=True, exist_ok=True)
    json_path, md_path = RESULTS / f"{name}.json", RESULTS / f"{name}.md"
    json_path.write_text(json.dumps(payload, indent=2) + "\n")
    md_path.write_text(markdown)
    return json_path, md_path


def likelihood_errors(likelihood, labels, rare_groups: int) -> tuple[float, float, "np.ndarray"]:
    """Against planted groups: mean |L - |C|/max|C||, the same over the ``rare_groups``
    smallest groups' samples, and the mask of those samples."""
    import numpy as np

    sizes = np.bincount(labels)
    error = np.abs(np.asarray(likelihood) - sizes[labels] / sizes.max())
    rare = np.isin(labels, np.argsort(sizes)[:rare_groups])
    return float(error.mean()), float(error[rare].mean()), rare


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in row) + " |")
    return "\n".join(lines) + "\n"
