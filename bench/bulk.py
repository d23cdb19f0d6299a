"""Array helpers for work done in bulk (reading sessions, exporting them)."""

from __future__ import annotations

import numpy as np

__all__ = ["ranges_mask"]


def ranges_mask(total: int, starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """A bool array of ``total`` that is True inside the ranges ``[starts[i], stops[i])``, which
    are sorted and do not overlap."""
    n = len(starts)
    if not n:
        return np.zeros(total, dtype=bool)
    counts = np.empty(2 * n + 1, dtype=np.int64)
    counts[0] = starts[0]
    counts[2:-1:2] = starts[1:] - stops[:-1]
    counts[1::2] = stops - starts
    counts[-1] = total - stops[-1]
    inside = np.zeros(2 * n + 1, dtype=bool)
    inside[1::2] = True
    return np.repeat(inside, counts)
