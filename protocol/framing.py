"""Framing: frame encoder and the resynchronising stream decoder.

Frame layout (little-endian; offsets in bytes)::

    0  sync0        0xA5
    1  sync1        0x5A
    2  length       payload length, 0..MAX_PAYLOAD
    3  type         MsgType
    4  seq          u16, per direction, +1 per frame, wraps at 65536
    6  header_check low byte of CRC-16 over bytes 2..5
    7  payload      `length` bytes
    7+length  crc   u16, CRC-16 over bytes 2 .. 6+length (header, header check and payload)

CRC-16 is CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740): polynomial 0x1021, init 0xFFFF, not
reflected, no final XOR; check value 0x29B1 for b"123456789". ``binascii.crc_hqx`` computes it in C.

The header check lets the decoder reject a false sync (0xA5 0x5A inside a payload or in line
noise) before waiting for the length it claims, so a false sync cannot swallow real frames.
On any failure the decoder moves one byte past the sync it tried and searches again. The 1/256
false headers that pass the check are dropped when their frame is still incomplete
FRAME_TIMEOUT_S after its header arrived (``expire``), so that one cannot hold up reception
until as many bytes as it claims have trickled in (SPEC 1.1, section 3).
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from bisect import bisect_right
from dataclasses import asdict, dataclass
from typing import Any

from protocol.messages import DECODERS, MsgType

SYNC = b"\xa5\x5a"
SYNC0 = SYNC[0]
HEADER_SIZE = 7
CRC_SIZE = 2
FRAME_OVERHEAD = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = 200
CRC_INIT = 0xFFFF
CRC_CHECK_VALUE = 0x29B1
#: A frame still incomplete this long after its header arrived is dropped (SPEC 3, rule 4):
#: a whole frame of MAX_PAYLOAD bytes takes 9 ms at 230400 baud.
FRAME_TIMEOUT_S = 0.05

_HEADER = struct.Struct("<2sBBH")  # sync, length, type, seq (header check appended separately)
_HEAD_UNPACK = struct.Struct("<BBHB").unpack_from  # length, type, seq, header_check at offset 2


def crc16(data: bytes | bytearray | memoryview, init: int = CRC_INIT) -> int:
    """CRC-16/CCITT-FALSE of ``data``."""
    return crc_hqx(data, init)


def encode_frame(msg_type: int, seq: int, payload: bytes) -> bytes:
    """One complete frame. Raises ValueError for a payload longer than MAX_PAYLOAD."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}")
    head = _HEADER.pack(SYNC, len(payload), msg_type, seq & 0xFFFF)
    head += bytes((crc_hqx(head[2:6], CRC_INIT) & 0xFF,))
    body = head + payload
    return body + struct.pack("<H", crc_hqx(body[2:], CRC_INIT))


class FrameEncoder:
    """Encodes messages for one direction, numbering frames with its own sequence counter."""

    def __init__(self, first_seq: int = 0) -> None:
        self.next_seq = first_seq & 0xFFFF
        self.frames_encoded = 0

    def encode(self, msg: Any) -> bytes:
        """Frame ``msg`` (any registered message) with the next sequence number."""
        return self.encode_payload(msg.TYPE, msg.payload())

    def encode_payload(self, msg_type: int, payload: bytes) -> bytes:
        """Frame a payload of any type (one of a later minor version too) with the next
        sequence number."""
        frame = encode_frame(msg_type, self.next_seq, payload)
        self.next_seq = (self.next_seq + 1) & 0xFFFF
        self.frames_encoded += 1
        return frame

    @property
    def last_seq(self) -> int:
        return (self.next_seq - 1) & 0xFFFF


@dataclass(slots=True)
class DecoderCounters:
    """What the stream decoder saw. Definitions (exact, tested):

    frames_accepted: frames with a valid header check and CRC (known type or not).
    crc_failures: a valid header whose frame CRC did not match.
    header_failures: a sync whose header check byte did not match.
    oversize_frames: a valid header claiming more than MAX_PAYLOAD bytes.
    bytes_discarded: bytes that were not part of an accepted frame (garbage before a sync,
        and one byte for every failed sync). Bytes still buffered are not counted.
    seq_gaps: accepted frames whose sequence number was not the previous one + 1 (a HELLO
        starts a new count and is never a gap).
    frames_lost: the number of frames those gaps skipped ((seq - expected) mod 65536).
    unknown_types: accepted frames of a type this decoder does not know (skipped).
    malformed: accepted frames of a known type whose payload was too short for its layout.
    frame_timeouts: valid headers whose frame was still incomplete FRAME_TIMEOUT_S after the
        header arrived (one byte discarded each, like any failed sync).
    """

    frames_accepted: int = 0
    crc_failures: int = 0
    header_failures: int = 0
    oversize_frames: int = 0
    bytes_discarded: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0
    unknown_types: int = 0
    malformed: int = 0
    frame_timeouts: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class StreamDecoder:
    """Turns a byte stream, fed in chunks of any size, into typed messages.

    ``feed`` never raises on any input: whatever cannot be decoded is counted in ``counters``
    and skipped. Messages come back in stream order.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        # a HELLO opens a new session: its sequence number starts a new count (SPEC section 4)
        self._sequence_starts = frozenset({int(MsgType.HELLO)})
        self._buf = bytearray()
        self._max_payload = max_payload
        self._expected_seq: int | None = None
        self._base = 0  # stream offset of self._buf[0]: bytes fed before it
        # (stream offset, arrival time) of a valid header whose frame is incomplete, when the
        # feeder gave a time for the read that brought its last byte: the timeout runs from then
        self._partial: tuple[int, float] | None = None
        # the reads still buffered: the stream offset of each one's first byte and its time
        # (None: untimed), so that a header seen late (behind another incomplete frame, or
        # after a timeout) still times out from when it arrived (SPEC 3, rule 4)
        self._read_offsets: list[int] = []
        self._read_times: list[float | None] = []
        self.counters = DecoderCounters()
        self.last_seq: int | None = None

    def reset_sequence(self) -> None:
        """Forget the expected sequence number (after a reconnect, the peer starts afresh)."""
        self._expected_seq = None

    @property
    def buffered(self) -> int:
        return len(self._buf)

    @property
    def bytes_fed(self) -> int:
        """Bytes fed so far: the stream offset of the next byte fed."""
        return self._base + len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview, now_s: float | None = None) -> list[Any]:
        """Append ``data`` and return every message now complete. ``now_s``: the time the
        data arrived (any monotonic clock, s), for the frame timeout (``expire``)."""
        return self._feed(data, 0, now_s)

    def feed_frames(
        self, data: bytes | bytearray | memoryview, now_s: float | None = None
    ) -> list[tuple[int, int, Any]]:
        """Like ``feed``, as ``(seq, msg_type, message)`` per accepted frame of a known type;
        ``message`` is None for a malformed one (so that the receiver can NAK it)."""
        return self._feed(data, 1, now_s)

    def feed_frames_at(
        self, data: bytes | bytearray | memoryview, now_s: float | None = None
    ) -> list[tuple[int, int, Any, int, int]]:
        """Like ``feed_frames``, as ``(seq, msg_type, message, stream_offset, length)``:
        ``stream_offset`` is the offset of the frame's first (sync) byte in the stream, counted
        from the first byte ever fed; ``length`` is its payload length (a newer minor version
        may send a longer payload than this decoder's layout)."""
        return self._feed(data, 2, now_s)

    def expire(self, now_s: float, detailed: int = 1) -> list[Any]:
        """Drop an incomplete frame whose header arrived more than FRAME_TIMEOUT_S before
        ``now_s`` (counted in ``frame_timeouts``; its first byte discarded) and decode what
        the buffer holds after it: the messages found, as ``feed`` (``detailed`` 0),
        ``feed_frames`` (1) or ``feed_frames_at`` (2) give them. Call it while waiting for
        data; it does nothing unless the feeder gave times."""
        out: list[Any] = []
        while self._partial is not None and now_s - self._partial[1] > FRAME_TIMEOUT_S:
            offset = self._partial[0]
            self._partial = None
            start = offset - self._base
            if not 0 <= start < len(self._buf):  # completed or dropped meanwhile
                break
            self.counters.frame_timeouts += 1
            self.counters.bytes_discarded += start + 1
            del self._buf[: start + 1]
            self._base += start + 1
            out.extend(self._feed(b"", detailed))
        return out

    def _header_time(self, offset: int) -> float | None:
        """When the header at stream ``offset`` arrived: the time of the read that brought its
        last byte."""
        k = bisect_right(self._read_offsets, offset + HEADER_SIZE - 1) - 1
        return self._read_times[k] if k >= 0 else None

    def _feed(
        self, data: bytes | bytearray | memoryview, detailed: int = 0, now_s: float | None = None
    ) -> list[Any]:
        buf = self._buf
        if data:
            self._read_offsets.append(self._base + len(buf))
            self._read_times.append(now_s)
        buf += data
        n = len(buf)
        if n < HEADER_SIZE:
            self._partial = None
            return []
        view = bytes(buf)  # one copy per call: cheap indexing and slicing below
        out: list[Any] = []
        append = out.append
        find = view.find
        head_unpack = _HEAD_UNPACK
        decoders = DECODERS
        max_payload = self._max_payload
        sequence_starts = self._sequence_starts
        c = self.counters
        expected = self._expected_seq
        accepted = discarded = 0
        pos = 0
        while True:
            i = find(SYNC, pos)
            if i < 0:
                # keep a trailing first sync byte: its partner may be in the next chunk
                keep_from = n - 1 if n > pos and view[n - 1] == SYNC0 else n
                discarded += keep_from - pos
                pos = keep_from
                break
            if i != pos:
                discarded += i - pos
                pos = i
            if n - i < HEADER_SIZE:
                break
            length, msg_type, seq, header_check = head_unpack(view, i + 2)
            if crc_hqx(view[i + 2 : i + 6], 0xFFFF) & 0xFF != header_check:
                c.header_failures += 1
                discarded += 1
                pos = i + 1
                continue
            if length > max_payload:
                c.oversize_frames += 1
                discarded += 1
                pos = i + 1
                continue
            end = i + HEADER_SIZE + length + CRC_SIZE
            if end > n:  # a valid header, its frame incomplete: its timeout runs
                offset = self._base + i
                if self._partial is None or self._partial[0] != offset:
                    header_s = self._header_time(offset)
                    self._partial = None if header_s is None else (offset, header_s)
                break
            if crc_hqx(view[i + 2 : end - 2], 0xFFFF) != view[end - 2] | (view[end - 1] << 8):
                c.crc_failures += 1
                discarded += 1
                pos = i + 1
                continue
            accepted += 1
            if msg_type in sequence_starts:
                expected = None
            if expected is not None and seq != expected:
                c.seq_gaps += 1
                c.frames_lost += (seq - expected) & 0xFFFF
            expected = (seq + 1) & 0xFFFF
            self.last_seq = seq
            decoder = decoders.get(msg_type)
            if decoder is None:
                c.unknown_types += 1
            else:
                msg = decoder(view, i + HEADER_SIZE, length)
                if msg is None:
                    c.malformed += 1
                if not detailed:
                    if msg is not None:
                        append(msg)
                elif detailed == 1:
                    append((seq, msg_type, msg))
                else:
                    append((seq, msg_type, msg, self._base + i, length))
            pos = end
        if self._partial is not None and self._partial[0] < self._base + pos:
            self._partial = None  # that frame was completed or dropped
        if pos:
            del buf[:pos]
            self._base += pos
            # forget the reads wholly consumed (the one holding the buffer's first byte stays)
            k = bisect_right(self._read_offsets, self._base) - 1
            if k > 0:
                del self._read_offsets[:k]
                del self._read_times[:k]
        c.frames_accepted += accepted
        c.bytes_discarded += discarded
        self._expected_seq = expected
        return out
