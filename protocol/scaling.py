"""Conversions of raw telemetry to engineering units (protocol/SPEC.md section 5, "Scalings").

Both ends use these: the OBC for its feedback and sensor checks, the PC for recording,
analysis and display. Scalar functions use ``math``; pass numpy arrays to the ``*_array``
variants (imported lazily, so that ``protocol`` stays pure).
"""

from __future__ import annotations

import math
from typing import Any

from protocol.messages import GearModel


def encoder_fin_deg(count: int, counts_per_rev: int, gear_ratio: float, gear_model: int) -> float:
    """Fin-equivalent angle of the gear output (the fin angle without backlash), deg.

    Gear model COS: N(alpha) = N0 / cos(alpha) (eq. 14), so d(alpha) / cos(alpha) =
    d(theta_m) / N0, whose integral gives alpha = atan(sinh(theta_m / N0)) (the Gudermannian).
    Model CONSTANT: alpha = theta_m / N0.
    """
    ratio = count * (2.0 * math.pi / counts_per_rev) / gear_ratio
    if gear_model == GearModel.COS:
        return math.degrees(math.atan(math.sinh(ratio)))
    return math.degrees(ratio)


def encoder_fin_deg_array(
    count: Any, counts_per_rev: int, gear_ratio: float, gear_model: int
) -> Any:
    """``encoder_fin_deg`` over a numpy array of counts."""
    import numpy as np

    ratio = np.asarray(count, dtype=np.float64) * (2.0 * np.pi / counts_per_rev) / gear_ratio
    if gear_model == GearModel.COS:
        return np.degrees(np.arctan(np.sinh(ratio)))
    return np.degrees(ratio)


def fin_deg_to_encoder_count(
    fin_deg: float, counts_per_rev: int, gear_ratio: float, gear_model: int
) -> float:
    """Inverse of ``encoder_fin_deg`` (fractional count)."""
    alpha = math.radians(fin_deg)
    theta_m = gear_ratio * (math.atanh(math.sin(alpha)) if gear_model == GearModel.COS else alpha)
    return theta_m * counts_per_rev / (2.0 * math.pi)
