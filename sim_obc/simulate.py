"""``sim-obc simulate``: run plant + controller in-process (no link) and write a CSV.

Library entry point: :func:`simulate_waveform` (used by the CLI and the tests).

Reference waveforms (``t`` from 0, ``A`` amplitude, ``F`` frequency, ``o`` offset):

* ``square``: ``o + A`` for the first half period, ``o - A`` for the second, period ``1/F``
  (it starts at ``+A``; the fin starts at rest at 0 deg, so the first edge is a step of
  ``o + A`` and the later ones are ``2A`` steps);
* ``sine``: ``o + A sin(2 pi F t)``;
* ``step``: ``o + A`` from ``t = 0`` (the fin starts at 0 deg; ``F`` is ignored).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim_obc.controllers import CONTROLLER_KINDS
from sim_obc.loop import FEEDBACK_SOURCES, ActuatorLoop, TickSample
from sim_obc.outputs import output_refusal
from sim_obc.params import Params, ParamsError, load_params

__all__ = [
    "CSV_COLUMNS",
    "WAVEFORMS",
    "add_simulate_parser",
    "main",
    "reference_deg",
    "run_simulate",
    "simulate_waveform",
]

WAVEFORMS = ("square", "sine", "step")

#: CSV columns, in order (``t_s`` is the tick time; the rest are TickSample fields).
CSV_COLUMNS = (
    "t_s",
    "ref_deg",
    "fin_deg",
    "gear_deg",
    "motor_deg",
    "motor_speed_rad_s",
    "encoder_count",
    "pot_raw",
    "pot_deg",
    "load_raw",
    "load_nm",
    "u_v",
    "current_a",
    "saturated",
    "rate_limited",
    "at_end_stop",
)

_INT_COLUMNS = frozenset({"tick", "encoder_count", "pot_raw", "load_raw"})
_BOOL_COLUMNS = frozenset({"enabled", "saturated", "rate_limited", "at_end_stop"})


def reference_deg(
    waveform: str, amplitude_deg: float, freq_hz: float, offset_deg: float, t_s: float
) -> float:
    """Reference fin angle at time ``t_s`` (s) for a waveform, deg (see the module docstring)."""
    if waveform == "square":
        phase = (t_s * freq_hz) % 1.0
        return offset_deg + (amplitude_deg if phase < 0.5 else -amplitude_deg)
    if waveform == "sine":
        return offset_deg + amplitude_deg * math.sin(2.0 * math.pi * freq_hz * t_s)
    if waveform == "step":
        return offset_deg + amplitude_deg
    raise ValueError(f"waveform must be one of {WAVEFORMS}, got {waveform!r}")


def check_reference(
    waveform: str, amplitude_deg: float, offset_deg: float, limit_deg: float
) -> None:
    """Raise ValueError if the waveform's reference can leave +-limit_deg (or is not finite)."""
    if not (math.isfinite(amplitude_deg) and math.isfinite(offset_deg)):
        raise ValueError("amplitude and offset must be finite")
    if waveform == "step":
        peak = abs(offset_deg + amplitude_deg)
    else:
        peak = abs(offset_deg) + abs(amplitude_deg)
    if peak > limit_deg:
        raise ValueError(
            f"reference reaches {peak:g} deg, beyond the +-{limit_deg:g} deg fin command limit "
            f"(mechanics.delta_max_deg)"
        )


def simulate_waveform(
    params: Params,
    waveform: str,
    amplitude_deg: float,
    freq_hz: float,
    duration_s: float,
    *,
    offset_deg: float = 0.0,
    controller: str | None = None,
    kp: float | None = None,
    ki: float | None = None,
    kd: float | None = None,
    output_limit_v: float | None = None,
    feedback: str | None = None,
) -> dict[str, np.ndarray]:
    """Run the closed loop on a reference waveform from rest at 0 deg, armed from tick 0.

    Controller settings default to ``params.controller``; the driver model, gear model,
    substeps and seed come from ``params``.

    Returns:
        One numpy array per :class:`TickSample` field, at the control rate (``t_s`` included),
        ``round(duration_s * control_rate_hz)`` samples.

    Raises:
        ValueError: unknown waveform, non-positive duration or frequency, or a reference
            beyond the command limit.
    """
    if waveform not in WAVEFORMS:
        raise ValueError(f"waveform must be one of {WAVEFORMS}, got {waveform!r}")
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    if waveform != "step" and not (math.isfinite(freq_hz) and freq_hz > 0.0):
        raise ValueError(f"freq_hz must be > 0 for a {waveform} wave, got {freq_hz!r}")
    check_reference(waveform, amplitude_deg, offset_deg, params.mechanics.delta_max_deg)
    c = params.controller
    loop = ActuatorLoop(params)
    loop.configure(
        controller=c.kind if controller is None else controller,
        kp=c.kp_v_per_deg if kp is None else kp,
        ki=c.ki_v_per_deg_s if ki is None else ki,
        kd=c.kd_v_s_per_deg if kd is None else kd,
        output_limit_v=c.output_limit_v if output_limit_v is None else output_limit_v,
        feedback=c.feedback if feedback is None else feedback,
    )
    loop.reset()
    n = round(duration_s * params.firmware.control_rate_hz)
    period = loop.period_s
    tick = loop.tick
    samples: list[TickSample] = []
    append = samples.append
    if waveform == "sine":
        w = 2.0 * math.pi * freq_hz
        sin = math.sin
        for k in range(n):
            append(tick(offset_deg + amplitude_deg * sin(w * k * period), True))
    else:
        for k in range(n):
            append(
                tick(reference_deg(waveform, amplitude_deg, freq_hz, offset_deg, k * period), True)
            )
    columns = list(zip(*samples, strict=True)) if samples else [()] * len(TickSample._fields)
    out: dict[str, np.ndarray] = {}
    for name, values in zip(TickSample._fields, columns, strict=True):
        if name in _BOOL_COLUMNS:
            out[name] = np.asarray(values, dtype=bool)
        elif name in _INT_COLUMNS:
            out[name] = np.asarray(values, dtype=np.int64)
        else:
            out[name] = np.asarray(values, dtype=float)
    return out


def write_csv(path: Path, data: dict[str, np.ndarray]) -> int:
    """Write the :data:`CSV_COLUMNS` of a :func:`simulate_waveform` result; return rows."""
    cols = [data[name].tolist() for name in CSV_COLUMNS]
    fmt: list[Any] = []
    for name in CSV_COLUMNS:
        if name in _BOOL_COLUMNS:
            fmt.append(lambda v: "1" if v else "0")
        elif name in _INT_COLUMNS:
            fmt.append(str)
        elif name == "t_s":
            fmt.append(lambda v: f"{v:.6f}")
        else:
            fmt.append(lambda v: f"{v:.9g}")
    rows = 0
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for row in zip(*cols, strict=True):
            writer.writerow([f(v) for f, v in zip(fmt, row, strict=True)])
            rows += 1
    return rows


# --- CLI ------------------------------------------------------------------------------------


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--waveform", choices=WAVEFORMS, default="square", help="reference shape")
    parser.add_argument("--amplitude-deg", type=float, default=10.0, help="amplitude, deg")
    parser.add_argument("--freq-hz", type=float, default=0.5, help="frequency, Hz")
    parser.add_argument("--offset-deg", type=float, default=0.0, help="offset, deg")
    parser.add_argument("--duration-s", type=float, default=4.0, help="simulated time, s")
    parser.add_argument("--controller", choices=CONTROLLER_KINDS, default=None)
    parser.add_argument("--kp", type=float, default=None, help="Kp, V/deg")
    parser.add_argument("--ki", type=float, default=None, help="Ki, V/(deg s)")
    parser.add_argument("--kd", type=float, default=None, help="Kd, V s/deg")
    parser.add_argument("--feedback", choices=FEEDBACK_SOURCES, default=None)
    parser.add_argument("--driver", choices=("averaged", "switching"), default=None)
    parser.add_argument("--params", type=Path, default=None, help="TOML parameter file")
    parser.add_argument("--seed", type=int, default=None, help="sensor-noise seed")
    parser.add_argument("--out", type=Path, required=True, help="output CSV (2 kHz rows)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")


def add_simulate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``simulate`` sub-command to an argparse ``add_subparsers()`` object.

    The sub-parser's default ``func`` is :func:`run_simulate`.
    """
    parser = subparsers.add_parser(
        "simulate",
        help="run the emulated actuator in-process on a waveform and write a CSV",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    _add_arguments(parser)
    parser.set_defaults(func=run_simulate)
    return parser


def _error(message: str) -> int:
    print(f"sim-obc simulate: error: {message}", file=sys.stderr)
    return 2


def run_simulate(args: argparse.Namespace) -> int:
    """Run the ``simulate`` command; return the exit code (0 ok, 2 bad input or params)."""
    overrides: dict[str, Any] = {}
    if args.driver is not None:
        overrides["driver.model"] = args.driver
    if args.seed is not None:
        overrides["seed"] = args.seed
    refusal = output_refusal(args.out, [args.params] if args.params else [], force=args.force)
    if refusal is not None:
        return _error(refusal)
    try:
        params = load_params(args.params, overrides)
    except ParamsError as error:
        return _error(str(error))
    try:
        data = simulate_waveform(
            params,
            args.waveform,
            args.amplitude_deg,
            args.freq_hz,
            args.duration_s,
            offset_deg=args.offset_deg,
            controller=args.controller,
            kp=args.kp,
            ki=args.ki,
            kd=args.kd,
            feedback=args.feedback,
        )
    except ValueError as error:
        return _error(str(error))
    try:
        rows = write_csv(args.out, data)
    except OSError as error:
        return _error(f"cannot write {args.out}: {error}")
    tail = data["t_s"] >= data["t_s"][-1] - 0.1
    err = np.abs(data["fin_deg"] - data["ref_deg"])[tail]
    print(
        f"wrote {rows} rows to {args.out} ({args.waveform}, controller "
        f"{args.controller or params.controller.kind}, feedback "
        f"{args.feedback or params.controller.feedback}, driver {params.driver.model}, "
        f"seed {params.seed}); mean |fin - ref| over the last 0.1 s {np.mean(err):.3f} deg"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m sim_obc.simulate --waveform ... --out run.csv``."""
    parser = argparse.ArgumentParser(prog="sim-obc simulate", description=__doc__)
    _add_arguments(parser)
    return run_simulate(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
