"""The limits both ends of the link share: the values of ``protocol/SPEC.md``, in one place.

The OBC enforces them (``sim_obc.firmware``); the bench checks them before anything is sent, so
that an operator's mistake is named on the PC instead of refused by the OBC mid-test.
"""

from __future__ import annotations

from protocol.messages import MDEG_PER_DEG

#: No reference beyond +-10 deg, whatever the mechanics allow (SPEC 8: CONFIG fin_limit_mdeg).
FIN_LIMIT_MDEG = 10_000
FIN_LIMIT_DEG = FIN_LIMIT_MDEG / MDEG_PER_DEG
#: CONFIG output_limit_v must lie within (0, 10] V (SPEC 8).
MAX_OUTPUT_LIMIT_V = 10.0
#: CONFIG disagreement_limit_mdeg >= 200: the 0.2 deg backlash would trip anything tighter.
MIN_DISAGREEMENT_LIMIT_MDEG = 200
#: The OBC queues at least this many future setpoints (SPEC 6); one more is NAK BUSY.
SETPOINT_QUEUE_DEPTH = 64
#: Reference mode LINEAR (SPEC 6): consecutive setpoints at most this many ticks apart ...
INTERPOLATE_MAX_TICKS = 8
#: ... and at most this far apart in value are interpolated; a larger jump is a step.
INTERPOLATE_MAX_STEP_MDEG = 1000
#: CONFIG watchdog_ms default (SPEC 5): the OBC disarms after this long without a frame ...
DEFAULT_WATCHDOG_MS = 100
#: ... and at most this (SPEC 1.1, 8); 0 disables the watchdog (bench tests only).
MAX_WATCHDOG_MS = 5000
