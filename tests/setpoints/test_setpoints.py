"""Setpoint waveforms: values, limits and their messages, parsing, CSV profiles, properties."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.errors import UsageError
from bench.setpoints import (
    Chirp,
    CustomProfile,
    ProfileFormatError,
    Ramp,
    SetpointLimitError,
    Sine,
    Square,
    Staircase,
    Step,
    Waveform,
    check_limits,
    parse_waveform,
)

FS_HZ = 500.0
DT_S = 1.0 / FS_HZ

# --------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------


def test_sine_values_and_duration() -> None:
    w = Sine(amplitude_deg=8.0, freq_hz=0.5, offset_deg=1.0, cycles=3)
    assert w.duration_s == 6.0
    quarter = 0.5  # s
    t = np.array([0.0, 1, 2, 3, 4]) * quarter
    assert w.sample(t) == pytest.approx([1.0, 9.0, 1.0, -7.0, 1.0], abs=1e-12)
    times = w.sample_times_s(FS_HZ)
    assert times[0] == 0.0 and times[-1] == pytest.approx(6.0 - DT_S) and times.size == 3000
    assert w.sample(times) == pytest.approx(1.0 + 8.0 * np.sin(2 * np.pi * 0.5 * times))


@pytest.mark.parametrize("duty", [0.5, 0.3, 0.8])
def test_square_levels_and_duty(duty: float) -> None:
    w = Square(amplitude_deg=10.0, freq_hz=2.0, duty=duty, cycles=4, offset_deg=-1.0)
    t = w.sample_times_s(FS_HZ)  # whole cycles, half-open
    v = w.sample(t)
    assert set(np.unique(v)) == {9.0, -11.0}
    assert v[0] == 9.0  # starts high
    assert np.mean(v == 9.0) == pytest.approx(duty, abs=1.0 / t.size)
    # The fall is exactly at duty * period on the sample grid (here a whole sample).
    fall = np.flatnonzero(np.diff(v) < 0)[0] + 1
    assert t[fall] == pytest.approx(duty / 2.0)


def test_chirp_instantaneous_frequency() -> None:
    for method in ("linear", "logarithmic"):
        w = Chirp(amplitude_deg=5.0, f0_hz=0.2, f1_hz=3.0, duration_s=20.0, method=method)
        t = np.linspace(0.0, w.duration_s, 400_001)
        v = w.sample(t)
        assert v[0] == pytest.approx(0.0, abs=1e-12)  # starts at the offset, no jump
        assert np.max(np.abs(v)) == pytest.approx(5.0, abs=1e-6)
        # Zero crossings half a period apart: local frequency 1 / (2 dt) at their midpoint.
        idx = np.flatnonzero(np.signbit(v[1:]) != np.signbit(v[:-1]))
        tz = t[idx] - v[idx] * (t[idx + 1] - t[idx]) / (v[idx + 1] - v[idx])
        tz = tz[1:]  # the start
        mid = 0.5 * (tz[1:] + tz[:-1])
        f_local = 0.5 / np.diff(tz)
        assert f_local == pytest.approx(w.instantaneous_freq_hz(mid), rel=0.01)
    lin = Chirp(amplitude_deg=5.0, f0_hz=0.2, f1_hz=3.0, duration_s=20.0)
    assert lin.instantaneous_freq_hz([0.0, 10.0, 20.0]) == pytest.approx([0.2, 1.6, 3.0])
    log = Chirp(5.0, 0.2, 3.0, 20.0, method="logarithmic")
    assert log.instantaneous_freq_hz(10.0) == pytest.approx(math.sqrt(0.2 * 3.0))


def test_ramp_endpoints_and_rate_or_duration() -> None:
    w = Ramp(start_deg=-5.0, end_deg=5.0, rate_deg_s=20.0)
    assert w.duration_s == 0.5
    assert w.sample([0.0, 0.25, 0.5]) == pytest.approx([-5.0, 0.0, 5.0])
    d = Ramp(start_deg=5.0, end_deg=-5.0, duration_s=2.0)
    assert d.rate_deg_s == 5.0 and d.max_rate_deg_s() == 5.0
    assert d.sample([0.0, 2.0]) == pytest.approx([5.0, -5.0])
    assert Ramp(1.0, 1.0, duration_s=1.0).sample([0.0, 1.0]) == pytest.approx([1.0, 1.0])
    with pytest.raises(ValueError, match=r"give rate_deg_s \(deg/s\) or duration_s"):
        Ramp(0.0, 1.0)
    with pytest.raises(ValueError, match="disagree"):
        Ramp(0.0, 10.0, rate_deg_s=20.0, duration_s=1.0)
    with pytest.raises(ValueError, match="zero duration"):
        Ramp(1.0, 1.0, rate_deg_s=10.0)


def test_step_and_staircase() -> None:
    s = Step(amplitude_deg=-8.0, hold_s=1.0, offset_deg=4.0, delay_s=0.2)
    assert s.duration_s == pytest.approx(1.2)
    assert s.sample([0.0, 0.198, 0.2, 1.2]) == pytest.approx([4.0, 4.0, -4.0, -4.0])
    assert Step(5.0, hold_s=1.0).sample([0.0]) == pytest.approx([5.0])

    st_ = Staircase.uniform(step_deg=2.0, n_steps=3, dwell_s=0.1, start_deg=-3.0)
    assert st_.levels_deg == (-3.0, -1.0, 1.0, 3.0)
    assert st_.duration_s == pytest.approx(0.4)
    t = st_.sample_times_s(FS_HZ)
    v = st_.sample(t)
    # Each level starts exactly on its boundary sample, despite 0.3 / 0.1 = 2.9999999999999996.
    for i, level in enumerate(st_.levels_deg):
        assert v[round(i * 0.1 * FS_HZ)] == level
        if i:
            assert v[round(i * 0.1 * FS_HZ) - 1] == st_.levels_deg[i - 1]
    assert v[-1] == 3.0 == st_.final_deg()  # the last sample holds the last level


def test_sample_outside_the_waveform_is_refused() -> None:
    w = Sine(1.0, 1.0)
    with pytest.raises(ValueError, match="t_s"):
        w.sample([1.5])
    with pytest.raises(ValueError, match="t_s"):
        w.sample([-0.1])
    with pytest.raises(ValueError, match="t_s"):
        w.sample([np.nan])
    assert w.sample([1.0 + 1e-12]) == pytest.approx([0.0], abs=1e-9)  # rounding is clamped


# --------------------------------------------------------------------------------------------
# Parameter validation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Sine(1.0, -1.0), r"sine: freq_hz must be positive \(in Hz\)"),
        (lambda: Sine(1.0, 0.0), "freq_hz"),
        (lambda: Sine(-1.0, 1.0), r"amplitude_deg must be >= 0 \(in deg\)"),
        (lambda: Sine(1.0, 1.0, cycles=0), "cycles must be a whole number >= 1"),
        (lambda: Sine(1.0, 1.0, cycles=1.5), "cycles"),
        (lambda: Sine(math.nan, 1.0), "amplitude_deg must be finite"),
        (lambda: Sine(1.0, math.inf), "freq_hz must be finite"),
        (lambda: Sine(True, 1.0), "amplitude_deg must be a number"),
        (lambda: Square(1.0, 1.0, duty=1.0), r"duty must be in \(0, 1\)"),
        (lambda: Square(1.0, 1.0, duty=0.0), "duty"),
        (lambda: Step(1.0, hold_s=0.0), "hold_s must be positive"),
        (lambda: Step(1.0, hold_s=1.0, delay_s=-1.0), "delay_s must be >= 0"),
        (lambda: Staircase((), 1.0), "at least one level"),
        (lambda: Staircase((1.0, "x"), 1.0), "levels_deg must be a number"),
        (lambda: Staircase((1.0,), -1.0), "dwell_s"),
        (lambda: Chirp(1.0, 0.0, 1.0, 1.0), "f0_hz"),
        (lambda: Chirp(1.0, 1.0, 2.0, 1.0, method="quadratic"), "method"),
        (lambda: Ramp(0.0, 1.0, rate_deg_s=-3.0), "rate_deg_s must be positive"),
        (lambda: CustomProfile((0.0, 1.0), (0.0,)), "has 2 values"),
        (lambda: CustomProfile((0.5, 1.0), (0.0, 1.0)), "start at 0"),
        (lambda: CustomProfile((0.0, 1.0, 1.0), (0.0, 1.0, 2.0)), "increase strictly"),
    ],
)
def test_invalid_parameters_are_named_with_units(make, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        make()


def test_whole_float_cycles_are_accepted() -> None:
    w = Sine(1.0, 1.0, cycles=3.0)
    assert w.cycles == 3 and isinstance(w.cycles, int)


# --------------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------------


def test_fin_limit_message() -> None:
    with pytest.raises(SetpointLimitError) as info:
        check_limits(Sine(12.0, 1.0))
    assert str(info.value) == "sine peak 12.0 deg exceeds the fin limit +-10.0 deg by 2.0 deg"
    assert (info.value.limit, info.value.value, info.value.excess) == ("fin", 12.0, 2.0)
    assert isinstance(info.value, ValueError) and isinstance(info.value, UsageError)
    with pytest.raises(SetpointLimitError, match=r"square peak 10\.5 deg .* by 0\.5 deg"):
        check_limits(Square(8.0, 1.0, offset_deg=-2.5))
    with pytest.raises(SetpointLimitError, match=r"step peak 11\.0 deg"):
        check_limits(Step(amplitude_deg=-17.0, hold_s=1.0, offset_deg=6.0))
    with pytest.raises(SetpointLimitError, match=r"by 0\.04 deg"):
        check_limits(Staircase((0.0, -10.04), 1.0))
    with pytest.raises(SetpointLimitError, match=r"fin limit \+-5\.0 deg"):
        check_limits(Ramp(0.0, 6.0, duration_s=1.0), fin_limit_deg=5.0)


def test_touching_the_limit_is_accepted() -> None:
    check_limits(Sine(6.7, 1.0, offset_deg=3.3))  # 3.3 + 6.7 rounds above 10.0
    check_limits(Ramp(-10.0, 10.0, rate_deg_s=200.0), rate_limit_deg_s=200.0)


def test_rate_limit_messages() -> None:
    with pytest.raises(SetpointLimitError) as info:
        check_limits(Ramp(0.0, 10.0, rate_deg_s=300.0), rate_limit_deg_s=200.0)
    assert str(info.value) == (
        "ramp rate 300.0 deg/s exceeds the rate limit 200.0 deg/s by 100.0 deg/s"
    )
    assert info.value.limit == "rate"
    # The paper's 10 deg sweep at 3 Hz asks 2 pi 3 10 = 188.5 deg/s.
    with pytest.raises(SetpointLimitError, match=r"sine peak rate 188.496 deg/s .* by 44.496"):
        check_limits(Sine(10.0, 3.0), rate_limit_deg_s=144.0)
    with pytest.raises(SetpointLimitError, match=r"chirp peak rate 62.832 deg/s"):
        check_limits(Chirp(5.0, 0.5, 2.0, 10.0), rate_limit_deg_s=50.0)
    with pytest.raises(SetpointLimitError, match=r"custom peak rate 40.0 deg/s"):
        check_limits(CustomProfile((0.0, 0.1, 0.3), (0.0, 4.0, 0.0)), rate_limit_deg_s=30.0)
    check_limits(Sine(10.0, 3.0))  # no rate limit given: no rate check


def test_steps_are_not_rate_checked() -> None:
    for w in (Square(10.0, 1.0), Step(10.0, 1.0), Staircase((0.0, 10.0), 0.5)):
        check_limits(w, rate_limit_deg_s=1.0)
        assert w.max_rate_deg_s() is None


def test_sample_rate_limits() -> None:
    with pytest.raises(SetpointLimitError, match=r"not below the Nyquist frequency 250\.0 Hz"):
        check_limits(Sine(1.0, 300.0))
    with pytest.raises(SetpointLimitError, match="Nyquist"):
        check_limits(Chirp(1.0, 1.0, 260.0, 1.0))
    with pytest.raises(SetpointLimitError, match=r"staircase dwell 1\.0 ms is shorter"):
        check_limits(Staircase((0.0, 1.0), 0.001))
    with pytest.raises(SetpointLimitError, match="square shortest level"):
        check_limits(Square(1.0, 100.0, duty=0.1))
    check_limits(Sine(1.0, 300.0), sample_rate_hz=2000.0)
    with pytest.raises(ValueError, match="fin_limit_deg"):
        check_limits(Sine(1.0, 1.0), fin_limit_deg=0.0)
    with pytest.raises(ValueError, match="waveform"):
        check_limits("sine")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Parsing and metadata
# --------------------------------------------------------------------------------------------

EXAMPLES: list[Waveform] = [
    Square(10.0, 0.5, cycles=4),
    Sine(10.0, 2.3, offset_deg=-1.0, cycles=5),
    Step(5.0, 2.0, offset_deg=-5.0, delay_s=0.5),
    Staircase((0.0, 2.0, 4.0), 1.0),
    Chirp(10.0, 0.1, 3.0, 60.0, method="logarithmic"),
    Ramp(-10.0, 10.0, rate_deg_s=40.0),
    CustomProfile((0.0, 1.0, 2.5), (0.0, 5.0, -5.0), source="hand-made"),
]


@pytest.mark.parametrize("wave", EXAMPLES, ids=lambda w: w.kind)
def test_to_dict_round_trips_through_parse_and_json(wave: Waveform) -> None:
    d = wave.to_dict()
    assert d["kind"] == wave.kind
    assert d["duration_s"] == wave.duration_s
    restored = parse_waveform(**json.loads(json.dumps(d)))
    assert restored == wave


def test_parse_waveform_forms_and_errors(tmp_path: Path) -> None:
    assert parse_waveform("SINE", amplitude_deg=1, freq_hz=2) == Sine(1.0, 2.0)
    assert parse_waveform("staircase", step_deg=2.5, n_steps=2, dwell_s=1.0).levels_deg == (
        0.0,
        2.5,
        5.0,
    )
    assert parse_waveform("staircase", levels_deg=[1, 2], dwell_s=1.0).levels_deg == (1.0, 2.0)
    path = tmp_path / "p.csv"
    path.write_text("t_s,ref_deg\n0,0\n1,2\n")
    custom = parse_waveform("custom", path=str(path))
    assert isinstance(custom, CustomProfile) and custom.source == str(path)
    assert parse_waveform("sine", amplitude_deg=1, freq_hz=2, cycles=3, duration_s=1.5).cycles == 3

    with pytest.raises(
        ValueError,
        match="valid kinds: chirp, custom, multisine, periodic_chirp, ramp, sine, square",
    ):
        parse_waveform("triangle")
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) amp; valid: amplitude_deg"):
        parse_waveform("sine", amp=1, freq_hz=2)
    with pytest.raises(ValueError, match=r"missing parameter\(s\) freq_hz"):
        parse_waveform("sine", amplitude_deg=1)
    with pytest.raises(ValueError, match="duration_s is derived"):
        parse_waveform("sine", amplitude_deg=1, freq_hz=1, duration_s=10)
    with pytest.raises(ValueError, match="missing parameter"):
        parse_waveform("staircase", step_deg=1.0, dwell_s=1.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        parse_waveform("custom", path=str(path), levels_deg=[1])


# --------------------------------------------------------------------------------------------
# CSV profiles
# --------------------------------------------------------------------------------------------


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "profile.csv"
    path.write_text(text)
    return path


def test_csv_profile_reads_and_interpolates(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "# a hand-written profile\nref_deg, t_s, note\n0.0, 0.0, start\n\n4.0, 0.1, up\n"
        "-2.0, 0.4, down\n",
    )
    w = CustomProfile.from_csv(path)
    assert w.t_points_s == (0.0, 0.1, 0.4) and w.ref_points_deg == (0.0, 4.0, -2.0)
    assert w.duration_s == 0.4
    t = w.sample_times_s(FS_HZ)
    assert t.size == 200
    assert w.sample(t) == pytest.approx(np.interp(t, [0.0, 0.1, 0.4], [0.0, 4.0, -2.0]))
    assert w.sample([0.05, 0.25]) == pytest.approx([2.0, 1.0])
    assert w.max_rate_deg_s() == pytest.approx(40.0)


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        ("0,0\n1,1\n", 1, "header naming the columns t_s and ref_deg"),
        ("time,angle\n0,0\n", 1, "header"),
        ("t_s,ref_deg\n0,0\n0.1,1\n0.2,abc\n", 4, "ref_deg value 'abc' is not a number"),
        ("t_s,ref_deg\n0,0\n0.1\n", 3, "expected 2 fields"),
        ("t_s,ref_deg\n0,0\n0.2,1\n0.2,2\n", 4, r"t_s 0.2 is not after 0.2 \(line 3\)"),
        ("t_s,ref_deg\n0,0\n0.5,1\n# note\n0.3,2\n", 5, "time must increase strictly"),
        ("t_s,ref_deg\n0.5,0\n1,1\n", 2, "t_s must start at 0"),
        ("t_s,ref_deg\n0,0\n0.1,nan\n", 3, "not finite"),
    ],
)
def test_csv_errors_name_file_and_line(tmp_path: Path, text: str, line: int, match: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ProfileFormatError, match=match) as info:
        CustomProfile.from_csv(path)
    assert str(info.value).startswith(f"{path}:{line}: ")
    assert info.value.line == line and info.value.path == str(path)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("text", "match"),
    [("", "empty file"), ("t_s,ref_deg\n0,1\n", "at least two data rows")],
)
def test_csv_errors_without_a_line(tmp_path: Path, text: str, match: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ProfileFormatError, match=match) as info:
        CustomProfile.from_csv(path)
    assert str(info.value).startswith(f"{path}: ")


def test_csv_with_byte_order_mark(tmp_path: Path) -> None:
    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbft_s,ref_deg\r\n0,1\r\n2,3\r\n")
    w = CustomProfile.from_csv(path)
    assert w.ref_points_deg == (1.0, 3.0) and w.duration_s == 2.0


def test_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProfileFormatError, match="cannot read"):
        CustomProfile.from_csv(tmp_path / "absent.csv")


# --------------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------------

angle = st.floats(-15.0, 15.0, allow_nan=False)
amplitude = st.floats(0.0, 15.0, allow_nan=False)
freq = st.floats(0.05, 20.0, allow_nan=False)
cycles = st.integers(1, 4)
dwell = st.floats(0.01, 2.0, allow_nan=False)

waveforms = st.one_of(
    st.builds(Sine, amplitude, freq, angle, cycles),
    st.builds(Square, amplitude, freq, angle, st.floats(0.05, 0.95), cycles),
    st.builds(Step, angle, dwell, angle, st.floats(0.0, 1.0)),
    st.builds(Staircase, st.lists(angle, min_size=1, max_size=8).map(tuple), dwell),
    st.builds(
        Chirp,
        amplitude,
        freq,
        freq,
        st.floats(0.5, 20.0),
        st.sampled_from(["linear", "logarithmic"]),
        angle,
    ),
    st.builds(Ramp, angle, angle, duration_s=st.floats(0.05, 5.0)),
    st.lists(st.tuples(st.floats(0.001, 1.0), angle), min_size=1, max_size=10).map(
        lambda pts: CustomProfile(
            tuple(np.concatenate([[0.0], np.cumsum([dt for dt, _ in pts])])),
            (0.0, *(a for _, a in pts)),
        )
    ),
)

PROPERTY_SETTINGS = settings(
    max_examples=int(os.environ.get("AFC_HYPOTHESIS_EXAMPLES", "200")),
    deadline=None,
    database=None,
    derandomize=os.environ.get("AFC_HYPOTHESIS_RANDOM") is None,  # reproducible in CI
    suppress_health_check=[HealthCheck.too_slow],
)


def dense_grid(w: Waveform) -> np.ndarray:
    return np.union1d(np.linspace(0.0, w.duration_s, 20_001), w.sample_times_s(FS_HZ))


@PROPERTY_SETTINGS
@given(waveforms)
def test_accepted_waveforms_stay_within_the_fin_limit(w: Waveform) -> None:
    peak = float(np.max(np.abs(w.sample(dense_grid(w)))))
    try:
        check_limits(w, fin_limit_deg=10.0)
    except SetpointLimitError as error:
        # Not over-cautious: where the peak is exact, a refused waveform does exceed the limit.
        # Not so for the chirp (a bound), a custom profile (points between grid times) or a
        # step without a delay the grid resolves (its initial level counts, though not streamed).
        exact_peak = w.kind not in ("chirp", "custom", "step") or (
            isinstance(w, Step) and w.delay_s > 2 * w.duration_s / 20_000
        )
        if error.limit == "fin" and exact_peak:
            assert peak > 10.0 - 1e-3
        return
    assert peak <= 10.0 + 1e-9


@PROPERTY_SETTINGS
@given(waveforms, st.floats(5.0, 500.0))
def test_accepted_continuous_waveforms_respect_the_rate_limit(w: Waveform, limit: float) -> None:
    try:
        check_limits(w, fin_limit_deg=15.0, rate_limit_deg_s=limit)
    except SetpointLimitError:
        return
    if w.max_rate_deg_s() is None:  # made of steps: not rate-limited by design
        return
    t = np.linspace(0.0, w.duration_s, 20_001)  # evenly spaced: no near-zero time steps
    slopes = np.abs(np.diff(w.sample(t)) / np.diff(t))
    assert np.max(slopes) <= limit * (1 + 1e-9) + 1e-9


@PROPERTY_SETTINGS
@given(waveforms)
def test_streamed_samples_cover_the_waveform_and_end_on_its_last_value(w: Waveform) -> None:
    """The stream's hold periods cover [0, duration) exactly, and its last setpoint is the
    waveform's own final value, never the first value of a cycle that is not streamed (the
    bug: a square test ended with a full-amplitude step)."""
    try:
        check_limits(w, fin_limit_deg=1e6, sample_rate_hz=FS_HZ)
    except SetpointLimitError:
        return  # not streamable at FS_HZ: refused before anything is sent
    t = w.sample_times_s(FS_HZ)
    assert t[0] == 0.0
    assert np.all(np.diff(t) == pytest.approx(DT_S))
    assert t[-1] < w.duration_s - 1e-12 or t.size == 1
    assert t[-1] + DT_S >= w.duration_s - 1e-9  # the last hold reaches the end
    last = float(w.sample(t)[-1])
    rate = w.max_rate_deg_s()
    if rate is None:  # made of levels: exactly the last level
        assert last == w.final_deg()
    else:  # continuous: within what it moves in one setpoint period
        assert abs(last - w.final_deg()) <= rate * DT_S + 1e-9


def test_square_stream_ends_on_the_low_level() -> None:
    w = Square(amplitude_deg=5.0, freq_hz=0.5, cycles=2)
    v = w.sample(w.sample_times_s(FS_HZ))
    assert v.size == 2000 and v[-1] == -5.0 == w.final_deg()
    assert np.count_nonzero(np.diff(v)) == 3  # high, low, high, low: no trailing edge
