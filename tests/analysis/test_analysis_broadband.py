"""The broadband estimate (H1 over averaged one-period segments, with coherence) on exact
linear references: scipy.signal.lsim of known closed loops, driven by the bench's periodic
chirp and Schroeder multisine, measured through the potentiometer model (noise and 12-bit
quantisation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from bench.analysis import broadband_response, summarise_points
from bench.experiments import broadband_points, broadband_waveform
from bench.setpoints import Multisine, PeriodicChirp

FS_HZ = 500.0
FREQS_HZ = tuple(round(0.2 + 0.1 * k, 3) for k in range(29))  # 0.2 .. 3.0 Hz
PERIOD_S = 10.0
SETTLE_S = 4.0  # the resonant reference (zeta 0.25 at 1.2 Hz) decays by e^-7.5


def second_order(fn_hz: float, zeta: float) -> scipy.signal.TransferFunction:
    wn = 2 * math.pi * fn_hz
    return scipy.signal.TransferFunction([wn**2], [1.0, 2 * zeta * wn, wn**2])


def third_order() -> scipy.signal.TransferFunction:
    """A resonant closed loop with a lag beyond -180 deg inside the band."""
    wn, zeta, pole = 2 * math.pi * 2.2, 0.35, 2 * math.pi * 1.5
    return scipy.signal.TransferFunction(
        [wn**2 * pole], np.polymul([1, 2 * zeta * wn, wn**2], [1, pole])
    )


def exact(system: scipy.signal.TransferFunction, freqs_hz) -> np.ndarray:
    _, h = scipy.signal.freqresp(system, 2 * math.pi * np.asarray(freqs_hz))
    return h


def measure(system, waveform, sensor):
    t = waveform.sample_times_s(FS_HZ)
    ref = waveform.sample(t)
    _, out, _ = scipy.signal.lsim(system, ref, t)
    return t, ref, sensor(out)


EXCITATIONS = {
    "chirp": lambda amplitude: PeriodicChirp.spanning(
        amplitude, 0.15, 3.5, PERIOD_S, SETTLE_S + 1.5 * PERIOD_S
    ),
    "multisine": lambda amplitude: Multisine(
        amplitude, FREQS_HZ, PERIOD_S, SETTLE_S + 1.5 * PERIOD_S
    ),
    # the sweep's own: the chirp's band and spectrum, falling, at the level of a sine
    "multisine of the sweep": lambda amplitude: broadband_waveform(
        "multisine", FREQS_HZ, amplitude_deg=amplitude, settle_s=SETTLE_S
    )[0],
}


@pytest.mark.parametrize("method", sorted(EXCITATIONS))
@pytest.mark.parametrize(
    "system",
    [second_order(2.5, 0.6), second_order(1.2, 0.25), third_order()],
    ids=["2nd-order 2.5 Hz", "resonant 1.2 Hz", "3rd-order"],
)
def test_linear_reference_within_0_05_db_and_0_5_deg(method, system, sensor) -> None:
    """Without frequency smoothing the estimate is exact for a linear system (to the noise):
    every segment holds whole periods of the periodic steady state."""
    t, ref, out = measure(system, EXCITATIONS[method](5.0), sensor)
    response = broadband_response(
        t, ref, out, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S, smoothing_bins=0
    )
    h = exact(system, FREQS_HZ)
    high = np.array(response.coherence) > 0.99
    assert high.sum() >= 20  # most of the band is well measured
    mag_error_db = np.array(response.mag_db) - 20 * np.log10(np.abs(h))
    phase_error_deg = (np.array(response.phase_deg) - np.degrees(np.angle(h)) + 180) % 360 - 180
    assert np.max(np.abs(mag_error_db[high])) < 0.05, mag_error_db
    assert np.max(np.abs(phase_error_deg[high])) < 0.5, phase_error_deg
    assert response.segments == 2 and response.averages == 2
    assert response.segment_s == pytest.approx(PERIOD_S)


def test_smoothing_trades_resolution_for_distortion_and_the_coherence_shows_it(sensor) -> None:
    """Summing 2 bins either side (the bench's default, against the emulator's friction
    distortion) biases a sharp resonance; the coherence of the smoothed spectra falls there,
    so those lines are flagged rather than silently used."""
    system = second_order(1.2, 0.25)
    t, ref, out = measure(system, EXCITATIONS["chirp"](5.0), sensor)
    smoothed = broadband_response(t, ref, out, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S)
    assert smoothed.smoothing_bins == 2 and smoothed.averages == 10
    error_db = np.abs(np.array(smoothed.mag_db) - 20 * np.log10(np.abs(exact(system, FREQS_HZ))))
    flagged = np.array(smoothed.low_coherence)
    assert flagged.any() and error_db[flagged].max() > 0.5  # the resonance, biased, flagged
    assert error_db[~flagged].max() < 0.5 * error_db[flagged].max()


def test_noise_lowers_the_coherence_and_the_lines_are_flagged(make_sensor) -> None:
    """Lines the output noise buries (small multisine lines past a steep roll-off) come out
    with a low coherence, are flagged, and are kept out of the bandwidth."""
    system = second_order(0.6, 0.7)  # -40 dB/decade beyond 0.6 Hz
    noisy = make_sensor(sigma_deg=0.3, seed=3)
    waveform = Multisine(1.0, FREQS_HZ, PERIOD_S, SETTLE_S + 3.5 * PERIOD_S)  # 6 segments
    t, ref, out = measure(system, waveform, noisy)
    response = broadband_response(
        t, ref, out, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S, smoothing_bins=0
    )
    assert response.segments == 6
    coherence = np.array(response.coherence)
    assert coherence[:4].min() > 0.95  # 0.2-0.5 Hz, in the pass band
    assert coherence[-5:].max() < 0.9  # 2.6-3 Hz, 25 dB down
    assert response.low_coherence == tuple(coherence < 0.9)
    # larger uncertainty where the coherence is lower
    assert response.mag_db_uncertainty[-1] > 5 * response.mag_db_uncertainty[0]
    summary = summarise_points(broadband_points(response))
    flagged = [p for p in summary.points if p.low_coherence]
    assert flagged and all(p.freq_hz > 1.0 for p in flagged)
    # the -3 dB point (0.6 Hz for zeta 0.7) comes from the well-measured lines
    assert summary.bandwidth_hz == pytest.approx(0.6, rel=0.1)
    assert not summary.bandwidth_is_lower_bound


def test_every_line_flagged_gives_no_figures() -> None:
    rng = np.random.default_rng(1)
    waveform = EXCITATIONS["multisine"](1.0)
    t = waveform.sample_times_s(FS_HZ)
    ref = waveform.sample(t)
    out = rng.normal(0.0, 1.0, t.size)  # unrelated to the reference
    response = broadband_response(t, ref, out, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S)
    assert all(response.low_coherence)
    summary = summarise_points(broadband_points(response))
    assert math.isnan(summary.bandwidth_hz) and not summary.bandwidth_is_lower_bound


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(period_s=10.001), "period_s"),
        (dict(freqs_hz=(0.25,)), r"freqs_hz: 0\.25 Hz is not a whole multiple"),
        (dict(freqs_hz=(260.0,)), "Nyquist"),
        (dict(settle_s=20.0), "no whole period"),
        (dict(smoothing_bins=-1), "smoothing_bins"),
        (dict(coherence_min=1.5), "coherence_min"),
    ],
)
def test_bad_input_names_the_argument(change, message, sensor) -> None:
    t, ref, out = measure(second_order(2.0, 0.7), EXCITATIONS["chirp"](5.0), sensor)
    kwargs = dict(freqs_hz=FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S) | change
    with pytest.raises(ValueError, match=message):
        broadband_response(t, ref, out, **kwargs)


def test_a_telemetry_gap_is_refused(sensor) -> None:
    t, ref, out = measure(second_order(2.0, 0.7), EXCITATIONS["chirp"](5.0), sensor)
    keep = np.ones(t.size, dtype=bool)
    keep[4000:4003] = False
    with pytest.raises(ValueError, match=r"not evenly sampled.*telemetry gap"):
        broadband_response(
            t[keep], ref[keep], out[keep], FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S
        )


def test_no_excitation_at_a_line_is_refused(sensor) -> None:
    waveform = Multisine(5.0, FREQS_HZ[:10], PERIOD_S, SETTLE_S + 1.5 * PERIOD_S)
    t, ref, out = measure(second_order(2.0, 0.7), waveform, sensor)
    with pytest.raises(ValueError, match=r"no excitation at 2\.5 Hz"):
        broadband_response(
            t, ref, out, (2.5,), period_s=PERIOD_S, settle_s=SETTLE_S, smoothing_bins=0
        )


def test_a_few_lost_frames_are_bridged_for_the_sweep_and_a_long_gap_is_refused(sensor) -> None:
    """bench's broadband sweep bridges a lost frame or two (the run's validity check still
    reports them) and gives the same response; a gap longer than 20 ms is refused."""
    from types import SimpleNamespace

    from bench.errors import UsageError
    from bench.experiments import _bridged

    system = second_order(2.0, 0.7)
    t, ref, out = measure(system, EXCITATIONS["chirp"](5.0), sensor)

    def telemetry(keep):
        return SimpleNamespace(
            t_s=t[keep],
            ref_deg=ref[keep],
            pot_deg=out[keep],
            encoder_fin_deg=out[keep],
            current_a=np.zeros(keep.sum()),
            rate_limited=np.zeros(keep.sum(), dtype=bool),
        )

    keep = np.ones(t.size, dtype=bool)
    keep[5000:5004] = False  # one full-rate frame's worth, 8 ms at 500 Hz
    even = _bridged(telemetry(keep), "chirp")
    assert even.t_s.size == t.size and np.allclose(even.t_s, t)
    whole = broadband_response(t, ref, out, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S)
    bridged = broadband_response(
        even.t_s, even.ref_deg, even.pot_deg, FREQS_HZ, period_s=PERIOD_S, settle_s=SETTLE_S
    )
    assert np.max(np.abs(np.subtract(whole.mag_db, bridged.mag_db))) < 0.05
    keep[5000:5020] = False  # 40 ms
    with pytest.raises(UsageError, match=r"gap of 42 ms at t = 9\.998 s"):
        _bridged(telemetry(keep), "chirp")
