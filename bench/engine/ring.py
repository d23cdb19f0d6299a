"""The telemetry ring: the link engine writes every telemetry sample into a memory-mapped file,
clients read what is new at their own pace. Nothing a client does (a frozen UI, a slow reader)
can hold up the writer, and a client never receives one call per sample.

Layout (little-endian, int64 throughout): a header of ``HEADER_FIELDS``, then ``capacity`` rows of
``ROW_COLUMNS`` (the raw protocol columns of ``bench.telemetry.RAW_COLUMNS`` and the host receive
time). The writer stores a frame's rows first and then advances ``rows_written``; a reader copies
the rows it has not seen and keeps only those the writer cannot have overwritten meanwhile
(``rows_written`` read again after the copy), so a reader lapped by the writer loses the oldest
rows, never reads torn ones.
"""

from __future__ import annotations

import mmap
import os
import tempfile
from pathlib import Path

import numpy as np

import protocol as p
from bench.errors import EngineError
from bench.telemetry import RAW_COLUMNS

MAGIC = 0x31474E4952434641  # "AFCRING1"
HEADER_FIELDS = (
    "magic",
    "capacity",
    "rows_written",  # total rows ever written (a cursor for readers)
    "last_tick",  # tick of the latest frame (-1: none yet)
    "epoch",  # OBC restarts seen (bench.link.Link.epoch)
    "obc_ticks_elapsed",  # OBC time since the session opened, summed across restarts
    "frames_written",
    "reserved",
)
ROW_COLUMNS = (*RAW_COLUMNS, "host_time_ns")
_MAP_POPULATE = getattr(mmap, "MAP_POPULATE", 0)  # Linux
DEFAULT_CAPACITY = 120_000  # 60 s of full-rate (2 kHz) samples, 4 min at 500 Hz: 9.6 MB
_H = {name: index for index, name in enumerate(HEADER_FIELDS)}
_SAMPLES = p.messages.SAMPLES_PER_FULL_FRAME


def ring_size_bytes(capacity: int) -> int:
    return 8 * (len(HEADER_FIELDS) + capacity * len(ROW_COLUMNS))


def create_ring_file(capacity: int = DEFAULT_CAPACITY) -> Path:
    """A new, zeroed ring file in shared memory (``/dev/shm``) where there is one."""
    folder = "/dev/shm" if os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    size = ring_size_bytes(capacity)
    try:
        fd, name = tempfile.mkstemp(prefix="afc-bench-ring-", dir=folder)
    except OSError as error:
        raise EngineError(f"cannot make the telemetry ring in {folder}: {error}") from error
    try:
        # the space taken now (on tmpfs a truncate takes none, and a full /dev/shm would be a
        # SIGBUS at the first write into the mapping)
        os.posix_fallocate(fd, 0, size)
    except OSError as error:  # no room (or a file size limit): say what was wanted, and where
        Path(name).unlink(missing_ok=True)
        raise EngineError(
            f"cannot make the link engine's telemetry ring ({size / 1e6:.1f} MB) in {folder}: "
            f"{error.strerror or error}"
        ) from error
    finally:
        os.close(fd)
    try:
        ring = TelemetryRing(Path(name), capacity=capacity, create=True)
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise
    ring.close()
    return Path(name)


class TelemetryRing:
    """A mapping of a ring file: ``write_frame`` in the engine, ``read_since`` in a client."""

    def __init__(self, path: Path, *, capacity: int | None = None, create: bool = False) -> None:
        self.path = Path(path)
        with open(self.path, "r+b") as handle:
            # every page mapped at once: the ring's memory is taken at the start, not page by
            # page as it first fills (no page faults in the reader thread, no resident memory
            # growing for its first minutes)
            self._map = mmap.mmap(handle.fileno(), 0, flags=mmap.MAP_SHARED | _MAP_POPULATE)
        words = np.frombuffer(self._map, dtype="<i8")
        self._header = words[: len(HEADER_FIELDS)]
        if create:
            assert capacity is not None
            self._header[:] = 0
            self._header[_H["capacity"]] = capacity
            self._header[_H["last_tick"]] = -1
            self._header[_H["magic"]] = MAGIC
        if int(self._header[_H["magic"]]) != MAGIC:
            raise ValueError(f"{self.path} is not a telemetry ring")
        self.capacity = int(self._header[_H["capacity"]])
        rows = words[len(HEADER_FIELDS) : len(HEADER_FIELDS) + self.capacity * len(ROW_COLUMNS)]
        self._rows = rows.reshape(self.capacity, len(ROW_COLUMNS))

    # ------------------------------------------------------------------ writer (the engine)

    def write_frame(self, msg: p.Telemetry | p.TelemetryFull, host_ns: int) -> None:
        """Append a frame's samples (one, or four for a full-rate frame); never blocks."""
        header, rows, capacity = self._header, self._rows, self.capacity
        written = int(header[2])
        if isinstance(msg, p.TelemetryFull):
            for k, s in enumerate(msg.samples):
                rows[(written + k) % capacity] = (
                    msg.tick - (_SAMPLES - 1 - k),
                    *s[:6],
                    msg.state,
                    s.flags,
                    host_ns,
                )
            written += len(msg.samples)
        else:
            rows[written % capacity] = (*msg, host_ns)
            written += 1
        header[3] = msg.tick
        header[6] += 1
        header[2] = written  # last: the rows are in place before a reader can see them

    def set_counters(self, *, epoch: int, obc_ticks_elapsed: int) -> None:
        self._header[_H["epoch"]] = epoch
        self._header[_H["obc_ticks_elapsed"]] = obc_ticks_elapsed

    # ------------------------------------------------------------------ readers (clients)

    @property
    def rows_written(self) -> int:
        return int(self._header[_H["rows_written"]])

    @property
    def last_tick(self) -> int:
        return int(self._header[_H["last_tick"]])

    @property
    def epoch(self) -> int:
        return int(self._header[_H["epoch"]])

    @property
    def obc_ticks_elapsed(self) -> int:
        return int(self._header[_H["obc_ticks_elapsed"]])

    @property
    def frames_written(self) -> int:
        return int(self._header[_H["frames_written"]])

    def read_since(self, cursor: int) -> tuple[int, np.ndarray]:
        """The rows written since ``cursor`` (at most the newest ``capacity``), as an array of
        shape (n, len(ROW_COLUMNS)), and the new cursor."""
        end = self.rows_written
        start = max(cursor, end - self.capacity)
        if start >= end:
            return end, np.empty((0, len(ROW_COLUMNS)), dtype=np.int64)
        index = np.arange(start, end) % self.capacity
        copied = self._rows[index].copy()
        # rows the writer may have overwritten while they were copied
        overwritten = self.rows_written - self.capacity - start
        if overwritten > 0:
            copied = copied[overwritten:]
        return end, copied

    @staticmethod
    def columns(rows: np.ndarray) -> dict[str, np.ndarray]:
        """Rows from ``read_since`` as named columns (ROW_COLUMNS)."""
        return {name: rows[:, i] for i, name in enumerate(ROW_COLUMNS)}

    def close(self) -> None:
        self._header = self._rows = None  # type: ignore[assignment]
        try:
            self._map.close()
        except BufferError:  # an array still refers to the mapping: the OS frees it at exit
            pass
