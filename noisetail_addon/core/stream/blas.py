"""Best-effort control of OpenBLAS' thread count in this process (Linux; elsewhere a no-op).

The live solver's matrices are small (a few hundred rows): BLAS threads there only compete
with the receiver, Blender and each other. Measured on the 2-core development machine, the
causal tracking step's p99 was 10.3 ms with one BLAS thread against 18.6 ms with two.
Environment variables cannot do this once numpy is imported (always, inside Blender), so the
OpenBLAS libraries already loaded (numpy's and scipy's own copies) are found in
/proc/self/maps and asked directly.
"""

from __future__ import annotations

import ctypes
import sys

_SETTERS = ("openblas_set_num_threads64_", "scipy_openblas_set_num_threads64_", "openblas_set_num_threads",
            "scipy_openblas_set_num_threads")
_GETTERS = ("openblas_get_num_threads64_", "scipy_openblas_get_num_threads64_", "openblas_get_num_threads",
            "scipy_openblas_get_num_threads")


def _libraries() -> list:
    if not sys.platform.startswith("linux"):
        return []
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line}
    except OSError:
        return []
    libs = []
    for path in sorted(paths):
        try:
            libs.append(ctypes.CDLL(path))
        except OSError:
            continue
    return libs


def _first(lib, names):
    for name in names:
        fn = getattr(lib, name, None)
        if fn is not None:
            return fn
    return None


def get_blas_threads() -> list[int]:
    out = []
    for lib in _libraries():
        fn = _first(lib, _GETTERS)
        if fn is not None:
            fn.restype = ctypes.c_int
            out.append(int(fn()))
    return out


def set_blas_threads(count: int) -> list[int]:
    """Set every loaded OpenBLAS to ``count`` threads; returns the previous counts (empty: none found)."""
    previous = []
    for lib in _libraries():
        getter, setter = _first(lib, _GETTERS), _first(lib, _SETTERS)
        if setter is None:
            continue
        if getter is not None:
            getter.restype = ctypes.c_int
            previous.append(int(getter()))
        setter.argtypes = [ctypes.c_int]
        setter(int(count))
    return previous
