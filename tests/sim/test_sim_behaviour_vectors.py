"""The emulated OBC against the behaviour vectors of protocol/vectors.json: what SPEC 1.1
section 8 says the OBC answers to each command in each state (the order of the NAK checks and
their details, STATUS after every ARM/DISARM/ESTOP, FAULT ESTOP's detail, the boot STATUS)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import protocol as p
from sim_obc.cli import build_firmware
from sim_obc.params import load_params

VECTORS = json.loads((Path(p.__file__).parent / "vectors.json").read_text())


def frames_of(firmware) -> list[object]:
    return p.StreamDecoder().feed(b"".join(firmware.take_output()))


def answers(firmware) -> list[object]:
    return [m for m in frames_of(firmware) if not isinstance(m, p.Telemetry | p.LinkCounters)]


def given(state: str):
    firmware = build_firmware(load_params(None, {"seed": 1}))
    if state == "boot":
        return firmware
    encoder = p.FrameEncoder()
    firmware.receive(encoder.encode(p.Hello()))
    if state in ("armed", "estop"):
        firmware.receive(encoder.encode(p.Arm()))
    if state == "estop":
        firmware.receive(encoder.encode(p.EStop()))
    firmware.run_to(8)
    firmware.take_output()
    return firmware


@pytest.mark.parametrize("case", VECTORS["behaviour"], ids=lambda c: c["name"])
def test_the_obc_answers_as_the_spec_says(case):
    firmware = given(case["given"])
    if case["send_hex"] is not None:
        firmware.receive(bytes.fromhex(case["send_hex"]))
    got = answers(firmware)
    assert [type(m).__name__ for m in got] == [a["message"] for a in case["answers"]], got
    for message, answer in zip(got, case["answers"], strict=True):
        for name, value in answer["fields"].items():
            assert getattr(message, name) == value, (case["name"], message, name)


@pytest.mark.parametrize("case", VECTORS["waveform_references"], ids=lambda c: c["name"])
def test_the_waveform_generator_gives_the_spec_references(case):
    """SPEC 1.1 section 8, "Waveform generator": the reference at each listed tick (None: the
    generator is not running then, the setpoint in force holds)."""
    firmware = build_firmware(load_params(None, {"seed": 1}))
    assert firmware.k.tick_rate_hz == case["tick_rate_hz"]
    wave = p.Waveform(**case["waveform"])
    got = [[tick, firmware._waveform_ref_mdeg(wave, tick)] for tick, _ in case["references"]]
    assert got == case["references"]


def test_a_waveform_runs_on_the_obc_as_its_vector_says():
    """The same through the wire: ARM, a WAVEFORM frame, then the reference each full-rate
    telemetry sample carries, tick by tick (the first case, a square wave of two cycles)."""
    case = VECTORS["waveform_references"][0]
    firmware = build_firmware(load_params(None, {"seed": 1}))
    encoder = p.FrameEncoder()
    for command in (p.Hello(), p.Config(telemetry_profile=p.TelemetryProfile.FULL_RATE), p.Arm()):
        firmware.receive(encoder.encode(command))
    wave = p.Waveform(**case["waveform"])
    expected = dict(map(tuple, case["references"]))
    firmware.receive(encoder.encode(wave))
    output = []
    for tick in range(100, max(expected) + 100, 100):  # heartbeats: the watchdog stays quiet
        firmware.run_to(tick)
        firmware.receive(encoder.encode(p.Heartbeat(0, 0)))
        output += firmware.take_output()
    seen = {}
    for message in p.StreamDecoder().feed(b"".join(output)):
        if isinstance(message, p.TelemetryFull):
            first = message.tick - len(message.samples) + 1
            for k, sample in enumerate(message.samples):
                seen[first + k] = sample.ref_mdeg
    for tick, reference in expected.items():
        if reference is not None:
            assert seen[tick] == reference, (tick, seen.get(tick), reference)


@pytest.mark.parametrize("case", VECTORS["queued_setpoints"], ids=lambda c: c["name"])
def test_queued_setpoints_are_dropped_only_where_the_spec_says(case):
    firmware = given(case["given"])
    firmware.receive(bytes.fromhex(case["send_hex"]))
    encoder = p.FrameEncoder(first_seq=200)
    output = []
    for tick in range(50, case["apply_tick"] + 60, 50):
        firmware.run_to(tick)
        firmware.receive(encoder.encode(p.Heartbeat(0, 0)))
        output += firmware.take_output()
    after = [
        m.ref_mdeg
        for m in p.StreamDecoder().feed(b"".join(output))
        if isinstance(m, p.Telemetry) and m.tick >= case["apply_tick"]
    ]
    assert after, "no telemetry after the apply tick"
    applied = all(ref == case["ref_mdeg"] for ref in after)
    assert applied == case["applied"], (case["name"], after[:3])
    if not case["applied"]:
        assert case["ref_mdeg"] not in after


@pytest.mark.parametrize("case", VECTORS["lockstep"], ids=lambda c: c["name"])
def test_a_lockstep_obc_runs_the_ticks_its_frames_allow(case):
    firmware = build_firmware(load_params(None, {"seed": 1}), lockstep=True)
    firmware.receive(bytes.fromhex(case["send_hex"]))
    firmware.run_to(firmware.lockstep_allowed_tick)  # what the serving loop does
    sent = frames_of(firmware)
    got = [m for m in sent if isinstance(m, p.Fault | p.Nak)]
    assert [type(m).__name__ for m in got] == [a["message"] for a in case["answers"]], got
    for message, answer in zip(got, case["answers"], strict=True):
        for name, value in answer["fields"].items():
            assert getattr(message, name) == value, (case["name"], message, name)
    counters = [m for m in sent if isinstance(m, p.LinkCounters)]
    assert counters[-1].tick == case["ticks_run"] == firmware.tick


@pytest.mark.parametrize("feedback", [p.FeedbackSource.ENCODER, p.FeedbackSource.POT])
def test_arm_holds_the_fin_where_the_configured_feedback_sensor_sees_it(feedback):
    """SPEC 1.1 section 8, ARM (point (g)): the reference becomes the fin angle as the
    CONFIG's feedback sensor measures it, so the controller's error is zero (no jump). The fin
    is driven to 5 deg against the torsion bar, disarmed (it springs back: the two sensors
    differ by the backlash and the gear's compliance), and armed again mid-swing."""
    firmware = build_firmware(load_params(None, {"seed": 1}))
    encoder = p.FrameEncoder()
    config = p.Config(telemetry_profile=p.TelemetryProfile.FULL_RATE, feedback=feedback)
    for command in (p.Hello(), config, p.Arm(), p.Setpoint(20, 5000)):
        firmware.receive(encoder.encode(command))
    for tick in range(50, 2001, 50):  # to 5 deg, heartbeats keeping the watchdog quiet
        firmware.run_to(tick)
        firmware.receive(encoder.encode(p.Heartbeat(0, 0)))
    firmware.receive(encoder.encode(p.Disarm()))
    firmware.run_to(2010)  # springing back
    firmware.take_output()
    armed_at = firmware.tick
    firmware.receive(encoder.encode(p.Arm()))
    firmware.run_to(2020)
    samples = {}
    for message in frames_of(firmware):
        if isinstance(message, p.TelemetryFull):
            first = message.tick - len(message.samples) + 1
            samples.update({first + k: s for k, s in enumerate(message.samples)})
    before = samples[armed_at - 1]  # the last sample before ARM: what the sensors saw
    pot_deg = before.pot_raw * firmware.k.pot_deg_per_lsb
    encoder_deg = firmware.loop.encoder_fin_deg(before.encoder_count)
    assert abs(pot_deg - encoder_deg) > 0.05  # the two sensors disagree here
    seen = pot_deg if feedback == p.FeedbackSource.POT else encoder_deg
    other = encoder_deg if feedback == p.FeedbackSource.POT else pot_deg
    assert before.ref_mdeg == 5000  # the disarmed OBC still held the old reference
    reference_deg = samples[armed_at].ref_mdeg / 1000
    assert reference_deg == pytest.approx(seen, abs=0.0005 + 1e-9)  # rounded to the mdeg
    assert abs(reference_deg - other) > 0.04
