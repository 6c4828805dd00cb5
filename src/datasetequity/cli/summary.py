"""The summary a run prints: counts, clusters, the likelihood, the rarest samples, time per stage."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


from .text import printable


def print_summary(bank, timings: dict, *, errors: int = 0, embedded=None, reused=None, out=None, file=None) -> None:
    """The analyze summary: counts, chosen eps, likelihood quantiles, rarest clusters, stage times."""
    file = file or sys.stdout
    table = bank.to_pandas()
    counts = bank.counts()
    params = bank.meta.get("parameters", {})
    say = lambda text="": print(text, file=file)  # noqa: E731
    say(f"samples            {counts['samples']}" + (f"  ({errors} skipped, see errors.csv)" if errors else ""))
    if embedded is not None:
        say(f"embedded           {embedded} new, {reused} reused from the store")
    if not bank.has_clusters:
        say(f"clusters           not fitted, nor the t-SNE: the {params.get('likelihood')} likelihood does not read them "
            "(--clusters fit, or a report, fits them)")
    else:
        say(f"clusters           {counts['clusters']}")
        say(f"noise fraction     {counts['noise'] / max(counts['samples'], 1):.1%}  (policy: {params.get('noise_policy')})")
    if params.get("eps") is not None:
        say(f"eps                {params['eps']:.4g}  ({params.get('eps_source')})")
    q = np.quantile(table["likelihood"].to_numpy(), [0.0, 0.05, 0.25, 0.5, 0.75, 1.0])
    say(f"likelihood         {params.get('likelihood', 'cluster')}: "
        + "min {:.3f}  p5 {:.3f}  p25 {:.3f}  median {:.3f}  p75 {:.3f}  max {:.3f}".format(*q))
    rarest = table.nsmallest(3, "likelihood")
    say("rarest samples     " + ", ".join(f"{printable(r.sample_id)} ({r.likelihood:.3f})" for r in rarest.itertuples()))
    clusters = bank.cluster_table()
    if len(clusters):
        say("rarest clusters    " + ", ".join(f"#{int(r.cluster_id)}: {int(r.size)} (cluster L={r.likelihood:.3f})"
                                            for r in clusters.head(5).itertuples()))
    noise = int(table["is_noise"].sum()) if "is_noise" in table else 0
    if noise:
        say(f"noise samples      {noise}, {params.get('likelihood', 'cluster')} likelihood {table.loc[table['is_noise'], 'likelihood'].min():.3f}"
            f"-{table.loc[table['is_noise'], 'likelihood'].max():.3f}")
    if timings:
        say("time per stage     " + ", ".join(f"{k} {v:.1f}s" for k, v in timings.items()))
    if out is not None:
        say(f"bank               {Path(out) / 'bank.parquet'}")
