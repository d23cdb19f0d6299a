"""CI's short soak (``benchmarks/soak.py`` runs the hour): sine tests back to back in one
lockstep session, everything recorded; nothing lost, and the memory of the bench and of its
link engine flat from the first tests to the last."""

from __future__ import annotations

import pytest
from faults.scenarios import soak

pytestmark = pytest.mark.e2e


def test_a_short_soak_loses_no_frame_and_grows_no_memory(tmp_path):
    figures = soak(tmp_path, duration_s=120, test_s=10)
    assert figures.exit_code == 0, figures.stderr
    assert figures.tests == 12 and figures.simulated_s == pytest.approx(120, abs=1)
    assert figures.frames_lost == 0 and figures.run_frames_missing == 0
    assert figures.late_setpoints == 0
    assert figures.rss_samples >= 10
    assert figures.rss_growth_mb < 10.0, figures
