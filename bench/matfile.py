"""MATLAB 5 files of large tables, written in bulk.

``scipy.io.savemat`` writes a cell array one element at a time (a few microseconds each, and the
hex of every raw link read of an hour is millions of them) and compresses each variable in one
zlib call at level 6. :func:`write_mat` writes the same variables (``scipy.io.loadmat`` reads
back the same content; before compression the bytes are scipy's, byte for byte,
``tests/recording/test_export_bulk.py``): a struct of column vectors (float64 or int64) and cell
columns of ASCII strings (the hex of the raw bytes) is laid out with numpy, any other variable
by scipy itself. Each variable is deflated at ``ZLIB_LEVEL`` (ISA-L's deflate when installed)
as a zlib stream of independent blocks compressed side by side, as ``pigz`` does.
"""

from __future__ import annotations

import importlib
import itertools
import os
from collections.abc import Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any, Final

import numpy as np
from scipy.io.matlab._mio5 import MatFile5Writer

from bench.csvtext import HexColumn

try:  # ISA-L's deflate: four times as fast as zlib's fastest level, at about its ratio
    # (imported by name: mypy then takes either module alike, with isal installed or not)
    _zlib = importlib.import_module("isal.isal_zlib")
except ImportError:  # pragma: no cover - an install without it: zlib itself
    _zlib = importlib.import_module("zlib")

__all__ = ["ZLIB_LEVEL", "write_mat"]

# deflate level of the variables (ISA-L's 0..3, or zlib's): scipy's zlib at its default (6)
# takes 25 times as long for files about 10 % smaller (benchmarks/session_read.py)
ZLIB_LEVEL: Final = 1
_BLOCK: Final = 8 << 20  # bytes deflated as one independent block
_CELL_ROWS: Final = 32_768  # cells laid out as one matrix

# MAT 5 data types and array classes
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_DOUBLE, _MI_INT64 = 1, 5, 6, 9, 12
_MI_MATRIX, _MI_COMPRESSED, _MI_UTF8 = 14, 15, 16
_MX_CELL, _MX_STRUCT, _MX_CHAR, _MX_DOUBLE, _MX_INT64 = 1, 2, 4, 6, 14
_NUMERIC: Final = {
    np.dtype("<f8"): (_MI_DOUBLE, _MX_DOUBLE),
    np.dtype("<i8"): (_MI_INT64, _MX_INT64),
}


def _u32(*values: int) -> bytes:
    return np.array(values, dtype="<u4").tobytes()


def _element(mdtype: int, data: bytes) -> bytes:
    """A data element (small-element form for up to 4 bytes), padded to 8 bytes."""
    if len(data) <= 4:
        return _u32((len(data) << 16) | mdtype) + data.ljust(4, b"\0")
    return _u32(mdtype, len(data)) + data + b"\0" * (-len(data) % 8)


def _header(mclass: int, dims: tuple[int, ...], name: bytes, size: int) -> bytes:
    """A matrix's tag, flags, dimensions and name; ``size`` the bytes that follow them."""
    body = (
        _u32(_MI_UINT32, 8, mclass, 0)
        + _element(_MI_INT32, np.array(dims, dtype="<i4").tobytes())
        + _element(_MI_INT8, name)
    )
    return _u32(_MI_MATRIX, len(body) + size) + body


def _numeric(column: np.ndarray) -> list[Any]:
    mdtype, mclass = _NUMERIC[column.dtype]
    data = np.ascontiguousarray(column).data.cast("B")
    element = _u32(mdtype, len(data))  # n >= 2: never a small element, no padding
    return [_header(mclass, (len(column), 1), b"", len(element) + len(data)), element, data]


def _windows(padded: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` bytes of ``padded`` (a text with at least ``width`` zeros after it) from
    each of ``starts``, one row each."""
    return np.lib.stride_tricks.sliding_window_view(padded, width)[starts]


def _hex_cells(column: HexColumn) -> list[Any]:
    """A cell column of the hex strings (each a 1 x L char array, UTF-8 data), laid out as
    scipy writes it: per cell a 56-byte header (matrix tag, flags, dims, empty name, data tag;
    up to 4 bytes of data inside it), then the data padded to 8 bytes."""
    n = len(column)
    chars = (2 * column.length).astype(np.int64)
    starts = 2 * column.start.astype(np.int64)
    small = chars <= 4
    data = np.where(small, 0, chars + (-chars % 8))  # bytes after the 56 of the header
    text = np.frombuffer(column.data.hex().encode() + bytes(int(data.max(initial=4))), np.uint8)
    heads = np.zeros((n, 14), dtype="<u4")
    heads[:, 0] = _MI_MATRIX
    heads[:, 1] = 48 + data
    heads[:, 2:6] = (_MI_UINT32, 8, _MX_CHAR, 0)
    heads[:, 6:8] = (_MI_INT32, 8)
    heads[:, 8] = np.where(chars > 0, 1, 0)  # an empty string is 0 x 0
    heads[:, 9] = chars
    heads[:, 10] = _MI_INT8  # the empty name, as a small element
    heads[:, 12] = np.where(small, (chars << 16) | _MI_UTF8, _MI_UTF8)
    heads[:, 13] = np.where(small, 0, chars)
    head_bytes = heads.view(np.uint8).reshape(n, 56)
    inline = _windows(text, starts, 4) * (np.arange(4) < chars[:, None])
    head_bytes[small, 52:] = inline[small]
    body = []
    for first in range(0, n, _CELL_ROWS):
        stop = min(first + _CELL_ROWS, n)
        # a matrix as wide as its rows' longest cell; a long one gets a matrix of its own
        long = data[first:stop] > 1024
        edges = first + np.flatnonzero(np.diff(long.astype(np.int8))) + 1
        for a, b in itertools.pairwise([first, *edges.tolist(), stop]):
            rows = slice(a, b)
            width = int(data[rows].max(initial=0))
            cells = np.empty((b - a, 56 + width), dtype=np.uint8)
            cells[:, :56] = head_bytes[rows]
            if width:
                shown = np.where(small[rows], 0, chars[rows])[:, None]
                cells[:, 56:] = _windows(text, starts[rows], width) * (np.arange(width) < shown)
            body.append(cells[np.arange(56 + width) < (56 + data[rows])[:, None]].tobytes())
    size = sum(len(part) for part in body)
    return [_header(_MX_CELL, (n, 1), b"", size), *body]


def _fits(table: Any) -> bool:
    """Whether :func:`_struct` writes ``table`` as scipy would (else scipy writes it)."""
    if not isinstance(table, Mapping) or not table:
        return False
    names = list(table)
    if any(not name or name[0] in "_0123456789" or not name.isascii() for name in names):
        return False
    for value in table.values():
        if isinstance(value, HexColumn):
            if len(value) < 2:
                return False
        elif not (isinstance(value, np.ndarray) and value.dtype in _NUMERIC and value.ndim == 1):
            return False
        elif len(value) < 2:
            return False
    return True


def _struct(name: str, table: Mapping[str, Any]) -> list[Any]:
    """The parts of a 1 x 1 struct of columns, as scipy's VarWriter5 writes it."""
    names = [field.encode() for field in table]
    width = max(len(field) for field in names) + 1
    fields = [
        _element(_MI_INT32, np.array([width], dtype="<i4").tobytes()),
        _element(_MI_INT8, b"".join(field.ljust(width, b"\0") for field in names)),
    ]
    for value in table.values():
        fields.extend(_hex_cells(value) if isinstance(value, HexColumn) else _numeric(value))
    size = sum(len(part) for part in fields)
    return [_header(_MX_STRUCT, (1, 1), name.encode("latin1"), size), *fields]


def _deflate(block: Any, level: int, last: bool) -> bytes:
    compressor = _zlib.compressobj(level, _zlib.DEFLATED, -15)
    flush = _zlib.Z_FINISH if last else _zlib.Z_FULL_FLUSH
    return compressor.compress(block) + compressor.flush(flush)


def _pieces(parts: list[Any]) -> Iterator[Any]:
    """``parts`` (bytes-like) as pieces of about ``_BLOCK`` bytes (a piece of one part is a
    view of it, not a copy)."""
    current: list[Any] = []
    size = 0
    for part in parts:
        view = memoryview(part).cast("B")
        while len(view):
            take = view[: _BLOCK - size]
            current.append(take)
            size += len(take)
            view = view[len(take) :]
            if size == _BLOCK:
                yield current[0] if len(current) == 1 else b"".join(current)
                current, size = [], 0
    if current or not size:
        yield b"".join(current)


def _compressed(parts: list[Any], pool: ThreadPoolExecutor, level: int) -> list[Any]:
    """A miCOMPRESSED element of ``parts``: one zlib stream whose deflate blocks (of
    ``_BLOCK`` bytes each, independent) are compressed side by side."""
    pieces = list(_pieces(parts))
    checksum = 1
    for piece in pieces:
        checksum = _zlib.adler32(piece, checksum)
    last = len(pieces) - 1
    deflated = list(pool.map(lambda k: _deflate(pieces[k], level, k == last), range(len(pieces))))
    length = 2 + sum(len(d) for d in deflated) + 4
    return [_u32(_MI_COMPRESSED, length), b"\x78\x01", *deflated, checksum.to_bytes(4, "big")]


def write_mat(stream: IO[bytes], content: Mapping[str, Any], level: int = ZLIB_LEVEL) -> None:
    """Write the variables of ``content`` (as ``scipy.io.savemat(..., do_compression=True,
    long_field_names=True, oned_as="column")`` would; HexColumn values as cell columns of
    their hex) to the binary ``stream``."""
    writer = MatFile5Writer(
        stream, do_compression=True, unicode_strings=True, long_field_names=True, oned_as="column"
    )
    writer.write_file_header()
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        for name, value in content.items():
            if _fits(value):
                stream.writelines(_compressed(_struct(name, value), pool, level))
            else:
                writer.put_variables({name: _plain(value)}, write_header=False)


def _plain(value: Any) -> Any:
    """``value`` with its HexColumns as arrays of hex strings (what scipy writes as cells)."""
    if isinstance(value, HexColumn):
        return np.asarray(value)
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value
