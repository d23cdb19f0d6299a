"""Typed, validated configuration of the emulated EMA-AFC actuator.

All of the seed paper's parameters (section 3) are here with the paper's values as defaults,
plus the emulator's own settings (sensors, controller defaults, firmware rates, integration
substep, seed). Every section is a frozen dataclass that validates itself on construction, so a
``Params`` object is always consistent. Field names carry their unit.

``load_params`` reads a TOML file (any subset of the keys, in the same sections) and/or a dict
of overrides; errors raise :class:`ParamsError` naming the dotted key and its unit.

Example TOML::

    seed = 7
    [mechanics]
    backlash_deg = 0.3
    gear_model = "constant"
    [controller]
    kind = "mpid"
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

__all__ = [
    "ControllerParams",
    "DriverParams",
    "FirmwareParams",
    "MechanicsParams",
    "MotorParams",
    "Params",
    "ParamsError",
    "SensorParams",
    "load_params",
    "params_to_dict",
]

#: Lowest integration rate accepted (control rate times substeps), Hz.
MIN_SUBSTEP_RATE_HZ = 10_000.0
MAX_PARAMS_BYTES = 1_000_000  # a parameter file is a few kB of TOML


class ParamsError(ValueError):
    """A configuration value is unknown, of the wrong type, non-finite or out of range.

    ``key`` is the dotted path of the offending entry (e.g. ``mechanics.backlash_deg``).
    """

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


# --- field helpers --------------------------------------------------------------------------


def _num(
    default: float,
    unit: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> Any:
    """A float field with its unit and an allowed range (closed unless ``*_open``)."""
    meta = {
        "kind": "float",
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "hi_open": hi_open,
    }
    return field(default=default, metadata=meta)


def _int(default: int, unit: str, lo: int, hi: int) -> Any:
    """An integer field with its unit and a closed allowed range."""
    return field(default=default, metadata={"kind": "int", "unit": unit, "lo": lo, "hi": hi})


def _choice(default: str, choices: tuple[str, ...]) -> Any:
    """A string field restricted to ``choices``."""
    return field(default=default, metadata={"kind": "choice", "unit": "", "choices": choices})


def _flag(default: bool) -> Any:
    """A boolean field."""
    return field(default=default, metadata={"kind": "bool", "unit": ""})


def _unit_text(unit: str) -> str:
    return f" (unit: {unit})" if unit else ""


def _check_value(key: str, meta: Mapping[str, Any], value: Any) -> Any:
    """Validate one value against its field metadata; return it coerced (int -> float)."""
    kind = meta["kind"]
    unit = _unit_text(meta["unit"])
    if kind == "bool":
        if not isinstance(value, bool):
            raise ParamsError(key, f"expected true or false, got {value!r}")
        return value
    if kind == "choice":
        choices = meta["choices"]
        if not isinstance(value, str) or value not in choices:
            raise ParamsError(key, f"expected one of {', '.join(choices)}, got {value!r}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(key, f"expected an integer{unit}, got {value!r}")
        if not meta["lo"] <= value <= meta["hi"]:
            raise ParamsError(key, f"{value} is out of range [{meta['lo']}, {meta['hi']}]{unit}")
        return value
    # float
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParamsError(key, f"expected a number{unit}, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParamsError(key, f"expected a finite number{unit}, got {value!r}")
    lo, hi = meta["lo"], meta["hi"]
    if lo is not None and (value < lo or (meta["lo_open"] and value == lo)):
        rel = ">" if meta["lo_open"] else ">="
        raise ParamsError(key, f"{value!r} is out of range: must be {rel} {lo}{unit}")
    if hi is not None and (value > hi or (meta["hi_open"] and value == hi)):
        rel = "<" if meta["hi_open"] else "<="
        raise ParamsError(key, f"{value!r} is out of range: must be {rel} {hi}{unit}")
    return value


class _Section:
    """Mixin: validates (and coerces) every field of a frozen dataclass section on creation."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            key = f"{self.SECTION}.{f.name}"
            value = _check_value(key, f.metadata, getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        self._check_cross()

    def _check_cross(self) -> None:
        """Checks that involve more than one field of the section (none by default)."""

    @classmethod
    def unit_of(cls, name: str) -> str:
        """Unit of field ``name`` ('' when dimensionless or not numeric)."""
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.name == name:
                return str(f.metadata["unit"])
        raise KeyError(name)


# --- sections -------------------------------------------------------------------------------


@dataclass(frozen=True)
class MechanicsParams(_Section):
    """Actuator mechanics: inertias, gear train, load, friction, backlash, end stops.

    Attributes:
        j_fin_kg_m2: fin moment of inertia J_fin about the output shaft, kg m2.
        j_lever_kg_m2: lever (crank) moment of inertia J_lever, kg m2.
        j_gearhead_kg_m2: planetary gearhead inertia J_pg (taken at the motor, as eq. 5), kg m2.
        j_screw_kg_m2: screw shaft inertia J_screw (taken at the motor, as eq. 5), kg m2.
        screw_efficiency: eta_g of eq. (5), dimensionless in (0, 1]. The paper gives no value;
            1.0 (lossless) is assumed. Used only where the paper uses it: the inertia reflection.
        lever_arm_m: l of eq. (14), normal distance roller nut axis to output shaft axis, m.
        screw_pitch_m: h of eq. (14), screw lead, m.
        gearhead_ratio: planetary gearhead reduction (Maxon GP 32: 3.7:1), dimensionless.
        gear_ratio_n0: N0, the total motor-to-fin ratio at zero deflection (paper: N = 395).
        gear_model: "cos": N(alpha) = N0 / cos(alpha) (eq. 14); "constant": N = N0.
        delta_max_deg: maximum commanded fin deflection (command limit) and the deflection at
            which the torsion bar gives ta_max_nm, deg.
        ta_max_nm: torsion-bar (aerodynamic) torque at delta_max_deg, at the fin, N m.
        friction_tf_nm: total Coulomb friction Tf referred to the fin (eq. 11: C = Tf/N), N m.
        fin_friction_share: part of Tf that acts at the output shaft (fin bearing, on the fin
            side of the backlash), dimensionless in [0, 1]; the rest acts at the motor side.
            While the gear is in contact the motor feels all of Tf, exactly as eq. (9)-(11).
            The paper does not split Tf; 0.5 is this emulator's assumption (see MODEL.md).
        static_friction_ratio: breakaway (static) friction over Coulomb friction, >= 1.
            The paper uses one C for both (1.0).
        viscous_b_nm_s_per_rad: viscous friction B at the motor shaft (eq. 9), N m s/rad.
        backlash_deg: total free play between gear output and fin, in fin degrees.
        end_stop_deg: mechanical end stops at +-end_stop_deg at the fin, deg; must not be
            below delta_max_deg.
    """

    SECTION: ClassVar[str] = "mechanics"

    j_fin_kg_m2: float = _num(1.5e-2, "kg m2", 0.0, 100.0)
    j_lever_kg_m2: float = _num(5e-3, "kg m2", 0.0, 100.0)
    j_gearhead_kg_m2: float = _num(0.15e-6, "kg m2", 0.0, 1.0)
    j_screw_kg_m2: float = _num(5e-6, "kg m2", 0.0, 1.0)
    screw_efficiency: float = _num(1.0, "", 0.0, 1.0, lo_open=True)
    lever_arm_m: float = _num(0.050, "m", 0.0, 10.0, lo_open=True)
    screw_pitch_m: float = _num(0.003, "m", 0.0, 1.0, lo_open=True)
    gearhead_ratio: float = _num(3.7, "", 0.0, 1e4, lo_open=True)
    gear_ratio_n0: float = _num(395.0, "", 1.0, 1e6)
    gear_model: str = _choice("cos", ("cos", "constant"))
    delta_max_deg: float = _num(10.0, "deg", 0.0, 60.0, lo_open=True)
    ta_max_nm: float = _num(19.0, "N m", 0.0, 1e5)
    friction_tf_nm: float = _num(10.0, "N m", 0.0, 1e5)
    fin_friction_share: float = _num(0.5, "", 0.0, 1.0)
    static_friction_ratio: float = _num(1.0, "", 1.0, 10.0)
    viscous_b_nm_s_per_rad: float = _num(0.0, "N m s/rad", 0.0, 1.0)
    backlash_deg: float = _num(0.2, "deg", 0.0, 5.0)
    end_stop_deg: float = _num(12.0, "deg", 0.0, 75.0, lo_open=True)

    def _check_cross(self) -> None:
        if self.end_stop_deg < self.delta_max_deg:
            raise ParamsError(
                "mechanics.end_stop_deg",
                f"{self.end_stop_deg!r} deg is below mechanics.delta_max_deg "
                f"({self.delta_max_deg!r} deg): the end stops must lie beyond the command limit",
            )
        if self.end_stop_deg + 0.5 * self.backlash_deg >= 80.0:
            raise ParamsError(
                "mechanics.end_stop_deg", "end stop plus half the backlash must stay below 80 deg"
            )

    @property
    def screw_lever_ratio(self) -> float:
        """Eq. (14) at zero deflection for the screw-lever alone: 2 pi l / h (104.7)."""
        return 2.0 * math.pi * self.lever_arm_m / self.screw_pitch_m

    @property
    def gear_ratio_geometric(self) -> float:
        """Total ratio from the geometry: screw-lever ratio times gearhead ratio (387.4).

        For reference only; the model uses ``gear_ratio_n0`` (the paper's N = 395).
        """
        return self.screw_lever_ratio * self.gearhead_ratio

    @property
    def torsion_stiffness_nm_per_deg(self) -> float:
        """Ta of eq. (13): ta_max_nm / delta_max_deg, N m per fin degree (1.9)."""
        return self.ta_max_nm / self.delta_max_deg

    @property
    def torsion_stiffness_nm_per_rad(self) -> float:
        """Torsion-bar stiffness at the fin, N m/rad (108.9)."""
        return self.ta_max_nm / math.radians(self.delta_max_deg)


@dataclass(frozen=True)
class MotorParams(_Section):
    """Permanent-magnet brush DC motor (Maxon RE 30).

    Attributes:
        j_motor_kg_m2: rotor inertia J_m, kg m2 (must be > 0).
        torque_constant_nm_per_a: K_M of eq. (1), N m/A.
        armature_resistance_ohm: R_A, ohm.
        armature_inductance_h: L_A, H.
        omega_max_rpm: motor speed limit (the paper's rate limiter), rpm.
        electrical_dynamics: when true, the motor current follows the driver's command through
            a first-order lag with time constant L_A / R_A (eq. 4 with a current driver that
            cancels the back EMF); when false (the paper's model, eq. 15) it equals the command.
    """

    SECTION: ClassVar[str] = "motor"

    j_motor_kg_m2: float = _num(3.33e-6, "kg m2", 0.0, 1.0, lo_open=True)
    torque_constant_nm_per_a: float = _num(0.026, "N m/A", 0.0, 100.0, lo_open=True)
    armature_resistance_ohm: float = _num(0.611, "ohm", 0.0, 1e4, lo_open=True)
    armature_inductance_h: float = _num(1.2e-4, "H", 0.0, 10.0)
    omega_max_rpm: float = _num(9500.0, "rpm", 0.0, 1e6, lo_open=True)
    electrical_dynamics: bool = _flag(False)

    @property
    def omega_max_rad_s(self) -> float:
        """Motor speed limit, rad/s (994.8)."""
        return self.omega_max_rpm * 2.0 * math.pi / 60.0

    @property
    def electrical_time_constant_s(self) -> float:
        """tau_e = L_A / R_A, s (1.96e-4)."""
        return self.armature_inductance_h / self.armature_resistance_ohm


@dataclass(frozen=True)
class DriverParams(_Section):
    """Constant-current motor driver.

    Attributes:
        model: "averaged": the paper's model, current = clip(u / full_scale_v * i_max_a) held
            for the tick; "switching": +-i_max_a with duty 0.5 + 0.5 u / full_scale_v within
            each control period.
        i_max_a: driver current I_max, A.
        full_scale_v: control voltage that commands +I_max (the paper's +-2.5 V), V.
    """

    SECTION: ClassVar[str] = "driver"

    model: str = _choice("averaged", ("averaged", "switching"))
    i_max_a: float = _num(6.5, "A", 0.0, 1e4, lo_open=True)
    full_scale_v: float = _num(2.5, "V", 0.0, 1e3, lo_open=True)


@dataclass(frozen=True)
class SensorParams(_Section):
    """Encoder (motor), potentiometer (fin) and load cell (torsion bar) with their ADCs.

    Attributes:
        encoder_pulses_per_rev: encoder lines per motor revolution (quadrature: x4 counts).
        pot_noise_sigma_deg: standard deviation of the potentiometer noise, deg.
        pot_range_deg: the pot ADC spans +-pot_range_deg, deg.
        pot_adc_bits: pot ADC resolution, bits.
        load_noise_sigma_nm: standard deviation of the load-cell noise, N m.
        load_range_nm: the load-cell ADC spans +-load_range_nm, N m.
        load_adc_bits: load-cell ADC resolution, bits.
    """

    SECTION: ClassVar[str] = "sensors"

    encoder_pulses_per_rev: int = _int(256, "pulses/rev", 1, 10_000_000)
    pot_noise_sigma_deg: float = _num(0.02, "deg", 0.0, 10.0)
    pot_range_deg: float = _num(30.0, "deg", 0.0, 360.0, lo_open=True)
    pot_adc_bits: int = _int(12, "bits", 2, 24)
    load_noise_sigma_nm: float = _num(0.05, "N m", 0.0, 1e4)
    load_range_nm: float = _num(40.0, "N m", 0.0, 1e6, lo_open=True)
    load_adc_bits: int = _int(16, "bits", 2, 32)

    @property
    def encoder_counts_per_rev(self) -> int:
        """Quadrature counts per motor revolution (1024)."""
        return 4 * self.encoder_pulses_per_rev

    @property
    def pot_deg_per_lsb(self) -> float:
        """Pot scaling, deg per raw count (60/4096)."""
        return 2.0 * self.pot_range_deg / (1 << self.pot_adc_bits)

    @property
    def pot_raw_min(self) -> int:
        """Lowest pot raw count (-2048)."""
        return -(1 << (self.pot_adc_bits - 1))

    @property
    def pot_raw_max(self) -> int:
        """Highest pot raw count (2047)."""
        return (1 << (self.pot_adc_bits - 1)) - 1

    @property
    def load_nm_per_lsb(self) -> float:
        """Load-cell scaling, N m per raw count (80/65536)."""
        return 2.0 * self.load_range_nm / (1 << self.load_adc_bits)

    @property
    def load_raw_min(self) -> int:
        """Lowest load raw count (-32768)."""
        return -(1 << (self.load_adc_bits - 1))

    @property
    def load_raw_max(self) -> int:
        """Highest load raw count (32767)."""
        return (1 << (self.load_adc_bits - 1)) - 1


@dataclass(frozen=True)
class ControllerParams(_Section):
    """Position controller defaults (the firmware may reconfigure at run time).

    Gains are continuous-time, on the error in fin degrees, output in volts.

    Attributes:
        kind: "pid" (eq. 16) or "mpid" (eqs. 17-18: e_c = sign(e) sqrt(|e|)).
        kp_v_per_deg: proportional gain Kp, V/deg.
        ki_v_per_deg_s: integral gain Ki, V/(deg s).
        kd_v_s_per_deg: derivative gain Kd, V s/deg.
        output_limit_v: controller output clipped to +-output_limit_v, V.
        feedback: "encoder" (motor side, through the gear model: does not see backlash) or
            "pot" (fin side).
        derivative_filter_hz: cut-off of an optional first-order filter on the derivative term,
            Hz; 0 means no filter (the paper's plain derivative).
        anti_windup: "conditional" (integration stopped while the output is saturated in the
            direction of the error, integrator clamped to +-output_limit_v) or "none".
    """

    SECTION: ClassVar[str] = "controller"

    kind: str = _choice("pid", ("pid", "mpid"))
    kp_v_per_deg: float = _num(1.5, "V/deg", 0.0, 1e4)
    ki_v_per_deg_s: float = _num(0.1, "V/(deg s)", 0.0, 1e5)
    kd_v_s_per_deg: float = _num(0.1, "V s/deg", 0.0, 1e3)
    output_limit_v: float = _num(2.5, "V", 0.0, 1e3, lo_open=True)
    feedback: str = _choice("encoder", ("encoder", "pot"))
    derivative_filter_hz: float = _num(0.0, "Hz", 0.0, 1e6)
    anti_windup: str = _choice("conditional", ("conditional", "none"))


@dataclass(frozen=True)
class FirmwareParams(_Section):
    """OBC timing and the plant integration substep.

    Attributes:
        control_rate_hz: control loop rate (the paper's 2 kHz), Hz.
        telemetry_rate_hz: telemetry rate (the paper's 500 Hz), Hz; must divide the control
            rate.
        substeps: plant integration substeps per control tick (5: a 10 kHz fixed step). The
            integration rate control_rate_hz * substeps must be at least 10 kHz.
    """

    SECTION: ClassVar[str] = "firmware"

    control_rate_hz: float = _num(2000.0, "Hz", 1.0, 1e6)
    telemetry_rate_hz: float = _num(500.0, "Hz", 0.0, 1e6, lo_open=True)
    substeps: int = _int(5, "per tick", 1, 10_000)

    def _check_cross(self) -> None:
        ratio = self.control_rate_hz / self.telemetry_rate_hz
        if ratio < 1.0 or abs(ratio - round(ratio)) > 1e-9:
            raise ParamsError(
                "firmware.telemetry_rate_hz",
                f"{self.telemetry_rate_hz!r} Hz must divide firmware.control_rate_hz "
                f"({self.control_rate_hz!r} Hz) a whole number of times",
            )
        if self.control_rate_hz * self.substeps < MIN_SUBSTEP_RATE_HZ:
            raise ParamsError(
                "firmware.substeps",
                f"{self.substeps} per tick gives {self.control_rate_hz * self.substeps:g} Hz; "
                f"the integration rate must be >= {MIN_SUBSTEP_RATE_HZ:g} Hz",
            )

    @property
    def control_period_s(self) -> float:
        """Control period, s (5e-4)."""
        return 1.0 / self.control_rate_hz

    @property
    def substep_s(self) -> float:
        """Integration substep, s (1e-4)."""
        return 1.0 / (self.control_rate_hz * self.substeps)

    @property
    def ticks_per_telemetry(self) -> int:
        """Control ticks per telemetry sample (4)."""
        return round(self.control_rate_hz / self.telemetry_rate_hz)


_SECTIONS: dict[str, type[_Section]] = {
    "mechanics": MechanicsParams,
    "motor": MotorParams,
    "driver": DriverParams,
    "sensors": SensorParams,
    "controller": ControllerParams,
    "firmware": FirmwareParams,
}


@dataclass(frozen=True)
class Params:
    """The complete emulator configuration: one frozen section per subsystem, and the seed.

    Attributes:
        mechanics, motor, driver, sensors, controller, firmware: see each section's class.
        seed: seed of the sensor-noise generator (numpy PCG64), a non-negative integer.
    """

    mechanics: MechanicsParams = field(default_factory=MechanicsParams)
    motor: MotorParams = field(default_factory=MotorParams)
    driver: DriverParams = field(default_factory=DriverParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    firmware: FirmwareParams = field(default_factory=FirmwareParams)
    seed: int = 0

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ParamsError(name, f"expected a {cls.__name__}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ParamsError("seed", f"expected a non-negative integer, got {self.seed!r}")
        m = self.mechanics
        if m.viscous_b_nm_s_per_rad * self.firmware.substep_s > self.j_total_kg_m2:
            # The viscous term is integrated explicitly: keep B h / J <= 1 (stable, accurate).
            raise ParamsError(
                "mechanics.viscous_b_nm_s_per_rad",
                f"{m.viscous_b_nm_s_per_rad!r} N m s/rad is too large for the substep "
                f"(B * substep / J must be <= 1)",
            )

    # --- derived quantities (eqs. 5, 7, 11, 13) ---

    @property
    def j_load_kg_m2(self) -> float:
        """J_L of eq. (5), reflected to the motor with N0, kg m2."""
        m = self.mechanics
        n_eta = m.gear_ratio_n0 * m.screw_efficiency
        return (m.j_fin_kg_m2 + m.j_lever_kg_m2) / (n_eta * n_eta) + (
            m.j_screw_kg_m2 + m.j_gearhead_kg_m2
        )

    @property
    def j_total_kg_m2(self) -> float:
        """J = J_m + J_L of eq. (7), kg m2 (8.61e-6)."""
        return self.motor.j_motor_kg_m2 + self.j_load_kg_m2

    @property
    def coulomb_c_nm(self) -> float:
        """C = Tf / N0 of eq. (11): Coulomb friction at the motor at zero deflection, N m."""
        return self.mechanics.friction_tf_nm / self.mechanics.gear_ratio_n0

    @property
    def peak_motor_torque_nm(self) -> float:
        """K_M * I_max, N m (0.169)."""
        return self.motor.torque_constant_nm_per_a * self.driver.i_max_a

    @property
    def fin_rate_max_deg_s(self) -> float:
        """Fin rate at the motor speed limit at zero deflection, deg/s (144.3)."""
        return math.degrees(self.motor.omega_max_rad_s / self.mechanics.gear_ratio_n0)


def params_to_dict(params: Params) -> dict[str, Any]:
    """The configuration as plain nested dicts (TOML/JSON-ready), e.g. for recording.

    ``load_params(overrides=params_to_dict(p)) == p`` holds.
    """
    return dataclasses.asdict(params)


def _flatten(data: Mapping[str, Any], prefix: str, out: dict[str, Any]) -> None:
    """Flatten nested tables and dotted keys into ``{"section.key": value}``."""
    for key, value in data.items():
        if not isinstance(key, str):
            raise ParamsError(f"{prefix}{key!r}", "keys must be strings")
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            _flatten(value, dotted + ".", out)
        else:
            out[dotted] = value


def load_params(path: Path | None = None, overrides: Mapping[str, Any] | None = None) -> Params:
    """Build a :class:`Params` from the defaults, a TOML file and overrides (applied last).

    Args:
        path: TOML file overriding any subset of the keys, organised in the same sections
            (``[mechanics]``, ``[motor]``, ...; ``seed`` at top level). ``None``: no file.
        overrides: nested dicts (``{"mechanics": {"backlash_deg": 0.3}}``) and/or dotted keys
            (``{"mechanics.backlash_deg": 0.3}``).

    Raises:
        ParamsError: unknown key, wrong type, non-finite or out-of-range value, an unreadable
            or malformed file; the message names the dotted key and its unit.
    """
    flat: dict[str, Any] = {}
    if path is not None:
        try:
            size = os.stat(path).st_size
            with Path(path).open("rb") as fh:  # a wrong path (a log, a device) not read whole
                raw = fh.read(MAX_PARAMS_BYTES + 1)
        except OSError as error:
            raise ParamsError(str(path), f"cannot read parameter file: {error}") from error
        if len(raw) > MAX_PARAMS_BYTES:
            raise ParamsError(
                str(path),
                f"{max(size, len(raw)) / 1e6:.1f} MB, more than the "
                f"{MAX_PARAMS_BYTES / 1e6:g} MB a parameter file may be",
            )
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as error:
            raise ParamsError(str(path), f"not UTF-8 TOML: {error}") from error
        except tomllib.TOMLDecodeError as error:
            raise ParamsError(str(path), f"malformed TOML: {error}") from error
        _flatten(data, "", flat)
    if overrides:
        _flatten(overrides, "", flat)

    per_section: dict[str, dict[str, Any]] = {name: {} for name in _SECTIONS}
    seed: Any = 0
    for dotted, value in flat.items():
        if dotted == "seed":
            seed = value
            continue
        section, _, name = dotted.partition(".")
        cls = _SECTIONS.get(section)
        if cls is None or not name:
            raise ParamsError(dotted, f"unknown key (sections: seed, {', '.join(_SECTIONS)})")
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if name not in names:
            raise ParamsError(dotted, f"unknown key in [{section}]")
        per_section[section][name] = value

    sections = {name: cls(**per_section[name]) for name, cls in _SECTIONS.items()}
    return Params(seed=seed, **sections)  # type: ignore[arg-type]
