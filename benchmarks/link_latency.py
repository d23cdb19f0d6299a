"""Setpoint-to-echo latency over a real pty at 1x real time.

Streams a staircase of distinct references to the embedded emulator (``sim-obc --pty``) through
the bench's own Link and streamer, records when each setpoint left the host and when the
telemetry frame echoing it as the applied reference arrived, and prints p50/p99 of the latency
and of the latency beyond the chosen lead. Target: p99 <= 4 ms beyond the lead.

Last lines: ``latency_p50_ms=<x>``, ``latency_p99_ms=<x>``, ``beyond_lead_p99_ms=<x>``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

import protocol as p
from bench.emulator import EmbeddedEmulator
from bench.link import DecodedFrame, Link
from bench.setpoints import parse_waveform
from bench.streaming import REALTIME_LEAD_TICKS, stream_waveform


class TimingSink:
    """Captures host times of setpoints sent and telemetry received (nothing else)."""

    def __init__(self) -> None:
        self.sent: dict[int, int] = {}  # apply tick -> host ns
        self.echo: dict[int, tuple[int, int]] = {}  # tick -> (ref_mdeg, host ns)

    def write_setpoint(self, setpoint: p.Setpoint, seq: int, log_ns: int, host_ns: int) -> None:
        self.sent[setpoint.apply_tick] = host_ns

    def write_rx(
        self,
        data: bytes,
        log_ns: int,
        host_ns: int,
        *,
        stream_offset: int,
        frames: Sequence[DecodedFrame],
    ) -> None:
        for _seq, _msg_type, msg, _offset, _length in frames:
            if isinstance(msg, p.Telemetry):
                self.echo[msg.tick] = (msg.ref_mdeg, host_ns)

    def __getattr__(self, name: str) -> Any:  # every other Sink method: ignore
        return lambda *args, **kwargs: None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=10.0)
    parser.add_argument("--lead-ticks", type=int, default=REALTIME_LEAD_TICKS)
    args = parser.parse_args()
    steps = int(args.duration_s * 500)
    # a distinct reference every 2 ms, so each echo identifies its setpoint
    levels = [round(-5.0 + 10.0 * k / steps, 3) for k in range(steps)]
    waveform = parse_waveform("staircase", levels_deg=levels, dwell_s=0.002)
    sink = TimingSink()
    with EmbeddedEmulator(speed=1.0) as emulator, Link(emulator.port, sink=sink) as link:
        link.arm()
        streamed = stream_waveform(link, waveform, lead_ticks=args.lead_ticks)
        link.disarm()
    latencies_ms = []
    for tick, ref in zip(streamed.apply_ticks.tolist(), streamed.ref_mdeg.tolist(), strict=True):
        echo = sink.echo.get(tick)
        if echo is None or echo[0] != ref or tick not in sink.sent:
            continue
        latencies_ms.append((echo[1] - sink.sent[tick]) / 1e6)
    latency = np.asarray(latencies_ms)
    lead_ms = args.lead_ticks / 2.0
    beyond = latency - lead_ms
    print(f"setpoints: {len(streamed.apply_ticks)} sent, {len(latency)} echoes matched")
    print(f"lead: {args.lead_ticks} ticks = {lead_ms:.1f} ms")
    print(
        f"latency send -> echo: p50 {np.percentile(latency, 50):.2f} ms, "
        f"p99 {np.percentile(latency, 99):.2f} ms, max {latency.max():.2f} ms"
    )
    print(f"latency_p50_ms={np.percentile(latency, 50):.3f}")
    print(f"latency_p99_ms={np.percentile(latency, 99):.3f}")
    print(f"beyond_lead_p99_ms={np.percentile(beyond, 99):.3f}")


if __name__ == "__main__":
    main()
