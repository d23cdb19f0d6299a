"""Running a study's tests on a batch of samples: the batched simulator, the bench's analysis.

Each test runs as a lockstep campaign runs it on the emulated OBC, from rest at 0 deg, armed
from the first tick. The setpoints are ``bench.streaming.sample_waveform``'s (the waveform at
the telemetry rate, in whole mdeg), interpolated between as the firmware's LINEAR reference
mode does. The telemetry is every ``ticks_per_telemetry``-th tick (``profile = "full-rate"``:
every tick), converted as ``bench.telemetry`` converts it (pot and encoder scalings, current
in mA), and analysed by ``bench.experiments.analyse_square`` / ``analyse_step`` /
``analyse_sine`` with the test's ``AnalysisSettings``; limits are checked by
``bench.campaign.evaluate_limits``. The firmware's LIMIT (end stop) and SENSOR_DISAGREEMENT
faults fail a test as they fail it in a campaign (no metrics, the error recorded). A sweep runs
each frequency from rest (a campaign runs them one after the other, back at rest in between).

Row columns (:func:`columns`): ``sample``, ``seed``, ``status`` (``ok``, or ``failed``: the
sample could not be simulated, e.g. a drawn value out of range), ``error``, ``passed`` (every
test passed), ``wall_s`` (its batch's wall time over its samples), ``param:KEY`` for each
varied parameter, and per test and controller ``TEST.CTRL.passed``, ``TEST.CTRL.error``,
``TEST.CTRL.METRIC`` (the fin metrics, named as the limit paths: ``rising.settling_time_s``
is the mean over the rising edges, as in results.json) and ``TEST.CTRL.limit:TEXT`` /
``TEST.CTRL.worst:TEXT`` (the limit's verdict and the worst value it checked).
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Sequence
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np

import protocol as p
from bench.analysis import summarise_sweep
from bench.campaign import TestSpec, evaluate_limits, limits_for, tracking_error
from bench.experiments import analyse_sine, analyse_square, analyse_step, sweep_waveforms
from bench.results import Gains, SweepResult, TestResult
from bench.setpoints import Waveform
from protocol.limits import INTERPOLATE_MAX_STEP_MDEG, INTERPOLATE_MAX_TICKS
from protocol.messages import MA_PER_A, MDEG_PER_DEG
from protocol.scaling import encoder_fin_deg_array
from sim_obc.batch import BatchLoop
from sim_obc.params import Params, ParamsError
from study.spec import TEST_GAIN_PARAMS, Study

__all__ = ["columns", "metric_names", "run_batch", "test_runs"]

STEP_METRICS = (
    "rise_time_s",
    "settling_time_s",
    "overshoot_pct",
    "peak_time_s",
    "steady_state_error_deg",
    "peak_rate_deg_s",
)
TRACKING_METRICS = ("tracking.rms_error_deg", "tracking.max_abs_error_deg")
SINE_METRICS = ("mag_db", "phase_deg", "thd_pct", "saturated_pct", "peak_rate_deg_s")
SWEEP_METRICS = (
    "bandwidth_hz",
    "bandwidth_is_lower_bound",
    "phase_90_hz",
    "peak_mag_db",
    "first_rate_limited_hz",
)


def metric_names(kind: str) -> tuple[str, ...]:
    """The metric columns of a test kind (without the ``TEST.CTRL.`` prefix)."""
    if kind == "square":
        return (
            *(f"{d}.{m}" for d in ("rising", "falling") for m in STEP_METRICS),
            *TRACKING_METRICS,
        )
    if kind == "step":
        return (*STEP_METRICS, *TRACKING_METRICS)
    if kind == "sine":
        return (*SINE_METRICS, *TRACKING_METRICS)
    return SWEEP_METRICS


def test_runs(study: Study) -> list[tuple[TestSpec, str]]:
    """Every (test, controller) of the study, in order."""
    return [(spec, controller) for spec in study.tests for controller in spec.controllers]


def columns(study: Study) -> list[tuple[str, str]]:
    """The row schema: (column, type) with type ``int``, ``float``, ``bool`` or ``str``."""
    out = [
        ("sample", "int"),
        ("seed", "int"),
        ("status", "str"),
        ("error", "str"),
        ("passed", "bool"),
        ("wall_s", "float"),
    ]
    kinds = {"float": "float", "int": "int", "choice": "str", "bool": "bool"}
    out += [(f"param:{d.key}", kinds[d.kind]) for d in study.distributions]
    for spec, controller in test_runs(study):
        prefix = f"{spec.name}.{controller}"
        out += [(f"{prefix}.passed", "bool"), (f"{prefix}.error", "str")]
        out += [(f"{prefix}.{m}", "float") for m in metric_names(spec.kind)]
        for limit in limits_for(spec.limits, controller) if spec.kind == "sweep" else spec.limits:
            out += [
                (f"{prefix}.limit:{limit.text}", "bool"),
                (f"{prefix}.worst:{limit.text}", "float"),
            ]
    return out


def _overrides(spec: TestSpec, controller: str) -> dict[str, Any]:
    out: dict[str, Any] = {"controller.kind": controller}
    for key, param in TEST_GAIN_PARAMS.items():
        if key in spec.gains:
            out[param] = spec.gains[key]
    return out


def _reference(waveform: Waveform, ticks_per_sample: int, tick_rate_hz: float) -> np.ndarray:
    """Per-tick reference as the OBC applies a streamed waveform.

    The setpoints are ``bench.streaming.sample_waveform``'s (the waveform at the telemetry
    rate, in whole mdeg), one every ``ticks_per_sample`` ticks; between two of them the
    firmware's default LINEAR reference mode interpolates in integer mdeg (SPEC section 6,
    ``sim_obc.firmware.Firmware._reference_at``) when they are at most
    ``INTERPOLATE_MAX_TICKS`` apart and differ by at most ``INTERPOLATE_MAX_STEP_MDEG``
    (a square wave's edges are larger: held). The last setpoint is held (in a campaign the
    return to rest follows it).
    """
    t_s = waveform.sample_times_s(tick_rate_hz / ticks_per_sample)
    ref_mdeg = np.rint(waveform.sample(t_s) * 1000.0).astype(np.int64)
    span = ticks_per_sample
    per_tick = np.repeat(ref_mdeg, span)
    if p.Config().reference_mode == p.ReferenceMode.LINEAR and 0 < span <= INTERPOLATE_MAX_TICKS:
        delta = np.diff(ref_mdeg)
        ok = np.abs(delta) <= INTERPOLATE_MAX_STEP_MDEG
        into = np.arange(span, dtype=np.int64)  # ticks since the setpoint in force
        step = (2 * np.abs(delta)[:, np.newaxis] * into + span) // (2 * span)
        step = np.where(ok[:, np.newaxis], np.where(delta[:, np.newaxis] >= 0, step, -step), 0)
        per_tick[: step.size] += step.reshape(-1)
    return per_tick / MDEG_PER_DEG


class _Run:
    """One plant's telemetry in the shape bench.experiments reads (``run.telemetry``)."""

    def __init__(self, params: Params, out: dict[str, np.ndarray], plant: int, rate_hz: float):
        s, m = params.sensors, params.mechanics
        model = p.GearModel.COS if m.gear_model == "cos" else p.GearModel.CONSTANT
        current_ma = np.clip(np.rint(out["current_a"][plant] * 1000.0), -32768, 32767)
        self.telemetry = SimpleNamespace(
            t_s=out["tick"] / float(rate_hz),
            ref_deg=np.rint(out["ref_deg"] * 1000.0) / MDEG_PER_DEG,
            pot_deg=out["pot_raw"][plant].astype(np.float64) * s.pot_deg_per_lsb,
            encoder_fin_deg=encoder_fin_deg_array(
                out["encoder_count"][plant], s.encoder_counts_per_rev, m.gear_ratio_n0, model
            ),
            current_a=current_ma / MA_PER_A,
            rate_limited=out["rate_limited"][plant],
        )


def _fault(out: dict[str, np.ndarray], plant: int, rate_hz: float) -> str | None:
    """The fault the firmware would have raised during the run, if any."""
    stop = int(out["first_end_stop_tick"][plant])
    if stop >= 0:
        return f"OBC fault LIMIT: end stop reached at t = {stop / rate_hz:.4f} s"
    worst = float(out["max_sensor_disagreement_deg"][plant])
    limit = p.Config().disagreement_limit_mdeg / MDEG_PER_DEG
    if worst > limit:
        return f"OBC fault SENSOR_DISAGREEMENT: {worst:.3f} deg between the sensors (> {limit:g})"
    return None


def _simulate(
    params: list[Params], ref: np.ndarray, every: int
) -> tuple[dict[str, np.ndarray], list[str | None]]:
    """Run one reference on every plant; per plant, the fault (or a refused reference)."""
    peak = float(np.max(np.abs(ref))) if ref.size else 0.0
    errors: list[str | None] = [None] * len(params)
    usable = []
    for i, one in enumerate(params):
        if peak > one.mechanics.delta_max_deg:
            errors[i] = (
                f"reference reaches {peak:g} deg, beyond this sample's +-"
                f"{one.mechanics.delta_max_deg:g} deg command limit (mechanics.delta_max_deg)"
            )
        else:
            usable.append(i)
    if not usable:
        return {}, errors
    batch = BatchLoop([params[i] for i in usable])
    out = batch.run(ref, record_every=every)
    rate = params[0].firmware.control_rate_hz
    full: dict[str, np.ndarray] = {}
    for name, value in out.items():
        if value.ndim == 2 or name in ("first_end_stop_tick", "max_sensor_disagreement_deg"):
            shape = (len(params), *value.shape[1:])
            arr = np.zeros(shape, dtype=value.dtype)
            arr[usable] = value
            full[name] = arr
        else:
            full[name] = value
    for row, i in enumerate(usable):
        errors[i] = _fault(out, row, rate)
    return full, errors


def _metric(node: Any, path: str) -> float:
    for part in path.split("."):
        node = getattr(node, part, None)
        if node is None:
            return math.nan
    if isinstance(node, bool | np.bool_):
        return 1.0 if node else 0.0
    return float(node) if isinstance(node, int | float | np.number) else math.nan


def _record(row: dict[str, Any], prefix: str, spec: TestSpec, entry: Any, checks: Any) -> None:
    for name in metric_names(spec.kind):
        source = entry if name.startswith("tracking.") or spec.kind == "sweep" else entry.fin
        row[f"{prefix}.{name}"] = _metric(source, name)
    passed = True
    for check in checks:
        row[f"{prefix}.limit:{check.limit}"] = bool(check.passed)
        row[f"{prefix}.worst:{check.limit}"] = math.nan if check.value is None else check.value
        passed = passed and check.passed
    row[f"{prefix}.passed"] = passed


def _run_waveform_test(
    spec: TestSpec, controller: str, params: list[Params], rows: list[dict[str, Any]]
) -> None:
    fw = params[0].firmware
    every = 1 if spec.gains.get("profile") == "full-rate" else fw.ticks_per_telemetry
    ref = _reference(spec.waveform(), fw.ticks_per_telemetry, fw.control_rate_hz)
    out, errors = _simulate(params, ref, every)
    prefix = f"{spec.name}.{controller}"
    for i, (one, row) in enumerate(zip(params, rows, strict=True)):
        if errors[i] is not None:
            row[f"{prefix}.error"] = errors[i]
            row[f"{prefix}.passed"] = False
            continue
        run = _Run(one, out, i, fw.control_rate_hz)
        head = TestResult(spec.name, spec.kind, 1, spec.settings, False, controller=controller)
        try:
            if spec.kind == "square":
                signals: dict[str, Any] = dict(analyse_square(run, spec.settings))  # type: ignore[arg-type]
            elif spec.kind == "step":
                signals = dict(analyse_step(run, spec.settings))  # type: ignore[arg-type]
            else:
                freq = float(spec.waveform_params["freq_hz"])
                signals = dict(analyse_sine(run, freq, spec.settings, one.driver.i_max_a))  # type: ignore[arg-type]
            entry = replace(head, tracking=tracking_error(run), **signals)
        except ValueError as error:
            row[f"{prefix}.error"] = f"analysis: {error}"
            row[f"{prefix}.passed"] = False
            continue
        _record(row, prefix, spec, entry, evaluate_limits(spec.limits, entry))


def _run_sweep_test(
    spec: TestSpec, controller: str, params: list[Params], rows: list[dict[str, Any]]
) -> None:
    fw = params[0].firmware
    every = 1 if spec.gains.get("profile") == "full-rate" else fw.ticks_per_telemetry
    sweep = spec.sweep
    waveforms = sweep_waveforms(
        sweep["freqs_hz"],
        amplitude_deg=sweep["amplitude_deg"],
        offset_deg=sweep["offset_deg"],
        cycles=math.ceil(spec.settings.settle_cycles) + sweep["cycles"],
    )
    errors: list[str | None] = [None] * len(params)
    responses: list[list[dict[str, Any]]] = [[] for _ in params]
    for freq, waveform in zip(sweep["freqs_hz"], waveforms, strict=True):
        live = [i for i in range(len(params)) if errors[i] is None]
        if not live:
            break
        ref = _reference(waveform, fw.ticks_per_telemetry, fw.control_rate_hz)
        out, point_errors = _simulate([params[i] for i in live], ref, every)
        for row_i, i in enumerate(live):
            if point_errors[row_i] is not None:
                errors[i] = f"{freq:g} Hz: {point_errors[row_i]}"
                continue
            run = _Run(params[i], out, row_i, fw.control_rate_hz)
            try:
                responses[i].append(
                    analyse_sine(run, freq, spec.settings, params[i].driver.i_max_a)  # type: ignore[arg-type]
                )
            except ValueError as error:
                errors[i] = f"{freq:g} Hz: analysis: {error}"
    prefix = f"{spec.name}.{controller}"
    limits = limits_for(spec.limits, controller)
    for i, (one, row) in enumerate(zip(params, rows, strict=True)):
        if errors[i] is not None:
            row[f"{prefix}.error"] = errors[i]
            row[f"{prefix}.passed"] = False
            continue
        c = one.controller
        fin = summarise_sweep([r["fin"] for r in responses[i]])
        result = SweepResult(
            controller=controller,
            config_hash="",
            gains=Gains(c.kp_v_per_deg, c.ki_v_per_deg_s, c.kd_v_s_per_deg),
            bandwidth_hz=fin.bandwidth_hz,
            bandwidth_is_lower_bound=fin.bandwidth_is_lower_bound,
            phase_90_hz=fin.phase_90_hz,
            peak_mag_db=fin.peak_mag_db,
            first_rate_limited_hz=fin.first_rate_limited_hz,
            fin=fin,
            motor_side=summarise_sweep([r["motor_side"] for r in responses[i]]),
            runs=(),
        )
        _record(row, prefix, spec, result, evaluate_limits(limits, result))


def _blank_row(study: Study, index: int) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for name, kind in columns(study):
        row[name] = {"int": 0, "float": math.nan, "bool": False, "str": ""}[kind]
    row["sample"] = index
    row["status"] = "ok"
    return row


def run_batch(study: Study, indices: Sequence[int]) -> list[dict[str, Any]]:
    """Simulate and analyse samples ``indices`` together; one row per sample (see the module
    docstring). Never raises for a sample's own problem: that sample's row says ``failed``."""
    started = time.perf_counter()
    rows = {i: _blank_row(study, i) for i in indices}
    for i, row in rows.items():
        values = study.sample_values(i)
        row["seed"] = values["seed"]
        for d in study.distributions:
            row[f"param:{d.key}"] = values[d.key]
    live = list(indices)
    for spec, controller in test_runs(study):
        params: list[Params] = []
        kept: list[int] = []
        for i in live:
            try:
                params.append(study.sample_params(i, _overrides(spec, controller)))
                kept.append(i)
            except ParamsError as error:
                rows[i]["status"] = "failed"
                rows[i]["error"] = f"parameters: {error}"
        live = kept
        if not live:
            break
        batch_rows = [rows[i] for i in live]
        try:
            if spec.kind == "sweep":
                _run_sweep_test(spec, controller, params, batch_rows)
            else:
                _run_waveform_test(spec, controller, params, batch_rows)
        except Exception as error:  # one bad batch must not lose the study
            detail = traceback.format_exception_only(error)[-1].strip()
            for i in live:
                rows[i]["status"] = "failed"
                rows[i]["error"] = f"{spec.name} {controller}: {detail}"
            live = []
    wall = (time.perf_counter() - started) / max(1, len(rows))
    for row in rows.values():
        row["wall_s"] = wall
        ok = row["status"] == "ok"
        row["passed"] = ok and all(
            row[f"{spec.name}.{controller}.passed"] for spec, controller in test_runs(study)
        )
    return [rows[i] for i in indices]


def simulated_s_per_sample(study: Study) -> float:
    """Simulated seconds each sample runs (all tests and controllers)."""
    total = 0.0
    for spec, _controller in test_runs(study):
        if spec.kind == "sweep":
            cycles = math.ceil(spec.settings.settle_cycles) + spec.sweep["cycles"]
            total += sum(cycles / f for f in spec.sweep["freqs_hz"])
        else:
            total += spec.waveform().duration_s
    return total
