"""Synthetic bench traffic for recorder tests and benchmarks (no OBC, no sim_obc).

A closed-loop-looking session at the wire's rates: 500 Hz TELEMETRY (or TELEMETRY_FULL) whose
fin angle follows a sine reference through a first-order lag with sensor noise, the 500 Hz
setpoint stream the PC sends ahead of the OBC clock, 20 Hz heartbeats, 1 Hz LINK_COUNTERS and
host-side link statistics. Every quantity is generated from the seed, so a test can compare what
it reads back with exactly what was written.

Times: ``tick`` is the OBC 2 kHz tick; host times are ``time.time_ns``-like integers (ns since the
Unix epoch) with a receive latency jitter of a few hundred microseconds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.signal import lfilter

import protocol as p
from protocol.scaling import fin_deg_to_encoder_count

TICK_RATE_HZ = 2000
TICKS_PER_FRAME = 4
FRAME_PERIOD_NS = 2_000_000
NS_PER_TICK = 500_000
SETPOINT_LEAD_TICKS = 32  # 16 ms ahead of the OBC clock
HEARTBEAT_EVERY = 25  # frames: 20 Hz


def emulator_ident(emulated: int = 1) -> p.Ident:
    """An IDENT with the emulator's default scalings (SPEC section 5)."""
    return p.Ident(
        proto_major=p.PROTOCOL_MAJOR,
        proto_minor=p.PROTOCOL_MINOR,
        emulated=emulated,
        gear_model=p.GearModel.COS,
        firmware_id=b"SYNTH\0\0\0",
        fw_major=1,
        fw_minor=2,
        fw_patch=3,
        reserved=0,
        tick_rate_hz=TICK_RATE_HZ,
        telemetry_rate_hz=500,
        encoder_counts_per_rev=1024,
        max_current_ma=6500,
        gear_ratio=395.0,
        pot_deg_per_lsb=60.0 / 4096.0,
        load_nm_per_lsb=80.0 / 65536.0,
        fin_limit_mdeg=10_000,
        output_limit_mv=2500,
        capabilities=int(p.Capability.FULL_RATE | p.Capability.WAVEFORM | p.Capability.MPID),
    )


@dataclass(frozen=True)
class Frame:
    """What happens on the link in one 2 ms telemetry period."""

    index: int
    telemetry: p.Telemetry | p.TelemetryFull
    rx_seq: int
    host_rx_ns: int  # host receive time of the telemetry frame
    rx_reads: tuple[bytes, ...]  # what the reader thread got from the port, in order
    setpoint: p.Setpoint
    tx_seq: int
    setpoint_log_ns: int  # the host's OBC time when it sent the setpoint (latest tick seen)
    host_tx_ns: int
    rx_log_ns: int  # the host's OBC time when it read the frame (the tick before it)
    tx_writes: tuple[bytes, ...]  # setpoint frame, then a heartbeat every 25th frame
    link_counters: p.LinkCounters | None  # once a second


@dataclass
class SyntheticSession:
    """``seconds`` of synthetic 500 Hz traffic; ``profile`` ``"standard"`` or ``"full"``."""

    seconds: float
    profile: str = "standard"
    freq_hz: float = 1.0
    amplitude_deg: float = 10.0
    tick0: int = 40_000
    host0_ns: int = 1_760_000_000_000_000_000
    seed: int = 20240601
    ident: p.Ident = field(default_factory=emulator_ident)

    def __post_init__(self) -> None:
        if self.profile not in ("standard", "full"):
            raise ValueError(f"profile must be 'standard' or 'full', not {self.profile!r}")
        self.n_frames = round(self.seconds * 500)
        rng = np.random.default_rng(self.seed)
        per = TICKS_PER_FRAME if self.profile == "standard" else 1
        n_samples = self.n_frames * (1 if self.profile == "standard" else TICKS_PER_FRAME)
        first = self.tick0 if self.profile == "standard" else self.tick0 - (TICKS_PER_FRAME - 1)
        ticks = first + per * np.arange(n_samples, dtype=np.int64)
        t_s = ticks / TICK_RATE_HZ
        ref_deg = self.amplitude_deg * np.sin(2 * math.pi * self.freq_hz * t_s)
        ref_mdeg = np.round(ref_deg * 1000).astype(np.int64)
        decay = math.exp(-per / (TICK_RATE_HZ * 0.05))  # 50 ms lag
        alpha = lfilter([1 - decay], [1, -decay], ref_mdeg / 1000.0)
        ident = self.ident
        pot = np.round((alpha + rng.normal(0, 0.02, n_samples)) / ident.pot_deg_per_lsb)
        enc = np.round(
            [
                fin_deg_to_encoder_count(
                    a, ident.encoder_counts_per_rev, ident.gear_ratio, ident.gear_model
                )
                for a in alpha
            ]
        )
        load = np.round((1.9 * alpha + rng.normal(0, 0.05, n_samples)) / ident.load_nm_per_lsb)
        u = np.clip(np.round(1.5 * (ref_mdeg / 1000.0 - alpha) * 1000), -2500, 2500)
        cur = np.round(u / 2500 * 6500)
        flags = np.where(np.abs(u) >= 2500, 0x11, 0x10)
        self._samples = np.column_stack([ticks, ref_mdeg, enc, pot, load, u, cur, flags]).astype(
            np.int64
        )
        self._host_jitter = rng.exponential(250_000, self.n_frames).astype(np.int64)
        self._split = rng.random(self.n_frames) < 0.1  # a frame split over two reads

    @property
    def scaling(self) -> Any:
        from bench.telemetry import Scaling

        return Scaling.from_ident(self.ident)

    def telemetry(self, k: int) -> p.Telemetry | p.TelemetryFull:
        """Telemetry frame ``k`` (state ARMED)."""
        state = p.ObcState.ARMED
        if self.profile == "standard":
            tick, ref, enc, pot, load, u, cur, flags = (int(v) for v in self._samples[k])
            return p.Telemetry(tick & 0xFFFFFFFF, ref, enc, pot, load, u, cur, state, flags)
        rows = self._samples[4 * k : 4 * k + 4]
        samples = tuple(p.TelemetrySample(*(int(v) for v in row[1:7]), int(row[7])) for row in rows)
        return p.TelemetryFull(int(rows[-1][0]) & 0xFFFFFFFF, state, samples)

    def frame_tick(self, k: int) -> int:
        return self.tick0 + TICKS_PER_FRAME * k

    def setpoint(self, k: int) -> p.Setpoint:
        apply_tick = self.frame_tick(k) + SETPOINT_LEAD_TICKS
        ref = self.amplitude_deg * math.sin(2 * math.pi * self.freq_hz * apply_tick / TICK_RATE_HZ)
        return p.Setpoint.from_deg(apply_tick & 0xFFFFFFFF, ref)

    def frames(self) -> Iterator[Frame]:
        rx = p.FrameEncoder(first_seq=100)
        tx = p.FrameEncoder(first_seq=7)
        for k in range(self.n_frames):
            tel = self.telemetry(k)
            rx_seq = rx.next_seq
            rx_bytes = rx.encode(tel)
            counters = None
            if k % 500 == 499:
                counters = p.LinkCounters(
                    self.frame_tick(k) & 0xFFFFFFFF, k, 0, 0, 0, 0, 0, 0, 0, 0, k + k // 500, 0
                )
                rx_bytes += rx.encode(counters)
            if self._split[k]:
                reads: tuple[bytes, ...] = (rx_bytes[:11], rx_bytes[11:])
            else:
                reads = (rx_bytes,)
            host_rx = self.host0_ns + k * FRAME_PERIOD_NS + int(self._host_jitter[k])
            sp = self.setpoint(k)
            tx_seq = tx.next_seq
            writes = [tx.encode(sp)]
            if k % HEARTBEAT_EVERY == 0:
                writes.append(tx.encode(p.Heartbeat((host_rx // 1000) & 0xFFFFFFFF, 0)))
            yield Frame(
                index=k,
                telemetry=tel,
                rx_seq=rx_seq,
                host_rx_ns=host_rx,
                rx_reads=reads,
                setpoint=sp,
                tx_seq=tx_seq,
                setpoint_log_ns=self.frame_tick(k) * NS_PER_TICK,
                host_tx_ns=host_rx + 150_000,
                rx_log_ns=max(self.frame_tick(k - 1), 0) * NS_PER_TICK,
                tx_writes=tuple(writes),
                link_counters=counters,
            )


def drive(
    recorder: Any,
    session: SyntheticSession,
    *,
    frames: Iterable[Frame] | None = None,
    realtime: bool = False,
    raw: bool = True,
    on_frame: Callable[[Frame], None] | None = None,
) -> int:
    """Feed ``session`` (or its pre-built ``frames``) into ``recorder`` the way the link would;
    returns the number of ``write_*`` calls. With ``raw``, each read goes to ``write_rx`` with
    the frames the decoder finds in it (the telemetry among them is recorded from there), and
    SETPOINT frames are left to ``write_setpoint``, as ``bench.link.Link`` does; without, the
    telemetry goes to ``write_telemetry``.

    ``realtime`` paces the frames at 500 Hz with ``time.sleep`` (for crash tests); otherwise as
    fast as possible. ``on_frame`` is called after each frame has been handed to the recorder.
    """
    start = time.monotonic()
    count = 0
    decoder = p.StreamDecoder()
    for fr in session.frames() if frames is None else frames:
        if realtime:
            delay = start + fr.index * 0.002 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if raw:
            last = len(fr.rx_reads) - 1
            for j, chunk in enumerate(fr.rx_reads):
                host_ns = fr.host_rx_ns - (last - j) * 40_000  # an earlier read: the frame's start
                offset = decoder.bytes_fed
                recorder.write_rx(
                    chunk,
                    fr.rx_log_ns,
                    host_ns,
                    stream_offset=offset,
                    frames=decoder.feed_frames_at(chunk),
                )
                count += 1
        else:
            recorder.write_telemetry(fr.telemetry, fr.host_rx_ns, seq=fr.rx_seq)
            count += 1
        if fr.link_counters is not None:
            recorder.write_status(fr.link_counters, fr.host_rx_ns)
            recorder.write_health(
                {"frames_accepted": fr.index + 1, "crc_failures": 0, "seq_gaps": 0},
                session.frame_tick(fr.index) * NS_PER_TICK,
                fr.host_rx_ns,
            )
            count += 2
        recorder.write_setpoint(fr.setpoint, fr.tx_seq, fr.setpoint_log_ns, fr.host_tx_ns)
        count += 1
        if raw:
            for data in fr.tx_writes[1:]:  # the first is the SETPOINT frame
                recorder.write_raw("tx", data, fr.setpoint_log_ns, fr.host_tx_ns)
                count += 1
        if on_frame is not None:
            on_frame(fr)
    return count
