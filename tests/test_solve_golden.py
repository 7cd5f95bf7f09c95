"""The solve's stages live in modules of their own (core/solve/, core/track/seed.py): the blind
tracking solve of the shipped example gives the pinned result (scripts/solve_golden.py writes the
pin; a change meant to change results rewrites it and says so in its commit)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _golden_script():
    spec = importlib.util.spec_from_file_location("solve_golden", ROOT / "scripts" / "solve_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_blind_solve_of_the_example_gives_the_pinned_result():
    golden = _golden_script()
    got = golden.arrays(golden.solve_example())
    with np.load(golden.GOLDEN) as want:
        assert str(got["mode"]) == str(want["mode"])
        np.testing.assert_array_equal(got["frame_track"], want["frame_track"])
        # Labels are discrete: the same points get the same markers on any CPU and BLAS.
        np.testing.assert_array_equal(got["point_labels"], want["point_labels"])
        # The body is the end of an iterative fit; another BLAS sums in another order, so allow
        # what float32 storage and a few ulp-level differences carried through the solver can give:
        # 1e-3 rad (0.06 degrees) and 1 mm, far below any change of what the solve does.
        np.testing.assert_allclose(got["poses"], want["poses"], atol=1e-3)
        np.testing.assert_allclose(got["trans"], want["trans"], atol=1e-3)
        np.testing.assert_allclose(got["betas"], want["betas"], atol=1e-3)
