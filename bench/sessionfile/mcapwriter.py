"""The recorder's MCAP writer: mcap's Writer with its chunks compressed at zstd level 19, and
:func:`close_chunk`."""

from __future__ import annotations

import threading
import types
from collections.abc import Callable
from typing import Final

import zstandard
from mcap.writer import Writer

__all__ = ["ZSTD_LEVEL", "SessionWriter", "close_chunk"]

# zstd level of the chunks: mcap's writer compresses at zstandard's default (3); 19 makes the
# files about 12 % smaller (benchmarks/recorder.py) for about 10 ms of one core per 0.75 s chunk
ZSTD_LEVEL: Final = 19


class _LeveledZstd:
    """What mcap's chunk code uses of the ``zstandard`` module (``compress``), at ``level``."""

    def __init__(self, level: int) -> None:
        self._compressor = threading.local()
        self.level = level

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._compressor, "value", None)
        if compressor is None:  # a ZstdCompressor is not thread-safe: one per thread
            compressor = zstandard.ZstdCompressor(level=self.level)
            self._compressor.value = compressor
        return compressor.compress(data)


def _finalize_chunk_at(level: int) -> Callable[..., None] | None:
    """mcap's own chunk-finishing method (``Writer.__finalize_chunk``: compress the chunk, write
    it and its message indexes) as a function whose ``zstandard`` compresses at ``level``; None
    if this mcap finishes chunks some other way (its Writer then keeps its own level)."""
    original = getattr(Writer, "_Writer__finalize_chunk", None)
    code = getattr(original, "__code__", None)
    if original is None or code is None or "zstandard" not in code.co_names:
        return None
    namespace = {**original.__globals__, "zstandard": _LeveledZstd(level)}
    return types.FunctionType(code, namespace, code.co_name, original.__defaults__)


class SessionWriter(Writer):
    """mcap's Writer, with the chunks compressed at ``ZSTD_LEVEL``.

    mcap's Writer has no option for the zstd level: it calls its module's
    ``zstandard.compress`` (level 3). This subclass runs the very same chunk code with a
    ``zstandard`` of its own, so that only the recorder's files are compressed at level 19:
    ``mcap.writer`` is left as it is, and so is every other Writer in the process (recovery,
    tests, other tools)."""

    _finalize = _finalize_chunk_at(ZSTD_LEVEL)
    if _finalize is not None:  # the method Writer calls as self.__finalize_chunk()
        _Writer__finalize_chunk = _finalize
    del _finalize


def close_chunk(writer: Writer) -> None:
    """Finish the MCAP chunk in progress (if it holds a message) and flush the stream to the OS.

    mcap's public ``Writer.flush()`` does exactly this (mcap 1.6, the release this project is
    tested with); a release without it only has the private ``__finalize_chunk``, which
    ``flush()`` wraps, so that is called instead.
    """
    flush = getattr(writer, "flush", None)
    if flush is not None:
        flush()
        return
    writer._Writer__finalize_chunk()  # type: ignore[attr-defined]  # mcap < flush()
    stream = writer._Writer__stream  # type: ignore[attr-defined]
    stream.flush()
