"""Fuzz target: ``protocol.StreamDecoder`` against SPEC 1.1 section 3.

Each input is a little program (read with ``atheris.FuzzedDataProvider``) that builds a byte
stream and feeds it: random bytes, valid frames of every type (from ``protocol.FrameEncoder``,
payloads of the layout's size, the first version's, shorter and longer), frames of any type
byte and length, false syncs, false headers whose check passes, bit flips, truncations, frames
wrapped in another frame's payload, sequence jumps; cut into reads with arrival times around
FRAME_TIMEOUT_S, with ``expire`` calls between them (or untimed), and at the end an ``expire``
far in the future.

Oracles, each checked after every call:

* nothing escapes ``feed``/``feed_frames``/``feed_frames_at``/``expire`` (they never raise);
* no wrongly accepted frame: every frame yielded is one that ``SpecDecoder`` accepts (same
  count, order, type and sequence; with ``feed_frames_at``, same offset and length), and its
  message is what its payload bytes in the stream decode to. ``SpecDecoder`` checks the header
  byte and the CRC with this file's own table-driven CRC-16/CCITT-FALSE (``oracle_crc16``,
  checked against the standard's check value), not ``protocol.crc16``, so a CRC bug cannot hide
  in both. A failure here is a ``WronglyAccepted``, counted as ``wrongly_accepted`` (and as an
  escape);
* the frames yielded and every ``DecoderCounters`` field equal those of ``SpecDecoder`` below,
  the rules of SPEC section 3 written out plainly over the whole stream with each byte's arrival
  time; ``bytes_discarded + buffered`` is exact (the decoder may leave a buffer shorter than a
  header unsearched, and bytes still buffered are not counted);
* counter identities: ``frames_accepted`` = frames yielded + ``unknown_types``, ``malformed`` =
  frames yielded without a message; bytes fed = accepted frame bytes + discarded + buffered;
* every message decodes as ``protocol.messages.decode_payload`` does (None exactly when the
  payload is shorter than the first layout that had the type), re-encodes to the payload's bytes
  (a longer payload's extra bytes ignored), and its properties compute;
* untimed streams: a valid frame generated and still intact in the stream is accepted, lies
  inside an accepted frame, or is still buffered (no real frame lost, SPEC section 3).

Run: ``python fuzz/fuzz_decoder.py -runs=1000000`` (see fuzz/README.md).
"""

from __future__ import annotations

import math
from dataclasses import fields
from operator import attrgetter
from typing import Any

import atheris
from harness import OracleFailure, WronglyAccepted, run

with atheris.instrument_imports(include=["protocol"]):
    import protocol as p
    from protocol.framing import FRAME_TIMEOUT_S, HEADER_SIZE, MAX_PAYLOAD, SYNC, crc16
    from protocol.messages import DECODERS, MESSAGE_CLASSES, decode_payload

COUNTER_NAMES = tuple(f.name for f in fields(p.DecoderCounters))
READ_COUNTERS = attrgetter(*COUNTER_NAMES)
KNOWN_TYPES = sorted(MESSAGE_CLASSES)
UNKNOWN_TYPES = [t for t in (0x00, 0x0B, 0x7F, 0x80, 0x8A, 0xFF) if t not in MESSAGE_CLASSES]
FULL_SIZE = {t: cls.LAYOUT.size for t, cls in MESSAGE_CLASSES.items()}
# the shortest payload a type decodes from: its first minor version's layout (SPEC section 4)
MIN_SIZE = {t: getattr(cls, "FIRST_LAYOUT", cls.LAYOUT).size for t, cls in MESSAGE_CLASSES.items()}
# steps of the arrival clock, s: around the frame timeout, where the rules change
TIME_STEPS_S = [0.0, 0.001, 0.01, 0.02, 0.045, 0.049, 0.05, 0.051, 0.06, 0.1, 1.0]
FLUSH_AFTER_S = 10.0  # the last expire: every incomplete frame's timeout has run out


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        table.append(crc)
    return table


CRC_TABLE = _crc_table()


def oracle_crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR), as SPEC
    section 3 names it: written here, not taken from ``protocol``."""
    crc = 0xFFFF
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[(crc >> 8) ^ byte]
    return crc


assert oracle_crc16(b"123456789") == 0x29B1  # the standard's check value


def _accessors(cls: type) -> list[str]:
    """Properties and argument-less methods of a message class (``payload`` aside)."""
    names = []
    for name, value in vars(cls).items():
        if name.startswith("_") or name == "payload":
            continue
        if isinstance(value, property):
            names.append(name)
        elif callable(value) and not isinstance(value, classmethod | staticmethod):
            names.append(name)
    return names


ACCESSORS = {t: _accessors(cls) for t, cls in MESSAGE_CLASSES.items()}


class SpecDecoder:
    """SPEC 1.1 section 3, rule by rule, over the whole stream (kept entire) and each byte's
    arrival time: slow and plain, the oracle for ``protocol.StreamDecoder``.

    A header "arrives" with its last (7th) byte. ``feed`` only appends and scans; ``expire(now)``
    also drops an incomplete frame whose header arrived more than FRAME_TIMEOUT_S before ``now``
    (the decoder's documented contract: the receiver calls it while it waits for data). Bytes of
    an untimed feed (``now_s`` None) never time out.
    """

    def __init__(self) -> None:
        self.stream = bytearray()
        self.arrival_s: list[float | None] = []
        self.pos = 0  # first byte not yet accepted or discarded
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.expected_seq: int | None = None
        self.last_seq: int | None = None
        self.accepted: list[tuple[int, int, int, int]] = []  # offset, type, seq, length

    @property
    def buffered(self) -> int:
        return len(self.stream) - self.pos

    def feed(self, data: bytes, now_s: float | None) -> list[tuple[int, int, int, int]]:
        self.stream += data
        self.arrival_s += [now_s] * len(data)
        return self._scan(None)

    def expire(self, now_s: float) -> list[tuple[int, int, int, int]]:
        return self._scan(now_s)

    def _discard(self, count: int) -> None:
        self.counters["bytes_discarded"] += count
        self.pos += count

    def _scan(self, expire_now_s: float | None) -> list[tuple[int, int, int, int]]:
        s, n, c = self.stream, len(self.stream), self.counters
        out = []
        while True:
            i = s.find(SYNC, self.pos)  # rule 1
            if i < 0:
                lone_sync = n > self.pos and s[n - 1] == SYNC[0]  # its 5A may come next
                self._discard(n - self.pos - (1 if lone_sync else 0))
                return out
            self._discard(i - self.pos)
            if n - i < HEADER_SIZE:  # rule 2: wait for the header
                return out
            length, msg_type = s[i + 2], s[i + 3]
            seq = s[i + 4] | s[i + 5] << 8
            if oracle_crc16(s[i + 2 : i + 6]) & 0xFF != s[i + 6]:
                c["header_failures"] += 1
                self._discard(1)
                continue
            if length > MAX_PAYLOAD:  # rule 3
                c["oversize_frames"] += 1
                self._discard(1)
                continue
            end = i + HEADER_SIZE + length + 2
            if end > n:  # rule 4: wait, but not past the timeout
                header_s = self.arrival_s[i + HEADER_SIZE - 1]
                if (
                    expire_now_s is not None
                    and header_s is not None
                    and expire_now_s - header_s > FRAME_TIMEOUT_S
                ):
                    c["frame_timeouts"] += 1
                    self._discard(1)
                    continue
                return out
            if oracle_crc16(s[i + 2 : end - 2]) != s[end - 2] | s[end - 1] << 8:  # rule 5
                c["crc_failures"] += 1
                self._discard(1)
                continue
            c["frames_accepted"] += 1  # rule 6
            if msg_type == p.MsgType.HELLO:
                self.expected_seq = None  # a HELLO starts a new count (section 4)
            if self.expected_seq is not None and seq != self.expected_seq:
                c["seq_gaps"] += 1
                c["frames_lost"] += (seq - self.expected_seq) % 65536
            self.expected_seq = (seq + 1) % 65536
            self.last_seq = seq
            if msg_type not in MESSAGE_CLASSES:
                c["unknown_types"] += 1
            elif length < MIN_SIZE[msg_type]:
                c["malformed"] += 1
            frame = (i, msg_type, seq, length)
            self.accepted.append(frame)
            out.append(frame)
            self.pos = end


def _nan_equal(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_nan_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def check_message(msg_type: int, payload: bytes, msg: Any) -> None:
    """A known type's message as the decoder gave it, against ``decode_payload``."""
    if len(payload) < MIN_SIZE[msg_type]:
        if msg is not None:
            raise WronglyAccepted(f"type 0x{msg_type:02X}: {len(payload)} bytes decoded to {msg!r}")
        try:
            decode_payload(msg_type, payload)
        except ValueError:
            return  # the documented malformed path
        raise OracleFailure(f"decode_payload accepted a short 0x{msg_type:02X} payload")
    cls = MESSAGE_CLASSES[msg_type]
    if type(msg) is not cls:
        raise WronglyAccepted(
            f"type 0x{msg_type:02X} gave {type(msg).__name__}, not {cls.__name__}"
        )
    if not _nan_equal(decode_payload(msg_type, payload), msg):
        raise WronglyAccepted(f"decode_payload disagrees with the stream decoder: {msg!r}")
    encoded = msg.payload()
    common = min(len(encoded), len(payload))
    # a float32 signalling NaN comes back quiet through a Python float: equal as a value
    if encoded[:common] != payload[:common] and not _nan_equal(
        decode_payload(msg_type, encoded), msg
    ):
        raise OracleFailure(f"{msg!r} re-encodes to {encoded.hex()}, not {payload.hex()}")
    for name in ACCESSORS[msg_type]:
        value = getattr(msg, name)
        if callable(value):
            value()


class Program:
    """The stream an input describes: reads (bytes, arrival time) and expire calls."""

    def __init__(self, fdp: atheris.FuzzedDataProvider) -> None:
        self.fdp = fdp
        self.timed = fdp.ConsumeBool()
        self.detail = fdp.ConsumeIntInRange(0, 2)  # feed, feed_frames or feed_frames_at
        # each read fed in pieces of this many bytes (0: whole): frames split anywhere
        self.piece_size = fdp.PickValueInList([0, 0, 0, 0, 1, 2, 3, 5, 8, 13])
        self.encoder = p.FrameEncoder(fdp.ConsumeIntInRange(0, 65535))
        self.now_s = 0.0
        self.events: list[tuple[str, bytes, float]] = []
        self.fed = 0  # bytes in events so far
        self.pending = bytearray()
        self.frames: list[tuple[int, bytes]] = []  # (stream offset, frame) generated valid

    def _frame(self, frame: bytes) -> None:
        self.frames.append((self.fed + len(self.pending), frame))
        self.pending += frame

    def _payload(self, size: int) -> bytes:
        data = self.fdp.ConsumeBytes(size)
        # a short input repeats what it has: long payloads without long inputs
        return (data * (size // len(data) + 1))[:size] if data else bytes(size)

    def _cut(self) -> None:
        if self.pending:
            self.events.append(("feed", bytes(self.pending), self.now_s))
            self.fed += len(self.pending)
            self.pending.clear()

    def build(self) -> None:
        fdp = self.fdp
        while fdp.remaining_bytes():
            op = fdp.ConsumeIntInRange(0, 12)
            if op == 0:  # random bytes
                self.pending += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 16))
            elif op == 1:  # a message of a known type, framed by the encoder
                msg_type = fdp.PickValueInList(KNOWN_TYPES)
                size = fdp.PickValueInList(
                    [FULL_SIZE[msg_type], MIN_SIZE[msg_type], FULL_SIZE[msg_type] + 3]
                )
                msg = DECODERS[msg_type](self._payload(size), 0, size)
                self._frame(self.encoder.encode(msg))
            elif op == 2:  # any type byte, any length: unknown, malformed, longer
                msg_type = fdp.PickValueInList(KNOWN_TYPES + UNKNOWN_TYPES)
                if fdp.ConsumeBool():
                    msg_type = fdp.ConsumeIntInRange(0, 255)
                size = fdp.ConsumeIntInRange(0, MAX_PAYLOAD)
                frame = p.encode_frame(msg_type, self.encoder.next_seq, self._payload(size))
                self.encoder.next_seq = (self.encoder.next_seq + 1) & 0xFFFF
                self._frame(frame)
            elif op == 3:  # a false header whose check passes, claiming any length
                head = bytes([fdp.ConsumeIntInRange(0, 255)]) + fdp.ConsumeBytes(3).ljust(3, b"\0")
                self.pending += SYNC + head + bytes([crc16(head) & 0xFF])
            elif op == 4:  # a false sync
                self.pending += SYNC + fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 5))
            elif op == 5 and self.pending:  # a bit flip
                index = fdp.ConsumeIntInRange(0, len(self.pending) - 1)
                self.pending[index] ^= 1 << fdp.ConsumeIntInRange(0, 7)
            elif op == 6:  # the end of what is pending lost
                del self.pending[max(0, len(self.pending) - fdp.ConsumeIntInRange(1, 16)) :]
            elif op == 7 and self.pending:  # what is pending becomes another frame's payload
                size = min(len(self.pending), fdp.ConsumeIntInRange(1, MAX_PAYLOAD))
                start = self.fed + len(self.pending) - size
                inner = bytes(self.pending[-size:])
                del self.pending[-size:]
                self.frames = [(o + HEADER_SIZE if o >= start else o, f) for o, f in self.frames]
                frame = p.encode_frame(fdp.ConsumeIntInRange(0, 255), self.encoder.next_seq, inner)
                self.encoder.next_seq = (self.encoder.next_seq + 1) & 0xFFFF
                self._frame(frame)
            elif op == 8:  # the sender's sequence jumps
                self.encoder.next_seq = fdp.ConsumeIntInRange(0, 65535)
            elif op == 9:  # a read ends here
                self._cut()
                self.now_s += fdp.PickValueInList(TIME_STEPS_S)
            elif op == 10:  # the receiver checks the timeout while waiting
                self._cut()
                self.now_s += fdp.PickValueInList(TIME_STEPS_S)
                self.events.append(("expire", b"", self.now_s))
            elif op == 11:  # a lone first sync byte
                self.pending += SYNC[:1]
            elif op == 12:  # the rest of the input as it is (seed inputs use it)
                self.pending += fdp.ConsumeBytes(fdp.remaining_bytes())
        self._cut()
        self.now_s += FLUSH_AFTER_S
        self.events.append(("expire", b"", self.now_s))


def _compare(
    got: list[Any], want: list[tuple[int, int, int, int]], prog: Program, stream: bytes
) -> None:
    """The frames one call yielded against the reference's, and each message's checks."""
    known = [f for f in want if f[1] in MESSAGE_CLASSES]
    if prog.detail == 0:  # messages only, malformed ones left out
        known = [f for f in known if f[3] >= MIN_SIZE[f[1]]]
    if len(got) > len(known):
        raise WronglyAccepted(f"{len(got)} frames yielded, SPEC gives {len(known)}: {want}")
    if len(got) < len(known):
        raise OracleFailure(f"{len(got)} frames yielded, SPEC gives {len(known)}: {want}")
    for item, (offset, msg_type, seq, length) in zip(got, known, strict=True):
        payload = stream[offset + HEADER_SIZE : offset + HEADER_SIZE + length]
        if prog.detail == 0:
            msg = item
        else:
            if item[:2] != (seq, msg_type) or (prog.detail == 2 and item[3:] != (offset, length)):
                raise WronglyAccepted(
                    f"yielded {item[:2]}{item[3:]}, SPEC: {offset, msg_type, seq, length}"
                )
            msg = item[2]
        check_message(msg_type, payload, msg)


def check(data: bytes) -> None:
    prog = Program(atheris.FuzzedDataProvider(data))
    prog.build()
    decoder = p.StreamDecoder()
    spec = SpecDecoder()
    stream = b"".join(chunk for _kind, chunk, _t in prog.events)
    for kind, chunk, now_s in prog.events:
        if kind == "feed":
            arrival_s = now_s if prog.timed else None
            feed = (decoder.feed, decoder.feed_frames, decoder.feed_frames_at)[prog.detail]
            if prog.piece_size:  # a read split anywhere gives what it gives whole
                got: list[Any] = []
                for k in range(0, len(chunk), prog.piece_size):
                    got += feed(chunk[k : k + prog.piece_size], arrival_s)
            else:
                got = feed(chunk, arrival_s)
            want = spec.feed(chunk, arrival_s)
        else:
            got = decoder.expire(now_s, prog.detail)
            want = spec.expire(now_s)
        _compare(got, want, prog, stream)
        _check_counters(decoder, spec)
    _check_totals(decoder, spec, prog, stream)


def _check_counters(decoder: p.StreamDecoder, spec: SpecDecoder) -> None:
    got = dict(zip(COUNTER_NAMES, READ_COUNTERS(decoder.counters), strict=True))
    want = spec.counters
    if got != want:  # (as_dict() would take most of the run's time)
        for name in COUNTER_NAMES:
            if name != "bytes_discarded" and got[name] != want[name]:
                raise OracleFailure(f"{name} = {got[name]}, SPEC gives {want[name]}: {got}")
    lazy = want["bytes_discarded"] - got["bytes_discarded"]
    # bytes fed = accepted + discarded + buffered, in both; only a buffer shorter than a header
    # may be left unsearched (its bytes not yet counted)
    if decoder.buffered - spec.buffered != lazy or not (
        lazy == 0 or (lazy > 0 and decoder.buffered < HEADER_SIZE)
    ):
        raise OracleFailure(
            f"bytes_discarded {got['bytes_discarded']} buffered {decoder.buffered}, SPEC gives "
            f"{want['bytes_discarded']} and {spec.buffered}"
        )
    if decoder.last_seq != spec.last_seq:
        raise OracleFailure(f"last_seq {decoder.last_seq}, SPEC gives {spec.last_seq}")


def _check_totals(
    decoder: p.StreamDecoder, spec: SpecDecoder, prog: Program, stream: bytes
) -> None:
    c = decoder.counters
    if decoder.bytes_fed != len(stream):
        raise OracleFailure(f"bytes_fed {decoder.bytes_fed}, {len(stream)} fed")
    accepted_bytes = sum(length + p.FRAME_OVERHEAD for _o, _t, _s, length in spec.accepted)
    if accepted_bytes + c.bytes_discarded + decoder.buffered != len(stream):
        raise OracleFailure(f"bytes unaccounted for: {c}, buffered {decoder.buffered}")
    known = [f for f in spec.accepted if f[1] in MESSAGE_CLASSES]
    if c.frames_accepted != len(known) + c.unknown_types:
        raise OracleFailure(f"frames_accepted is not yielded + unknown: {c}")
    if c.malformed != sum(1 for f in known if f[3] < MIN_SIZE[f[1]]):
        raise OracleFailure(f"malformed is not the short payloads yielded: {c}")
    if prog.timed:
        return
    # untimed, nothing times out: every intact generated frame is found (SPEC section 3)
    spans = [(o, o + length + p.FRAME_OVERHEAD) for o, _t, _s, length in spec.accepted]
    starts = {o for o, _e in spans}
    buffer_start = len(stream) - decoder.buffered
    for offset, frame in prog.frames:
        if stream[offset : offset + len(frame)] != frame or offset in starts:
            continue
        if offset >= buffer_start or any(a < offset < b for a, b in spans):
            continue
        raise OracleFailure(f"the intact frame at {offset} ({frame.hex()}) was lost")


if __name__ == "__main__":
    run("decoder", check, keys=("wrongly_accepted",))
