"""docs/options.md: every option of the library and the command line, from the option tables.

Rewrite it with ``python -c 'from datasetequity.cli.reference import write_options_markdown as w;
w("docs/options.md")'``; tests/test_ecosystem.py fails when the file differs.
"""

from __future__ import annotations

from pathlib import Path

from ..embed_config import EMBED_OPTIONS
from ..evaluation import EVALUATE_OPTIONS
from ..export import EXPORT_FLAG_OPTIONS
from ..fit_options import FIT_OPTIONS
from ..options import options_table
from ..report import REPORT_OPTIONS
from ..score import SCORE_OPTIONS
from ..selection import SELECT_OPTIONS
from ..sources.source_options import SOURCE_OPTIONS
from ..weights import TAIL_SHARE_OPTION, WEIGHT_OPTIONS
from .parser import COMMAND_OPTIONS, defaults_option

__all__ = ["SECTIONS", "options_markdown", "write_options_markdown"]

# (title, the table it is made from, its options, the words their help takes)
SECTIONS = (
    ("Fitting (`DatasetEquity`, `analyze`, `cluster`)", "datasetequity.fit_options.FIT_OPTIONS", FIT_OPTIONS, {}),
    ("Embedding (`EmbedConfig`, `analyze`, `embed`; `score` and `select` take the options that leave an embedding unchanged)",
     "datasetequity.embed_config.EMBED_OPTIONS", EMBED_OPTIONS, {"models": "the registered backends"}),
    ("Input (`analyze`, `embed`, `score`, `select`, `dataset_options=` in Python)", "datasetequity.sources.source_options.SOURCE_OPTIONS",
     SOURCE_OPTIONS, {}),
    ("Weights (`weights`, `export`, `score`, `report`, `figures`)", "datasetequity.weights.WEIGHT_OPTIONS",
     (*WEIGHT_OPTIONS, TAIL_SHARE_OPTION), {"what": "the weight"}),
    ("Report (`analyze`, `report`)", "datasetequity.report.REPORT_OPTIONS", REPORT_OPTIONS, {}),
    ("Export (`export`; `trust_pickle` also `import-pkl`)", "datasetequity.export.EXPORT_FLAG_OPTIONS", EXPORT_FLAG_OPTIONS, {}),
    ("Scoring (`score`, `select`)", "datasetequity.score.SCORE_OPTIONS", SCORE_OPTIONS, {}),
    ("Evaluation (`evaluate`, `datasetequity.evaluate`)", "datasetequity.evaluation.EVALUATE_OPTIONS", EVALUATE_OPTIONS, {}),
    ("Selection (`select`, `datasetequity.select`)", "datasetequity.selection.SELECT_OPTIONS", SELECT_OPTIONS, {}),
    ("The commands' own (`--out` says what each command writes)", "datasetequity.cli.parser.COMMAND_OPTIONS",
     (*(o for o in COMMAND_OPTIONS.values() if o.name != "weights"), defaults_option()),
     {"what": "what the command writes (see its --help)"}),
)


def options_markdown() -> str:
    """docs/options.md: each table's options, their flag, TOML key and default."""
    tables = ", ".join(f"`{table}`" for _, table, _, _ in SECTIONS)
    lines = ["# Options", "", f"Generated from the option tables ({tables}; one declaration each, "
             "`datasetequity.options.Option`). tests/test_ecosystem.py fails when this file differs: rewrite it with "
             "`python -c 'from datasetequity.cli.reference import write_options_markdown as w; w(\"docs/options.md\")'`. "
             "A Python parameter is also the key in a `--config` TOML file. `datasetequity COMMAND --help` lists the flags "
             "each command takes."]
    for title, _, options, words in SECTIONS:
        lines += ["", f"## {title}", "", *options_table(options, **words)]
    lines += ["", *estimators_table()]
    return "\n".join(lines) + "\n"


def estimators_table() -> list[str]:
    """What `--likelihood` takes: each registered estimator, its bank column and what its L means
    (the registry's own words, likelihood_estimators.ESTIMATORS), and whether it needs the clusters."""
    from ..likelihood_estimators import ESTIMATORS, reads_clusters
    from ..fit_options import FIT_OPTIONS

    default = next(o.default for o in FIT_OPTIONS if o.name == "likelihood")
    lines = ["## Likelihood estimators (`--likelihood`)", "",
             f"Each is a column of every bank; `--likelihood` (default `{default}`) picks the one in the `likelihood` column. "
             "From the registry (`datasetequity.likelihood_estimators.ESTIMATORS`); the formulas are in "
             "[the method](method.md#likelihood-estimators).", "",
             "| `--likelihood` | bank column | what its L means | needs the clusters |", "|---|---|---|---|"]
    for name, estimator in ESTIMATORS.items():
        lines.append(f"| `{name}` | `{estimator.column}` | {estimator.meaning.replace('|', chr(92) + '|')} | "
                     f"{'yes' if reads_clusters(name) else 'no'} |")
    return lines


def write_options_markdown(path) -> None:
    """Write :func:`options_markdown` to ``path`` (docs/options.md)."""
    Path(path).write_text(options_markdown(), encoding="utf-8")
