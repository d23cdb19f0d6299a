"""The broadband sweep excitations: the periodic logarithmic chirp and the Schroeder multisine,
with the same limit checks as every waveform."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.errors import SetpointLimitError, UsageError
from bench.setpoints import Multisine, PeriodicChirp, check_limits, parse_waveform

LINES = tuple(round(0.2 + 0.1 * k, 3) for k in range(29))


def test_multisine_lines_peak_and_start() -> None:
    wave = Multisine(5.0, LINES, 10.0, 17.0)
    t = np.arange(0, 10.0, 1 / 2000)
    x = wave.sample(t)
    assert x[0] == pytest.approx(0.0, abs=1e-9)  # starts at the offset: no jump
    assert np.max(np.abs(x)) <= 5.0 and np.max(np.abs(x)) > 5.0 * 0.999
    spectrum = np.fft.rfft(x) / (t.size / 2)
    amplitude = np.abs(spectrum)
    bins = np.rint(np.asarray(LINES) * 10).astype(int)
    assert np.allclose(amplitude[bins], wave.line_amplitudes_deg, rtol=1e-6)
    others = np.delete(amplitude[1:400], bins - 1)
    assert others.max() < 1e-9  # nothing between the lines
    # Schroeder phases keep the crest factor low: peak / rms well under sqrt(2 N) ~ 7.6
    assert np.max(np.abs(x)) / np.sqrt(np.mean(x**2)) < 2.0
    # periodic: the second period repeats the first
    early = np.arange(0, 7.0, 0.01)
    assert np.allclose(wave.sample(early + 10.0), wave.sample(early), atol=1e-9)


def test_multisine_rate_bound_is_tight_and_checked() -> None:
    wave = Multisine(5.0, LINES, 10.0, 17.0)
    t = np.arange(0, 10.0, 1 / 20000)
    slope = np.max(np.abs(np.diff(wave.sample(t)))) * 20000
    assert slope <= wave.max_rate_deg_s() <= slope * 1.001
    with pytest.raises(SetpointLimitError, match=r"multisine peak rate .* exceeds the rate limit"):
        check_limits(wave, rate_limit_deg_s=50.0)
    check_limits(wave, rate_limit_deg_s=500.0)
    with pytest.raises(SetpointLimitError, match="fin limit"):
        check_limits(Multisine(9.0, LINES, 10.0, 17.0, offset_deg=2.0))


def test_multisine_round_trips_and_names_bad_parameters() -> None:
    wave = Multisine(5.0, LINES, 10.0, 17.0, offset_deg=1.0)
    assert parse_waveform(**wave.to_dict()) == wave
    for kwargs, message in (
        (dict(freqs_hz=(0.25,)), r"0\.25 Hz is not a whole multiple of 1 / period_s = 0\.1 Hz"),
        (dict(freqs_hz=()), "at least one frequency"),
        (dict(freqs_hz=(0.2, 0.2)), "names a line twice"),
        (dict(freqs_hz=(-1.0,)), r"freqs_hz must be positive \(in Hz\)"),
        (dict(period_s=0.0), r"period_s must be positive \(in s\)"),
        (dict(spectrum="pink"), "spectrum must be 'flat' or 'logarithmic', got 'pink'"),
        (dict(sweep="up"), "sweep must be 'rising' or 'falling', got 'up'"),
    ):
        params = dict(amplitude_deg=5.0, freqs_hz=LINES, period_s=10.0, duration_s=17.0) | kwargs
        with pytest.raises(UsageError, match=message):
            Multisine(**params)


def test_flat_schroeder_phases_are_the_classic_ones() -> None:
    n = len(LINES)
    k = np.arange(1, n + 1)
    assert np.allclose(Multisine(5.0, LINES, 10.0, 17.0).phases_rad, -np.pi * k * (k - 1) / n)


def test_logarithmic_multisine_has_the_log_chirps_spectrum_and_a_low_crest_factor() -> None:
    lines = tuple(round(0.1 * k, 3) for k in range(1, 37))  # 0.1 .. 3.6 Hz
    wave = Multisine(5.0, lines, 10.0, 17.0, spectrum="logarithmic")
    t = np.arange(0, 10.0, 1 / 2000)
    x = wave.sample(t)
    amplitude = np.abs(np.fft.rfft(x)) / (t.size / 2)
    bins = np.arange(1, 37)
    measured = amplitude[bins]
    assert np.allclose(measured, wave.line_amplitudes_deg, rtol=1e-6)
    # the same power per octave: amplitude * sqrt(f) is constant
    assert np.allclose(measured * np.sqrt(lines), measured[0] * np.sqrt(lines[0]), rtol=1e-6)
    assert np.max(np.abs(x)) <= 5.0 and np.max(np.abs(x)) / np.sqrt(np.mean(x**2)) < 2.1
    # the generalised phases matter: with the flat spectrum's phases the crest factor is higher
    flat_phases = np.sin(
        2 * np.pi * np.outer(t / 10.0, bins) + np.asarray(Multisine(1, lines, 10.0, 1).phases_rad)
    ) @ (measured / measured.max())
    assert np.max(np.abs(flat_phases)) / np.sqrt(np.mean(flat_phases**2)) > 2.5
    assert parse_waveform(**wave.to_dict()) == wave


def test_a_falling_multisine_sweeps_down_through_its_lines() -> None:
    """Schroeder phases make the sum a sweep: line k is loudest at the fraction of the period
    where the cumulative power reaches it; the falling one visits the lines in reverse."""
    lines = tuple(round(0.1 * k, 3) for k in range(1, 37))
    rising = Multisine(5.0, lines, 10.0, 10.0, spectrum="logarithmic")
    falling = Multisine(5.0, lines, 10.0, 10.0, spectrum="logarithmic", sweep="falling")
    assert np.allclose(falling.phases_rad, -np.asarray(rising.phases_rad))
    t = np.arange(0, 10.0, 1 / 2000)
    for wave, rises in ((rising, True), (falling, False)):
        # the local frequency, one over the time from a zero crossing to the next but one
        crossings = t[np.flatnonzero(np.diff(np.signbit(wave.sample(t))))]
        local_hz = 1.0 / (crossings[2:] - crossings[:-2])
        assert local_hz.min() < 0.35 and local_hz.max() > 3.0  # the whole band, once
        # a saw tooth: up (rising) or down (falling) but for the jump back and the edges
        going_up = np.mean(np.diff(local_hz) > 0)
        assert going_up > 0.8 if rises else going_up < 0.25, local_hz


def test_at_sine_level_has_the_mean_square_of_that_sine() -> None:
    lines = tuple(round(0.1 * k, 3) for k in range(1, 37))
    wave = Multisine.at_sine_level(5.0, lines, 10.0, 17.0, spectrum="logarithmic")
    x = wave.sample(np.arange(0, 10.0, 1 / 2000))
    assert np.mean(x**2) == pytest.approx(5.0**2 / 2, rel=1e-6)
    assert wave.sine_level_deg == pytest.approx(5.0)
    assert wave.amplitude_deg == pytest.approx(
        5.0 * np.max(np.abs(x)) / np.sqrt(2 * np.mean(x**2)), rel=1e-3
    )


def test_periodic_chirp_whole_cycles_continuity_and_band() -> None:
    wave = PeriodicChirp.spanning(5.0, 0.15, 3.5, 10.0, 17.0)
    assert wave.f1_hz >= 3.5 and wave.cycles_per_period == pytest.approx(11.0, abs=1e-9)
    dt = 1 / 2000
    around = wave.sample(np.array([10.0 - dt, 10.0, 10.0 + dt]))
    assert around[1] == pytest.approx(0.0, abs=1e-6)  # each period ends where the next begins
    assert np.max(np.abs(np.diff(around))) < 2 * math.pi * 5.0 * wave.f1_hz * dt * 1.01
    assert wave.instantaneous_freq_hz([0.0, 5.0, 9.999999]) == pytest.approx(
        [0.15, math.sqrt(0.15 * wave.f1_hz), wave.f1_hz], rel=1e-5
    )
    assert wave.max_rate_deg_s() == pytest.approx(2 * math.pi * 5.0 * wave.f1_hz)
    assert parse_waveform(**wave.to_dict()) == wave
    with pytest.raises(SetpointLimitError, match="periodic_chirp peak rate"):
        check_limits(wave, rate_limit_deg_s=100.0)


def test_periodic_chirp_needs_whole_cycles_and_a_rising_band() -> None:
    with pytest.raises(UsageError, match=r"10\.6353 cycles per period; it needs a whole number"):
        PeriodicChirp(5.0, 0.15, 3.5, 10.0, 17.0)
    with pytest.raises(UsageError, match="f1_hz must be above f0_hz"):
        PeriodicChirp(5.0, 3.0, 0.2, 10.0, 17.0)
