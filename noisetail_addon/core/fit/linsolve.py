"""Solving the fitters' damped normal equations.

The systems are small (tens of unknowns per frame) and symmetric positive definite (Gauss-Newton
J^T J plus Levenberg-Marquardt damping). numpy's batched ``linalg.solve`` hands each one to its
LAPACK through OpenBLAS, whose worker threads, on a machine whose cores are busy (Blender's UI, a
capture stream, a second solve), spin and wait for each other: measured here on 2 busy cores, a
(1, 75, 75) solve took 4 ms, 80x its single-threaded time, and a (128, 75, 75) batch 0.5 s.
A Cholesky factorisation per system through SciPy's LAPACK does not hit that (0.07 ms and 5.6 ms
on the same busy machine; ``benchmarks/linsolve_benchmark.py`` prints both).

The factorisation and the solve call LAPACK's ``dpotrf`` / ``dpotrs`` directly, as
``scipy.linalg.cho_factor`` / ``cho_solve`` do inside (upper factor, the other triangle left as
it was): the same routines on the same arrays give the same numbers, without the wrappers'
argument checks, which cost about as much as the solve itself on these small systems (tens of
thousands of calls in a take's tracking).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import get_lapack_funcs

_POTRF, _POTRS = get_lapack_funcs(("potrf", "potrs"), dtype=np.float64)


def solve_spd(matrices: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``matrices @ x = rhs`` for symmetric positive definite ``matrices`` (..., n, n);
    ``rhs`` (..., n) or (..., n, k). A system that is not positive definite (a degenerate frame)
    falls back to a general solve."""
    matrices = np.asarray(matrices, dtype=np.float64)
    rhs = np.asarray(rhs, dtype=np.float64)
    n = matrices.shape[-1]
    vector = rhs.ndim == matrices.ndim - 1
    batch_shape = matrices.shape[:-2]
    a = matrices.reshape(-1, n, n)
    b = rhs.reshape(len(a), n, -1)
    out = np.empty_like(b)
    for i in range(len(a)):
        factor, info = _POTRF(a[i], lower=False, overwrite_a=False, clean=False)
        if info == 0:
            solved, info = _POTRS(factor, b[i], lower=False, overwrite_b=False)
        # info > 0: not positive definite; info < 0: LAPACK refused an argument (cho_factor /
        # cho_solve raise for both, which fell back here).
        out[i] = solved if info == 0 else np.linalg.lstsq(a[i], b[i], rcond=None)[0]
    if vector:
        return out.reshape(batch_shape + (n,))
    return out.reshape(batch_shape + (n, rhs.shape[-1]))
