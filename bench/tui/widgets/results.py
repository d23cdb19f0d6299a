"""The results: the last test's metrics (per edge, or magnitude and phase), and the session's
results tables as the report defines them (step metrics, sweeps, limit checks)."""

from __future__ import annotations

from typing import Any

from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.containers import VerticalScroll
from textual.css.query import NoMatches
from textual.widgets import DataTable, Static

from bench.analysis import SineResponse, StepMetrics
from bench.results import SquareResult, TestResult
from bench.tui.widgets.panels import AXIS_STYLE
from bench.tui.widgets.panels import fmt as _fmt


def _metric_row(label: str, edge: Any, when: str | None = None) -> list[str]:
    """A table row of step metrics (an ``analysis.StepMetrics`` or a ``DirectionResult``)."""
    return [
        label,
        when if when is not None else _fmt(getattr(edge, "t_edge_s", None), ".2f"),
        _fmt(edge.rise_time_s, ".3f"),
        _fmt(edge.settling_time_s, ".3f"),
        _fmt(edge.overshoot_pct, ".1f"),
        _fmt(edge.steady_state_error_deg, "+.2f"),
    ]


def _table(*headers: str) -> Table:
    table = Table(*headers, box=None, padding=(0, 1, 0, 0), pad_edge=False, header_style="bold")
    table.columns[0].style = "grey70"
    for column in table.columns[1:]:
        column.justify = "right"
    return table


def metrics_table(entry: TestResult) -> Table:
    """The fin's metrics of one test: per edge (square, step) or at the driving frequency
    (sine)."""
    fin = entry.fin
    if isinstance(fin, SquareResult | StepMetrics) or entry.kind in ("square", "step"):
        table = _table("edge", "t", "rise", "settle", "OS", "sse")
        if isinstance(fin, StepMetrics):
            table.add_row(*_metric_row("step", fin))
            return table
        if not isinstance(fin, SquareResult):
            return table
        arrows = {"rising": "↑", "falling": "↓"}
        edges = [
            (arrows[name], edge)
            for name in ("rising", "falling")
            for edge in getattr(fin, name).edges
        ]
        for arrow, edge in sorted(edges, key=lambda item: item[1].t_edge_s):
            table.add_row(*_metric_row(arrow, edge))
        for name, arrow in arrows.items():
            summary = getattr(fin, name)
            if summary.n_edges:
                row = _metric_row(f"{arrow} mean", summary, f"n={summary.n_edges}")
                table.add_row(*row, style="bold")
        return table
    table = _table("signal", "mag dB", "phase", "THD %", "rate lim")
    for name in ("fin", "motor_side"):
        response = entry.signal(name)
        if not isinstance(response, SineResponse):
            continue
        table.add_row(
            "fin (pot)" if name == "fin" else "motor side",
            _fmt(response.mag_db, "+.2f"),
            _fmt(response.phase_deg, "+.1f"),
            _fmt(response.thd_pct, ".1f"),
            "yes" if response.rate_limited else "no",
        )
    return table


class MetricsPanel(Static):
    """The last test's metrics (fin): per edge for square and step, mag/phase for sine."""

    def show_entry(self, entry: TestResult, results_path: str) -> None:
        failed = [
            f"{item.limit} ({_fmt(item.value, 'g')})" for item in entry.limits if not item.passed
        ]
        head = Text(f"{entry.name} {entry.controller or ''}: ")
        head.append(
            "pass" if entry.passed else "FAIL",
            "bold green" if entry.passed else "bold red",
        )
        if entry.tracking is not None:
            head.append(f"  rms error {_fmt(entry.tracking.rms_error_deg, '.2f', ' deg')}")
        grid = Table.grid()
        grid.add_row(head)
        if entry.error is not None:
            grid.add_row(Text(entry.error, "red"))
            grid.add_row(Text(results_path, AXIS_STYLE, overflow="ellipsis", no_wrap=True))
            self.update(grid)
            return
        if failed:
            grid.add_row(Text("failed: " + "; ".join(failed), "red"))
        grid.add_row(metrics_table(entry))
        if entry.kind in ("square", "step"):
            grid.add_row(Text("t, rise, settle in s; OS (overshoot) %; sse deg", AXIS_STYLE))
        else:
            grid.add_row(Text("phase in deg", AXIS_STYLE))
        grid.add_row(Text(results_path, AXIS_STYLE, overflow="ellipsis", no_wrap=True))
        self.update(grid)


class ResultsView(VerticalScroll):
    """Every test of the session: the report's step and sweep tables and the limit checks."""

    def compose(self) -> ComposeResult:
        yield MetricsPanel("no test yet", id="metrics")
        yield DataTable(id="results-steps", zebra_stripes=True, cursor_type="row")
        yield DataTable(id="results-sweeps", zebra_stripes=True, cursor_type="row")
        yield DataTable(id="results-limits", zebra_stripes=True, cursor_type="row")

    def on_mount(self) -> None:
        titles = {
            "#metrics": "last test (fin)",
            "#results-steps": "step metrics (fin, mean per direction)",
            "#results-sweeps": "sweeps (fin)",
            "#results-limits": "limit checks",
        }
        for selector, title in titles.items():
            self.query_one(selector).border_title = title

    def show_tables(self, tables: tuple[Any, ...]) -> None:
        """``tables`` as ``summary.results_tables`` returns them."""
        step_header, step_rows, sweep_header, sweep_rows, limit_header, limit_rows = tables
        try:
            shown = [
                (self.query_one(selector, DataTable), header, rows)
                for selector, header, rows in (
                    ("#results-steps", step_header, step_rows),
                    ("#results-sweeps", sweep_header, sweep_rows),
                    ("#results-limits", limit_header, limit_rows),
                )
            ]
        except NoMatches:  # built in a worker, arriving as the app closes: its tables are gone
            return
        for table, header, rows in shown:
            table.clear(columns=True)
            table.add_columns(*header)
            for row in rows:
                table.add_row(*(_verdict(cell) for cell in row))


def _verdict(cell: str) -> str | Text:
    if cell == "pass":
        return Text("pass", "bold green")
    if cell == "FAIL":
        return Text("FAIL", "bold red")
    return cell
