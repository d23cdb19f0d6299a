"""The campaign loader on files that are not campaigns: a CampaignError naming the file, never
another exception (regressions found by fuzz/fuzz_campaign.py)."""

from __future__ import annotations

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
