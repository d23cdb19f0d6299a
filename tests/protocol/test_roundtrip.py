"""Hypothesis round-trips of every message over every field's full range."""

from __future__ import annotations

import struct

from hypothesis import given
from hypothesis import strategies as st

import protocol as p
from protocol.messages import MESSAGE_CLASSES

_INT_RANGES = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "I": (0, 0xFFFFFFFF),
    "b": (-0x80, 0x7F),
    "h": (-0x8000, 0x7FFF),
    "i": (-0x80000000, 0x7FFFFFFF),
}


def _strategy_for(code: str):
    if code in _INT_RANGES:
        lo, hi = _INT_RANGES[code]
        return st.integers(lo, hi)
    if code == "f":
        return st.floats(width=32, allow_nan=False)
    if code == "8s":
        return st.binary(min_size=8, max_size=8)
    raise AssertionError(f"no strategy for struct code {code!r}")


def _codes(fmt: str) -> list[str]:
    codes, count = [], ""
    for ch in fmt.lstrip("<"):
        if ch.isdigit():
            count += ch
        elif ch == "s":
            codes.append(f"{count}s")
            count = ""
        else:
            codes.extend([ch] * int(count or 1))
            count = ""
    return codes


def messages_of(cls):
    if cls is p.TelemetryFull:
        sample = st.builds(
            p.TelemetrySample, *[_strategy_for(c) for c in _codes(p.TelemetrySample.LAYOUT.format)]
        )
        return st.builds(
            p.TelemetryFull,
            st.integers(0, 0xFFFFFFFF),
            st.integers(0, 0xFF),
            st.tuples(sample, sample, sample, sample),
        )
    return st.builds(cls, *[_strategy_for(c) for c in _codes(cls.LAYOUT.format)])


any_message = st.one_of(*[messages_of(cls) for cls in MESSAGE_CLASSES.values()])


def test_layout_strategies_cover_every_field():
    for cls in MESSAGE_CLASSES.values():
        if cls is not p.TelemetryFull:
            assert len(_codes(cls.LAYOUT.format)) == len(cls._fields), cls.__name__


@given(st.lists(any_message, min_size=1, max_size=8), st.integers(0, 0xFFFF))
def test_roundtrip_through_stream(messages, first_seq):
    encoder = p.FrameEncoder(first_seq)
    decoder = p.StreamDecoder()
    stream = b"".join(encoder.encode(m) for m in messages)
    assert decoder.feed(stream) == messages
    assert decoder.counters.frames_accepted == len(messages)
    assert decoder.counters.seq_gaps == 0  # wraps at 65535 -> 0 without a gap
    assert decoder.counters.bytes_discarded == 0


@given(st.floats(-32.0, 32.0), st.integers(0, 0xFFFFFFFF))
def test_setpoint_from_deg_quantises_to_millidegrees(ref_deg, tick):
    sp = p.Setpoint.from_deg(tick, ref_deg)
    assert abs(sp.ref_deg - ref_deg) <= 0.0005 + 1e-12
    assert p.messages.decode_payload(p.MsgType.SETPOINT, sp.payload()) == sp


def test_setpoint_outside_int16_millidegrees_cannot_be_encoded():
    try:
        p.Setpoint.from_deg(0, 40.0).payload()
    except struct.error:
        pass
    else:
        raise AssertionError("40 deg does not fit int16 millidegrees and must not encode")


def test_config_hash_changes_with_any_field():
    base = p.Config()
    assert p.ConfigReport.of(base).config_hash == base.config_hash()
    assert base._replace(kp_v_per_deg=1.6).config_hash() != base.config_hash()
    assert base._replace(controller=p.ControllerKind.MPID).config_hash() != base.config_hash()
    assert p.ConfigReport.of(base).config() == base
