from __future__ import annotations

import pytest

import protocol as p
from protocol.budget import link_budget, telemetry_frame_bytes


def test_frame_sizes_stated_in_spec():
    assert telemetry_frame_bytes(p.TelemetryProfile.STANDARD) == 29
    assert telemetry_frame_bytes(p.TelemetryProfile.FULL_RATE) == 74


def test_standard_profile_fits_230400_with_25_percent_headroom():
    budget = p.check_profile_fits(p.TelemetryProfile.STANDARD, 230_400)
    assert budget.headroom >= 0.25


def test_full_rate_profile_fits_921600_with_25_percent_headroom():
    budget = p.check_profile_fits(p.TelemetryProfile.FULL_RATE, 921_600)
    assert budget.headroom >= 0.25


@pytest.mark.parametrize(
    ("profile", "baud"),
    [(p.TelemetryProfile.STANDARD, 115_200), (p.TelemetryProfile.FULL_RATE, 460_800)],
)
def test_profile_that_does_not_fit_is_refused_with_the_figures(profile, baud):
    with pytest.raises(p.LinkBudgetError, match=rf"{baud} baud.*headroom"):
        p.check_profile_fits(profile, baud)


def test_bad_baud():
    with pytest.raises(ValueError, match="baud"):
        link_budget(p.TelemetryProfile.STANDARD, 0)
