"""The comparison with the paper: its claims, and statements about them computed from the data.

Ristanović, Lazić, Inđin, "Experimental validation of improved performances of an
electromechanical aerofin control system with a PWM controlled DC motor", FME Transactions
(2006), section 4.3, on the +-10 deg square wave and the 0.1-3 Hz sweep at 10 deg:

* "the settling time with modified PID is approximately 100 ms smaller than with conventional
  PID" (Figures 8 and 9): one statement per square-wave test and edge direction;
* "taking into account gear backlash, the steady-state error is eliminated": read as |error|
  within the bench's 0.2 deg backlash (section 3), one statement per square-wave test;
* "modified PID controller provides broader bandwidth of the closed loop system"
  (Figures 10 and 11): one statement per sweep, on the -3 dB bandwidth.

Each statement agrees, disagrees or cannot tell, and gives the numbers it rests on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bench.report.contents import (
    DIRECTIONS,
    SquareGroup,
    Sweep,
    amplitude_maps,
    label,
    square_groups,
    square_of,
)
from bench.report.contents import sweeps as sweeps_of
from bench.results import DirectionResult, ResultsDocument, SweepResult

#: The paper, as the report cites it.
PAPER = "Ristanović, Lazić, Inđin (FME Transactions 2006)"

#: The paper's claim (section 4.3): "the settling time with modified PID is approximately
#: 100 ms smaller than with conventional PID". The paper's number, not a result.
PAPER_SETTLING_ADVANTAGE_S = 0.100

#: The gear backlash of the paper's bench (section 3), deg: "taking into account gear backlash,
#: the steady-state error is eliminated" (section 4.3) reads as |error| within it.
PAPER_BACKLASH_DEG = 0.2

#: Settling times closer than this are reported as the same: one 500 Hz telemetry period.
SAME_SETTLING_TOL_S = 0.002
#: Bandwidths closer than this are reported as the same, Hz.
SAME_BANDWIDTH_TOL_HZ = 0.005


@dataclass(frozen=True)
class PaperStatement:
    """One of the paper's claims checked against the data."""

    text: str
    agrees: bool | None
    """True: the data agree with the paper; False: they disagree; None: cannot tell."""


def data_words(emulated: bool | None) -> str:
    """Whose data the statements are about."""
    if emulated is None:
        return "the data"
    return "the emulator's data" if emulated else "the bench's data"


def paper_claims(emulated: bool | None) -> str:
    """The paper's claims in one sentence, introducing the statements."""
    return (
        f"{PAPER}, section 4.3: the modified PID settles the +-10 deg square wave about "
        f"{PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster than the PID, removes the "
        f"steady-state error up to the {PAPER_BACKLASH_DEG:g} deg gear backlash and gives the "
        f"broader closed-loop bandwidth. Checked against {data_words(emulated)}:"
    )


def _side(group: SquareGroup, controller: str, direction: str) -> DirectionResult | None:
    fin = square_of(group.entries[controller])
    if fin is None:
        return None
    return fin.rising if direction == "rising" else fin.falling


def _settling_statement(group: SquareGroup, direction: str, source: str) -> PaperStatement:
    values = {}
    for controller in ("pid", "mpid"):
        side = _side(group, controller, direction)
        values[controller] = side.settling_time_s if side is not None else math.nan
    pid, mpid = values["pid"], values["mpid"]
    where = f"{direction} edge ({group.title})"
    if not (math.isfinite(pid) and math.isfinite(mpid)):
        missing = [label(c) for c, v in values.items() if not math.isfinite(v)]
        return PaperStatement(
            f"On the {where} the comparison cannot be made: the {' and the '.join(missing)} "
            "never settled within the band (settling time undefined).",
            None,
        )
    difference = pid - mpid
    numbers = f"(modified PID {mpid * 1e3:.0f} ms, PID {pid * 1e3:.0f} ms)"
    paper = f"the paper reports about {PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster"
    if abs(difference) < SAME_SETTLING_TOL_S:
        return PaperStatement(
            f"On the {where} both controllers settled in the same time within "
            f"{SAME_SETTLING_TOL_S * 1e3:.0f} ms {numbers}: {source} do not show the modified "
            f"PID's advantage ({paper}).",
            False,
        )
    if difference > 0:
        if difference < 0.5 * PAPER_SETTLING_ADVANTAGE_S:
            paper = f"less of an advantage than {paper}"
        elif difference > 2.0 * PAPER_SETTLING_ADVANTAGE_S:
            paper = f"more of an advantage than {paper}"
        return PaperStatement(
            f"On the {where} the modified PID settled {difference * 1e3:.0f} ms faster than "
            f"the PID {numbers}; {paper}.",
            True,
        )
    return PaperStatement(
        f"On the {where} the modified PID settled {-difference * 1e3:.0f} ms slower than the "
        f"PID {numbers}: {source} disagree with the paper, which reports the modified PID "
        f"about {PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster.",
        False,
    )


def _steady_state_statement(group: SquareGroup, source: str) -> PaperStatement:
    """The paper's steady-state claim: the error is within the gear backlash on both edges."""
    errors: list[tuple[str, str, float]] = []
    for controller in group.controllers():
        for direction in DIRECTIONS:
            side = _side(group, controller, direction)
            if side is not None:
                errors.append((controller, direction, side.steady_state_error_deg))
    measured = [(c, d, e) for c, d, e in errors if math.isfinite(e)]
    if not measured:
        return PaperStatement(
            f"In {group.title} no steady-state error was measured: the paper's steady-state "
            "claim cannot be checked.",
            None,
        )
    listing = ", ".join(f"{label(c)} {d} {e:+.3f} deg" for c, d, e in measured)
    outside = [(c, d, e) for c, d, e in measured if abs(e) > PAPER_BACKLASH_DEG]
    if not outside:
        return PaperStatement(
            f"In {group.title} the steady-state error is within the "
            f"{PAPER_BACKLASH_DEG:g} deg gear backlash on every edge ({listing}), as the paper "
            "reports.",
            True,
        )
    return PaperStatement(
        f"In {group.title} the steady-state error exceeds the {PAPER_BACKLASH_DEG:g} deg gear "
        f"backlash for "
        + ", ".join(f"the {label(c)} on the {d} edge" for c, d, _ in outside)
        + f" ({listing}): {source} disagree with the paper, which reports the steady-state "
        "error eliminated up to the backlash.",
        False,
    )


def _bandwidth_statement(sweep: Sweep, source: str) -> PaperStatement:
    pid, mpid = sweep.controllers["pid"], sweep.controllers["mpid"]
    bw_pid, bw_mpid = pid.bandwidth_hz, mpid.bandwidth_hz
    above_pid, above_mpid = pid.bandwidth_is_lower_bound, mpid.bandwidth_is_lower_bound
    f_max = mpid.fin.freq_max_hz
    top = f"{f_max:g} Hz" if math.isfinite(f_max) else "the highest frequency swept"
    where = f"In the sweep {sweep.title!r}"
    claim = "the paper says the modified PID gives the broader bandwidth"
    if above_pid and above_mpid:
        return PaperStatement(
            f"{where} both controllers stay above -3 dB up to {top}: the sweep cannot show "
            f"which bandwidth is wider ({claim})." + _top_magnitudes(pid, mpid),
            None,
        )
    if above_mpid and math.isfinite(bw_pid):
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is wider: above {top} (not reached), "
            f"against {bw_pid:.2f} Hz for the PID; {claim}.",
            True,
        )
    if above_pid and math.isfinite(bw_mpid):
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is narrower: {bw_mpid:.2f} Hz, while "
            f"the PID stays above -3 dB up to {top}. {source.capitalize()} disagree with the "
            f"paper, which says the modified PID gives the broader bandwidth.",
            False,
        )
    if not (math.isfinite(bw_pid) and math.isfinite(bw_mpid)):
        return PaperStatement(
            f"{where} the -3 dB bandwidth is undefined for "
            + " and ".join(
                label(c) for c, v in (("pid", bw_pid), ("mpid", bw_mpid)) if not math.isfinite(v)
            )
            + " (already below -3 dB at the lowest frequency): no comparison.",
            None,
        )
    difference = bw_mpid - bw_pid
    numbers = f"(modified PID {bw_mpid:.2f} Hz, PID {bw_pid:.2f} Hz)"
    if abs(difference) < SAME_BANDWIDTH_TOL_HZ:
        return PaperStatement(
            f"{where} both controllers have the same -3 dB bandwidth {numbers}: "
            f"{source} do not show the broader bandwidth the paper reports.",
            False,
        )
    if difference > 0:
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is wider by {difference:.2f} Hz "
            f"{numbers}; {claim}.",
            True,
        )
    return PaperStatement(
        f"{where} the modified PID's -3 dB bandwidth is narrower by {-difference:.2f} Hz "
        f"{numbers}: {source} disagree with the paper, which says the modified PID gives the "
        "broader bandwidth.",
        False,
    )


def _top_magnitudes(pid: SweepResult, mpid: SweepResult) -> str:
    """The two magnitudes at the highest frequency both sweeps measured, as a sentence."""
    mag_pid = {point.freq_hz: point.mag_db for point in pid.fin.points}
    mag_mpid = {point.freq_hz: point.mag_db for point in mpid.fin.points}
    common = sorted(mag_pid.keys() & mag_mpid.keys())
    if not common:
        return ""
    f = common[-1]
    if not (math.isfinite(mag_pid[f]) and math.isfinite(mag_mpid[f])):
        return ""
    return (
        f" At {f:g} Hz, the highest frequency both swept, the magnitude is {mag_mpid[f]:.2f} dB "
        f"with the modified PID and {mag_pid[f]:.2f} dB with the PID."
    )


def compare_with_paper(document: ResultsDocument, *, emulated: bool | None) -> list[PaperStatement]:
    """The paper's claims checked against the data: the modified PID settling about 100 ms
    faster (one statement per square-wave edge direction), the steady-state error within the
    gear backlash (one per square-wave test) and the wider -3 dB bandwidth (one per sweep).
    ``emulated`` picks the wording ("the emulator's data", "the bench's data")."""
    source = data_words(emulated)
    statements: list[PaperStatement] = []
    groups = [g for g in square_groups(document.tests) if {"pid", "mpid"} <= g.entries.keys()]
    for group in groups:
        for direction in DIRECTIONS:
            statements.append(_settling_statement(group, direction, source))
        statements.append(_steady_state_statement(group, source))
    if not groups:
        statements.append(_cannot_check("square-wave test", "settling-time"))
    sweeps = [s for s in sweeps_of(document.tests) if {"pid", "mpid"} <= s.controllers.keys()]
    for sweep in sweeps:
        statements.append(_bandwidth_statement(sweep, source))
    if not sweeps:
        statements.append(_cannot_check("sweep", "bandwidth"))
    for title, _test, amplitude_map in amplitude_maps(document.tests):
        controllers = amplitude_map.sweeps[0].controllers if amplitude_map.sweeps else {}
        if not {"pid", "mpid"} <= controllers.keys():
            continue
        wider = amplitude_map.mpid_wider_at_deg
        told = set(amplitude_map.amplitudes_deg) - set(amplitude_map.undecided_at_deg)
        agrees = None if not told else bool(wider)
        statements.append(
            PaperStatement(
                f"Over the amplitude map {title!r} "
                f"({', '.join(f'{a:g}' for a in amplitude_map.amplitudes_deg)} deg): "
                + amplitude_map.bandwidth_statement,
                agrees,
            )
        )
    return statements


def _cannot_check(test: str, claim: str) -> PaperStatement:
    return PaperStatement(
        f"No {test} with both the PID and the modified PID in the results: the {claim} claim "
        "cannot be checked.",
        None,
    )
