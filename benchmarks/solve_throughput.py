"""Throughput of the default solve on a long take: track + calibrate + fit, then bake into Blender.

    python benchmarks/solve_throughput.py [--minutes 10] [--take ../shared/data/c3d/01_01.c3d]
        [--no-blend] [--json out.json]

Builds a take of ``--minutes`` at the recording's rate from a real recording played forward and
backward in turn (continuous motion, no jumps at the joins), strips its labels and shuffles
each frame's points, then runs the default solve (``core.pipeline.solve_take``: seeds through the
shipped landmark model, tracking both ways, subject calibration, relabeling, the final fit) and,
unless ``--no-blend``, bakes the result and the cloud into a .blend through the bpy module.
Prints the frames/s of each stage, the wall time and the labeling accuracy against the
recording's own labels. The aim: a 10-minute 120 Hz take (72,000 frames) in 10 minutes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_TAKE = REPO.parent / "shared" / "data" / "c3d" / "01_01.c3d"
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


def long_take(path: Path, minutes: float):
    from noisetail_addon.core.evaluate_real import unlabeled_take
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import load_layout
    from noisetail_addon.core.layouts.matching import match_markers

    take = read_take(path)
    truth = match_markers(load_layout("cmu41"), take)
    frames = int(round(minutes * 60 * take.fps))
    pieces, total, forward = [], 0, True
    while total < frames:
        piece = truth if forward else truth[::-1]
        pieces.append(piece[:frames - total])
        total += len(pieces[-1])
        forward = not forward
    points = np.concatenate(pieces)
    from noisetail_addon.core.io.take import MarkerTake

    base = MarkerTake(points=points, fps=take.fps, labels=None, source_path=str(path))
    raw, point_truth = unlabeled_take(base, points, [np.zeros((0, 3))] * len(points), np.random.default_rng(0))
    return raw, point_truth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--take", default=str(DEFAULT_TAKE if DEFAULT_TAKE.exists() else EXAMPLE))
    ap.add_argument("--no-blend", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from noisetail_addon.core.evaluate_real import labeling_metrics
    from noisetail_addon.core.pipeline import SolveOptions, open_landmark_model, solve_take

    started = time.perf_counter()
    raw, point_truth = long_take(Path(args.take), args.minutes)
    build_s = time.perf_counter() - started
    print(f"take: {raw.num_frames} frames at {raw.fps:g} Hz ({raw.num_frames / raw.fps / 60:.1f} min) "
          f"from {Path(args.take).name}, built in {build_s:.1f} s")
    model = open_landmark_model()
    last = [time.perf_counter()]

    def progress(done, total):
        now = time.perf_counter()
        if now - last[0] > 30:
            last[0] = now
            print(f"  ... {done}/{total}", flush=True)

    t0 = time.perf_counter()
    result = solve_take(raw, model, options=SolveOptions(), progress=progress)
    solve_s = time.perf_counter() - t0
    timings = result.report["timings_s"]
    stages = {k: v for k, v in timings.items() if k.endswith("_s") and not k.startswith("frames_")}
    figures = {"frames": raw.num_frames, "solve_s": solve_s, "stages_s": stages,
               "stages_frames_per_s": {k: raw.num_frames / v for k, v in stages.items() if v > 0},
               "labeling": labeling_metrics(result.point_labels, point_truth)}
    if not args.no_blend:
        try:
            from noisetail_addon.blender import headless
        except ImportError as exc:
            print(f"no bpy here ({exc}): skipping the bake")
        else:
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                headless.write_blend(result, Path(tmp) / "long.blend", take=raw, layout_name=result.layout_name)
                figures["bake_s"] = time.perf_counter() - t0
    total = solve_s + figures.get("bake_s", 0.0)
    figures["total_s"] = total
    print(f"solve: {solve_s:.1f} s ({raw.num_frames / solve_s:.0f} frames/s)")
    for k, v in stages.items():
        print(f"  {k:22s} {v:8.1f} s  {raw.num_frames / v if v > 0 else float('inf'):9.0f} frames/s")
    if "bake_s" in figures:
        print(f"bake into .blend: {figures['bake_s']:.1f} s ({raw.num_frames / figures['bake_s']:.0f} frames/s)")
    print(f"total: {total:.1f} s = {total / 60:.1f} min for {raw.num_frames / raw.fps / 60:.1f} min of take "
          f"({raw.num_frames / total:.0f} frames/s); labeling accuracy {figures['labeling']['accuracy']:.2%}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
