"""Link budget: does a telemetry profile fit a serial port's baud rate?

A UART frame of 8N1 carries one byte in 10 bit times. Per direction, the steady load is the
500 Hz stream plus the slow traffic beside it; the budget requires at least 25% headroom:
``utilisation = bytes_per_s * 10 / baud <= 0.75``.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.framing import FRAME_OVERHEAD
from protocol.messages import (
    Heartbeat,
    LinkCounters,
    Setpoint,
    Telemetry,
    TelemetryFull,
    TelemetryProfile,
)

BITS_PER_BYTE_8N1 = 10
TELEMETRY_RATE_HZ = 500
SETPOINT_RATE_HZ = 500
HEARTBEAT_RATE_HZ = 20
LINK_COUNTERS_RATE_HZ = 1
MIN_HEADROOM = 0.25
COMMON_BAUD_RATES = (115_200, 230_400, 460_800, 921_600, 1_000_000, 2_000_000)


class LinkBudgetError(ValueError):
    """A telemetry profile does not fit the port's baud rate with the required headroom."""


def frame_bytes(layout_size: int) -> int:
    return layout_size + FRAME_OVERHEAD


def telemetry_frame_bytes(profile: TelemetryProfile | int) -> int:
    layout = Telemetry.LAYOUT if profile == TelemetryProfile.STANDARD else TelemetryFull.LAYOUT
    return frame_bytes(layout.size)


@dataclass(frozen=True, slots=True)
class LinkBudget:
    profile: TelemetryProfile
    baud: int
    downlink_bytes_per_s: float  # OBC -> PC
    uplink_bytes_per_s: float  # PC -> OBC
    downlink_utilisation: float  # fraction of the line's capacity
    uplink_utilisation: float

    @property
    def headroom(self) -> float:
        """Spare capacity of the busier direction, as a fraction of the line's capacity."""
        return 1.0 - max(self.downlink_utilisation, self.uplink_utilisation)

    @property
    def fits(self) -> bool:
        return self.headroom >= MIN_HEADROOM


def link_budget(profile: TelemetryProfile | int, baud: int) -> LinkBudget:
    """Steady-state load of each direction for ``profile`` at ``baud`` (8N1)."""
    if baud <= 0:
        raise ValueError(f"baud rate must be positive, got {baud}")
    profile = TelemetryProfile(profile)
    down = (
        telemetry_frame_bytes(profile) * TELEMETRY_RATE_HZ
        + frame_bytes(LinkCounters.LAYOUT.size) * LINK_COUNTERS_RATE_HZ
    )
    up = (
        frame_bytes(Setpoint.LAYOUT.size) * SETPOINT_RATE_HZ
        + frame_bytes(Heartbeat.LAYOUT.size) * HEARTBEAT_RATE_HZ
    )
    capacity_bytes_per_s = baud / BITS_PER_BYTE_8N1
    return LinkBudget(
        profile=profile,
        baud=baud,
        downlink_bytes_per_s=down,
        uplink_bytes_per_s=up,
        downlink_utilisation=down / capacity_bytes_per_s,
        uplink_utilisation=up / capacity_bytes_per_s,
    )


def check_profile_fits(profile: TelemetryProfile | int, baud: int) -> LinkBudget:
    """The budget, or LinkBudgetError naming the profile, the load and the baud rate needed."""
    budget = link_budget(profile, baud)
    if not budget.fits:
        need = max(budget.downlink_bytes_per_s, budget.uplink_bytes_per_s)
        min_baud = need * BITS_PER_BYTE_8N1 / (1.0 - MIN_HEADROOM)
        fitting = [b for b in COMMON_BAUD_RATES if b >= min_baud]
        hint = f"; use at least {fitting[0]} baud" if fitting else ""
        raise LinkBudgetError(
            f"telemetry profile {budget.profile.name.lower()} needs {need:.0f} B/s, "
            f"{(1 - budget.headroom) * 100:.0f}% of {baud} baud; at least "
            f"{MIN_HEADROOM * 100:.0f}% headroom is required (>= {min_baud:.0f} baud){hint}"
        )
    return budget
