"""The numerics of the terminal plots, without any widget: braille traces with min/max
decimation, axis limits, and the character grid of the Bode view.

Imports no textual (numpy only), so that it is tested on its own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# braille dot bits by (row in the cell 0..3, column in the cell 0..1)
BRAILLE_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]])
# (column side, first sub-row, end sub-row): the bits of that run of dots in a cell (0 if empty)
_RUN_BITS = np.array(
    [
        [[int(BRAILLE_BITS[a:b, side].sum()) for b in range(5)] for a in range(5)]
        for side in range(2)
    ],
    dtype=np.int64,
)
_NICE_LIMITS = (1.0, 2.0, 5.0, 10.0, 12.0, 15.0, 20.0, 30.0, 45.0, 90.0)


def nice_limit(peak: float) -> float:
    """The symmetric y-axis half-range shown for a trace whose largest |value| is ``peak``."""
    if not math.isfinite(peak):
        return _NICE_LIMITS[0]
    for limit in _NICE_LIMITS:
        if peak <= limit * 0.98:
            return limit
    return float(np.ceil(peak / 10.0) * 10.0)


@dataclass(frozen=True)
class DotColumns:
    """Which samples of a sorted time base fall in which dot column of a window: shared by
    every channel drawn against that time base (``braille_cells``' time half)."""

    first: int  # samples first..last-1 are drawn (first: the one before the window, joined)
    last: int
    starts: np.ndarray  # per run of samples in one column, its first sample (from ``first``)
    present: np.ndarray  # the column of each run
    before: np.ndarray  # the sample before each run's first (its own for the first run)
    dot_cols: int

    @classmethod
    def of(cls, t: np.ndarray, t_end: float, window_s: float, cols: int) -> DotColumns | None:
        """The columns of ``t_end - window_s <= t <= t_end`` in ``cols`` cells (None: no
        sample to draw)."""
        dot_cols = cols * 2
        t0 = t_end - window_s
        first = max(int(np.searchsorted(t, t0, side="left")) - 1, 0)  # joins the left edge
        last = int(np.searchsorted(t, t_end, side="right"))
        if last - first < 1 or (last - first == 1 and t[first] < t0):
            return None
        col = ((t[first:last] - t0) / window_s * dot_cols).astype(np.int64)
        col = np.clip(col, 0, dot_cols - 1)
        starts = np.concatenate(([0], np.flatnonzero(np.diff(col)) + 1))
        return cls(first, last, starts, col[starts], np.maximum(starts - 1, 0), dot_cols)

    def window(self, values: np.ndarray) -> np.ndarray:
        """The samples drawn (``first:last`` along the last axis) of one channel or several."""
        return values[..., self.first : self.last]


def braille_cells(
    t: np.ndarray,
    y: np.ndarray,
    t_end: float,
    window_s: float,
    ylim: float | tuple[float, float],
    rows: int,
    cols: int,
    columns: DotColumns | None = None,
) -> np.ndarray:
    """Braille dot codes (rows x cols cells) of the line through (t, y) for
    ``t_end - window_s <= t <= t_end`` (``t`` sorted), ``ylim`` a half-range or (low, high);
    ``columns``: ``DotColumns.of(t, t_end, window_s, cols)`` if already known.

    Min/max decimation: each dot column spans every sample that falls in it, joined to the
    sample before, so that a one-sample excursion and a square edge are always drawn, however
    many samples share a column.
    """
    if columns is None:
        columns = DotColumns.of(t, t_end, window_s, cols)
    if columns is None:
        return np.zeros((rows, cols), dtype=np.int64)
    return braille_channels(columns, columns.window(y[None]), ylim, rows, cols)[0]


def braille_channels(
    columns: DotColumns,
    y: np.ndarray,
    ylim: float | tuple[float, float],
    rows: int,
    cols: int,
) -> np.ndarray:
    """``braille_cells`` of several channels against one time base at once (channels x rows x
    cols), ``y`` their ``columns.window`` (channels x samples): a plot's channels in one pass
    of each array operation, not one pass per channel."""
    low_y, high_y = (-ylim, ylim) if isinstance(ylim, int | float) else ylim
    dot_rows = rows * 4
    span = (high_y - low_y) or 1.0
    # a dot row falls as y rises, so a column's top dot is its largest y and its bottom dot
    # its smallest: reduced over the samples first, then only those turned into rows (NaN
    # drawn at the top, as the largest)
    channels = len(y)
    if np.isnan(y).any():
        y = np.where(np.isnan(y), np.inf, y)
    starts = columns.starts
    before = y[:, columns.before]  # the sample before each column's, joined to it
    extremes = np.concatenate(
        (
            np.maximum(np.maximum.reduceat(y, starts, axis=1), before),
            np.minimum(np.minimum.reduceat(y, starts, axis=1), before),
        ),
        axis=1,
    )
    scaled = np.rint((high_y - extremes) / span * (dot_rows - 1))
    low, high = np.split(np.clip(scaled, 0, dot_rows - 1).astype(np.int64), 2, axis=1)
    low, high = low.ravel(), high.ravel()  # channel by channel, each its columns in turn
    present = np.tile(columns.present, channels)
    # each dot column lights the dots low..high, in the cell rows low // 4 .. high // 4 only:
    # in cell row r, its sub-rows from max(low - 4r, 0) to min(high - 4r + 1, 4) (exclusive),
    # one look-up per (cell row, dot column) lit
    first_row, last_row = low // 4, high // 4
    count = last_row - first_row + 1
    dot_col = np.repeat(present, count)
    row = np.repeat(first_row - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
    top = 4 * row
    first_dot = np.maximum(np.repeat(low, count) - top, 0)
    end_dot = np.minimum(np.repeat(high, count) - top + 1, 4)
    bits = _RUN_BITS[dot_col & 1, first_dot, end_dot]
    channel = np.repeat(np.arange(channels) * (rows * cols), len(columns.present))
    # each (channel, cell, dot column) once, and a cell's two dot columns own disjoint bits:
    # the sum of a cell's bits is their OR
    cells = np.bincount(
        np.repeat(channel, count) + row * cols + (dot_col >> 1),
        weights=bits,
        minlength=channels * rows * cols,
    )
    return cells.astype(np.int64).reshape(channels, rows, cols)


def braille_text(codes: np.ndarray) -> list[str]:
    """One string per row of braille codes (0 is a space)."""
    chars = np.where(codes != 0, codes + 0x2800, 0x20).astype("<u4")
    text = chars.tobytes().decode("utf-32-le")
    width = codes.shape[1]
    return [text[r * width : (r + 1) * width] for r in range(codes.shape[0])]


def blanks_joined(owner: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """``owner`` (the channel of each cell) with each blank cell given to the drawn cell on its
    left (leading blanks: on its right; a blank row: the axis, 0). A blank looks the same in
    any channel's style (they share the background), so a row is a segment per run of channels,
    not one per gap between dots: fewer segments to build, compose and send to the terminal."""
    cols = owner.shape[1]
    column = np.arange(cols)
    left = np.maximum.accumulate(np.where(drawn, column, -1), axis=1)
    right = np.minimum.accumulate(np.where(drawn, column, cols)[:, ::-1], axis=1)[:, ::-1]
    source = np.where(left >= 0, left, right)
    joined = np.take_along_axis(owner, np.minimum(source, cols - 1), axis=1)
    return np.where(source < cols, joined, 0)


def zero_line(rows: int, cols: int, ylim: float | tuple[float, float]) -> np.ndarray:
    """A dotted line at y = 0 (braille codes), if 0 is in view."""
    low_y, high_y = (-ylim, ylim) if isinstance(ylim, int | float) else ylim
    out = np.zeros((rows, cols), dtype=np.int64)
    if not low_y <= 0.0 <= high_y or high_y == low_y:
        return out
    dot = round(high_y / (high_y - low_y) * (rows * 4 - 1))
    out[dot // 4, ::2] = BRAILLE_BITS[dot % 4, 0]
    return out


def time_ticks(t_end: float, window_s: float) -> tuple[str, str]:
    """The time axis' left and right labels."""
    return f"{t_end - window_s:.1f} s", f"{t_end:.1f} s"


# ---------------------------------------------------------------------------- Bode


@dataclass(frozen=True)
class BodePoint:
    """One analysed frequency of a sweep (the fin's response)."""

    controller: str
    freq_hz: float
    mag_db: float
    phase_deg: float
    rate_limited: bool


#: per controller: (glyph, glyph when rate-limited), so that neither needs colour to be told
BODE_GLYPHS = {"pid": ("●", "○"), "mpid": ("◆", "◇")}
_OTHER_GLYPHS = ("■", "□")


BOTH_GLYPH = "◈"  # two controllers' points in one cell


def bode_glyph(controller: str, rate_limited: bool) -> str:
    pair = BODE_GLYPHS.get(controller, _OTHER_GLYPHS)
    return pair[1] if rate_limited else pair[0]


def log_column(freq_hz: float, f_min: float, f_max: float, cols: int) -> int:
    """The column of ``freq_hz`` on a log axis from ``f_min`` to ``f_max``."""
    if f_max <= f_min:
        return cols // 2
    fraction = (math.log10(freq_hz) - math.log10(f_min)) / (math.log10(f_max) - math.log10(f_min))
    return min(max(round(fraction * (cols - 1)), 0), cols - 1)


def value_row(value: float, low: float, high: float, rows: int) -> int | None:
    """The row (0 at the top) of ``value`` on a linear axis, None if it is not a number."""
    if not math.isfinite(value):
        return None
    fraction = (high - value) / ((high - low) or 1.0)
    return min(max(round(fraction * (rows - 1)), 0), rows - 1)


def bode_limits(points: Sequence[BodePoint]) -> tuple[tuple[float, float], tuple[float, float]]:
    """(magnitude dB low, high) and (phase deg low, high): the -3 dB and -90 deg lines always in
    view, rounded out to 3 dB and 45 deg."""
    mags = [pt.mag_db for pt in points if math.isfinite(pt.mag_db)]
    phases = [pt.phase_deg for pt in points if math.isfinite(pt.phase_deg)]
    mag_low = min([-6.0, *mags])
    mag_high = max([3.0, *mags])
    phase_low = min([-135.0, *phases])
    phase_high = max([0.0, *phases])
    return (
        (math.floor(mag_low / 3.0) * 3.0, math.ceil(mag_high / 3.0) * 3.0),
        (math.floor(phase_low / 45.0) * 45.0, math.ceil(phase_high / 45.0) * 45.0),
    )
