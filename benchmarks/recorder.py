"""Session recorder throughput and file size on synthetic 500 Hz bench traffic.

Writes ``--seconds`` of synthetic traffic (telemetry, setpoints, raw link bytes in both
directions, 20 Hz heartbeats, 1 Hz LINK_COUNTERS and link health) into a Recorder as fast as the
calls go, closes it (summary and indexes written), and reads the file back. The traffic comes
from ``tests/recording/synthetic_bench.py`` (frames are built before the clock starts).

Figures: ``recorder_msgs_per_s`` is ``write_*`` calls per second of wall time from the first call
to the end of ``close()`` (so it includes the writer thread's encoding, compression and I/O);
``bytes_per_hour`` is the file size scaled to one hour of traffic (the size budget is 100 MB per
hour with the standard profile); ``realtime_factor`` is recorded seconds per wall second.
Per topic (MB per hour): ``chunk`` is the topic's share of the compressed chunks (each chunk's
size split in proportion to what each topic's records compress to alone, zstd level 3 as in
mcap's writer), ``index`` its MCAP message index records (16 bytes per message, uncompressed);
``other`` is the rest of the file (header, metadata, chunk headers, summary).
Last line: ``recorder_msgs_per_s=<n> bytes_per_hour=<n> mb_per_hour=<x> realtime_factor=<x>``.
"""

from __future__ import annotations

import argparse
import collections
import struct
import sys
import tempfile
import time
from pathlib import Path

import zstandard
from mcap.records import Channel, Chunk, MessageIndex
from mcap.stream_reader import StreamReader

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "recording"))

from synthetic_bench import SyntheticSession, drive  # noqa: E402

from bench.sessionfile.reader import read_session  # noqa: E402
from bench.sessionfile.writer import CHUNK_INTERVAL_S, Recorder  # noqa: E402

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_OPCODE = 0x05


def topic_sizes(path: Path) -> dict[str, tuple[float, int]]:
    """Bytes of the file attributed to each topic: (share of the compressed chunks, message
    index bytes); ``""`` is what no topic owns inside the chunks (schemas, channels)."""
    topics: dict[int, str] = {}
    chunk_share: collections.Counter[int] = collections.Counter()
    index: collections.Counter[int] = collections.Counter()
    with open(path, "rb") as stream:
        for record in StreamReader(stream, emit_chunks=True).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Chunk):
                data = zstandard.ZstdDecompressor().decompress(
                    record.data, max_output_size=record.uncompressed_size
                )
                groups: dict[int, bytearray] = collections.defaultdict(bytearray)
                pos = 0
                while pos < len(data):
                    opcode, length = _RECORD_HEAD.unpack_from(data, pos)
                    channel = -1
                    if opcode == _MESSAGE_OPCODE:
                        (channel,) = struct.unpack_from("<H", data, pos + 9)
                    groups[channel] += data[pos : pos + 9 + length]
                    pos += 9 + length
                alone = {ch: len(zstandard.compress(bytes(g))) for ch, g in groups.items()}
                total = sum(alone.values())
                for channel, size in alone.items():
                    chunk_share[channel] += len(record.data) * size / total
            elif isinstance(record, MessageIndex):
                index[record.channel_id] += 9 + 2 + 4 + 16 * len(record.records)
    return {
        topics.get(ch, ""): (chunk_share[ch], index[ch]) for ch in set(chunk_share) | set(index)
    }


def run(seconds: float, profile: str, chunk_interval_s: float) -> dict[str, float]:
    session = SyntheticSession(seconds, profile=profile)
    frames = list(session.frames())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        with Recorder(
            path,
            {"session": {"benchmark": "recorder"}},
            ident=session.ident,
            chunk_interval_s=chunk_interval_s,
        ) as recorder:
            calls = drive(recorder, session, frames=frames)
            enqueued = time.perf_counter()
        elapsed = time.perf_counter() - start
        size = path.stat().st_size
        per_topic = topic_sizes(path)
        read_start = time.perf_counter()
        read_back = read_session(path)
        telemetry = read_back.telemetry()
        read_s = time.perf_counter() - read_start
        if read_back.truncated or len(telemetry) != len(frames) * (4 if profile == "full" else 1):
            raise SystemExit(f"read back {len(telemetry)} samples from {path}: {read_back}")
    return {
        "calls": calls,
        "enqueue_s": enqueued - start,
        "elapsed_s": elapsed,
        "msgs_per_s": calls / elapsed,
        "size": size,
        "bytes_per_hour": size * 3600.0 / seconds,
        "realtime_factor": seconds / elapsed,
        "read_s": read_s,
        "per_topic": per_topic,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="traffic to record, s")
    parser.add_argument("--profile", choices=("standard", "full"), default="standard")
    parser.add_argument(
        "--chunk-interval", type=float, default=CHUNK_INTERVAL_S, help="chunk age limit, s"
    )
    args = parser.parse_args()
    r = run(args.seconds, args.profile, args.chunk_interval)
    print(f"profile {args.profile}, {args.seconds:g} s of 500 Hz traffic, {r['calls']} calls")
    print(f"enqueue {r['enqueue_s']:.2f} s, until closed {r['elapsed_s']:.2f} s")
    print(f"file {r['size'] / 1e6:.2f} MB -> {r['bytes_per_hour'] / 1e6:.1f} MB per hour")
    print(f"read back (read_session + telemetry) {r['read_s']:.2f} s")
    scale = 3600.0 / args.seconds / 1e6
    attributed = 0.0
    print("MB per hour by topic:      chunk   index     sum")
    for topic, (chunk, index) in sorted(r["per_topic"].items(), key=lambda t: -sum(t[1])):
        attributed += chunk + index
        name = topic or "(schemas, channels)"
        print(
            f"  {name:22s} {chunk * scale:7.1f} {index * scale:7.1f} {(chunk + index) * scale:7.1f}"
        )
    print(f"  {'other':22s} {'':15s} {(r['size'] - attributed) * scale:7.1f}")
    print(
        f"recorder_msgs_per_s={r['msgs_per_s']:.0f} bytes_per_hour={r['bytes_per_hour']:.0f} "
        f"mb_per_hour={r['bytes_per_hour'] / 1e6:.1f} realtime_factor={r['realtime_factor']:.1f}"
    )


if __name__ == "__main__":
    main()
