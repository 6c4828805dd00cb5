"""The stages wired together: ``DatasetEquity`` (embeddings -> bank, :mod:`.estimator`; its saved
state, :mod:`.fitted_state`), ingestion (:mod:`.ingest`) and the runs (``analyze``, ``embed_source``,
``fit_bank``: :mod:`.analysis`)."""

from .analysis import analyze, embed_source, fit_bank, package_versions
from .estimator import DatasetEquity
from .ingest import AnalysisResult

__all__ = ["AnalysisResult", "DatasetEquity", "analyze", "embed_source", "fit_bank", "package_versions"]
