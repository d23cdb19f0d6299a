"""The test report: figures and an offline HTML page from a results directory.

``build_report(source, out_dir)`` reads ``results.json`` (as written by ``bench run``,
``bench sweep`` or ``bench square``) through the results model (:mod:`bench.results`) and the
session's telemetry and metadata (MCAP, through :mod:`bench.sessionfile.reader`), and writes into
``out_dir``:

* the square-wave responses on the rising and falling edges with the PID and the modified PID
  overlaid on the reference (the paper's Figures 6 and 7), and their steady-state zooms around
  the final reference with the settling band (Figures 8 and 9);
* the closed-loop magnitude and phase against frequency of both controllers from the sweep
  (Figures 10 and 11), with the rate-limited points marked and the -3 dB line, and the same as
  a Bode view (magnitude over phase, logarithmic frequency axis);
* ``report.html``: one self-contained page (inline CSS, the PNGs embedded as data URIs, the
  SVGs beside it): the verdict of the limit checks, the comparison with the paper computed
  from the data and the figures first; the step metrics and sweep summaries next; the
  session, the OBC identity and the definitions used last.

The package, by concern: :mod:`~bench.report.contents` (what the report picks out of the
results), :mod:`~bench.report.figures` (matplotlib, no pyplot), :mod:`~bench.report.paper`
(the paper's claims checked against the data), :mod:`~bench.report.html` (the page) and
:mod:`~bench.report.build` (reading the inputs, writing the outputs).
"""

from bench.report.build import (
    ReportResult,
    SessionData,
    build_report,
    load_session,
    render_report,
)
from bench.report.contents import CONTROLLER_LABELS
from bench.report.figures import (
    PRE_EDGE_S,
    EdgeTrace,
    bode_figure,
    edge_figure,
    edge_trace,
    magnitude_phase_figures,
    time_window_s,
    zoom_half_range_deg,
)
from bench.report.html import STEP_METRICS, SWEEP_METRICS, format_value
from bench.report.paper import (
    PAPER_BACKLASH_DEG,
    PAPER_SETTLING_ADVANTAGE_S,
    PaperStatement,
    compare_with_paper,
)

__all__ = [
    "CONTROLLER_LABELS",
    "PAPER_BACKLASH_DEG",
    "PAPER_SETTLING_ADVANTAGE_S",
    "PRE_EDGE_S",
    "STEP_METRICS",
    "SWEEP_METRICS",
    "EdgeTrace",
    "PaperStatement",
    "ReportResult",
    "SessionData",
    "bode_figure",
    "build_report",
    "compare_with_paper",
    "edge_figure",
    "edge_trace",
    "format_value",
    "load_session",
    "magnitude_phase_figures",
    "render_report",
    "time_window_s",
    "zoom_half_range_deg",
]
