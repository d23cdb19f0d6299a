"""The fuzz targets of fuzz/ run briefly, as their documented command, so that CI exercises them:
a few thousand inputs each with a fixed libFuzzer seed, no escape, no wrongly accepted frame.
Each input ever kept in ``fuzz/regressions/<target>/`` (one that escaped once) is replayed.
And the decoder target's oracle is shown to catch a decoder that accepts what it should not."""

from __future__ import annotations

import inspect
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import atheris  # noqa: F401  (the test extra installs the fuzz extra: never skipped)
import pytest

REPO = Path(__file__).resolve().parents[2]
FUZZ = REPO / "fuzz"
LAST_LINE = re.compile(r"^(?:wrongly_accepted=(\d+) )?fuzz_inputs=(\d+) fuzz_escapes=(\d+)$")

# inputs per target: each run takes a few seconds here
RUNS = {"decoder": 20000, "campaign": 2000, "session": 300}


def fuzz(target: str, *args: str, crash_dir: Path) -> tuple[subprocess.CompletedProcess, tuple]:
    done = subprocess.run(
        [sys.executable, str(FUZZ / f"fuzz_{target}.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        env={**os.environ, "FUZZ_CRASH_DIR": str(crash_dir)},
    )
    lines = done.stdout.strip().splitlines()
    match = LAST_LINE.match(lines[-1]) if lines else None
    assert match, f"no closing figures (exit {done.returncode}): {done.stderr[-2000:]}"
    wrongly, inputs, escapes = match.groups()
    return done, (None if wrongly is None else int(wrongly), int(inputs), int(escapes))


@pytest.mark.parametrize("target", sorted(RUNS))
def test_a_short_fuzz_run_finds_nothing(target, tmp_path):
    runs = RUNS[target]
    done, (wrongly, inputs, escapes) = fuzz(target, f"-runs={runs}", "-seed=1", crash_dir=tmp_path)
    assert (inputs, escapes) == (runs, 0), done.stderr[-4000:]
    assert done.returncode == 0, done.stderr[-2000:]
    if target == "decoder":
        assert wrongly == 0
    assert not any(tmp_path.rglob("escape-*"))


def kept_inputs(target: str) -> list[Path]:
    return sorted((FUZZ / "regressions" / target).glob("escape-*"))


# the targets with inputs kept (the decoder's one bug is covered by tests/protocol instead)
@pytest.mark.parametrize("target", [t for t in sorted(RUNS) if kept_inputs(t)])
def test_inputs_that_once_escaped_no_longer_do(target, tmp_path):
    kept = kept_inputs(target)
    done, (_wrongly, inputs, escapes) = fuzz(target, *map(str, kept), crash_dir=tmp_path)
    assert (inputs, escapes) == (len(kept), 0), done.stderr[-4000:]
    assert done.returncode == 0


@pytest.fixture
def decoder_target(monkeypatch):
    monkeypatch.syspath_prepend(str(FUZZ))
    import fuzz_decoder
    import harness

    return fuzz_decoder, harness


def _escapes(target, inputs: int) -> list[BaseException]:
    import random

    rng = random.Random(7)
    found = []
    for _ in range(inputs):
        try:
            target.check(rng.randbytes(rng.randrange(16, 400)))
        except Exception as error:
            found.append(error)
    return found


def test_the_decoder_oracle_passes_the_real_decoder(decoder_target):
    target, _harness = decoder_target
    assert _escapes(target, 500) == []


def test_the_decoder_oracle_catches_a_frame_accepted_twice(decoder_target, monkeypatch):
    """A mutant decoder that yields each frame's message twice: wrongly accepted."""
    target, harness = decoder_target
    real = target.p.StreamDecoder._feed

    def doubled(self, data, detailed=0, now_s=None):
        out = real(self, data, detailed, now_s)
        return out + out[:1]

    monkeypatch.setattr(target.p.StreamDecoder, "_feed", doubled)
    found = _escapes(target, 500)
    assert found and all(isinstance(e, harness.WronglyAccepted) for e in found)


def test_the_decoder_oracle_catches_a_frame_whose_crc_is_not_checked(decoder_target, monkeypatch):
    """A mutant decoder (its source edited, as mutation testing does) that takes every frame's
    CRC as good: the frames damaged under their CRC are wrongly accepted."""
    target, harness = decoder_target
    framing = target.p.framing
    source = textwrap.dedent(inspect.getsource(framing.StreamDecoder._feed))
    check = "!= view[end - 2] | (view[end - 1] << 8):"
    assert source.count(check) == 1
    namespace: dict = {}
    exec(source.replace(check, check[:-1] + " and False:"), vars(framing), namespace)
    monkeypatch.setattr(framing.StreamDecoder, "_feed", namespace["_feed"])
    found = _escapes(target, 1500)
    assert any(isinstance(e, harness.WronglyAccepted) for e in found)
