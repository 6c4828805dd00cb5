"""A self-contained HTML page of selected pool images: each pick, why, and its nearest training image."""

from __future__ import annotations

import html as _html
from pathlib import Path

import pandas as pd

from .._io import write_text_atomic
from ..bank import LikelihoodBank, resolve_bank_folder
from ._data import data_uri, image_root, load_thumbnail

__all__ = ["write_selection_gallery"]

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>
body{{font-family:system-ui,sans-serif;margin:1.5rem;color:#222}} table{{border-collapse:collapse}}
td,th{{border-bottom:1px solid #ddd;padding:.35rem .6rem;text-align:left;vertical-align:top}} img{{max-width:128px;max-height:128px}}
.note{{color:#666}}</style></head><body>
<h1>{title}</h1><p class="note">{summary}</p>
<table><tr><th>#</th><th>pool image</th><th>nearest training image</th><th>why</th></tr>
{rows}
</table><p class="note">Made by datasetequity select. This file is self-contained: it loads nothing from the network.</p>
</body></html>
"""


def _cell(data: bytes | None, caption: str) -> str:
    uri = data_uri(data)
    image = f'<img src="{uri}" alt="">' if uri else '<span class="note">(not readable)</span>'
    return f"<td>{image}<br>{_html.escape(caption)}</td>"


def write_selection_gallery(picks: pd.DataFrame, out, *, pool_root=None, bank=None, size: int = 128) -> Path:
    """Write the picks of :func:`~datasetequity.selection.select` as an HTML page to ``out``.

    ``pool_root`` is the folder the picks' ``path`` values are relative to (the pool source);
    ``bank`` (its run folder) gives each pick's nearest training image beside it.
    """
    out = Path(out)
    root = Path(pool_root) if pool_root is not None and Path(pool_root).is_dir() else None
    training: dict[str, str] = {}
    bank_root = None
    if bank is not None:
        loaded = LikelihoodBank.load(resolve_bank_folder(bank))
        table = loaded.to_pandas()
        if "path" in table:
            training = dict(zip(table["sample_id"].astype(str), table["path"]))
        bank_root = image_root(loaded)
    rows = []
    for pick in picks.itertuples(index=False):
        path = getattr(pick, "path", None)
        near = training.get(str(pick.nearest_id))
        rows.append(f"<tr><td>{pick.pick}</td>{_cell(load_thumbnail(root, path, size), str(path or pick.sample_id))}"
                    f"{_cell(load_thumbnail(bank_root, near, size) if near else None, str(pick.nearest_id))}"
                    f"<td>L {pick.likelihood:.3f}<br>{_html.escape(pick.reason)}</td></tr>")
    summary = (f"{len(picks)} picks of {picks.attrs.get('pool_size', '?')} pool images, in the order chosen; "
               f"near-duplicate radius {picks.attrs.get('radius', float('nan')):.4g} in the bank's PCA space.")
    write_text_atomic(out, _PAGE.format(title="Pool images to label next", summary=_html.escape(summary), rows="\n".join(rows)))
    return out
