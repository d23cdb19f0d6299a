"""Fuzz target: the session reader, ``bench.sessionfile.reader`` (``read_session``,
``session_info``) and what ``bench info``, ``bench report`` and the exports ask of a session.

The seeds are real session files, written at start-up by ``bench.sessionfile.writer.Recorder``
from the synthetic traffic of ``tests/recording/synthetic_bench.py`` (a standard-profile session
with raw link bytes and one of every other topic, a full-rate one without; small chunks, so
that each file has several). Each input picks a seed and a mode (read with
``atheris.FuzzedDataProvider``):

* ``cut``: the file cut at any byte (what ``kill -9`` or a full disk leaves);
* ``chunk``: bits flipped inside the compressed data of chunks, their CRC left as it is;
* ``bytes``: bytes flipped, overwritten, inserted or deleted anywhere, a u32/u64 field set to
  an edge value (lengths, sizes, CRCs, times);
* ``records``: the file's MCAP records edited and written back consistent: metadata values
  (scaling, format version, ident) set to edge strings, keys removed or added; inside a chunk
  (decompressed, edited, compressed again with its size and CRC right, or the CRC set to 0):
  message payloads flipped, cut or extended, channel ids, sequence numbers and times set to
  edge values, channels and schemas renamed or re-pointed, records duplicated, dropped or
  swapped; top-level records duplicated, dropped or swapped.

What counts as an escape: any exception other than ``bench.errors.SessionFileError`` from
``read_session``, ``session_info`` (and ``json.dumps`` of it, as ``bench info`` does) or from
every accessor a consumer calls: ``topics``, ``duration_s``, ``telemetry_table``,
``telemetry``, ``telemetry_frames``, ``setpoints``, ``events``, ``faults``, ``gaps``,
``raw("rx")``, ``raw("tx")``, ``messages(topic)`` for each topic in the file (iterated to the
end). ``SessionFileError`` is the documented error (a file that is not a session, or a session
without telemetry or scaling, asked for its telemetry).

Oracle for ``cut`` and ``chunk``, damage a reader must not mistake for data: the file reads
(no SessionFileError, once past the header), says it is not complete if rows are missing, and
its telemetry rows and setpoints are the intact file's with rows left out: at the end only for a
cut (a prefix), anywhere for damaged chunks (the chunks after one are read; a chunk is used only
whole and with its CRC).

Run: ``python fuzz/fuzz_session.py -runs=2000`` (see fuzz/README.md).
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import sys
import tempfile
import zlib
from pathlib import Path
from typing import Any

import atheris
from harness import REPO, OracleFailure, run

sys.path.insert(0, str(REPO / "tests" / "recording"))

with atheris.instrument_imports(include=["bench.sessionfile", "mcap"]):
    import numpy as np
    import zstandard
    from mcap.data_stream import ReadDataStream, RecordBuilder
    from mcap.records import Channel, Metadata, Schema
    from synthetic_bench import NS_PER_TICK, SyntheticSession, drive

    import protocol as p
    from bench.errors import SessionFileError
    from bench.sessionfile.format import TOPICS
    from bench.sessionfile.metadata import config_metadata
    from bench.sessionfile.reader import Session, read_session, session_info
    from bench.sessionfile.writer import Recorder

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_METADATA = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x06,
    0x0C,
)
RECORD_HEAD = struct.Struct("<BQ")
CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
U64_EDGES = [0, 1, 2, 21, 22, 23, 255, 2**16, 2**31, 2**32 - 1, 2**32, 2**62, 2**63 - 1, 2**63]
U64_EDGES += [2**64 - 1]
U32_EDGES = [0, 1, 2, 3, 255, 256, 2**16 - 1, 2**31 - 1, 2**31, 2**32 - 1]
STRING_EDGES = [
    "0",
    "-1",
    "1",
    "2",
    "3",
    "4",
    "500",
    "2000",
    "1000000000000",
    "99999999999999999999999",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "1e-320",
    "-0.0",
    "0.5",
    "",
    " ",
    "x",
    "true",
    "null",
    "[]",
    "{}",
    '{"a": 1}',
    "0x10",
    "\u00e9\u4e2d",
    "afc-bench-session",
    "1.0",
    "2.0",
]
TOPIC_NAMES = [t.topic for t in TOPICS.values()] + ["/other", ""]
SCHEMA_NAMES = [t.schema_name for t in TOPICS.values()] + ["other", ""]
ENCODINGS = ["cdr", "json", "ros2msg", "jsonschema", "protobuf", ""]

WORK = Path(tempfile.mkdtemp(prefix="fuzz-session-"))
FILE = WORK / "session.mcap"
CHUNK_INTERVAL_S = 0.05  # several chunks in a short session


def _write_seed(path: Path, synthetic: SyntheticSession, extras: bool, raw: bool) -> None:
    """A session as the bench records one (the recorder tests' write_session, smaller)."""
    config = p.ConfigReport.of(p.Config(controller=p.ControllerKind.MPID, kp_v_per_deg=1.25))
    metadata = {
        "session": {"operator_note": "fuzz seed", "emulated": True, "campaign": "fuzz"},
        "config_start": config_metadata(config),
    }
    with Recorder(
        path,
        metadata,
        ident=synthetic.ident,
        chunk_interval_s=CHUNK_INTERVAL_S,
        fsync_interval_s=None,
    ) as rec:
        t0 = synthetic.tick0 * NS_PER_TICK
        host0 = synthetic.host0_ns
        if extras:
            rec.write_command("ARM", {}, 3, t0, host0)
            rec.write_reply(p.Ack(p.MsgType.ARM, 0, 3), t0 + 10, host0 + 10, seq=40)
            rec.write_reply(p.Nak(p.MsgType.SETPOINT, p.NakCode.BUSY, 4, 7), t0 + 20, host0 + 20)
            rec.write_reply(config, t0 + 30, host0 + 30)
            rec.write_reply(synthetic.ident, t0 + 40, host0 + 40)
            rec.write_status(
                p.Status(synthetic.tick0, p.ObcState.ARMED, 0, p.StatusReason.COMMAND),
                host0 + 50,
            )
            rec.write_event("note", "fuzz seed", t0 + 60, host0 + 60, step=1)
        frames = list(synthetic.frames())
        drive(rec, synthetic, frames=frames, raw=raw)
        if extras:
            end_tick = synthetic.frame_tick(len(frames) - 1)
            rec.write_status(p.Fault(end_tick, p.FaultCode.WATCHDOG, 3, 0, 120), host0 + 70)
            rec.mark_gap((end_tick - 40) * NS_PER_TICK, (end_tick - 20) * NS_PER_TICK, "lost", 5)
            rec.set_end_metadata("config_end", config_metadata(config))


class Seed:
    """An intact session file and what it reads as (the prefix oracle's reference)."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        FILE.write_bytes(data)
        session = read_session(FILE)
        if not session.complete:
            raise RuntimeError("a seed session does not read as complete")
        self.telemetry = session.telemetry_table()
        self.setpoints = session.setpoints()
        self.records = split_records(data)
        # the file up to the end of its Header record: a cut before it is not a session
        self.header_end = len(MAGIC) + 9 + len(self.records[0][1])
        # where each chunk's compressed data lies in the file: (start, end, crc)
        self.chunk_data: list[tuple[int, int, int]] = []
        offset = len(MAGIC)
        for opcode, body in self.records:
            if opcode == OP_CHUNK:
                _s, _e, _size, crc = CHUNK_HEAD.unpack_from(body)
                (name_length,) = struct.unpack_from("<I", body, CHUNK_HEAD.size)
                pos = CHUNK_HEAD.size + 4 + name_length
                (length,) = struct.unpack_from("<Q", body, pos)
                start = offset + 9 + pos + 8
                self.chunk_data.append((start, start + length, crc))
            offset += 9 + len(body)


def split_records(data: bytes) -> list[tuple[int, bytes]]:
    """The records of an intact MCAP file (or chunk content) as (opcode, body)."""
    out = []
    pos = len(MAGIC) if data.startswith(MAGIC) else 0
    while pos + 9 <= len(data):
        opcode, length = RECORD_HEAD.unpack_from(data, pos)
        out.append((opcode, bytes(data[pos + 9 : pos + 9 + length])))
        pos += 9 + length
        if opcode == OP_FOOTER:
            break
    return out


def join_records(records: list[tuple[int, bytes]]) -> bytes:
    return b"".join(RECORD_HEAD.pack(opcode, len(body)) + body for opcode, body in records)


def _record_bytes(record: Any) -> tuple[int, bytes]:
    builder = RecordBuilder()
    record.write(builder)
    data = builder.end()
    return data[0], data[9:]


def _make_seeds() -> list[Seed]:
    seeds = []
    for name, synthetic, extras, raw in (
        ("standard", SyntheticSession(0.25), True, True),
        ("full", SyntheticSession(0.12, profile="full"), False, False),
    ):
        path = WORK / f"{name}.mcap"
        _write_seed(path, synthetic, extras, raw)
        seeds.append(Seed(path.read_bytes()))
    return seeds


SEEDS = _make_seeds()


class Mutator:
    def __init__(self, fdp: atheris.FuzzedDataProvider) -> None:
        self.fdp = fdp

    def index(self, size: int) -> int:
        return self.fdp.ConsumeIntInRange(0, max(0, size - 1))

    def string(self) -> str:
        if self.fdp.ConsumeIntInRange(0, 3) == 0:
            return self.fdp.ConsumeUnicodeNoSurrogates(self.fdp.ConsumeIntInRange(0, 12))
        return self.fdp.PickValueInList(STRING_EDGES)

    def flip(self, data: bytearray, start: int = 0, end: int | None = None) -> None:
        end = len(data) if end is None else end
        if end > start:
            data[self.fdp.ConsumeIntInRange(start, end - 1)] ^= 1 << self.fdp.ConsumeIntInRange(
                0, 7
            )

    def bytes_op(self, data: bytearray) -> None:
        """One edit anywhere in ``data``."""
        fdp = self.fdp
        op = fdp.ConsumeIntInRange(0, 6)
        at = self.index(len(data))
        if op == 0:
            self.flip(data)
        elif op == 1:
            chunk = fdp.ConsumeBytes(fdp.ConsumeIntInRange(1, 16))
            data[at : at + len(chunk)] = chunk
        elif op == 2:
            data[at:at] = fdp.ConsumeBytes(fdp.ConsumeIntInRange(1, 16))
        elif op == 3:
            del data[at : at + fdp.ConsumeIntInRange(1, 64)]
        elif op == 4 and at + 8 <= len(data):
            data[at : at + 8] = struct.pack("<Q", fdp.PickValueInList(U64_EDGES))
        elif op == 5 and at + 4 <= len(data):
            data[at : at + 4] = struct.pack("<I", fdp.PickValueInList(U32_EDGES))
        elif op == 6:
            size = fdp.ConsumeIntInRange(1, 256)
            data[at:at] = data[at : at + size]  # a run repeated

    def metadata(self, body: bytes) -> bytes:
        record = Metadata.read(ReadDataStream(io.BytesIO(body)))
        items = dict(record.metadata)
        fdp = self.fdp
        op = fdp.ConsumeIntInRange(0, 3)
        keys = sorted(items)
        if op == 0 and keys:
            items[fdp.PickValueInList(keys)] = self.string()
        elif op == 1 and keys:
            del items[fdp.PickValueInList(keys)]
        elif op == 2:
            items[self.string()] = self.string()
        else:
            record.name = fdp.PickValueInList(
                ["scaling", "obc_ident", "recording", "session", "config_start", self.string()]
            )
        record.metadata = items
        return _record_bytes(record)[1]

    def inner(self, records: list[tuple[int, bytes]]) -> None:
        """One edit of a chunk's records."""
        fdp = self.fdp
        if not records:
            return
        k = self.index(len(records))
        opcode, body = records[k]
        op = fdp.ConsumeIntInRange(0, 9)
        if op == 0:
            records.insert(k, records[k])
        elif op == 1:
            del records[k]
        elif op == 2:
            j = self.index(len(records))
            records[k], records[j] = records[j], records[k]
        elif opcode == OP_MESSAGE:
            data = bytearray(body)
            if op == 3:  # the payload
                self.flip(data, 22)
            elif op == 4:  # cut or extended: another size than its schema's
                size = fdp.ConsumeIntInRange(22, len(data) + 16)
                data = (data + fdp.ConsumeBytes(16).ljust(16, b"\0"))[:size]
            elif op == 5:
                data[0:2] = struct.pack("<H", fdp.ConsumeIntInRange(0, 12))
            elif op == 6:
                data[2:6] = struct.pack("<I", fdp.PickValueInList(U32_EDGES))
            elif op == 7:  # log time or publish time
                where = fdp.PickValueInList([6, 14])
                data[where : where + 8] = struct.pack("<Q", fdp.PickValueInList(U64_EDGES))
            else:
                self.bytes_op(data)
            records[k] = (opcode, bytes(data))
        elif opcode == OP_CHANNEL:
            channel = Channel.read(ReadDataStream(io.BytesIO(body)))
            if op == 3:
                channel.topic = fdp.PickValueInList(TOPIC_NAMES)
            elif op == 4:
                channel.schema_id = fdp.ConsumeIntInRange(0, 12)
            elif op == 5:
                channel.message_encoding = fdp.PickValueInList(ENCODINGS)
            elif op == 6:
                channel.id = fdp.ConsumeIntInRange(0, 12)
            else:
                channel.metadata = {self.string(): self.string()}
            records[k] = _record_bytes(channel)
        elif opcode == OP_SCHEMA:
            schema = Schema.read(ReadDataStream(io.BytesIO(body)))
            if op == 3:
                schema.name = fdp.PickValueInList(SCHEMA_NAMES)
            elif op == 4:
                schema.id = fdp.ConsumeIntInRange(0, 12)
            elif op == 5:
                schema.encoding = fdp.PickValueInList(ENCODINGS)
            else:
                data = bytearray(schema.data)
                self.bytes_op(data)
                schema.data = bytes(data)
            records[k] = _record_bytes(schema)
        else:
            data = bytearray(body)
            self.bytes_op(data)
            records[k] = (opcode, bytes(data))

    def chunk(self, body: bytes) -> bytes:
        start, end, _size, _crc = CHUNK_HEAD.unpack_from(body)
        (name_length,) = struct.unpack_from("<I", body, CHUNK_HEAD.size)
        pos = CHUNK_HEAD.size + 4
        compression = body[pos : pos + name_length].decode()
        pos += name_length
        (length,) = struct.unpack_from("<Q", body, pos)
        data = body[pos + 8 : pos + 8 + length]
        content = zstandard.ZstdDecompressor().decompress(data) if compression else data
        records = split_records(content)
        for _ in range(self.fdp.ConsumeIntInRange(1, 3)):
            self.inner(records)
        content = join_records(records)
        if self.fdp.ConsumeBool():
            compression = ""
        packed = zstandard.ZstdCompressor(level=1).compress(content) if compression else content
        crc = 0 if self.fdp.ConsumeIntInRange(0, 3) == 0 else zlib.crc32(content)
        name = compression.encode()
        return (
            CHUNK_HEAD.pack(start, end, len(content), crc)
            + struct.pack("<I", len(name))
            + name
            + struct.pack("<Q", len(packed))
            + packed
        )

    def file(self, seed: Seed) -> bytes:
        records = list(seed.records)
        fdp = self.fdp
        for _ in range(fdp.ConsumeIntInRange(1, 4)):
            k = self.index(len(records))
            opcode, body = records[k]
            op = fdp.ConsumeIntInRange(0, 5)
            if op == 0:
                records.insert(k, records[k])
            elif op == 1 and opcode not in (OP_HEADER, OP_FOOTER):
                del records[k]
            elif op == 2:
                j = self.index(len(records))
                records[k], records[j] = records[j], records[k]
            else:
                wanted = fdp.PickValueInList([OP_METADATA, OP_CHUNK, OP_CHUNK])
                picks = [i for i, (o, _b) in enumerate(records) if o == wanted]
                if not picks:
                    continue
                k = fdp.PickValueInList(picks)
                opcode, body = records[k]
                body = self.metadata(body) if opcode == OP_METADATA else self.chunk(body)
                records[k] = (opcode, body)
        return MAGIC + join_records(records) + MAGIC


def consume(session: Session) -> None:
    """Everything a consumer of a session asks of it."""
    _ = session.topics, session.duration_s, session.message_count, repr(session)
    for call in (session.telemetry_table, session.telemetry, session.telemetry_frames):
        try:
            call()
        except SessionFileError:
            pass  # no telemetry topic, or no scaling: documented
    session.setpoints()
    session.events()
    session.faults()
    try:
        session.gaps()
    except SessionFileError:
        pass
    for direction in ("rx", "tx"):
        try:
            session.raw(direction)
        except SessionFileError:
            pass
    for topic in session.topics:
        for _message in session.messages(topic):
            pass


def _kept(read: np.ndarray, full: np.ndarray, what: str, *, prefix: bool) -> None:
    """``read`` is ``full`` with rows left out: at its end only (``prefix``), or anywhere."""
    if prefix:
        if len(read) > len(full) or not np.array_equal(read, full[: len(read)]):
            raise OracleFailure(
                f"{what}: {len(read)} rows read that are not a prefix of the file's"
            )
        return
    j = 0
    for row in read:
        while j < len(full) and full[j] != row:
            j += 1
        if j == len(full):
            raise OracleFailure(f"{what}: {len(read)} rows read that are not the file's, in order")
        j += 1


def check_damage(seed: Seed, *, cut: bool) -> None:
    """A cut file (read as a truncated prefix) or chunks damaged under their CRC (the file's
    rows but theirs)."""
    session = read_session(FILE)
    try:
        table = session.telemetry_table()
    except SessionFileError:
        # the cut came before the telemetry channel (or the scaling metadata) was written
        table = seed.telemetry[:0]
    _kept(table, seed.telemetry, "telemetry", prefix=cut)
    sp, full = session.setpoints(), seed.setpoints
    for name in ("apply_tick", "ref_mdeg", "seq", "log_time_ns", "host_time_ns"):
        _kept(getattr(sp, name), getattr(full, name), f"setpoints.{name}", prefix=cut)
    # a flipped bit that zstd ignores gives the chunk back as it was: then complete is right
    if session.complete and len(table) < len(seed.telemetry):
        raise OracleFailure("a damaged file reads as complete, with rows missing")
    consume(session)


written: dict[str, bytes] = {}


def check(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    seed = SEEDS[fdp.ConsumeIntInRange(0, len(SEEDS) - 1)]
    mode = fdp.ConsumeIntInRange(0, 5)
    damage = False
    if mode == 0:  # cut
        cut = fdp.ConsumeIntInRange(0, len(seed.data) - 1)
        content = seed.data[:cut]
        damage = cut >= seed.header_end
    elif mode == 1 and seed.chunk_data:  # bits flipped inside chunks, their CRC kept
        buffer = bytearray(seed.data)
        mutator = Mutator(fdp)
        for _ in range(fdp.ConsumeIntInRange(1, 4)):
            start, end, _crc = fdp.PickValueInList(seed.chunk_data)
            mutator.flip(buffer, start, end)
        content = bytes(buffer)
        damage = content != seed.data
    elif mode in (1, 2):  # bytes anywhere
        buffer = bytearray(seed.data)
        mutator = Mutator(fdp)
        for _ in range(fdp.ConsumeIntInRange(1, 6)):
            mutator.bytes_op(buffer)
        content = bytes(buffer)
    else:  # records edited and written back consistent
        content = Mutator(fdp).file(seed)
    FILE.write_bytes(content)
    written.clear()
    written[".mcap"] = content
    try:
        if damage:
            check_damage(seed, cut=mode == 0)
            return
        json.dumps(session_info(FILE), default=str)
        consume(read_session(FILE))
    except SessionFileError as error:
        if damage and "MCAP header" not in str(error):
            raise OracleFailure(f"a damaged session was refused: {error}") from error


if __name__ == "__main__":
    run(
        "session",
        check,
        artifacts=lambda: dict(written),
        cleanup=lambda: shutil.rmtree(WORK),
        # inputs of any length from the start: libFuzzer's default grows them from 4 bytes, a
        # few choices, too slowly for the few thousand inputs this target runs
        defaults=("-len_control=0", "-max_len=256"),
    )
else:  # imported by the tests: the temporary directory goes at exit
    import atexit

    atexit.register(shutil.rmtree, WORK, True)
