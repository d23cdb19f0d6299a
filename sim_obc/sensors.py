"""Sensors: motor encoder, fin potentiometer, torsion-bar load cell (with their ADCs).

* Encoder on the motor: ``pulses`` lines/rev in quadrature = ``4 * pulses`` counts/rev; the
  count is ``floor(theta_m * counts_per_rev / (2 pi))`` (signed, 0 at zero deflection).
* Potentiometer on the output shaft: true fin angle + Gaussian noise, quantised by a signed
  ADC spanning +-``pot_range_deg`` (mid-tread: raw 0 is 0 deg), clipped to the ADC range.
* Load cell on the torsion bar: torsion torque (``Ta_max`` at ``delta_max``, i.e. 19 N m at
  10 deg) + Gaussian noise, signed ADC spanning +-``load_range_nm``, clipped.

Noise comes from ``numpy.random.Generator(PCG64(seed))`` drawn in blocks and consumed as Python
floats (two normals per reading: pot, then load), so the same seed gives identical readings.
The scalings (``*_per_lsb``) are the ones the firmware publishes to the PC.
"""

from __future__ import annotations

import math

import numpy as np

from sim_obc.params import Params

__all__ = ["NOISE_BLOCK", "Sensors"]

#: Readings per noise block (two normals each).
NOISE_BLOCK = 4096

_floor = math.floor


class Sensors:
    """Converts the true plant state into raw sensor counts."""

    def __init__(self, params: Params) -> None:
        s = params.sensors
        self.encoder_counts_per_rev = s.encoder_counts_per_rev
        self.encoder_rad_per_count = 2.0 * math.pi / s.encoder_counts_per_rev
        self.pot_deg_per_lsb = s.pot_deg_per_lsb
        self.pot_raw_min = s.pot_raw_min
        self.pot_raw_max = s.pot_raw_max
        self.load_nm_per_lsb = s.load_nm_per_lsb
        self.load_raw_min = s.load_raw_min
        self.load_raw_max = s.load_raw_max
        self.pot_noise_sigma_deg = s.pot_noise_sigma_deg
        self.load_noise_sigma_nm = s.load_noise_sigma_nm
        self._counts_per_rad = 1.0 / self.encoder_rad_per_count
        # Pot noise and scaling folded into one factor per term (fin in rad -> raw counts).
        self._pot_raw_per_rad = math.degrees(1.0) / s.pot_deg_per_lsb
        self._pot_raw_per_sigma = s.pot_noise_sigma_deg / s.pot_deg_per_lsb
        self._load_raw_per_nm = 1.0 / s.load_nm_per_lsb
        self._load_raw_per_sigma = s.load_noise_sigma_nm / s.load_nm_per_lsb
        self._buf: list[float] = []
        self._idx = 0
        self._rng = np.random.Generator(np.random.PCG64(params.seed))
        self.reseed(params.seed)

    def reseed(self, seed: int) -> None:
        """Restart the noise sequence from ``seed`` (non-negative integer)."""
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._buf = []
        self._idx = 0

    def _refill(self) -> list[float]:
        self._buf = self._rng.standard_normal(2 * NOISE_BLOCK).tolist()
        self._idx = 0
        return self._buf

    def encoder_count(self, motor_angle_rad: float) -> int:
        """Signed quadrature count for a motor angle."""
        return _floor(motor_angle_rad * self._counts_per_rad)

    def read(
        self, motor_angle_rad: float, fin_rad: float, torsion_torque_nm: float
    ) -> tuple[int, int, int]:
        """One reading of all three sensors.

        Args:
            motor_angle_rad: true motor angle, rad.
            fin_rad: true fin angle, rad.
            torsion_torque_nm: true torsion-bar torque at the fin, N m.

        Returns:
            ``(encoder_count, pot_raw, load_raw)``, signed integers. Multiply ``pot_raw`` by
            ``pot_deg_per_lsb`` for deg and ``load_raw`` by ``load_nm_per_lsb`` for N m.
        """
        i = self._idx
        buf = self._buf
        if i >= len(buf):
            buf = self._refill()
            i = 0
        self._idx = i + 2
        pot = _floor(fin_rad * self._pot_raw_per_rad + buf[i] * self._pot_raw_per_sigma + 0.5)
        if pot > self.pot_raw_max:
            pot = self.pot_raw_max
        elif pot < self.pot_raw_min:
            pot = self.pot_raw_min
        load = _floor(
            torsion_torque_nm * self._load_raw_per_nm + buf[i + 1] * self._load_raw_per_sigma + 0.5
        )
        if load > self.load_raw_max:
            load = self.load_raw_max
        elif load < self.load_raw_min:
            load = self.load_raw_min
        return _floor(motor_angle_rad * self._counts_per_rad), pot, load
