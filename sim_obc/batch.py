"""Batched closed-loop simulation: many emulated actuators advanced together.

:class:`BatchLoop` holds the state of ``n`` plants, each with its own
:class:`~sim_obc.params.Params` (mechanics, motor, driver, sensors, controller, firmware,
seed), and advances all of them by the same reference, one control tick at a time, in a
compiled kernel. Every plant's telemetry is **bit-for-bit** the one
:class:`~sim_obc.loop.ActuatorLoop` gives for the same parameters and seed
(``tests/sim/test_batch.py`` compares the arrays exactly):

* the kernel is the scalar code of :class:`~sim_obc.plant.Plant.advance_tick`,
  :meth:`~sim_obc.sensors.Sensors.read`, :meth:`~sim_obc.controllers.PositionController.update`,
  :meth:`~sim_obc.driver.Driver.command` and :meth:`~sim_obc.loop.ActuatorLoop.tick`, with the
  same floating-point operations in the same order (no reassociation, no fused multiply-add);
  where the scalar code branches, the kernel computes both sides and selects one, which gives
  the same float;
* every derived constant (``1/J``, the friction shares, the end-stop motor angle, the sensor
  scalings, the controller's ``Ki T`` ...) is read from the scalar objects built for the same
  parameters, so it is the same float;
* the gear function ``gd(x) = atan(sinh(x))`` and the tick's ``cos(alpha)`` are
  :func:`~sim_obc.kernel.gd_series` and :func:`~sim_obc.kernel.cos_series`, plain arithmetic,
  in both (the C library's beyond their range); ``exp`` (electrical dynamics) is the C
  library's, as Python's ``math`` module calls it. numpy's own vectorised functions are *not*
  the C library's (they differ in the last bit for about one argument in ten on an AVX-512
  machine);
* the sensor noise is each plant's own ``PCG64(seed)`` stream, drawn in the same
  ``2 * NOISE_BLOCK`` blocks as :class:`~sim_obc.sensors.Sensors`.

The kernel (:mod:`sim_obc.kernel`) is vector code, one plant per SIMD lane, in blocks of
:data:`~sim_obc.kernel.LANES` plants; it is compiled with numba (``pip install
afc-bench[study]``) when it is installed, and without it runs as plain Python (the same
results, far slower). ``benchmarks/study.py`` measures it against the single-plant emulator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from sim_obc import kernel
from sim_obc.controllers import PositionController
from sim_obc.driver import Driver
from sim_obc.kernel import (  # the buffer's rows
    _B,
    _BETA,
    _BLOCK,
    _CM,
    _CNT_PER_RAD,
    _CONDITIONAL,
    _COS,
    _DERIV,
    _ELEC,
    _ENC_X,
    _FB_ENC,
    _FIN,
    _FIRST_STOP,
    _G,
    _H,
    _HAS_PREV,
    _HB,
    _HOLD,
    _IACT,
    _IMAX,
    _INTEG,
    _INV_FS,
    _INV_J,
    _INV_N0,
    _KD_T,
    _KFIN,
    _KFIN_LOOP,
    _KI_T,
    _KM,
    _KP,
    _LIM,
    _LOAD_LSB,
    _LOAD_MAX,
    _LOAD_MIN,
    _LOAD_PER_NM,
    _LOAD_PER_SIGMA,
    _LOWER,
    _MAX_DISAGREE,
    _MODIFIED,
    _NSUB,
    _POT_LSB,
    _POT_MAX,
    _POT_MIN,
    _POT_PER_RAD,
    _POT_PER_SIGMA,
    _PREV_EC,
    _STATIC,
    _SWITCHING,
    _TAU,
    _TFF,
    _TH,
    _THMAX,
    _TICK_S,
    _UPPER,
    _W,
    _WMAX,
    GD_SERIES_MAX_X,
    LANES,
    N_FIELDS,
    OUT_BOOL_FIELDS,
    OUT_FLOAT_FIELDS,
    OUT_INT_FIELDS,
)
from sim_obc.loop import ActuatorLoop
from sim_obc.params import Params
from sim_obc.plant import Plant
from sim_obc.sensors import NOISE_BLOCK, Sensors

__all__ = ["BATCH_FIELDS", "CHUNK_TICKS", "HAVE_NUMBA", "BatchLoop"]

#: Ticks advanced per kernel call (one noise block: two normals per tick).
CHUNK_TICKS = NOISE_BLOCK

#: The kernel compiled with numba (``pip install afc-bench[study]``); without it the same
#: code runs as plain Python: the same results, far slower.
HAVE_NUMBA = kernel.jit_compile()

#: Per-plant telemetry fields :meth:`BatchLoop.run` returns (the TickSample fields that differ
#: between plants; ``tick``, ``t_s``, ``ref_deg`` and ``enabled`` are returned once).
BATCH_FIELDS = (
    "fin_deg",
    "gear_deg",
    "motor_deg",
    "motor_speed_rad_s",
    "torsion_torque_nm",
    "encoder_count",
    "pot_raw",
    "pot_deg",
    "load_raw",
    "load_nm",
    "feedback_deg",
    "u_v",
    "current_a",
    "saturated",
    "rate_limited",
    "at_end_stop",
)


class _NoiseStream:
    """One plant's sensor-noise stream: the blocks :class:`Sensors` draws, consumed in order."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._buf = np.zeros(0)
        self._idx = 0

    def take(self, out: np.ndarray) -> None:
        """Fill ``out`` with the next ``out.size`` normals of the stream."""
        filled = 0
        need = out.size
        while filled < need:
            if self._idx >= self._buf.size:
                self._buf = self._rng.standard_normal(2 * NOISE_BLOCK)
                self._idx = 0
            count = min(need - filled, self._buf.size - self._idx)
            out[filled : filled + count] = self._buf[self._idx : self._idx + count]
            self._idx += count
            filled += count


class BatchLoop:
    """``n`` actuator loops (plant, driver, sensors, controller) stepped together.

    Each plant starts as :class:`~sim_obc.loop.ActuatorLoop` does for its parameters: at rest
    at zero deflection, controller from ``params.controller`` and reset, noise from
    ``params.seed``. All plants must share the control rate (one reference tick for all).

    Attributes:
        params: the configurations, one per plant.
        n_plants: number of plants.
        tick_count: ticks run so far (the same for every plant).
        period_s: control period, s.
    """

    def __init__(self, params: Sequence[Params]) -> None:
        self.params = tuple(params)
        if not self.params:
            raise ValueError("params: a batch needs at least one plant")
        rates = {p.firmware.control_rate_hz for p in self.params}
        if len(rates) != 1:
            raise ValueError(
                f"firmware.control_rate_hz: the plants of a batch share one control rate; "
                f"got {sorted(rates)} Hz"
            )
        n = len(self.params)
        self.n_plants = n
        self.period_s = self.params[0].firmware.control_period_s
        self.tick_count = 0
        self._n_blocks = -(-n // LANES)
        self._n_pad = self._n_blocks * LANES
        self._buf = np.zeros(self._n_blocks * _BLOCK)
        # the same buffer as (block, field, lane): one plant's fields are [block, :, lane]
        self._fields = self._buf.reshape(self._n_blocks, N_FIELDS, LANES)
        self.ref_limit_deg = np.zeros(n)
        self._noise = [_NoiseStream(p.seed) for p in self.params]
        for index, one in enumerate(self.params):
            self._load(index, one)
        # the lanes beyond the last plant run a copy of the first (their results unread)
        for index in range(n, self._n_pad):
            self._column(index)[:] = self._column(0)
        cols = self._fields
        # Kernel variants: can a gear angle leave the series' range (the encoder's count of
        # rounding included)? Does a plant integrate its current lag (exp)?
        reach = (
            cols[:, _THMAX // LANES] * cols[:, _INV_N0 // LANES] + 2.0 * cols[:, _ENC_X // LANES]
        )
        self._wide = bool(np.any((cols[:, _COS // LANES] != 0.0) & (reach >= GD_SERIES_MAX_X)))
        self._elec = bool(np.any(cols[:, _ELEC // LANES] != 0.0))
        self._n_sub_max = int(cols[:, _NSUB // LANES].max())
        self._switching = bool(np.any(cols[:, _SWITCHING // LANES] != 0.0))

    def _column(self, index: int) -> np.ndarray:
        """Plant ``index``'s fields (a view into the buffer), indexed by ``_FIELD // LANES``."""
        return self._fields[index // LANES, :, index % LANES]

    def _load(self, index: int, params: Params) -> None:
        """Copy one plant's constants and initial state from the scalar emulator's objects."""
        plant = Plant(params)
        driver = Driver(params)
        sensors = Sensors(params)
        loop = ActuatorLoop(params)
        ctrl: PositionController = loop.controller
        values = {
            _INV_N0: plant._inv_n0,
            _KFIN: plant._k_fin,
            _TFF: plant._tf_fin,
            _CM: plant._c_motor,
            _STATIC: plant._static,
            _B: plant._b,
            _INV_J: plant._inv_j,
            _KM: plant._km,
            _WMAX: plant._w_max,
            _THMAX: plant._theta_max,
            _HB: plant._hb,
            _HOLD: plant._hold,
            _H: plant.substep_s,
            _TAU: plant._tau,
            _TICK_S: driver.tick_s,
            _INV_FS: driver._inv_fs,
            _IMAX: driver.i_max_a,
            _CNT_PER_RAD: sensors._counts_per_rad,
            _POT_PER_RAD: sensors._pot_raw_per_rad,
            _POT_PER_SIGMA: sensors._pot_raw_per_sigma,
            _LOAD_PER_NM: sensors._load_raw_per_nm,
            _LOAD_PER_SIGMA: sensors._load_raw_per_sigma,
            _POT_MIN: sensors.pot_raw_min,
            _POT_MAX: sensors.pot_raw_max,
            _LOAD_MIN: sensors.load_raw_min,
            _LOAD_MAX: sensors.load_raw_max,
            _ENC_X: loop._enc_x_per_count,
            _POT_LSB: loop._pot_lsb,
            _LOAD_LSB: loop._load_lsb,
            _KFIN_LOOP: loop._k_fin,
            _KP: ctrl.kp,
            _KI_T: ctrl._ki_t,
            _KD_T: ctrl._kd_over_t,
            _BETA: ctrl._beta,
            _LIM: ctrl.output_limit_v,
            _COS: plant._cos_model,
            _NSUB: plant._nsub,
            _ELEC: plant._elec,
            _SWITCHING: driver._switching,
            _FB_ENC: loop._fb_encoder,
            _MODIFIED: ctrl._modified,
            _CONDITIONAL: ctrl._conditional,
            _TH: plant.motor_angle_rad,
            _W: plant.motor_speed_rad_s,
            _FIN: plant.fin_rad,
            _G: plant.gear_rad,
            _IACT: plant.motor_current_a,
            _LOWER: plant._lower,
            _UPPER: plant._upper,
        }
        column = self._column(index)
        for offset, value in values.items():
            column[offset // LANES] = float(value)
        self.ref_limit_deg[index] = loop.ref_limit_deg
        self._reset_controller(index)

    def _reset_controller(self, index: int) -> None:
        column = self._column(index)
        for offset in (_INTEG, _DERIV, _PREV_EC, _HAS_PREV):
            column[offset // LANES] = 0.0

    def reset(self) -> None:
        """Reset every controller's state (integrator, derivative memory): call on arm."""
        for index in range(self._n_pad):
            self._reset_controller(index)

    def run(
        self, ref_deg: ArrayLike, enabled: bool | ArrayLike = True, *, record_every: int = 1
    ) -> dict[str, np.ndarray]:
        """Run ``n_ticks`` control ticks on every plant.

        Args:
            ref_deg: reference fin angle per tick, deg: shape ``(n_ticks,)`` (the same for
                every plant) or ``(n_plants, n_ticks)``; within each plant's command limit.
            enabled: driver enabled (armed): one flag for the run or one per tick.
            record_every: record the ticks whose index (counted from the loop's first tick)
                is a multiple of this, as the firmware's telemetry does (4: 500 Hz at 2 kHz).

        Returns:
            ``tick`` and ``t_s`` (recorded ticks), ``ref_deg`` and ``enabled`` (as given, at
            the recorded ticks: 1-D, or 2-D for a per-plant reference), and one
            ``(n_plants, n_recorded)`` array per :data:`BATCH_FIELDS` name, equal to the
            :class:`~sim_obc.loop.TickSample` fields of the same ticks; and, per plant, over
            every armed tick of the run (recorded or not), ``first_end_stop_tick`` (the first
            whose sample reports the end stop, -1 if none: the firmware's LIMIT fault) and
            ``max_sensor_disagreement_deg`` (the largest ``|encoder-side fin angle - pot
            angle|`` of the others: what the firmware's SENSOR_DISAGREEMENT check compares).

        Raises:
            ValueError: a reference that is not finite or beyond a plant's command limit
                (naming the plant and tick), shapes that do not fit, a bad ``record_every``.
        """
        ref = np.asarray(ref_deg, dtype=np.float64)
        per_plant = ref.ndim == 2
        if ref.ndim not in (1, 2) or (per_plant and ref.shape[0] != self.n_plants):
            raise ValueError(
                f"ref_deg: expected shape (n_ticks,) or ({self.n_plants}, n_ticks), got {ref.shape}"
            )
        ref2 = ref if per_plant else ref[np.newaxis, :]
        n_ticks = ref2.shape[1]
        if isinstance(record_every, bool) or not isinstance(record_every, int | np.integer):
            raise ValueError(f"record_every: expected an integer >= 1, got {record_every!r}")
        if record_every < 1:
            raise ValueError(f"record_every: expected an integer >= 1, got {record_every!r}")
        limits = self.ref_limit_deg[:, np.newaxis] if per_plant else self.ref_limit_deg.min()
        bad = ~(np.abs(ref2) <= limits)
        if np.any(bad):
            plant_i, tick_i = (int(v[0]) for v in np.nonzero(bad))
            plant_i = plant_i if per_plant else int(np.argmin(self.ref_limit_deg))
            raise ValueError(
                f"ref_deg {ref2[plant_i if per_plant else 0, tick_i]!r} at tick {tick_i} is "
                f"outside the +-{self.ref_limit_deg[plant_i]:g} deg command limit of plant "
                f"{plant_i}"
            )
        if isinstance(enabled, bool | np.bool_):
            en = np.full(n_ticks, 1 if enabled else 0, dtype=np.uint8)
        else:
            en = np.asarray(enabled, dtype=bool).astype(np.uint8)
            if en.shape != (n_ticks,):
                raise ValueError(f"enabled: expected a flag or shape ({n_ticks},), got {en.shape}")
        k0 = self.tick_count
        rec_first = -(-k0 // record_every)
        rec_end = -(-(k0 + n_ticks) // record_every)
        n_rec = rec_end - rec_first
        n = self.n_plants
        n_pad = self._n_pad
        # (field, plant, row): each plant's series of a field consecutive, returned as views
        out_f = np.zeros((len(OUT_FLOAT_FIELDS), n_pad, n_rec))
        out_i = np.zeros((len(OUT_INT_FIELDS), n_pad, n_rec), dtype=np.int64)
        out_b = np.zeros((len(OUT_BOOL_FIELDS), n_pad, n_rec), dtype=np.bool_)
        # each plant's normals of a chunk in order; the padding lanes' noise stays zero
        noise = np.zeros((n_pad, 2 * CHUNK_TICKS))
        ref_chunk = np.zeros((CHUNK_TICKS, n_pad)) if per_plant else np.zeros(0)
        self._fields[:, _FIRST_STOP // LANES] = -1.0
        self._fields[:, _MAX_DISAGREE // LANES] = 0.0
        run_kernel = kernel.kernel_for(self._wide, self._elec)
        for start in range(0, n_ticks, CHUNK_TICKS):
            stop = min(start + CHUNK_TICKS, n_ticks)
            count = stop - start
            for index, stream in enumerate(self._noise):
                stream.take(noise[index, : 2 * count])
            if per_plant:
                ref_chunk[:count, :n] = ref2[:, start:stop].T
                ref_flat = ref_chunk[:count].reshape(-1)
            else:
                ref_flat = np.ascontiguousarray(ref2[0, start:stop])
            run_kernel(
                (
                    self._buf,
                    self._n_blocks,
                    self._n_sub_max,
                    self._switching,
                    ref_flat,
                    per_plant,
                    en[start:stop],
                    noise.reshape(-1),
                    k0 + start,
                    int(record_every),
                    rec_first,
                    out_f.reshape(-1),
                    out_i.reshape(-1),
                    out_b.reshape(-1),
                )
            )
        self.tick_count = k0 + n_ticks
        first_stop = self._fields[:, _FIRST_STOP // LANES].reshape(n_pad)
        max_disagree = self._fields[:, _MAX_DISAGREE // LANES].reshape(n_pad)
        ticks = np.arange(rec_first, rec_end, dtype=np.int64) * record_every
        local = ticks - k0
        result: dict[str, np.ndarray] = {
            "tick": ticks,
            "t_s": ticks * self.period_s,
            "ref_deg": ref[..., local],
            "enabled": en[local].astype(bool),
            "first_end_stop_tick": first_stop[:n].astype(np.int64),
            "max_sensor_disagreement_deg": max_disagree[:n].copy(),
        }
        outputs = ((out_f, OUT_FLOAT_FIELDS), (out_i, OUT_INT_FIELDS), (out_b, OUT_BOOL_FIELDS))
        for out, names in outputs:
            for row, name in enumerate(names):
                result[name] = out[row, :n]
        return result
