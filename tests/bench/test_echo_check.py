"""The run-validity check "echoed reference = setpoints sent" against the reference the OBC
applies: the setpoint in force (HOLD), or interpolated between setpoints (LINEAR, SPEC section
6), which full-rate telemetry shows at its 2 kHz samples."""

from __future__ import annotations

import numpy as np

import protocol as p
from bench.runner import echo_mismatches
from bench.streaming import StreamedWaveform
from bench.telemetry import TelemetryArrays


def telemetry(ticks: list[int], ref_mdeg: list[int]) -> TelemetryArrays:
    n = len(ticks)
    zeros = np.zeros(n)
    return TelemetryArrays(
        tick=np.asarray(ticks, dtype=np.int64),
        t_s=np.asarray(ticks) / 2000.0,
        ref_deg=np.asarray(ref_mdeg) / 1000.0,
        encoder_count=np.zeros(n, dtype=np.int64),
        motor_deg=zeros,
        encoder_fin_deg=zeros,
        pot_deg=zeros,
        load_nm=zeros,
        u_v=zeros,
        current_a=zeros,
        state=np.zeros(n, dtype=np.int64),
        flags=np.zeros(n, dtype=np.int64),
    )


STREAM = StreamedWaveform(100, 112, np.array([100, 104, 108]), np.array([0, 400, 400]), 0)
FULL_RATE_TICKS = list(range(100, 112))


def test_full_rate_samples_between_setpoints_are_checked_against_the_interpolation():
    # 0 -> 400 mdeg over 4 ticks: 100 per tick; then 400 held (the last has no next one)
    linear = [0, 100, 200, 300, 400, 400, 400, 400, 400, 400, 400, 400]
    tel = telemetry(FULL_RATE_TICKS, linear)
    assert echo_mismatches(STREAM, tel, p.ReferenceMode.LINEAR) == 0
    assert echo_mismatches(STREAM, tel, p.ReferenceMode.HOLD) == 3  # a held reference differs
    wrong = [*linear[:2], 250, *linear[3:]]
    assert echo_mismatches(STREAM, telemetry(FULL_RATE_TICKS, wrong), p.ReferenceMode.LINEAR) == 1


def test_standard_rate_samples_fall_on_the_setpoints_in_either_mode():
    tel = telemetry([100, 104, 108], [0, 400, 400])
    for mode in (p.ReferenceMode.HOLD, p.ReferenceMode.LINEAR):
        assert echo_mismatches(STREAM, tel, mode) == 0
        assert echo_mismatches(STREAM, telemetry([100, 104, 108], [0, 401, 400]), mode) == 1


def test_a_step_too_large_to_interpolate_is_held():
    big = StreamedWaveform(0, 8, np.array([0, 4]), np.array([0, 5000]), 0)  # > 1000 mdeg
    tel = telemetry([0, 1, 2, 3, 4], [0, 0, 0, 0, 5000])
    assert echo_mismatches(big, tel, p.ReferenceMode.LINEAR) == 0
