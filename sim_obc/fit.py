"""``sim-obc fit``: the plant's parameters estimated from a bench session, so that the emulator
can stand in for the bench in front of the engineer.

The input is a session exported with ``bench export SESSION --format csv --out DIR`` (the export
is the interface: the emulator never reads the bench's files otherwise); ``DIR/telemetry.csv``
gives, per control-loop sample, the commanded current ``current_a``, the motor angle
``motor_deg`` (encoder), the fin angle ``pot_deg`` (potentiometer), the gear output angle
``encoder_fin_deg`` (the encoder through the gear, before the backlash), the torsion-bar torque
``load_nm`` (load cell) and the ``flags``. The session must be recorded with ``--profile
full-rate`` (the loop's 2 kHz samples): the 500 Hz profile shows one current sample in four,
and the torque constant and friction then come out 10-20 % off (it is refused).

The fit is least squares (``scipy.optimize.least_squares``) on the equations of the emulator's
own model (``sim_obc/MODEL.md`` sections 3-6), written as equation errors on the measured
samples, one channel each:

* **backlash** (deg): while the fin rests on a wall of the play, ``pot - encoder_fin`` is
  ``pot_offset -+ backlash / 2``; each sample is given to the nearer wall and a soft-L1 loss
  keeps the few samples caught crossing the play from pulling the walls inwards;
* **torsion bar** (N m): ``load = Ta (pot - pot_offset) + load_offset``, Ta the stiffness at the
  fin (``mechanics.ta_max_nm = Ta * delta_max_deg``);
* **motion** (N m, at the motor): on samples where the motor moves (``|w|`` above 2 % of its
  speed limit), below the speed limit (no ``RATE_LIMITED`` flag) and with the fin on a wall
  (the gear drives it, so the motor feels the spring and all the friction, eq. 9-11),
  ``K_M I = J dw/dt + (load - load_offset) r + C(alpha) sign(w) + B w`` with
  ``r = cos(alpha) / N0`` (``1 / N0`` for the constant gear model) and
  ``C(alpha) = Tf ((1 - s) + s cos(alpha)) / N0`` (``s`` the fin-side friction share, from
  the base parameters). ``w`` and ``dw/dt`` are Savitzky-Golay derivatives (cubic, 20 ms) of
  the encoder angle; the current (centred on the sample instants: each sample's current is
  held over the tick after it) and the load are smoothed by the same filter; a sample is used
  only if its whole filter window moves one way, below the limiter, on one wall.

Fitted: the total inertia J (written as ``motor.j_motor_kg_m2 = J - J_L``, the reflected load
inertia J_L kept from the base), the Coulomb friction Tf, the viscous friction B, the
torsion-bar stiffness, the backlash, the torque constant K_M, and the potentiometer and
load-cell offsets. The emulator has no sensor-offset parameter: the offsets are reported, not
written. The gear ratio, the gear model, the friction share and the rest come from the base
parameters. Confidence intervals are 95 % (1.96 standard errors from the Jacobian at the
solution, the residuals' variance per channel); the filtered samples are not independent, so
they are indications, narrower than the truth.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_obc.outputs import output_refusal
from sim_obc.params import Params, ParamsError, load_params, params_to_dict

__all__ = ["FitError", "FitResult", "FittedParameter", "fit_session", "main", "write_params"]

#: Columns of ``telemetry.csv`` the fit reads.
COLUMNS = ("t_s", "pot_deg", "motor_deg", "encoder_fin_deg", "load_nm", "current_a", "flags")
FLAG_RATE_LIMITED = 2
FLAG_DRIVER_ENABLED = 16
MOVING_FRAC = 0.02  # of the motor's speed limit: slower is "at rest" (stiction), not used
RATE_MARGIN = 0.98  # of the speed limit: faster is at the limiter
MIN_SAMPLES = 2000
#: Savitzky-Golay window (cubic) of the derivatives, s: shorter windows let the encoder's
#: quantisation into dw/dt, whose noise biases the inertia (and with it the rest) low.
FILTER_WINDOW_S = 0.02
#: A sample is on a wall of the backlash within this many times the pot noise (2 sigma).
WALL_TOLERANCE = 1.0
MAX_SAMPLE_PERIOD_S = 0.001  # the 2 kHz full-rate profile (0.5 ms) passes, 500 Hz does not


class FitError(ValueError):
    """The export cannot be fitted: names the file and what is wrong with it."""


@dataclass(frozen=True)
class FittedParameter:
    """One estimate: its value, the 95 % confidence half-width, the unit and the TOML key it
    is written to (empty: reported only)."""

    name: str
    value: float
    ci95: float
    unit: str
    key: str
    base: float


@dataclass(frozen=True)
class FitResult:
    parameters: tuple[FittedParameter, ...]
    residual_rms: dict[str, float]
    """Per channel: backlash (deg), torsion bar (N m), motion (N m)."""
    residual_unit: dict[str, str]
    samples: dict[str, int]
    params: Params
    """The base parameters with the fitted values written."""

    def by_name(self, name: str) -> FittedParameter:
        for parameter in self.parameters:
            if parameter.name == name:
                return parameter
        raise KeyError(name)


def read_export(directory: Path) -> dict[str, np.ndarray]:
    """The columns of ``DIRECTORY/telemetry.csv`` as arrays; FitError naming what is missing."""
    path = Path(directory) / "telemetry.csv"
    if not Path(directory).is_dir():
        raise FitError(f"{directory}: not a directory (give a `bench export --format csv` one)")
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as error:
        raise FitError(f"{path}: cannot read the telemetry of the export: {error}") from error
    rows = []
    line = 1
    try:
        with handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                raise FitError(f"{path}: empty file")
            missing = [c for c in COLUMNS if c not in header]
            if missing:
                raise FitError(
                    f"{path}: no column {', '.join(missing)} (is it a `bench export --format "
                    "csv` telemetry table?)"
                )
            index = [header.index(c) for c in COLUMNS]
            for line, row in enumerate(reader, start=2):
                try:
                    rows.append([float(row[i]) for i in index])
                except (ValueError, IndexError):
                    raise FitError(f"{path}:{line}: not a row of numbers: {row[:4]!r}...") from None
    except UnicodeDecodeError as error:
        raise FitError(
            f"{path}: not a text file (after line {line}: {error.reason}); is it a `bench "
            "export --format csv` telemetry table?"
        ) from None
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
    finite = np.isfinite(data)
    if not finite.all():  # "nan" and "inf" parse as numbers: the first row holding one
        first = int(np.flatnonzero(~finite.all(axis=1))[0])
        bad = [c for c, ok in zip(COLUMNS, finite[first], strict=True) if not ok]
        raise FitError(f"{path}:{first + 2}: {', '.join(bad)} not a finite number")
    return {name: data[:, i] for i, name in enumerate(COLUMNS)}


def _segments(t: np.ndarray, enabled: np.ndarray, dt: float) -> list[np.ndarray]:
    """Index runs of enabled samples, evenly spaced (a gap or a disabled sample ends a run)."""
    breaks = np.flatnonzero((np.abs(np.diff(t) - dt) > 0.25 * dt) | ~enabled[1:] | ~enabled[:-1])
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks + 1, [t.size]])
    return [np.arange(a, b) for a, b in zip(starts, stops, strict=True) if enabled[a] and b > a]


def fit_session(directory: Path, base: Params) -> FitResult:
    """Fit the plant's parameters to the export in ``directory`` (see the module)."""
    import scipy.optimize
    import scipy.signal

    data = read_export(directory)
    t = data["t_s"]
    if t.size < MIN_SAMPLES:
        raise FitError(f"{directory}: {t.size} telemetry samples, the fit needs {MIN_SAMPLES}")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise FitError(f"{directory}/telemetry.csv: t_s does not increase")
    if dt > MAX_SAMPLE_PERIOD_S:
        raise FitError(
            f"{directory}/telemetry.csv: samples {dt * 1e3:.3g} ms apart; the fit needs the "
            "control loop's own samples (record the session with `--profile full-rate`, 2 kHz): "
            "at 500 Hz one current sample in four is seen, and the torque constant and the "
            "friction come out 10-20 % off"
        )
    flags = data["flags"].astype(np.int64)
    enabled = (flags & FLAG_DRIVER_ENABLED) != 0
    window = max(5, round(FILTER_WINDOW_S / dt) | 1)  # odd
    m = base.mechanics
    n0 = m.gear_ratio_n0
    w_max = base.motor.omega_max_rad_s
    share = m.fin_friction_share
    pieces: dict[str, list[np.ndarray]] = {k: [] for k in ("I", "a", "w", "g", "load", "dev")}
    pieces["ok"] = []
    dev_all, pot_all, load_all = [], [], []
    for seg in _segments(t, enabled, dt):
        if seg.size < 4 * window:
            continue
        theta = np.radians(data["motor_deg"][seg])
        smooth = dict(window_length=window, polyorder=3, delta=dt, mode="interp")
        w = scipy.signal.savgol_filter(theta, deriv=1, **smooth)
        a = scipy.signal.savgol_filter(theta, deriv=2, **smooth)
        # the current of a sample is held over the tick after it (the angles are read at its
        # start): the current centred on a sample instant is the mean of the ticks either side
        held = data["current_a"][seg]
        centred = np.concatenate([held[:1], 0.5 * (held[1:] + held[:-1])])
        current = scipy.signal.savgol_filter(centred, deriv=0, **smooth)
        load = scipy.signal.savgol_filter(data["load_nm"][seg], deriv=0, **smooth)
        gear = np.radians(data["encoder_fin_deg"][seg])
        dev = data["pot_deg"][seg] - data["encoder_fin_deg"][seg]
        limited = (flags[seg] & FLAG_RATE_LIMITED) != 0
        # a sample is fit for the motion channel if its whole filter window is: moving, below
        # the limiter
        # (the filtered equation holds where its nonlinear terms are linear over the window:
        # one direction of motion throughout, no speed limit, below)
        ones = np.ones(window)
        near = np.convolve(limited.astype(float), ones, mode="same") > 0
        moving = (np.abs(w) > MOVING_FRAC * w_max) & (np.abs(w) < RATE_MARGIN * w_max)
        forward = np.convolve((moving & (w > 0)).astype(float), ones, mode="same") == window
        backward = np.convolve((moving & (w < 0)).astype(float), ones, mode="same") == window
        ok = (forward | backward) & ~near
        ok[: window // 2] = ok[-(window // 2) :] = False
        for key, value in (("I", current), ("a", a), ("w", w), ("g", gear), ("load", load)):
            pieces[key].append(value)
        pieces["dev"].append(dev)
        pieces["ok"].append(ok)
        dev_all.append(dev)
        pot_all.append(data["pot_deg"][seg])
        load_all.append(data["load_nm"][seg])
    if not pieces["ok"]:
        raise FitError(f"{directory}: no stretch of the session with the driver enabled")
    cat = {k: np.concatenate(v) for k, v in pieces.items()}
    dev = np.concatenate(dev_all)
    pot = np.concatenate(pot_all)
    load_raw = np.concatenate(load_all)
    if np.count_nonzero(cat["ok"]) < 200:
        raise FitError(
            f"{directory}: the motor hardly moved ({np.count_nonzero(cat['ok'])} moving samples);"
            " record a sweep or square waves to fit"
        )

    # --- backlash and pot offset: the two walls (start from the quartiles)
    lo, hi = np.percentile(dev, [10, 90])
    off0, half0 = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-3)

    def wall_residual(x: np.ndarray) -> np.ndarray:
        off, half = x
        side = np.where(dev >= off, 1.0, -1.0)
        return dev - (off + side * half)

    sigma_pot = base.sensors.pot_noise_sigma_deg
    lsb = 2 * base.sensors.pot_range_deg / 2**base.sensors.pot_adc_bits
    f_scale = 2.0 * math.hypot(sigma_pot, lsb / math.sqrt(12)) + 1e-6
    walls = scipy.optimize.least_squares(
        wall_residual, [off0, half0], loss="soft_l1", f_scale=f_scale
    )
    pot_off, half = (float(v) for v in walls.x)
    wall = (np.abs(np.abs(cat["dev"] - pot_off) - half) < WALL_TOLERANCE * f_scale).astype(float)
    # on a wall over the whole filter window (the contact, and so the equation, unchanged)
    on_wall = np.convolve(wall, np.ones(window), mode="same") >= window - 0.5

    # --- torsion bar: load = Ta (pot - pot_off) + load_off, over every enabled sample
    def bar_residual(x: np.ndarray) -> np.ndarray:
        ta, load_off = x
        return load_raw - (ta * (pot - pot_off) + load_off)

    ta0 = m.torsion_stiffness_nm_per_deg
    bar = scipy.optimize.least_squares(bar_residual, [ta0, 0.0], x_scale=[ta0, 0.1])
    ta_deg, load_off = (float(v) for v in bar.x)

    # --- motion at the motor, engaged and moving
    use = cat["ok"] & on_wall
    if np.count_nonzero(use) < 200:
        raise FitError(f"{directory}: too few samples with the gear driving the fin to fit")
    cos_g = np.cos(cat["g"][use]) if m.gear_model == "cos" else np.ones(np.count_nonzero(use))
    r = cos_g / n0
    spring = (cat["load"][use] - load_off) * r
    friction_shape = ((1.0 - share) + share * cos_g) / n0 * np.sign(cat["w"][use])
    current, accel, speed = cat["I"][use], cat["a"][use], cat["w"][use]
    scale = np.array(
        [
            base.motor.torque_constant_nm_per_a,
            base.j_total_kg_m2,
            max(m.friction_tf_nm, 1e-3),
            1e-5,
        ]
    )

    def motion_residual(x: np.ndarray) -> np.ndarray:
        km, j, tf, b = x * scale
        return km * current - j * accel - spring - tf * friction_shape - b * speed

    motion = scipy.optimize.least_squares(motion_residual, np.ones(4) * [1, 1, 1, 0.1])
    km, j_total, tf, b_visc = (float(v) for v in motion.x * scale)

    def ci(result: Any, x_scale: np.ndarray | None = None) -> np.ndarray:
        jac = result.jac
        dof = max(1, jac.shape[0] - jac.shape[1])
        s2 = float(np.sum(result.fun**2)) / dof
        try:
            cov = np.linalg.inv(jac.T @ jac) * s2
        except np.linalg.LinAlgError:
            return np.full(jac.shape[1], math.nan)
        half_width = 1.96 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return half_width * (x_scale if x_scale is not None else 1.0)

    ci_walls, ci_bar, ci_motion = ci(walls), ci(bar), ci(motion, scale)
    j_load = base.j_load_kg_m2
    parameters = (
        FittedParameter(
            "total inertia",
            j_total,
            ci_motion[1],
            "kg m2",
            "motor.j_motor_kg_m2",
            base.j_total_kg_m2,
        ),
        FittedParameter(
            "Coulomb friction Tf",
            tf,
            ci_motion[2],
            "N m",
            "mechanics.friction_tf_nm",
            m.friction_tf_nm,
        ),
        FittedParameter(
            "viscous friction B",
            b_visc,
            ci_motion[3],
            "N m s/rad",
            "mechanics.viscous_b_nm_s_per_rad",
            m.viscous_b_nm_s_per_rad,
        ),
        FittedParameter(
            "torsion-bar stiffness",
            ta_deg,
            ci_bar[0],
            "N m/deg",
            "mechanics.ta_max_nm",
            ta0,
        ),
        FittedParameter(
            "backlash",
            2.0 * half,
            2.0 * ci_walls[1],
            "deg",
            "mechanics.backlash_deg",
            m.backlash_deg,
        ),
        FittedParameter(
            "torque constant K_M",
            km,
            ci_motion[0],
            "N m/A",
            "motor.torque_constant_nm_per_a",
            base.motor.torque_constant_nm_per_a,
        ),
        FittedParameter("potentiometer offset", pot_off, ci_walls[0], "deg", "", 0.0),
        FittedParameter("load-cell offset", load_off, ci_bar[1], "N m", "", 0.0),
    )
    values = {
        "motor.j_motor_kg_m2": j_total - j_load,
        "mechanics.friction_tf_nm": tf,
        "mechanics.viscous_b_nm_s_per_rad": max(b_visc, 0.0),
        "mechanics.ta_max_nm": ta_deg * m.delta_max_deg,
        "mechanics.backlash_deg": max(2.0 * half, 0.0),
        "motor.torque_constant_nm_per_a": km,
    }
    if values["motor.j_motor_kg_m2"] <= 0:
        raise FitError(
            f"{directory}: the fitted total inertia {j_total:.4g} kg m2 is below the reflected "
            f"load inertia {j_load:.4g} kg m2 of the base parameters; the session does not "
            "excite the inertia (record faster motion) or the base gear ratio is wrong"
        )
    try:
        fitted = load_params(overrides={**params_to_dict(base), **_nested(values)})
    except ParamsError as error:
        raise FitError(
            f"{directory}: the fitted values are not valid parameters: {error}"
        ) from None
    return FitResult(
        parameters=parameters,
        residual_rms={
            "backlash": _rms(walls.fun),
            "torsion_bar": _rms(bar.fun),
            "motion": _rms(motion.fun),
        },
        residual_unit={"backlash": "deg", "torsion_bar": "N m", "motion": "N m"},
        samples={
            "backlash": int(dev.size),
            "torsion_bar": int(load_raw.size),
            "motion": int(np.count_nonzero(use)),
        },
        params=fitted,
    )


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(values) ** 2)))


def _nested(flat: dict[str, float]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for dotted, value in flat.items():
        section, _, name = dotted.partition(".")
        out.setdefault(section, {})[name] = value
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    raise TypeError(f"no TOML form for {value!r}")


def write_params(path: Path, result: FitResult, source: str) -> None:
    """``path``: the complete parameter file (every section), the fitted keys commented with
    their estimate and confidence interval; ``sim-obc --params path`` loads it."""
    data = params_to_dict(result.params)
    notes = {p.key: p for p in result.parameters if p.key}
    lines = [
        f"# sim-obc parameters fitted by `sim-obc fit` to {source}",
        "# (95 % confidence intervals; residual RMS per channel: "
        + ", ".join(
            f"{k} {v:.4g} {result.residual_unit[k]}" for k, v in result.residual_rms.items()
        )
        + ")",
    ]
    for p in result.parameters:
        if not p.key:
            lines.append(
                f"# {p.name}: {p.value:.6g} +- {p.ci95:.2g} {p.unit} (the emulator has no "
                "such parameter: not written)"
            )
    lines.append(f"seed = {data.pop('seed')}")
    for section, values in data.items():
        lines.append("")
        lines.append(f"[{section}]")
        for name, value in values.items():
            note = notes.get(f"{section}.{name}")
            comment = ""
            if note is not None:
                comment = f"  # fitted: {note.name} {note.value:.6g} +- {note.ci95:.2g} {note.unit}"
            lines.append(f"{name} = {_toml_value(value)}{comment}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def add_fit_parser(sub: Any) -> None:
    parser = sub.add_parser(
        "fit",
        help="fit the plant's parameters to a session exported with `bench export --format csv`",
        description=(__doc__ or "").split("\n\n")[0],
    )
    parser.add_argument("export_dir", type=Path, metavar="SESSION_EXPORT_DIR")
    parser.add_argument(
        "--params",
        type=Path,
        dest="fit_params",
        metavar="BASE.toml",
        help="base parameters (the gear ratio, friction share, sensors... are kept from them; "
        "default: the paper's)",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="FITTED.toml")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")
    parser.add_argument("--json", action="store_true", help="print the estimates as JSON")


def run_fit(args: argparse.Namespace) -> int:
    base_path = getattr(args, "fit_params", None) or getattr(args, "params", None)
    inputs = [args.export_dir, *([base_path] if base_path else [])]
    refusal = output_refusal(args.out, inputs, force=args.force)
    if refusal is not None:
        print(f"sim-obc fit: {refusal}", file=sys.stderr)
        return 2
    try:
        base = load_params(base_path)
        result = fit_session(args.export_dir, base)
    except (FitError, ParamsError) as error:
        print(f"sim-obc fit: {error}", file=sys.stderr)
        return 2
    write_params(args.out, result, str(args.export_dir))
    if args.json:
        print(
            json.dumps(
                {
                    "parameters": [p.__dict__ for p in result.parameters],
                    "residual_rms": result.residual_rms,
                    "residual_unit": result.residual_unit,
                    "samples": result.samples,
                },
                indent=2,
            )
        )
    else:
        for p in result.parameters:
            written = f" -> {p.key}" if p.key else " (not an emulator parameter)"
            print(f"{p.name}: {p.value:.6g} +- {p.ci95:.2g} {p.unit} (base {p.base:.6g}){written}")
        for channel, value in result.residual_rms.items():
            print(
                f"residual {channel}: {value:.4g} {result.residual_unit[channel]} rms over "
                f"{result.samples[channel]} samples"
            )
        print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-obc")
    sub = parser.add_subparsers(dest="command", required=True)
    add_fit_parser(sub)
    return run_fit(parser.parse_args(argv))
