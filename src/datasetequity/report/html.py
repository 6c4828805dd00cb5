"""One self-contained HTML report: data, styles and script inlined, so it opens offline."""

from __future__ import annotations

import html as _html
import json
from importlib import resources
from pathlib import Path

from .._io import write_text_atomic
from ..bank import LikelihoodBank
from ._data import ReportLimits, report_data
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA

__all__ = ["render_report", "write_report"]

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title><style>{css}</style></head>
<body data-status="loading">
<header><h1>{title}</h1><p>Appearance likelihood L of every training sample (DatasetEquity), by the estimator <b>{estimator}</b>: {meaning}. Weight W = (&eta; + (1 &minus; L)<sup>&gamma;</sup>) / (&eta; + 1).</p></header>
<main>
<section id="summary"><h2>Summary</h2><div class="cards" id="cards"></div><div id="warnings"></div>
<details><summary class="note">all parameters</summary><table id="params"></table></details></section>
<section><h2>Projection</h2><p class="note" id="scatter-note"></p><canvas class="plot" id="scatter" width="900" height="560"></canvas></section>
<section><h2>Distributions</h2><div class="row">
<div><h3>Likelihood of each sample</h3><canvas class="plot" id="histogram" width="520" height="260"></canvas></div>
<div><h3>Cluster sizes</h3><canvas class="plot" id="sizes" width="520" height="260"></canvas></div></div></section>
<section><h2>Generalized Focal Loss weights</h2><canvas class="plot" id="weights" width="520" height="260"></canvas><p class="note" id="weights-legend"></p></section>
<section><h2>Galleries</h2><div id="galleries"></div></section>
<section id="objects-section"><h2>Rarest objects per class</h2><div id="objects"></div></section>
<section><h2>Attributes by likelihood band</h2><div id="attributes"></div></section>
<section><h2>Skipped inputs</h2><div id="skipped"></div></section>
<p class="note">Made by datasetequity. This file is self-contained: it loads nothing from the network.</p>
</main><div id="tooltip"></div>
<script type="application/json" id="report-data">{data}</script>
<script>{js}</script>
</body></html>
"""


def _asset(name: str) -> str:
    return resources.files("datasetequity.report").joinpath("assets", name).read_text(encoding="utf-8")


def render_report(bank: LikelihoodBank, *, folder=None, limits: ReportLimits | None = None, eta: float = DEFAULT_ETA,
                  gamma: float = DEFAULT_GAMMA, thumbnails: bool = True) -> str:
    """The report as an HTML string."""
    data = report_data(bank, folder=Path(folder) if folder else None, limits=limits, eta=eta, gamma=gamma, thumbnails=thumbnails)
    # Whatever a file name or id holds must stay data: "</script>" would end the element and
    # "<!--<script>" would make the parser swallow its end tag, so no "<", ">" or "&" is left
    # in the payload (JSON's \\u escapes read back as the same characters).
    payload = (json.dumps(data, separators=(",", ":"), allow_nan=False, default=str)
               .replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026"))
    return _PAGE.format(title=_html.escape(data["title"]), css=_asset("report.css"), js=_asset("report.js"), data=payload,
                        estimator=_html.escape(data["estimators"]["chosen"]), meaning=_html.escape(data["estimators"]["meaning"]))


def write_report(bank: LikelihoodBank, out, *, folder=None, **options) -> Path:
    """Write the report to ``out`` (atomically) and return the path."""
    out = Path(out)
    write_text_atomic(out, render_report(bank, folder=folder, **options))
    return out
