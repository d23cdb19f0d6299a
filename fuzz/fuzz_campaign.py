"""Fuzz target: the campaign loader, ``bench.campaign.load_campaign(path)``.

Each input is one of (the first choice read from the input's end):

* raw bytes written as the campaign file (invalid UTF-8, binary);
* text (valid UTF-8) written as it is: TOML syntax errors of every kind;
* a TOML document built from the real schema: ``name``, ``description``, ``[defaults]``,
  ``[[test]]`` tables with keys the loader knows (every test, control, analysis, sweep and
  waveform parameter, taken from ``bench.campaign`` and ``bench.setpoints``) and some it does not,
  each with a value of any TOML type (numbers at the edges, NaN and infinities, strings that are
  almost right, arrays, inline tables, dates); a custom profile's ``path`` names a CSV file the
  input also writes;
* a value nested thousands of arrays or inline tables deep.

Oracles: ``load_campaign`` returns a campaign or raises a ``bench.errors.BenchError`` whose
message is a non-empty string (a ``CampaignError``'s names the file); nothing else escapes
(TypeError, KeyError, RecursionError, ...). A campaign it accepts can be used: every waveform
builds and samples to finite values, the controller configuration packs into a CONFIG payload,
and the campaign's duration is a finite number.

Run: ``python fuzz/fuzz_campaign.py -runs=20000`` (see fuzz/README.md).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import tempfile
from dataclasses import fields
from pathlib import Path
from typing import Any

import atheris
from harness import OracleFailure, run

with atheris.instrument_imports(include=["bench", "tomllib"]):
    import numpy as np

    import protocol as p
    from bench import campaign as bench_campaign
    from bench.campaign import campaign_duration_s, config_for, load_campaign
    from bench.errors import BenchError, CampaignError
    from bench.setpoints import _REGISTRY as WAVEFORMS

WORK = Path(tempfile.mkdtemp(prefix="fuzz-campaign-"))
CAMPAIGN_PATH = WORK / "campaign.toml"
PROFILE_PATH = WORK / "profile.csv"
(WORK / "subdir").mkdir()
(WORK / "empty.csv").write_bytes(b"")

WAVEFORM_KEYS = sorted({f.name for cls in WAVEFORMS.values() for f in fields(cls)})
EXTRA_FORM_KEYS = ["step_deg", "n_steps", "start_deg", "path"]  # staircase, custom forms
TEST_KEYS = sorted(
    bench_campaign.TEST_KEYS
    | bench_campaign.CONTROL_KEYS
    | bench_campaign.ANALYSIS_KEYS
    | bench_campaign.SWEEP_KEYS
    | {"steady_state_frac", "thd_harmonics"}
    | set(WAVEFORM_KEYS)
    | set(EXTRA_FORM_KEYS)
)
TOP_KEYS = sorted(bench_campaign.CAMPAIGN_KEYS)

STRINGS = [
    *bench_campaign.TEST_KINDS,
    "SINE",
    " square ",
    "pid",
    "mpid",
    "encoder",
    "pot",
    "standard",
    "full-rate",
    "linear",
    "logarithmic",
    "rising.settling_time_s < 0.6",
    "falling.overshoot_pct <= 5",
    "pid.rising.settling_time_s < 1",
    "mpid.bandwidth_hz > 2",
    "motor_side.rise_time_s < 0.2",
    "bandwidth_hz > nan",
    "x == inf",
    "rising. < 1",
    "settling_time_s <",
    "0.1:3.0:0.1",
    "1,2,3",
    "0:1:0",
    "1:0:1",
    "1e-300:1e300:1e-300",
    "0.001:3600:0.001",
    "nan:1:1",
    "1,,2",
    ":",
    "",
    " ",
    "\x00",
    "\u00e9\u4e2d\U0001f600",
    str(PROFILE_PATH),
    str(WORK / "missing.csv"),
    str(WORK / "subdir"),
    str(WORK / "empty.csv"),
    str(WORK),
    "profile.csv",
]
INTS = [0, 1, -1, 2, 3, 4, 10, 100, 1000, 3600, 10**6, 2**31, 2**63 - 1, -(2**63)]
FLOATS = [
    0.0,
    -0.0,
    1e-9,
    5e-324,
    0.05,
    0.1,
    0.5,
    0.9,
    0.95,
    1.0,
    2.5,
    10.0,
    10.000001,
    -10.0,
    3600.0,
    3600.5,
    1e300,
    -1e300,
    math.nan,
    math.inf,
    -math.inf,
]
DATES = ["1979-05-27T07:32:00Z", "1979-05-27", "07:32:00", "1979-05-27T00:32:00.999999-07:00"]
CSV_TOKENS = [
    "t_s,ref_deg",
    "ref_deg,t_s,note",
    "0,0",
    "0.1,1",
    "0.2,-1",
    "0.2,0.5",
    "1,nan",
    "inf,1",
    "x,1",
    "0.3",
    "0.3,1,2",
    "# a comment",
    "",
    ",",
    '"0",1',
    "1e308,1",
]
MAX_DEPTH = 3  # of arrays and inline tables in the structured documents


def toml_string(text: str) -> str:
    out = []
    for ch in text:
        code = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04x}")
        elif 0xD800 <= code <= 0xDFFF:  # a lone surrogate has no TOML (or UTF-8) form
            out.append("\\ufffd")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_float(value: float) -> str:
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    text = repr(value)
    return text if any(c in text for c in ".en") else text + ".0"


class Document:
    """A TOML document from the input: keys of the schema, values of any type."""

    def __init__(self, fdp: atheris.FuzzedDataProvider) -> None:
        self.fdp = fdp

    def value(self, depth: int = 0) -> str:
        fdp = self.fdp
        kind = fdp.ConsumeIntInRange(0, 9)
        if kind == 0:
            return str(fdp.PickValueInList(INTS))
        if kind == 1:
            return str(fdp.ConsumeIntInRange(-(10**6), 10**6))
        if kind == 2:
            return toml_float(fdp.PickValueInList(FLOATS))
        if kind == 3:
            return toml_float(fdp.ConsumeRegularFloat())
        if kind == 4:
            return fdp.PickValueInList(["true", "false"])
        if kind == 5:
            return toml_string(fdp.PickValueInList(STRINGS))
        if kind == 6:
            return toml_string(fdp.ConsumeUnicodeNoSurrogates(fdp.ConsumeIntInRange(0, 12)))
        if kind == 7 and depth < MAX_DEPTH:
            items = [self.value(depth + 1) for _ in range(fdp.ConsumeIntInRange(0, 4))]
            return "[" + ", ".join(items) + "]"
        if kind == 8 and depth < MAX_DEPTH:
            keys = dict.fromkeys(self.key(TEST_KEYS) for _ in range(fdp.ConsumeIntInRange(0, 3)))
            return "{" + ", ".join(f"{k} = {self.value(depth + 1)}" for k in keys) + "}"
        if kind == 9:
            return fdp.PickValueInList(DATES)
        return toml_float(fdp.PickValueInList(FLOATS))

    def key(self, known: list[str]) -> str:
        if self.fdp.ConsumeIntInRange(0, 15) == 0:  # one the loader does not know
            return toml_string(self.fdp.ConsumeUnicodeNoSurrogates(6) or "unknown")
        return self.fdp.PickValueInList(known)

    def table(self, known: list[str], count: int) -> list[str]:
        seen: set[str] = set()
        lines = []
        for _ in range(count):
            key = self.key(known)
            if key in seen:  # TOML refuses a key given twice: not what is fuzzed here
                continue
            seen.add(key)
            lines.append(f"{key} = {self.value()}")
        return lines

    def build(self) -> str:
        fdp = self.fdp
        lines = self.table(["name", "description"], fdp.ConsumeIntInRange(0, 2))
        if fdp.ConsumeIntInRange(0, 7) == 0:
            lines += self.table(TOP_KEYS, 1)
        if fdp.ConsumeBool():
            lines.append("[defaults]")
            lines += self.table(TEST_KEYS, fdp.ConsumeIntInRange(0, 6))
        for _ in range(fdp.ConsumeIntInRange(0, 3)):
            lines.append("[[test]]")
            lines.append(f"kind = {toml_string(fdp.PickValueInList(STRINGS[:12]))}")
            lines += self.table([k for k in TEST_KEYS if k != "kind"], fdp.ConsumeIntInRange(0, 10))
        return "\n".join(lines) + "\n"


def nested(fdp: atheris.FuzzedDataProvider) -> str:
    """A document with one value nested ``depth`` arrays or inline tables deep."""
    depth = fdp.ConsumeIntInRange(1, 5000)
    key = fdp.PickValueInList(["name", "amplitude_deg", "limits", "levels_deg", "defaults"])
    if fdp.ConsumeBool():
        value = "[" * depth + "1" + "]" * depth
    else:
        value = "{a = " * depth + "1" + "}" * depth
    where = fdp.ConsumeIntInRange(0, 2)
    if where == 0:
        return f"{key} = {value}\n"
    if where == 1:
        return f'name = "n"\n[defaults]\n{key} = {value}\n[[test]]\nkind = "sine"\n'
    return f'name = "n"\n[[test]]\nkind = "sine"\n{key} = {value}\n'


def profile_csv(fdp: atheris.FuzzedDataProvider) -> bytes:
    if fdp.ConsumeIntInRange(0, 7) == 0:
        return fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 64))  # any bytes (BOM, bad UTF-8)
    rows = [fdp.PickValueInList(CSV_TOKENS) for _ in range(fdp.ConsumeIntInRange(0, 6))]
    return ("\n".join(rows) + "\n").encode()


def check_campaign(campaign: Any) -> None:
    """What running the campaign will do first with what the loader accepted."""
    if not campaign.tests:
        raise OracleFailure("a campaign without tests was accepted")
    names = [spec.name for spec in campaign.tests]
    if len(set(names)) != len(names):
        raise OracleFailure(f"duplicate test names accepted: {names}")
    for spec in campaign.tests:
        for controller in spec.controllers:
            config_for(p.Config(), spec, controller).payload()
        if spec.kind != "sweep":
            wave = spec.waveform()
            times_s = np.array([0.0, wave.duration_s / 2, wave.duration_s])
            if not np.all(np.isfinite(wave.sample(times_s))):
                raise OracleFailure(f"{spec.name}: non-finite setpoints from {wave!r}")
    duration_s = campaign_duration_s(campaign)
    if not math.isfinite(duration_s) or duration_s <= 0:
        raise OracleFailure(f"campaign lasts {duration_s!r} s")


written: dict[str, bytes] = {}


def check(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    mode = fdp.ConsumeIntInRange(0, 3)
    if mode == 0:
        content = fdp.ConsumeBytes(fdp.remaining_bytes())
    elif mode == 1:
        content = fdp.ConsumeUnicodeNoSurrogates(fdp.remaining_bytes()).encode()
    elif mode == 2:
        content = Document(fdp).build().encode()
        PROFILE_PATH.write_bytes(profile_csv(fdp))
    else:
        content = nested(fdp).encode()
    CAMPAIGN_PATH.write_bytes(content)
    written.clear()
    written[".toml"] = content
    if PROFILE_PATH.exists():
        written[".csv"] = PROFILE_PATH.read_bytes()
    try:
        campaign = load_campaign(CAMPAIGN_PATH)
    except BenchError as error:
        message = error.args[0] if error.args else None
        if not isinstance(message, str) or not message.strip():
            raise OracleFailure(f"{type(error).__name__} without a message: {error!r}") from error
        if isinstance(error, CampaignError) and not message.startswith(str(CAMPAIGN_PATH)):
            raise OracleFailure(
                f"a CampaignError that does not name the file: {message}"
            ) from error
        return
    check_campaign(campaign)


def _absolute(arg: str) -> str:
    """A corpus or input path of the command line, made absolute before the chdir."""
    if arg.startswith("--minimize="):
        return "--minimize=" + os.path.abspath(arg.partition("=")[2])
    return arg if arg.startswith("-") else os.path.abspath(arg)


if __name__ == "__main__":
    sys.argv[1:] = [_absolute(arg) for arg in sys.argv[1:]]
    os.chdir(WORK)  # a relative profile path resolves here
    run(
        "campaign",
        check,
        artifacts=lambda: dict(written),
        cleanup=lambda: shutil.rmtree(WORK),
        # inputs of any length from the start (libFuzzer's default grows them from 4 bytes)
        defaults=("-len_control=0", "-max_len=512"),
    )
