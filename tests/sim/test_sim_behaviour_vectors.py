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
