"""Body forward-pass timings (numpy): full mesh vs joints only vs a layout's landmarks.

Run: python benchmarks/body_forward.py [--frames 64] [--repeats 20]
Prints ms per frame for each path and ratios against the full-mesh forward in the same run.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from noisetail_addon.core.body import load_body  # noqa: E402
from noisetail_addon.core.fit.jacobians import LandmarkJacobian  # noqa: E402
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout  # noqa: E402


def best_ms_per_frame(fn, frames: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return min(times) / frames * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    body = load_body()
    layout = load_layout("cmu41", body)
    marks = LayoutLandmarks(body, layout)
    rng = np.random.default_rng(0)
    pose = rng.normal(0, 0.3, (args.frames, 24, 3))
    betas = rng.normal(size=body.num_betas)
    result = marks.compute(betas, pose)
    jacobian = LandmarkJacobian(marks)
    rows = {
        "full mesh (13,718 vertices)": lambda: body.forward(betas, pose, vertex_ids="all"),
        "joints only": lambda: body.forward(betas, pose),
        f"cmu41 landmarks ({len(marks.support_vertices)} support vertices)": lambda: marks(betas, pose),
        "cmu41 landmark Jacobian": lambda: jacobian(result, betas),
    }
    print(f"body {body.name}, batch {args.frames} frames, best of {args.repeats}")
    baseline = None
    for name, fn in rows.items():
        ms = best_ms_per_frame(fn, args.frames, args.repeats)
        baseline = baseline or ms
        print(f"  {name:45s} {ms:8.3f} ms/frame   full-mesh time / this = {baseline / ms:7.1f}")
    single = best_ms_per_frame(lambda: marks(betas, pose[:1]), 1, args.repeats * 5)
    print(f"  {'cmu41 landmarks, batch 1':45s} {single:8.3f} ms/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
