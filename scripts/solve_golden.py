"""Write (or check) the pinned result of the blind tracking solve on the shipped example.

    python scripts/solve_golden.py            # rewrite tests/data/solve_golden_example.npz
    python scripts/solve_golden.py --check    # compare the current code with it (what the test does)

The pin holds the solve's labels, states and body so that a change meant to reorganise the
solve (moving a stage to its own module) is seen to change nothing; a change meant to change
results rewrites it with this script and says so in its commit.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"
GOLDEN = ROOT / "tests" / "data" / "solve_golden_example.npz"
FRAMES = slice(0, 360)  # 3 s: the opening T-pose (the network's worst frames), seeds, calibration
SHUFFLE_SEED = 0


def solve_example():
    from noisetail_addon.core.evaluate_real import unlabeled_take
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import load_layout
    from noisetail_addon.core.layouts.matching import match_markers
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.pipeline import SolveOptions, open_landmark_model, solve_take

    take = read_take(EXAMPLE).subset(FRAMES)
    body = load_body(None)
    layout = load_layout("cmu41", body)
    truth = match_markers(layout, take)
    raw, _ = unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(SHUFFLE_SEED))
    return solve_take(raw, open_landmark_model(), body, layout, options=SolveOptions())


def arrays(result) -> dict:
    return {"point_labels": result.point_labels.astype(np.int16), "frame_track": result.frame_track.astype(str),
            "poses": result.poses.astype(np.float32), "trans": result.trans.astype(np.float32),
            "betas": result.betas.astype(np.float32), "mode": np.array(result.report["mode"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    got = arrays(solve_example())
    if args.check:
        with np.load(GOLDEN) as want:
            for key in got:
                same = np.array_equal(got[key], want[key]) if got[key].dtype.kind in "iUS" else \
                    float(np.max(np.abs(got[key] - want[key]))) if got[key].size else 0.0
                print(f"{key}: {same}")
        return 0
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN, **got)
    print(f"wrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
