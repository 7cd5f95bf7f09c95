"""Per-row statistics of small (B, L) arrays that the fitters need every iteration.

``np.nanmedian`` along an axis goes through masked arrays for small inputs: measured at 0.5 ms a
call on a (1, 65) array, three times per tracked frame, a fifth of a live frame's budget.
"""

from __future__ import annotations

import numpy as np


def row_nanmedian(values: np.ndarray) -> np.ndarray:
    """(B, L) -> (B,) median of each row's finite entries (NaN where a row has none), as
    ``np.nanmedian(values, axis=1)`` without its RuntimeWarning."""
    values = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(values)
    count = finite.sum(1)
    ordered = np.sort(np.where(finite, values, np.inf), axis=1)
    rows = np.arange(len(values))
    low = ordered[rows, np.maximum((count - 1) // 2, 0)]
    high = ordered[rows, np.maximum(count // 2, 0)]
    return np.where(count > 0, 0.5 * (low + high), np.nan)
