"""Steady-state cost of the causal (live) tracking step: association + warm fit, per frame.

    python benchmarks/track_causal.py [--take TAKE.c3d] [--frames 600]

Runs ``core.track.CausalTracker`` frame by frame over a take's points (labels stripped, points
shuffled) with the shipped landmark model for acquisition, and prints the per-frame time of the
steady-state frames (tracked, not re-acquired) split into association and fit, beside the
offline tracker's per-frame time on the same frames (the baseline, same run), and the labeling
accuracy against the take's own labels.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from noisetail_addon.core.body import load_body
from noisetail_addon.core.evaluate_real import unlabeled_take
from noisetail_addon.core.io import read_take
from noisetail_addon.core.layouts import load_layout
from noisetail_addon.core.layouts.matching import match_markers
from noisetail_addon.core.pipeline import SolveOptions, make_fitter, model_landmarks, open_landmark_model
from noisetail_addon.core.track import CausalTracker, Tracker, TRACK_FORWARD, track_take
import noisetail_addon.core.track.tracker as tracker_module

EXAMPLE = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", default=str(EXAMPLE))
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args(argv)
    take = read_take(args.take).subset(slice(0, args.frames))
    body = load_body(None)
    layout = load_layout("cmu41", body)
    truth = match_markers(layout, take)
    raw, point_truth = unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(0))
    points = raw.points
    model = open_landmark_model()
    fitter = make_fitter(body, layout, SolveOptions())
    tracker = Tracker(fitter)

    def network_frame(frame_points):
        targets, sigma, _ = model_landmarks(model, frame_points[None], np.ones(1, bool), 1, layout)
        return targets, sigma

    def network_rows(idx):
        targets, sigma, _ = model_landmarks(model, points[idx], np.ones(len(idx), bool), 256, layout)
        return targets, sigma

    usable = np.isfinite(points).all(-1).sum(1) >= 8
    started = time.perf_counter()
    offline = track_take(points, usable, take.fps, tracker, network_rows)
    offline_s = time.perf_counter() - started
    betas = offline.betas

    # Time the association inside the step by wrapping the module function (same code path).
    spent = {"associate": 0.0}
    real_associate = tracker_module.associate

    def timed(*a, **k):
        t0 = time.perf_counter()
        try:
            return real_associate(*a, **k)
        finally:
            spent["associate"] += time.perf_counter() - t0

    tracker_module.associate = timed
    live = CausalTracker(tracker, betas, network=network_frame)
    per_frame, assoc, states, correct, total = [], [], [], 0, 0
    for f in range(take.num_frames):
        spent["associate"] = 0.0
        t0 = time.perf_counter()
        out = live.step(points[f])
        per_frame.append(time.perf_counter() - t0)
        assoc.append(spent["associate"])
        states.append(out.state)
        labels = np.full(points.shape[1], -1)
        has = out.point_of_marker >= 0
        labels[out.point_of_marker[has]] = np.flatnonzero(has)
        real = point_truth[f] != -2
        correct += int((labels[real] == point_truth[f][real]).sum())
        total += int(real.sum())
    tracker_module.associate = real_associate
    per_frame, assoc, states = np.array(per_frame), np.array(assoc), np.array(states)
    steady = states == TRACK_FORWARD
    steady[:10] = False  # warm-up
    ms = per_frame[steady] * 1e3
    print(f"take {Path(args.take).name}: {take.num_frames} frames at {take.fps:g} Hz, {int(steady.sum())} steady-state frames")
    print(f"causal step (association + fit): median {np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms, "
          f"p99 {np.percentile(ms, 99):.2f} ms per frame")
    print(f"  of which association: median {np.median(assoc[steady]) * 1e3:.3f} ms")
    print(f"offline tracker (baseline, batched lanes, both directions, seeds included): "
          f"{offline_s / take.num_frames * 1e3:.2f} ms per frame; causal / offline = "
          f"{np.median(ms) / (offline_s / take.num_frames * 1e3):.2f}")
    states_u, counts = np.unique(states, return_counts=True)
    print("frames by state: " + ", ".join(f"{s} {c}" for s, c in zip(states_u, counts)))
    print(f"causal labeling accuracy (ghosts none): {correct / max(total, 1):.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
