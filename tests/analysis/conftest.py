"""Shared test fixtures for bench.analysis: the bench's sampling and sensor model."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest


@dataclass
class Sensor:
    """Potentiometer model: Gaussian noise, then 12-bit quantisation over a 60 deg range."""

    sigma_deg: float = 0.02
    lsb_deg: float = 60.0 / 4096.0
    seed: int = 20060201
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    @property
    def sigma_total_deg(self) -> float:
        """Noise plus quantisation (uniform, lsb / sqrt(12)) standard deviation, deg."""
        return float(np.hypot(self.sigma_deg, self.lsb_deg / np.sqrt(12.0)))

    def __call__(self, angle_deg: np.ndarray) -> np.ndarray:
        noisy = angle_deg + self.rng.normal(0.0, self.sigma_deg, np.shape(angle_deg))
        return np.round(noisy / self.lsb_deg) * self.lsb_deg


@pytest.fixture
def sensor() -> Sensor:
    """A fresh, seeded potentiometer model."""
    return Sensor()


@pytest.fixture(scope="session")
def make_sensor() -> type[Sensor]:
    """The sensor model class, for module-scoped fixtures that need their own seed."""
    return Sensor
