"""Float bounds derived from the arithmetic of what a test compares, so that they hold on any
CPU and BLAS (summation order, FMA, SIMD width all change the last bits), with the reasoning
next to each. A test that compares two computations of the same quantity uses these instead
of a bound picked below the computation's own resolution."""

import numpy as np

EPS = float(np.finfo(np.float64).eps)  # the spacing of doubles at 1.0


def arccos_floor_deg(ulps: float) -> float:
    """The angle an arccos-based measure reports for two equal rotations or directions when
    the cosine it computes is off by `ulps` units in the last place of 1.0. Such measures
    (``rotation_angle_deg``: arccos((trace(A B^T) - 1) / 2); the arccos of a dot product of
    unit vectors) are ill-conditioned at 0: cos x = 1 - x^2 / 2, so an error d in the cosine
    reads as an angle of sqrt(2 d) (1 ulp: 1.2e-6 degrees)."""
    return float(np.degrees(np.sqrt(2.0 * ulps * EPS)))


# Two computations of one rotation (a look_at, a product or an inverse of 3x3 matrices, a few
# ulps per entry) differ in their trace of A B^T (a sum of 9 products) by up to a few tens of
# ulps; 64 ulps read through arccos: 9.7e-6 degrees. Any real error in the tests that use it
# (a wrong frame, a wrong sensor, the 0.1-degree nudges they apply) is 10^4 times larger.
SAME_ROTATION_DEG = arccos_floor_deg(64)
