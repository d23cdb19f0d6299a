"""The raw link bytes of a session put back together, in bulk (reader side of the deduplication
of :mod:`bench.sessionfile.encode`).

``/link/raw_rx`` keeps each read's residue; the telemetry frames it lacks are re-encoded from
their ``/obc/telemetry`` records and put back where ``stream_skip`` places them.
``/link/raw_tx`` keeps every write but the SETPOINT frames, which are re-encoded from
``/bench/setpoints`` and merged in by host time (ties by sequence number). Frames are encoded and
checksummed as whole arrays (one row per frame), and the streams assembled with byte masks, so
that an hour of 500 Hz traffic is rebuilt without a Python object per frame.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Final

import numpy as np

from bench.bulk import ranges_mask
from protocol.framing import CRC_INIT, FRAME_OVERHEAD, HEADER_SIZE, SYNC

__all__ = ["RawStream", "encode_frames", "frame_seqs", "merge_tx", "rebuild_rx"]


@dataclass(frozen=True)
class RawStream:
    """The reads or writes of one direction, in order: item ``i`` is ``data[start[i]:start[i] +
    length[i]]``, at ``log_time_ns[i]`` and ``host_time_ns[i]`` (int64 arrays, times to 1 us)."""

    log_time_ns: np.ndarray
    host_time_ns: np.ndarray
    start: np.ndarray
    length: np.ndarray
    data: bytes

    def __len__(self) -> int:
        return len(self.length)

    @classmethod
    def empty(cls) -> RawStream:
        none = np.zeros(0, dtype=np.int64)
        return cls(none, none, none, none, b"")


def _crc_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table[byte] = crc & 0xFFFF
    return table


_CRC_TABLE: Final = _crc_table()


def _crc16(rows: np.ndarray) -> np.ndarray:
    """CRC-16/CCITT-FALSE (``protocol.crc16``) of each row of a uint8 matrix."""
    crc = np.full(len(rows), CRC_INIT, dtype=np.uint16)
    for column in range(rows.shape[1]):
        index = (crc >> 8) ^ rows[:, column]
        crc = (crc << 8) ^ _CRC_TABLE[index]
    return crc


def encode_frames(msg_type: int, seq: np.ndarray, payloads: np.ndarray) -> np.ndarray:
    """The frames (``protocol.encode_frame``) of one message type, one row each: ``payloads``
    is a uint8 matrix, one payload per row."""
    n, size = payloads.shape
    frames = np.empty((n, size + FRAME_OVERHEAD), dtype=np.uint8)
    frames[:, 0] = SYNC[0]
    frames[:, 1] = SYNC[1]
    frames[:, 2] = size
    frames[:, 3] = msg_type
    frames[:, 4] = seq & 0xFF
    frames[:, 5] = (seq >> 8) & 0xFF
    frames[:, 6] = _crc16(frames[:, 2:6]) & 0xFF
    frames[:, HEADER_SIZE : HEADER_SIZE + size] = payloads
    crc = _crc16(frames[:, 2 : HEADER_SIZE + size])
    frames[:, -2] = crc & 0xFF
    frames[:, -1] = crc >> 8
    return frames


def _flat(rows: list[np.ndarray], order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of several byte matrices, taken in ``order`` (indices into their
    concatenation), as one flat byte array, and the start of each row in it."""
    used = [r for r in rows if len(r)]
    if len(used) == 1:  # one layout: its rows in order
        matrix = used[0]
        first = sum(len(r) for r in rows[: next(k for k, r in enumerate(rows) if len(r))])
        width = matrix.shape[1]
        flat = matrix[order - first].ravel()
        return flat, np.arange(len(order), dtype=np.int64) * width
    widths = [np.full(len(r), r.shape[1], dtype=np.int64) for r in rows]
    sizes = np.concatenate([np.zeros(0, np.int64), *widths])[order]
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
    total = int(sizes.sum())
    flat = np.empty(total, dtype=np.uint8)
    # each matrix's rows go where its own rows are, in order
    source = np.repeat(np.arange(len(rows)), [len(r) for r in rows])[order]
    first = 0
    for k, matrix in enumerate(rows):
        mine = source == k
        if mine.any():
            ranks = order[mine] - first  # its rows, in the order they are taken
            where = ranges_mask(total, starts[mine], starts[mine] + matrix.shape[1])
            flat[where] = matrix[ranks].ravel()
        first += len(matrix)
    return flat, starts


def rebuild_rx(
    reads: RawStream,
    stream_offset: np.ndarray,
    stored: np.ndarray,
    frame_offset: np.ndarray,
    frame_rows: list[np.ndarray],
    frame_host_ns: np.ndarray,
) -> tuple[RawStream, int]:
    """The reads put back together, and how many could not be (left out: a read whose frames
    are missing, as at the end of a truncated file, or inconsistent).

    ``reads``: each read's residue (``stored`` of its ``length`` bytes, in ``data``), at
    ``stream_offset`` in the received stream. The frames the residues lack: the rows of the
    byte matrices ``frame_rows`` (one frame per row), taken together, at ``frame_offset`` in
    the stream, received at ``frame_host_ns`` (a rebuilt read takes the host time of its last
    frame, ``RAW_RX_BATCH_SCHEMA``)."""
    n = len(reads)
    length = reads.length
    need = stored < length
    order = np.argsort(frame_offset, kind="stable")
    f_start = frame_offset[order]
    f_host = frame_host_ns[order]
    flat, f_flat = _flat(frame_rows, order)
    f_size = np.diff(np.concatenate((f_flat, [len(flat)])))
    f_end = f_start + f_size
    r_start = stream_offset
    r_stop = stream_offset + length
    if n and not bool((r_start[1:] >= r_stop[:-1]).all()):
        return _rebuild_rx_one_by_one(reads, stream_offset, stored, f_start, f_end, f_host, flat)
    # the read each frame ends in: start < end <= stop (RAW_RX_BATCH_SCHEMA)
    read = np.searchsorted(r_start, f_end - 1, side="right") - 1
    ok = (read >= 0) & (f_end > r_start[np.maximum(read, 0)])
    ok &= f_end <= r_stop[np.maximum(read, 0)]
    ok &= need[np.maximum(read, 0)]
    read, f_start, f_end, f_host = read[ok], f_start[ok], f_end[ok], f_host[ok]
    f_flat, f_size = f_flat[ok], f_size[ok]
    cut = np.maximum(f_start, r_start[read])
    bad = np.zeros(n, dtype=bool)
    same = read[1:] == read[:-1]
    bad[read[1:][same & (cut[1:] < f_end[:-1])]] = True  # overlapping frames
    covered = np.bincount(read, weights=f_end - cut, minlength=n).astype(np.int64)
    valid = need & ~bad & (stored + covered == length)
    keep = ~need | valid
    host = reads.host_time_ns.copy()
    if len(read):
        last = np.flatnonzero(np.concatenate((read[1:] != read[:-1], [True])))
        host[read[last]] = f_host[last]
    # the kept reads, one after the other
    kept_length = length[keep]
    out_start = np.concatenate(([0], np.cumsum(kept_length)[:-1])).astype(np.int64)
    total = int(kept_length.sum())
    position = np.full(n, -1, dtype=np.int64)
    position[keep] = out_start
    use = valid[read]
    read, cut, f_end, f_start = read[use], cut[use], f_end[use], f_start[use]
    f_flat, f_size = f_flat[use], f_size[use]
    at = position[read] + (cut - r_start[read])
    from_frames = ranges_mask(total, at, at + (f_end - cut))
    pieces = flat[ranges_mask(len(flat), f_flat + (cut - f_start), f_flat + f_size)]
    residue = np.frombuffer(reads.data, dtype=np.uint8)
    if not keep.all():
        r_first = np.concatenate(([0], np.cumsum(stored)[:-1])).astype(np.int64)
        residue = residue[ranges_mask(len(residue), r_first[keep], r_first[keep] + stored[keep])]
    out = np.empty(total, dtype=np.uint8)
    out[from_frames] = pieces
    out[np.flatnonzero(~from_frames)] = residue  # usually few bytes
    rebuilt = RawStream(reads.log_time_ns[keep], host[keep], out_start, kept_length, out.tobytes())
    return rebuilt, int(n - keep.sum())


def _rebuild_rx_one_by_one(
    reads: RawStream,
    stream_offset: np.ndarray,
    stored: np.ndarray,
    f_start: np.ndarray,
    f_end: np.ndarray,
    f_host: np.ndarray,
    flat: np.ndarray,
) -> tuple[RawStream, int]:
    """:func:`rebuild_rx` for reads that overlap in the stream (no recorder writes them): each
    read with the frames that end in it, one at a time."""
    starts, ends, hosts = f_start.tolist(), f_end.tolist(), f_host.tolist()
    f_flat = np.concatenate(([0], np.cumsum(f_end - f_start)[:-1])).tolist()
    frames = flat.tobytes()
    data = reads.data
    out: list[bytes] = []
    log_ns: list[int] = []
    host_ns: list[int] = []
    pos_in = 0
    for i, (start, length, size) in enumerate(
        zip(stream_offset.tolist(), reads.length.tolist(), stored.tolist(), strict=True)
    ):
        residue = data[pos_in : pos_in + size]
        pos_in += size
        host = int(reads.host_time_ns[i])
        if size != length:
            stop = start + length
            pieces, pos, used = [], start, 0
            for k in range(bisect.bisect_right(ends, start), bisect.bisect_right(ends, stop)):
                host = hosts[k]
                cut = max(starts[k], start)
                if cut < pos:
                    break
                pieces.append(residue[used : used + cut - pos])
                used += cut - pos
                pieces.append(frames[f_flat[k] + cut - starts[k] : f_flat[k] + ends[k] - starts[k]])
                pos = ends[k]
            else:
                pieces.append(residue[used:])
                residue = b"".join(pieces)
            if len(residue) != length or used > size:
                continue
        out.append(residue)
        log_ns.append(int(reads.log_time_ns[i]))
        host_ns.append(host)
    lengths = np.array([len(x) for x in out], dtype=np.int64)
    start_out = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    rebuilt = RawStream(
        np.array(log_ns, dtype=np.int64), np.array(host_ns, dtype=np.int64), start_out,
        lengths, b"".join(out),
    )  # fmt: skip
    return rebuilt, len(reads) - len(out)


def frame_seqs(stream: RawStream) -> np.ndarray:
    """The sequence number of each item that is a whole frame (starts with the sync and is at
    least a frame long), else -1."""
    buf = np.frombuffer(stream.data + bytes(FRAME_OVERHEAD), dtype=np.uint8)
    start = stream.start
    whole = (
        (stream.length >= FRAME_OVERHEAD) & (buf[start] == SYNC[0]) & (buf[start + 1] == SYNC[1])
    )
    seq = buf[start + 4].astype(np.int64) | buf[start + 5].astype(np.int64) << 8
    return np.where(whole, seq, -1)


def _goes_first(
    a_us: np.ndarray, a_seq: np.ndarray, b_us: np.ndarray, b_seq: np.ndarray
) -> np.ndarray:
    """Whether a stored write goes before a setpoint (``merge_tx``), element by element."""
    later = ((b_seq - a_seq) & 0xFFFF) < 0x8000
    return (a_us < b_us) | ((a_us == b_us) & ((a_seq < 0) | later))


def _merged(a_us: np.ndarray, a_seq: np.ndarray, b_us: np.ndarray, b_seq: np.ndarray) -> np.ndarray:
    """Where each stored write goes in the merge: how many setpoints come before it. Found in
    bulk, and checked against the one-at-a-time merge's every choice; one at a time if that
    fails (times that go back)."""
    na, nb = len(a_us), len(b_us)
    # the first setpoint that is later than the write (host times may go back a little)
    latest = np.maximum.accumulate(b_us)
    before = np.searchsorted(latest, a_us, side="left")
    at = np.minimum(before, nb - 1)
    tie = (before < nb) & (b_us[at] == a_us)
    if tie.any():  # a setpoint of the same microsecond: before the write, or after it
        later = np.searchsorted(latest, a_us, side="right")
        before = np.where(tie & ~_goes_first(a_us, a_seq, b_us[at], b_seq[at]), later, before)
    ok = bool((np.diff(before) >= 0).all())
    if ok:
        # each stored write taken while the setpoint ``before`` is the other head ...
        head = before < nb
        at = np.minimum(before, nb - 1)
        ok = bool(_goes_first(a_us, a_seq, b_us[at], b_seq[at])[head].all())
        # ... and each setpoint while the first write after it is
        after = np.searchsorted(before, np.arange(nb), side="right")
        head = after < na
        at = np.minimum(after, na - 1)
        ok = ok and not bool(_goes_first(a_us[at], a_seq[at], b_us, b_seq)[head].any())
    if ok:
        return before
    return _merged_one_by_one(a_us.tolist(), a_seq.tolist(), b_us.tolist(), b_seq.tolist())


def _merged_one_by_one(
    a_us: list[int], a_seq: list[int], b_us: list[int], b_seq: list[int]
) -> np.ndarray:
    before = []
    j = 0
    for a, sa in zip(a_us, a_seq, strict=True):
        while j < len(b_us) and not (
            a < b_us[j] or (a == b_us[j] and (sa < 0 or (b_seq[j] - sa) & 0xFFFF < 0x8000))
        ):
            j += 1
        before.append(j)
    return np.array(before, dtype=np.int64)


def merge_tx(stored: RawStream, setpoints: RawStream, setpoint_seq: np.ndarray) -> RawStream:
    """The writes: ``stored`` and the SETPOINT frames (``setpoints``, with their sequence
    numbers) merged by host time to 1 us; at the same microsecond a stored frame goes first if
    the setpoint's sequence number comes after its own (mod 2**16), or if it is no whole frame.
    (A merge of the two lists, each kept in its order: at each step the head that goes first.)"""
    if not len(setpoints):
        return stored
    if not len(stored):
        return setpoints
    before = _merged(
        stored.host_time_ns // 1000,
        frame_seqs(stored),
        setpoints.host_time_ns // 1000,
        setpoint_seq.astype(np.int64),
    )
    na, nb = len(stored), len(setpoints)
    is_stored = np.zeros(na + nb, dtype=bool)
    is_stored[np.arange(na) + before] = True
    n = na + nb
    length = np.empty(n, dtype=np.int64)
    log_ns = np.empty(n, dtype=np.int64)
    host_ns = np.empty(n, dtype=np.int64)
    for flag, source in ((True, stored), (False, setpoints)):
        where = is_stored if flag else ~is_stored
        length[where] = source.length
        log_ns[where] = source.log_time_ns
        host_ns[where] = source.host_time_ns
    start = np.concatenate(([0], np.cumsum(length)[:-1])).astype(np.int64)
    total = int(length.sum())
    mask = ranges_mask(total, start[is_stored], start[is_stored] + stored.length)
    out = np.empty(total, dtype=np.uint8)
    out[mask] = np.frombuffer(stored.data, dtype=np.uint8)[: int(stored.length.sum())]
    out[~mask] = np.frombuffer(setpoints.data, dtype=np.uint8)
    return RawStream(log_ns, host_ns, start, length, out.tobytes())
