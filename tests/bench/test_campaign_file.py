"""The campaign loader on files that are not campaigns: a CampaignError naming the file, never
another exception (regressions found by fuzz/fuzz_campaign.py)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bench.campaign import load_campaign
from bench.errors import CampaignError


def test_a_file_that_is_not_utf8_is_a_campaign_error_naming_file_and_line(tmp_path):
    """Before: a UnicodeDecodeError traceback (and the file was read in the locale's
    encoding, not TOML's UTF-8)."""
    path = tmp_path / "c.toml"
    path.write_bytes(b'name = "x"\n\x8b\x00')
    with pytest.raises(CampaignError, match=rf"^{path}:2: not valid TOML: not UTF-8 \(byte 0x8b\)"):
        load_campaign(path)


def test_utf8_text_is_read_as_utf8(tmp_path):
    path = tmp_path / "c.toml"
    text = 'name = "b\u00e9ta \u4e2d"\n[[test]]\nkind = "sine"\namplitude_deg = 2\nfreq_hz = 1\n'
    path.write_bytes(text.encode())
    assert load_campaign(path).name == "b\u00e9ta \u4e2d"


@pytest.mark.parametrize(
    "value", ["[" * 5000 + "1" + "]" * 5000, "{a = " * 5000 + "1" + "}" * 5000]
)
def test_values_nested_thousands_deep_are_a_campaign_error(tmp_path, value):
    """Before: a RecursionError traceback from tomllib."""
    path = tmp_path / "c.toml"
    path.write_text(f'name = "n"\n[[test]]\nkind = "sine"\namplitude_deg = {value}\n')
    with pytest.raises(CampaignError, match=rf"^{path}: not valid TOML: values nested too deeply"):
        load_campaign(path)


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


SQUARE = 'name = "c"\n[[test]]\nname = "sq"\nkind = "square"\namplitude_deg = 5.0\nfreq_hz = 1.0\n'


@pytest.mark.parametrize(
    "limit, problem",
    [
        ("rising.setling_time_s < 0.6", "no 'setling_time_s' in rising"),
        ("rising < 0.6", "'rising' is a group of metrics"),
        ("rising.settling_time_s.max < 1", "'rising.settling_time_s' is a value"),
    ],
)
def test_a_limit_on_a_metric_that_does_not_exist_is_refused_at_its_line(tmp_path, limit, problem):
    path = write(tmp_path / "c.toml", SQUARE + f'limits = ["{limit}"]\n')
    with pytest.raises(CampaignError, match=rf"c.toml:7: limits: limit '.*': {re.escape(problem)}"):
        load_campaign(path)


def test_limits_on_metrics_of_every_kind_are_accepted(tmp_path):
    limits = (
        '["rising.settling_time_s < 1", "falling.stats.overshoot_pct.max < 9", '
        '"tracking.rms_error_deg < 1"]'
    )
    load_campaign(write(tmp_path / "a.toml", SQUARE + f"limits = {limits}\n"))
    sweep = 'name = "c"\n[[test]]\nname = "sw"\nkind = "sweep"\nfreqs = "1,2"\n'
    limits = '["bandwidth_hz > 1", "mpid.peak_mag_db < 3", "fin.bandwidth_hz > 1"]'
    load_campaign(
        write(tmp_path / "b.toml", sweep + f'controllers = ["pid", "mpid"]\nlimits = {limits}\n')
    )


def test_an_unknown_key_is_named_at_its_own_line_in_the_test_or_in_defaults(tmp_path):
    path = write(tmp_path / "c.toml", SQUARE + "cycle = 2\n")
    with pytest.raises(
        CampaignError, match=r"c.toml:7: cycle: square: unknown parameter\(s\) cycle"
    ):
        load_campaign(path)
    text = 'name = "c"\n[defaults]\nkpp = 1.5\n' + SQUARE.removeprefix('name = "c"\n')
    with pytest.raises(CampaignError, match=r"d.toml:3: kpp \(in \[defaults\]\): square: unknown"):
        load_campaign(write(tmp_path / "d.toml", text))


def test_a_custom_profile_is_found_beside_its_campaign_file(tmp_path, monkeypatch):
    write(tmp_path / "sub" / "prof.csv", "t_s,ref_deg\n0,0\n1,5\n2,5\n3,0\n")
    body = 'name = "c"\n[[test]]\nname = "p"\nkind = "custom"\npath = "prof.csv"\n'
    campaign = write(tmp_path / "sub" / "c.toml", body)
    monkeypatch.chdir(tmp_path)
    (spec,) = load_campaign(Path("sub/c.toml")).tests
    assert spec.waveform().duration_s == 3.0
    write(tmp_path / "sub" / "m.toml", body.replace("prof.csv", "missing.csv"))
    with pytest.raises(CampaignError, match=r"m.toml:5: path: sub/missing.csv: cannot read"):
        load_campaign(Path("sub/m.toml"))
    assert campaign.exists()
