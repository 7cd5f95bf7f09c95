"""Throughput of the default solve on a long take: track + calibrate + fit, then bake into Blender.

    python benchmarks/solve_throughput.py [--minutes 10] [--take ../shared/data/c3d/01_01.c3d]
        [--frames a:b] [--no-blend] [--json out.json] [--baseline /tmp/nt-base]

Builds a take of ``--minutes`` at the recording's rate from a real recording played forward and
backward in turn (continuous motion, no jumps at the joins), strips its labels and shuffles
each frame's points, then runs the default solve (``core.pipeline.solve_take``: seeds through the
shipped landmark model, tracking both ways, subject calibration, relabeling, the final fit) and,
unless ``--no-blend``, bakes the result and the cloud into a .blend through the bpy module.
Prints the frames/s of each stage, the wall time and the labeling accuracy against the
recording's own labels. The aim: a 10-minute 120 Hz take (72,000 frames) in 10 minutes.

``--frames a:b`` solves that range of the recording as it is (a hard take's own motion, no
mirrored repeats; ``--minutes`` is then unused), blind like ``evaluate-real``: labels stripped,
points shuffled. ``--baseline DIR`` runs the same measurement on the checkout in DIR (e.g.
``git worktree add /tmp/nt-base HEAD``) and on this tree, each in a subprocess of its own, in turn
``--repeat`` times (baseline, now, baseline, now ...), and prints each stage's best time as a ratio
baseline / now (> 1: faster now) with the load average around the runs: on a shared machine a
single pair mostly measures how busy the machine was at the time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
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


def blind_range(path: Path, frames: str):
    """The recording's frames ``a:b`` with labels stripped and each frame's points shuffled, as
    ``evaluate-real`` builds its blind input (same matching, same seed)."""
    from noisetail_addon.core.evaluate_real import unlabeled_take
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import load_layout
    from noisetail_addon.core.layouts.matching import match_markers
    from noisetail_addon.core.pipeline import frame_slice

    take = read_take(path)
    take = take.subset(frame_slice(frames, take.num_frames))
    truth = match_markers(load_layout("cmu41"), take)
    return unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(0))


def load_average() -> float:
    return os.getloadavg()[0]


def run_checkout(checkout: Path, argv: list[str]) -> dict:
    """This script's measurement on the checkout in ``checkout`` (its noisetail_addon first on the
    path), in a subprocess; returns its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "figures.json"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(checkout), os.environ.get("PYTHONPATH", "")]))
        subprocess.run([sys.executable, __file__, *argv, "--json", str(out)], env=env, check=True)
        return json.loads(out.read_text())


def best_of(runs: list[dict]) -> dict:
    """Each figure's best (lowest) time over repeated runs of one checkout."""
    best = dict(runs[0])
    for key in ("solve_s", "solve_cpu_s"):
        best[key] = min(r[key] for r in runs)
    best["stages_s"] = {k: min(r["stages_s"][k] for r in runs) for k in runs[0]["stages_s"]}
    best["load_before"], best["load_after"] = runs[0]["load_before"], runs[-1]["load_after"]
    return best


def print_ratios(base: dict, now: dict) -> None:
    print(f"baseline / now (> 1: faster now); load average {base['load_before']:.2f} -> {base['load_after']:.2f} "
          f"(baseline), {now['load_before']:.2f} -> {now['load_after']:.2f} (now)")
    # CPU time (all threads) alongside the wall time: on a shared machine the wall time also
    # counts the waits for a core.
    rows = [("solve_s", base["solve_s"], now["solve_s"]), ("solve_cpu_s", base["solve_cpu_s"], now["solve_cpu_s"])]
    rows += [(k, v, now["stages_s"].get(k, float("nan"))) for k, v in base["stages_s"].items()]
    for key, was, is_ in rows:
        print(f"  {key:22s} {was:8.1f} s -> {is_:8.1f} s  x{was / is_ if is_ > 0 else float('inf'):5.2f}")
    print(f"  solve frames/s {now['frames'] / base['solve_s']:.1f} -> {now['frames'] / now['solve_s']:.1f}; "
          f"labeling accuracy {base['labeling']['accuracy']:.2%} -> {now['labeling']['accuracy']:.2%}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--take", default=str(DEFAULT_TAKE if DEFAULT_TAKE.exists() else EXAMPLE))
    ap.add_argument("--frames", default=None, help="solve the recording's frames a:b as they are (blind)")
    ap.add_argument("--no-blend", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--baseline", default=None, help="checkout to measure in turn with this one, for ratios")
    ap.add_argument("--repeat", type=int, default=2, help="with --baseline: runs of each checkout")
    args = ap.parse_args(argv)
    if args.baseline:
        same_take = ["--take", args.take, "--minutes", str(args.minutes)] + (
            ["--frames", args.frames] if args.frames else []) + (["--no-blend"] if args.no_blend else [])
        base_runs, now_runs = [], []
        for _ in range(max(1, args.repeat)):
            base_runs.append(run_checkout(Path(args.baseline), same_take))
            now_runs.append(run_checkout(REPO, same_take))
        print(f"best of {len(base_runs)} runs each:")
        print_ratios(best_of(base_runs), best_of(now_runs))
        return 0
    measure(args)
    return 0


def measure(args) -> dict:
    from noisetail_addon.core.evaluate_real import labeling_metrics
    from noisetail_addon.core.pipeline import SolveOptions, open_landmark_model, solve_take
    import noisetail_addon

    print(f"noisetail_addon from {Path(noisetail_addon.__file__).parent}")
    started = time.perf_counter()
    if args.frames:
        raw, point_truth = blind_range(Path(args.take), args.frames)
    else:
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

    load_before = load_average()
    t0, cpu0 = time.perf_counter(), time.process_time()
    result = solve_take(raw, model, options=SolveOptions(), progress=progress)
    solve_s, solve_cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    load_after = load_average()
    timings = result.report["timings_s"]
    stages = {k: v for k, v in timings.items() if k.endswith("_s") and not k.startswith("frames_")}
    figures = {"frames": raw.num_frames, "solve_s": solve_s, "solve_cpu_s": solve_cpu_s, "stages_s": stages,
               "stages_frames_per_s": {k: raw.num_frames / v for k, v in stages.items() if v > 0},
               "labeling": labeling_metrics(result.point_labels, point_truth),
               "load_before": load_before, "load_after": load_after}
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
    print(f"solve: {solve_s:.1f} s ({raw.num_frames / solve_s:.0f} frames/s), {solve_cpu_s:.1f} s CPU")
    for k, v in stages.items():
        print(f"  {k:22s} {v:8.1f} s  {raw.num_frames / v if v > 0 else float('inf'):9.0f} frames/s")
    if "bake_s" in figures:
        print(f"bake into .blend: {figures['bake_s']:.1f} s ({raw.num_frames / figures['bake_s']:.0f} frames/s)")
    print(f"total: {total:.1f} s = {total / 60:.1f} min for {raw.num_frames / raw.fps / 60:.1f} min of take "
          f"({raw.num_frames / total:.0f} frames/s); labeling accuracy {figures['labeling']['accuracy']:.2%}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1) + "\n")
    return figures


if __name__ == "__main__":
    raise SystemExit(main())
