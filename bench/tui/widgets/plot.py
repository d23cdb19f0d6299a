"""The plots: a braille trace of several channels against OBC time, and the Bode view of a
sweep (magnitude and phase against a log frequency axis, controllers overlaid).

Both are line-API widgets: the rows are built once per data update (only when the widget is on
screen), as a few segments per row, and served from that cache until the next update. The trace,
redrawn at the poll rate, serves its rows itself (``render_lines``) rather than through Textual's
per-line styling: it has no border, padding or tint of its own (a box around it draws them), so
what that would add is its background, baked into the rows as they are built.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from rich.segment import Segment
from rich.style import Style
from textual.geometry import Region
from textual.strip import Strip
from textual.widget import Widget

from bench.tui.plotting import (
    BOTH_GLYPH,
    BodePoint,
    DotColumns,
    blanks_joined,
    bode_glyph,
    bode_limits,
    braille_channels,
    braille_text,
    log_column,
    nice_limit,
    time_ticks,
    value_row,
    zero_line,
)

AXIS_STYLE = "grey50"
AXIS_WIDTH = 7


class TracePlot(Widget):
    """Channels against OBC time in braille dots, min/max decimated; ``set_data`` redraws."""

    DEFAULT_CSS = "TracePlot { width: 1fr; height: 1fr; }"
    can_focus = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._paint: tuple[tuple[Any, ...], Callable[[Style], Style], Style] | None = None
        self._t = np.empty(0)
        self._series: list[tuple[np.ndarray, Style]] = []
        self._t_end = 0.0
        self._window_s = 10.0
        self._ylim: float | tuple[float, float] | None = None
        self._note = "waiting for telemetry…"
        self._lines: list[Strip] = []
        self._built_for: tuple[Any, ...] | None = None
        self._axis = Style.parse(AXIS_STYLE)
        self._styles: dict[str, Style] = {}
        self.builds = 0  # how many times the rows were rebuilt
        self.repaints = 0  # how many times new data changed rows on screen (marked for repaint)

    def set_data(
        self,
        t: np.ndarray,
        series: Sequence[tuple[np.ndarray, str]],
        *,
        t_end: float | None = None,
        window_s: float = 10.0,
        ylim: float | tuple[float, float] | None = None,
        note: str = "",
    ) -> None:
        """``series``: (values, style) drawn in order (the last on top); ``ylim`` None: a
        symmetric range that fits the window's values."""
        self._t = t
        self._series = [(values, self._style(style)) for values, style in series]
        self._t_end = float(t[-1]) if t_end is None and len(t) else (t_end or 0.0)
        self._window_s = window_s
        self._ylim = ylim
        self._note = note
        self._redraw()

    def _plain(self) -> bool:
        """No border, padding, tint or opacity of its own: the rows are served as built."""
        styles = self.styles
        return not (styles.gutter or styles.tint.a or self.opacity != 1.0)

    def _redraw(self) -> None:
        """On screen: the rows built now from the new data, and only those that changed
        repainted (a flat trace changes its time labels only; the rest of the screen is not
        redrawn beneath it). Otherwise: built when Textual next asks for them."""
        width, height = self.size
        if not (self.is_mounted and width and height and self._plain()):
            self._built_for = None
            self.repaints += 1
            self.refresh()
            return
        paint, _fill = self._painter()
        key = (width, height, paint)
        previous = self._lines if self._built_for == key else None
        self._built_for = None
        rows = self._rows(width, height, paint)
        if previous is None or len(previous) != len(rows):
            self.repaints += 1
            self.refresh()
            return
        changed = [Region(0, y, width, 1) for y, row in enumerate(rows) if row != previous[y]]
        if changed:
            self.repaints += 1
            self.refresh(*changed)

    def _style(self, name: str) -> Style:
        style = self._styles.get(name)
        if style is None:
            style = self._styles[name] = Style.parse(name)
        return style

    def notify_style_update(self) -> None:
        super().notify_style_update()
        self._paint = None  # a new theme or class: the background is looked up again
        self._built_for = None

    def _painter(self) -> tuple[Callable[[Style], Style], Style]:
        """The final style of a row's style (the background beneath it, then the app's line
        filters, which map each segment's style on its own: ANSI colours to the theme's, no
        colour, dimming) and the background's, looked up once per style, not per segment."""
        filters = tuple(self.get_line_filters())
        if self._paint is None or self._paint[0] != filters:
            base, background = self.background_colors
            color = base + background
            fill = Style(bgcolor=color.rich_color)
            cache: dict[Style, Style] = {}

            def paint(style: Style) -> Style:
                out = cache.get(style)
                if out is None:
                    segments = [Segment(" ", fill + style)]
                    for line_filter in filters:
                        segments = line_filter.apply(segments, color)
                    out = cache[style] = segments[0].style or Style()
                return out

            self._paint = (filters, paint, paint(Style()))
        return self._paint[1], self._paint[2]

    def _rows(self, width: int, height: int, paint: Callable[[Style], Style]) -> list[Strip]:
        key = (width, height, paint)
        if self._built_for != key:
            self._lines = self._build(width, height, paint)
            self._built_for = key
            self.builds += 1
        return self._lines

    def render_lines(self, crop: Region) -> list[Strip]:
        if not self._plain():  # styled: Textual draws it around the rows
            return super().render_lines(crop)
        width, height = self.size
        paint, fill = self._painter()
        rows = self._rows(width, height, paint)
        lines = [rows[y] if y < len(rows) else Strip.blank(width, fill) for y in crop.line_range]
        if crop.column_span != (0, width):
            x1, x2 = crop.column_span
            lines = [line.crop(x1, x2) for line in lines]
        return lines

    def render_line(self, y: int) -> Strip:  # a styled plot's rows, through Textual
        width, height = self.content_size
        rows = self._rows(width, height, _as_is)
        return rows[y] if y < len(rows) else Strip.blank(width)

    def _build(self, width: int, height: int, paint: Callable[[Style], Style]) -> list[Strip]:
        """The rows, each ``width`` cells, their styles through ``paint``."""
        axis, fill = paint(self._axis), paint(Style())
        cols, rows = width - AXIS_WIDTH, height - 1
        if cols < 4 or rows < 1 or len(self._t) == 0 or not self._series:
            note = "waiting for telemetry…" if len(self._t) == 0 else "(no channel chosen)"
            if cols < 4 or rows < 1:
                note = "(too small)"
            return [Strip([Segment(note[:width], axis)]).adjust_cell_length(width, fill)]
        t, t_end, window_s = self._t, self._t_end, self._window_s
        columns = _columns_of(t, t_end, window_s, cols)  # the same for every channel
        window = None
        if columns is not None:
            window = np.stack([columns.window(values) for values, _style in self._series])
        ylim = (
            self._ylim
            if self._ylim is not None
            else _fitting_limit(t, t_end - window_s, columns, window)
        )
        if columns is None or window is None:
            cells = np.zeros((1, rows, cols), dtype=np.int64)
        else:
            cells = braille_channels(columns, window, ylim, rows, cols)
        drawn = cells != 0
        codes = np.bitwise_or.reduce(cells, axis=0)
        # the last channel drawn in a cell is on top: its number (from 1), 0 where none is
        on_top = len(cells) - np.argmax(drawn[::-1], axis=0)
        owner = np.where(drawn.any(axis=0), on_top, 0)
        codes = np.where(codes != 0, codes, zero_line(rows, cols, ylim))
        owner = blanks_joined(owner, codes != 0)
        styles = [axis, *(paint(style) for _values, style in self._series)]
        low_y, high_y = (-ylim, ylim) if isinstance(ylim, int | float) else ylim
        labels = {0: f"{high_y:+.3g}", rows - 1: f"{low_y:+.3g}"}
        if rows >= 5 and low_y < 0 < high_y:
            labels[round(high_y / (high_y - low_y) * (rows - 1))] = "0"
        lines = []
        texts = braille_text(codes)
        # where each row changes owner (channel), all rows at once
        changes = np.flatnonzero(np.diff(owner, axis=1, prepend=-1, append=-1))
        per_row: list[list[int]] = [[] for _ in range(rows)]
        for flat in changes.tolist():
            per_row[flat // (cols + 1)].append(flat % (cols + 1))
        owners = owner.tolist()
        for r in range(rows):
            chars, row_owner, cuts = texts[r], owners[r], per_row[r]
            segments = [Segment(f"{labels.get(r, ''):>{AXIS_WIDTH - 1}}┤", axis)]
            for start, stop in itertools.pairwise(cuts):
                segments.append(Segment(chars[start:stop], styles[row_owner[start]]))
            lines.append(Strip(segments, width))
        left, right = time_ticks(self._t_end, self._window_s)
        middle = self._note
        gap = max(cols - len(left) - len(right) - len(middle), 2)
        footer = " " * AXIS_WIDTH + left + " " * (gap // 2) + middle
        footer += " " * (gap - gap // 2) + right
        lines.append(Strip([Segment(footer[:width], axis)]).adjust_cell_length(width, fill))
        return lines


def _as_is(style: Style) -> Style:
    return style


_shared_columns: tuple[np.ndarray, float, float, int, DotColumns | None] | None = None


def _columns_of(t: np.ndarray, t_end: float, window_s: float, cols: int) -> DotColumns | None:
    """``DotColumns.of``, found once for the plots drawn against the same time base (the
    console's two, the same width, from one ``t`` array, which this keeps alive)."""
    global _shared_columns
    kept = _shared_columns
    if kept is None or kept[0] is not t or kept[1:4] != (t_end, window_s, cols):
        kept = _shared_columns = (t, t_end, window_s, cols, DotColumns.of(t, t_end, window_s, cols))
    return kept[4]


def _fitting_limit(
    t: np.ndarray, t0: float, columns: DotColumns | None, window: np.ndarray | None
) -> float:
    """The symmetric y-axis half-range that fits the values from ``t0`` on: the window's drawn
    samples but the one joined from before its left edge."""
    if columns is None or window is None:
        return nice_limit(0.0)
    inside = window[:, 1:] if t[columns.first] < t0 else window
    return nice_limit(float(np.nanmax(np.abs(inside), initial=0.0)))


#: What a Bode view too small to draw says (at 80x24 F10 twice gives the tabs the screen).
BODE_TOO_SMALL = "(too small for the Bode view: F10 twice zooms the tabs)"


class BodePlot(Widget):
    """Magnitude (dB) over phase (deg) against a log frequency axis, one glyph per controller,
    hollow where the motor was rate-limited; -3 dB and -90 deg marked. Fills in point by point
    (``add_point``)."""

    can_focus = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.points: list[BodePoint] = []
        self.f_min, self.f_max = 0.1, 3.0
        self._styles: dict[str, Style] = {}
        self._axis = Style.parse(AXIS_STYLE)
        self._lines: list[Strip] = []
        self._built_for: tuple[int, int] | None = None

    def reset(self, freqs_hz: Sequence[float], styles: dict[str, str]) -> None:
        """A new sweep over ``freqs_hz``; ``styles`` per controller."""
        self.points = []
        if freqs_hz:
            self.f_min, self.f_max = min(freqs_hz), max(freqs_hz)
        self._styles = {name: Style.parse(style) for name, style in styles.items()}
        self._built_for = None
        self.refresh()

    def add_point(self, point: BodePoint) -> None:
        self.points.append(point)
        self._built_for = None
        self.refresh()

    def render_line(self, y: int) -> Strip:
        width, height = self.content_size
        if self._built_for != (width, height):
            self._lines = self._build(width, height)
            self._built_for = (width, height)
        return self._lines[y] if y < len(self._lines) else Strip.blank(width)

    def _build(self, width: int, height: int) -> list[Strip]:
        cols = width - AXIS_WIDTH
        if cols < 8 or height < 5:
            return [Strip([Segment(BODE_TOO_SMALL[:width], self._axis)])]
        if not self.points:
            note = "no sweep point yet: the Bode view fills in as each frequency is analysed"
            return [Strip([Segment(note[:width], self._axis)])]
        mag_rows = (height - 2) // 2
        phase_rows = height - 2 - mag_rows
        (mag_low, mag_high), (phase_low, phase_high) = bode_limits(self.points)
        lines: list[Strip] = []
        lines += self._pane(cols, mag_rows, mag_low, mag_high, -3.0, "dB", "mag_db")
        lines += self._pane(cols, phase_rows, phase_low, phase_high, -90.0, "°", "phase_deg")
        left, right = f"{self.f_min:g} Hz", f"{self.f_max:g} Hz (log)"
        axis = " " * AXIS_WIDTH + left + " " * max(cols - len(left) - len(right), 1) + right
        lines.append(Strip([Segment(axis[:width], self._axis)]))
        legend = " " * AXIS_WIDTH
        segments = [Segment(legend, self._axis)]
        for controller in dict.fromkeys(pt.controller for pt in self.points):
            style = self._styles.get(controller, Style())
            segments.append(Segment(f"{bode_glyph(controller, False)} {controller}  ", style))
        segments.append(Segment(f"{BOTH_GLYPH} both  hollow: rate-limited", self._axis))
        lines.append(Strip(segments, width).crop(0, width))
        return lines[:height]

    def _pane(
        self, cols: int, rows: int, low: float, high: float, mark: float, unit: str, field: str
    ) -> list[Strip]:
        grid = [[" "] * cols for _ in range(rows)]
        owner: list[list[str]] = [[""] * cols for _ in range(rows)]
        mark_row = value_row(mark, low, high, rows)
        if mark_row is not None:
            grid[mark_row] = ["·"] * cols
        for point in self.points:
            row = value_row(getattr(point, field), low, high, rows)
            if row is None:
                continue
            col = log_column(point.freq_hz, self.f_min, self.f_max, cols)
            if owner[row][col] not in ("", point.controller):
                grid[row][col], owner[row][col] = BOTH_GLYPH, ""  # both controllers here
                continue
            grid[row][col] = bode_glyph(point.controller, point.rate_limited)
            owner[row][col] = point.controller
        labels = {0: f"{high:+g}", rows - 1: f"{low:+g}"}
        if mark_row is not None:
            labels.setdefault(mark_row, f"{mark:+g}")
        out = []
        for r in range(rows):
            label = labels.get(r, unit if r == rows // 2 else "")
            segments = [Segment(f"{label:>{AXIS_WIDTH - 1}}┤", self._axis)]
            run, run_owner = "", owner[r][0]
            for c in range(cols):
                if owner[r][c] != run_owner:
                    segments.append(Segment(run, self._styles.get(run_owner, self._axis)))
                    run, run_owner = "", owner[r][c]
                run += grid[r][c]
            segments.append(Segment(run, self._styles.get(run_owner, self._axis)))
            out.append(Strip(segments, AXIS_WIDTH + cols))
        return out
