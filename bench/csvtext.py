"""Numeric columns as the CSV text Python writes for them, in bulk.

``csv.writer`` writes a float as ``repr(x)`` (the shortest decimal that reads back as ``x``)
and an int as ``str(n)``, one object at a time: an hour of 500 Hz telemetry is some 80 million
of them. :func:`write_csv` writes exactly the same bytes (the ``excel`` dialect: ``,`` and
``\\r\\n``, nothing quoted) from numpy arrays, a block of rows at a time:

- an int is its digits, four at a time from a table;
- a float whose shortest decimal has at most 15 significant digits (the decimals of exact
  quotients like ``tick / 2000`` or ``raw * 60 / 4096``) is found by scaling it to a 15-digit
  integer: a decimal of 15 digits or fewer that reads back as ``x`` is the only one (a double
  carries 15 decimal digits exactly), so it is ``repr``'s;
- one of 16 or 17 digits with a small enough fraction (host times, ``ns / 1e9``) is checked in
  exact integer arithmetic against the interval of reals that round to it: the nearest decimal
  of 16, else of 17 digits, that lies in it;
- anything else (other 16-17 digit fractions, tiny or huge numbers, infinities) goes through
  ``repr`` itself; NaN is an empty cell.

A block of rows is one byte matrix: each column a fixed-width cell per row (sign, integer
digits right-aligned, point, fraction digits left-aligned) with NUL bytes where a value is
shorter, and the separators; the NULs are then taken out (``bytes.translate``). A text column
at the end of the rows (the hex of the raw link bytes, of any length) is put in between.
"""

from __future__ import annotations

import functools
import math
import os
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import IO, Any, Final

import numpy as np

from bench.bulk import ranges_mask

__all__ = ["HexColumn", "float_words", "int_words", "write_csv"]

_BLOCK_ROWS: Final = 16_384
_THREADS: Final = min(4, os.cpu_count() or 1)
_P10: Final = np.array([10**k for k in range(19)], dtype=np.int64)
_P10F: Final = np.array([10.0**k for k in range(23)])  # exact


@dataclass(frozen=True)
class HexColumn:
    """A column of bytes written as hex: item ``i`` is ``data[start[i]:start[i] +
    length[i]].hex()`` (the items one after the other in ``data``)."""

    data: bytes
    start: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return len(self.length)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        """The hex strings, as an object array."""
        data = self.data
        spans = zip(self.start.tolist(), self.length.tolist(), strict=True)
        return np.array([data[s : s + n].hex() for s, n in spans], dtype=object)


def _group_table(strip: str) -> np.ndarray:
    """The 4-digit groups "0000".."9999" as little-endian uint32 (the digit bytes in memory
    order), with their leading or trailing zeros as NUL (``strip`` "leading"/"trailing") or not
    (``""``)."""
    groups = [f"{k:04d}" for k in range(10_000)]
    if strip == "leading":
        groups = [g.lstrip("0").rjust(4, "\0") for g in groups]
    elif strip == "trailing":
        groups = [g.rstrip("0").ljust(4, "\0") for g in groups]
    return np.frombuffer("".join(groups).encode(), dtype="<u4").copy()


_DIGITS4: Final = _group_table("")
_LEADING4: Final = _group_table("leading")  # the highest group of a number
_TRAILING4: Final = _group_table("trailing")  # the last group of a fraction


def _word(text: bytes) -> int:
    """A cell word: ``text`` right-aligned in four bytes, NULs before."""
    return int(np.frombuffer(text.rjust(4, b"\0"), dtype="<u4")[0])


_SIGN, _POINT, _COMMA, _ZERO = _word(b"-"), _word(b"."), _word(b","), _word(b"0")
_CRLF = _word(b"\r\n")


def _groups(values: np.ndarray) -> np.ndarray:
    """Non-negative int64 values in base 10000, the most significant group first: an
    ``(n, groups)`` int64 matrix with as many groups as the largest value needs."""
    out = []
    rest = values
    while True:
        rest, low = np.divmod(rest, 10_000)
        out.append(low)
        if not rest.any():
            break
    return out[0][:, None] if len(out) == 1 else np.stack(out[::-1], axis=1)


def _integer_words(values: np.ndarray) -> np.ndarray:
    """Decimal digits of non-negative int64 values, right-aligned with NULs before (0 is
    "0"), four to a word: an ``(n, groups)`` uint32 matrix."""
    if values.max(initial=0) < 10_000:  # one group: its leading zeros off, "0" for 0
        return np.where(values > 0, _LEADING4[values], _ZERO).astype("<u4")[:, None]
    groups = _groups(values)
    out = np.empty(groups.shape, dtype="<u4")
    above = np.zeros(len(values), dtype=bool)  # a nonzero group before this one
    for g in range(groups.shape[1]):
        low = groups[:, g]
        out[:, g] = np.where(above, _DIGITS4[low], _LEADING4[low])
        above |= low > 0
    out[:, -1] = np.where(above, out[:, -1], _ZERO)
    return out


def _fraction_words(fraction: np.ndarray, decimals: np.ndarray) -> np.ndarray:
    """Fractions of ``decimals`` digits (at least 1): their digits left-aligned, their
    trailing zeros but the first digit NUL, four to a word (the first word may start with
    NULs): an ``(n, groups)`` uint32 matrix."""
    most = int(decimals.max(initial=1))
    width = -(-most // 4)  # words
    groups = _groups(fraction * _P10[most - decimals])  # the fractions scaled to ``most`` digits
    if groups.shape[1] < width:
        pad = np.zeros((len(fraction), width - groups.shape[1]), np.int64)
        groups = np.concatenate((pad, groups), axis=1)
    out = np.empty(groups.shape, dtype="<u4")
    after = np.zeros(len(fraction), dtype=bool)  # a nonzero group after this one
    for g in range(width - 1, -1, -1):
        low = groups[:, g]
        out[:, g] = np.where(after, _DIGITS4[low], _TRAILING4[low])
        after |= low > 0
    first = 4 * width - most  # the fraction's first digit; before it, zeros of the scaling
    chars = out.view(np.uint8).reshape(len(fraction), 4 * width)  # a view of ``out``
    chars[:, :first] = 0
    chars[:, first] = np.where(after, chars[:, first], ord("0"))  # a zero fraction is "0"
    return out


def _string_words(strings: list[str]) -> np.ndarray:
    """Strings (without NUL) left-aligned in words: an ``(n, words)`` uint32 matrix."""
    if not strings:
        return np.zeros((0, 1), dtype="<u4")
    fixed = np.array([s.encode() for s in strings])
    width = -(-max(fixed.dtype.itemsize, 1) // 4) * 4
    chars = np.zeros((len(strings), width), dtype=np.uint8)
    chars[:, : fixed.dtype.itemsize] = fixed.view(np.uint8).reshape(len(strings), -1)
    return chars.view("<u4")


def _sign_words(negative: np.ndarray) -> list[np.ndarray]:
    """The sign word column, if any value is negative."""
    if not negative.any():
        return []
    return [np.where(negative, _SIGN, 0).astype("<u4")[:, None]]


_SMALL: Final = (-(1 << 15), 1 << 16)  # the ints of int16 and uint16, from a table


@functools.cache
def _small_table() -> np.ndarray:
    """The cells of every int of ``_SMALL``: two words each."""
    text = b"".join(str(v).encode().rjust(8, b"\0") for v in range(*_SMALL))
    return np.frombuffer(text, dtype="<u4").reshape(-1, 2).copy()


def int_words(values: np.ndarray) -> list[np.ndarray]:
    """``str(v)`` of each integer, as word columns (NULs are no text)."""
    values = np.asarray(values)
    big = values.dtype == np.uint64 and len(values) and int(values.max()) > np.iinfo(np.int64).max
    values = values if big else values.astype(np.int64)
    if big or ((values < 0).any() and (values == np.iinfo(np.int64).min).any()):
        return [_string_words([str(v) for v in values.tolist()])]
    if len(values) and values.min() >= _SMALL[0] and values.max() < _SMALL[1]:
        return [_small_table()[values - _SMALL[0]]]
    negative = values < 0
    return [*_sign_words(negative), _integer_words(np.abs(values))]


def _float_parts(
    x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The integer part, fraction digits and number of decimals of ``repr`` of each float,
    and which are found (the others need ``repr`` itself; zeros and NaNs are found)."""
    n = len(x)
    ax = np.abs(x)
    integer = np.zeros(n, dtype=np.int64)
    fraction = np.zeros(n, dtype=np.int64)
    decimals = np.ones(n, dtype=np.int64)
    done = (x == 0) | np.isnan(x)
    with np.errstate(all="ignore"):
        # at most 15 significant digits: scaled to a 15-digit integer, if it reads back; its
        # integer part is that of x (a decimal of 15 digits or fewer is the only one near x)
        short = ~done & (ax >= 1e-4) & (ax < 1e15)
        digits = np.floor(np.log10(np.where(short, ax, 1.0))).astype(np.int64) + 1
        scale = np.clip(15 - digits, 0, 18)
        scaled = np.rint(ax * _P10F[scale])
        short &= (scaled < 1e15) & (scaled / _P10F[scale] == ax)
        whole = np.floor(ax)
    integer[short] = whole[short]
    fraction[short] = scaled[short].astype(np.int64) - integer[short] * _P10[scale[short]]
    decimals[short] = np.maximum(scale[short], 1)
    done |= short
    rows = np.flatnonzero(~done & np.isfinite(x) & (ax >= 1.0) & (ax < 1e15))
    if len(rows):
        found, i_part, f_part, d = _exact_16_17(ax[rows])
        rows, i_part, f_part, d = rows[found], i_part[found], f_part[found], d[found]
        integer[rows], fraction[rows], decimals[rows] = i_part, f_part, d
        done[rows] = True
    return integer, fraction, decimals, done


def float_words(values: np.ndarray) -> list[np.ndarray]:
    """``repr(v)`` of each float (float64 values; NaN gives no text), as word columns."""
    x = np.asarray(values, dtype=np.float64)
    n = len(x)
    integer, fraction, decimals, done = _float_parts(x)
    empty = np.isnan(x)
    rest = np.flatnonzero(~done)
    if len(rest):  # these are repr's, in a column of their own
        empty[rest] = True
    words = [
        *_sign_words(np.signbit(x) & ~empty),
        _integer_words(integer),
        np.full((n, 1), _POINT, dtype="<u4"),
        _fraction_words(fraction, decimals),
    ]
    if empty.any():
        for block in words:
            block[empty] = 0
    if len(rest):
        strings = _string_words([repr(v) for v in x[rest].tolist()])
        extra = np.zeros((n, strings.shape[1]), dtype="<u4")
        extra[rest] = strings
        words.append(extra)
    return words


def _exact_16_17(ax: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For positive floats 1 <= x < 1e15 whose shortest decimal has more than 15 digits: which
    are solved here, and their integer part, fraction digits and number of decimals.

    ``x = I + f / 2**k`` exactly (``k`` fractional bits). A decimal of ``d`` decimals reads back
    as ``x`` if it lies within half a unit in the last place of ``x`` (on the boundary: if the
    significand is even, ties-to-even); the nearest of 16 significant digits, else of 17, is
    the one ``repr`` gives. Solved only where the integer arithmetic fits in 63 bits, and not
    at an exact tie between two candidates (left to repr)."""
    _, exponent = np.frexp(ax)
    bits = (53 - exponent).astype(np.int64)  # fractional bits of the significand
    significand = np.ldexp(ax, bits).astype(np.int64)
    whole = significand >> bits
    frac = significand & ((np.int64(1) << bits) - 1)
    even = (significand & 1) == 0
    int_digits = np.maximum(np.searchsorted(_P10, whole, side="right"), 1)
    found = np.zeros(len(ax), dtype=bool)
    out_fraction = np.zeros(len(ax), dtype=np.int64)
    out_decimals = np.zeros(len(ax), dtype=np.int64)
    tied = np.zeros(len(ax), dtype=bool)
    for digits in (16, 17):
        decimals = digits - int_digits
        todo = ~found & ~tied & (decimals >= 1)
        # |g * 2**(k+1) - 2 f 10**d| <= 10**d must not overflow: k + 1 + d log2(10) < 62
        todo &= bits + 1 + np.ceil(decimals * math.log2(10)).astype(np.int64) < 62
        rows = np.flatnonzero(todo)
        if not len(rows):
            continue
        k = bits[rows]
        d = decimals[rows]
        scaled = frac[rows] * _P10[d]  # f * 10**d, over 2**k
        half = np.int64(1) << (k - 1)
        g = (scaled + half) >> k  # the nearest d-decimal fraction
        tie = (scaled & ((np.int64(1) << k) - 1)) == half
        error = np.abs((g << (k + 1)) - 2 * scaled)  # 2 |g/10**d - f/2**k| * 10**d * 2**k
        inside = (error < _P10[d]) | ((error == _P10[d]) & even[rows])
        ok = inside & ~tie & (g < _P10[d])
        tied[rows[tie]] = True  # two candidates as near: left to repr
        rows = rows[ok]
        found[rows] = True
        out_fraction[rows] = g[ok]
        out_decimals[rows] = d[ok]
    return found, whole, out_fraction, out_decimals


def _words(column: np.ndarray) -> list[np.ndarray]:
    if column.dtype.kind == "f":
        return float_words(column)
    if column.dtype.kind in "iu":
        return int_words(column)
    return [_string_words([str(v) for v in column.tolist()])]


def _column_words(column: np.ndarray) -> Callable[[slice], list[np.ndarray]]:
    """The word columns of blocks of ``column``. A float column that would mostly go through
    ``repr`` (values computed through a nonlinear model, of 17 digits) but takes few distinct
    values (it is computed from a few thousand encoder counts) is formatted once per value."""
    if column.dtype.kind == "f" and len(column) > 4 * _BLOCK_ROWS:
        x = column.astype(np.float64, copy=False)
        sample = x[:: len(x) // _BLOCK_ROWS]
        if np.count_nonzero(~_float_parts(sample)[3]) > len(sample) // 8:
            bits, inverse = np.unique(x.view(np.int64), return_inverse=True)  # -0.0 too
            if len(bits) < len(x) // 4:
                words = np.concatenate(float_words(bits.view(np.float64)), axis=1)
                return lambda block: [words[inverse[block]]]
    return lambda block: _words(column[block])


def _lines(columns: list[list[np.ndarray]], hex_tail: HexColumn | None) -> bytes:
    """The CSV lines of a block of rows: the columns' words joined by commas (and the hex of
    ``hex_tail`` as the last field), each line ended by CRLF; NULs are no text."""
    n = len(columns[0][0]) if columns else len(hex_tail or ())
    comma = np.full((n, 1), _COMMA, dtype="<u4")
    parts: list[np.ndarray] = []
    for k, words in enumerate(columns):
        parts.extend(words)
        if k < len(columns) - 1 or hex_tail is not None:
            parts.append(comma)
    parts.append(np.full((n, 1), _CRLF, dtype="<u4"))
    matrix = np.concatenate(parts, axis=1)
    heads = matrix.tobytes().translate(None, b"\0")
    if hex_tail is None:
        return heads
    # the hex goes between each row's cells and its CRLF
    head_length = np.count_nonzero(matrix.view(np.uint8).reshape(n, -1), axis=1) - 2
    first = int(hex_tail.start[0]) if n else 0
    stop = int(hex_tail.start[-1] + hex_tail.length[-1]) if n else 0
    tail = np.frombuffer(hex_tail.data[first:stop].hex().encode(), dtype=np.uint8)
    tail_length = 2 * hex_tail.length
    line_start = np.cumsum(head_length + tail_length + 2) - (head_length + tail_length + 2)
    total = len(heads) + len(tail)
    at = line_start + head_length
    in_tail = ranges_mask(total, at, at + tail_length)
    out = np.empty(total, dtype=np.uint8)
    out[in_tail] = tail
    out[~in_tail] = np.frombuffer(heads, dtype=np.uint8)
    return out.tobytes()


def write_csv(stream: IO[bytes], header: bytes, columns: Sequence[np.ndarray | HexColumn]) -> None:
    """Write ``header`` then the rows of ``columns`` (numeric arrays, and a HexColumn last if
    any) to the binary ``stream``, as ``csv.writer`` writes their values. Blocks of rows are
    made side by side (numpy lets other threads run while it computes) and written in order."""
    stream.write(header)
    hex_tail = columns[-1] if isinstance(columns[-1], HexColumn) else None
    arrays = [np.asarray(c) for c in columns if not isinstance(c, HexColumn)]
    if len(arrays) + (hex_tail is not None) != len(columns):
        raise ValueError("only the last column may be a HexColumn")
    n = len(columns[0])
    makers = [_column_words(c) for c in arrays]

    def lines(first: int) -> bytes:
        block = slice(first, min(first + _BLOCK_ROWS, n))
        tail = None
        if hex_tail is not None:
            tail = HexColumn(hex_tail.data, hex_tail.start[block], hex_tail.length[block])
        return _lines([make(block) for make in makers], tail)

    if _THREADS == 1:
        for first in range(0, n, _BLOCK_ROWS):
            stream.write(lines(first))
        return
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        pending: deque[Future[bytes]] = deque()
        for first in range(0, n, _BLOCK_ROWS):
            pending.append(pool.submit(lines, first))
            if len(pending) > 2 * _THREADS:
                stream.write(pending.popleft().result())
        while pending:
            stream.write(pending.popleft().result())
