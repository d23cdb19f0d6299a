"""Decode throughput of the OBC stream decoder against pymavlink as a baseline.

Decodes a long stream of TELEMETRY frames fed in 4 KiB chunks into typed messages, then parses
the same number of MAVLink 2 ATTITUDE frames (40 bytes each) with pymavlink (which uses fastcrc
when it is installed). Benchmark-only dependencies: ``pip install -e '.[benchmarks]'``.

Last line: ``decode_fps=<n> pymavlink_fps=<n> ratio=<x>``. Target: >= 500000 frames/s and >= 3x.
"""

from __future__ import annotations

import argparse
import os
import time

from protocol import FrameEncoder, StreamDecoder, Telemetry

CHUNK = 4096


def telemetry_stream(n_frames: int) -> bytes:
    encoder = FrameEncoder()
    return b"".join(
        encoder.encode(
            Telemetry(
                k * 4,
                (k % 20000) - 10000,
                k,
                k % 4096 - 2048,
                -k % 30000,
                (k * 7) % 2500,
                (k * 13) % 6500,
                1,
                0x10,
            )
        )
        for k in range(n_frames)
    )


def best_of(repeats: int, run) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def bench_ours(n_frames: int, repeats: int) -> float:
    stream = telemetry_stream(n_frames)
    chunks = [stream[i : i + CHUNK] for i in range(0, len(stream), CHUNK)]

    def run() -> None:
        decoder = StreamDecoder()
        count = 0
        for chunk in chunks:
            count += len(decoder.feed(chunk))
        if count != n_frames or decoder.counters.crc_failures:
            raise SystemExit(f"decoded {count} of {n_frames} frames: {decoder.counters}")

    return n_frames / best_of(repeats, run)


def bench_pymavlink(n_frames: int, repeats: int) -> float:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mavlink2

    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        sender.attitude_encode(k, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03).pack(sender)
        for k in range(n_frames)
    ]
    if len(frames[0]) != 40:
        raise SystemExit(f"expected 40-byte ATTITUDE frames, got {len(frames[0])}")
    stream = b"".join(frames)
    chunks = [stream[i : i + CHUNK] for i in range(0, len(stream), CHUNK)]

    def run() -> None:
        receiver = mavlink2.MAVLink(None)
        count = 0
        for chunk in chunks:
            messages = receiver.parse_buffer(chunk)
            if messages:
                count += len(messages)
        if count != n_frames:
            raise SystemExit(f"pymavlink parsed {count} of {n_frames} frames")

    return n_frames / best_of(repeats, run)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    ours = bench_ours(args.frames, args.repeats)
    print(f"afc-bench StreamDecoder: {ours:,.0f} TELEMETRY frames/s (29 B, 4 KiB chunks)")
    try:
        import fastcrc  # noqa: F401

        crc_note = "with fastcrc"
    except ImportError:
        crc_note = "WITHOUT fastcrc (pip install fastcrc for the intended baseline)"
    theirs = bench_pymavlink(args.frames, max(1, args.repeats // 2))
    print(f"pymavlink parse_buffer ({crc_note}): {theirs:,.0f} ATTITUDE frames/s (40 B)")
    print(f"decode_fps={ours:.0f} pymavlink_fps={theirs:.0f} ratio={ours / theirs:.2f}")


if __name__ == "__main__":
    main()
