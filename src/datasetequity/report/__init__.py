"""Reports: a self-contained HTML page and static figures of a bank."""

from ._data import REPORT_OPTIONS, ReportLimits, report_data
from .gallery import write_selection_gallery
from .html import render_report, write_report

__all__ = ["REPORT_OPTIONS", "ReportLimits", "render_report", "report_data", "write_report", "write_figures", "write_selection_gallery"]


def write_figures(bank, out, **options):
    """Static PNG and PDF figures (needs matplotlib: ``pip install 'datasetequity[report]'``)."""
    from .figures import write_figures as _write

    return _write(bank, out, **options)
