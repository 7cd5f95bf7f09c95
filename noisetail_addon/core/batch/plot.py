"""A per-frame residual plot as a PNG, drawn with numpy (core needs no matplotlib).

One column of pixels per group of frames spans the smallest to the largest residual of its frames
(a min-max envelope: every spike shows, however long the take); grid lines every ``GRID_MM``; the
review line (``threshold_mm``) in red; frames that were not solved as a grey tick at the bottom.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..preview import BACKGROUND, write_png

PLOT_SIZE = (640, 160)  # pixels (width, height): a strip that reads beside the preview
GRID_MM = 10.0  # a grey grid line every 10 mm of residual
TOP_QUANTILE = 99  # the scale's top: this percentile (one wild frame does not flatten the rest) ...
TOP_MARGIN = 1.2  # ... times this, and at least the review line with room above it
LINE_COLOUR = (30, 60, 200)
OVER_COLOUR = (220, 30, 30)
GRID_COLOUR = (220, 220, 220)
UNSOLVED_COLOUR = (150, 150, 150)
UNSOLVED_TICK = 6  # pixels
LINE_HALF_WIDTH = 1  # pixels above and below the line


def residual_plot(residuals_mm: np.ndarray, path: Path, threshold_mm: float, size=PLOT_SIZE) -> float:
    """Write the plot of ``residuals_mm`` (F,) (NaN: not solved) to ``path``. Returns the value
    (mm) at the top of the plot, for its caption."""
    width, height = size
    values = np.asarray(residuals_mm, dtype=np.float64)
    image = np.empty((height, width, 3), np.uint8)
    image[:] = BACKGROUND
    finite = values[np.isfinite(values)]
    top = max(float(np.percentile(finite, TOP_QUANTILE)) * TOP_MARGIN if finite.size else 0.0,
              threshold_mm * TOP_MARGIN)

    def row_of(mm):
        return np.clip(np.round((1.0 - np.asarray(mm) / top) * (height - 1)), 0, height - 1).astype(int)

    for grid in np.arange(GRID_MM, top, GRID_MM):
        image[row_of(grid)] = GRID_COLOUR
    image[row_of(threshold_mm)] = OVER_COLOUR
    count = values.size
    for x in range(width if count else 0):
        # The column's frames and the next one, so that neighbouring columns join into a line.
        first = x * count // width
        group = values[first:min(count - 1, (x + 1) * count // width) + 1]
        solved = group[np.isfinite(group)]
        if solved.size < group.size:
            image[height - UNSOLVED_TICK:, x] = UNSOLVED_COLOUR
        if solved.size:
            high, low = row_of(solved.max()), row_of(solved.min())
            image[max(high - LINE_HALF_WIDTH, 0):low + LINE_HALF_WIDTH + 1, x] = (
                OVER_COLOUR if solved.max() > threshold_mm else LINE_COLOUR)
    write_png(path, image)
    return top
