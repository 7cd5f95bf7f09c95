"""The ToF chain on the simulator, in memory: calibration error vs truth, per-sensor extraction
and fused-cloud recall / precision / error, ghosts, and per-stage times. Prints a markdown table
(the one in docs/sensors.md) and optionally writes the full report as JSON.

    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 10 --seed 0
    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 4 --variants   # extraction/fusion options
    python benchmarks/sensors_pipeline.py --motion ../shared/data/cmu/01_01__fbxcmu.npz  # a CMU clip (training)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from noisetail_addon.core.sensors.calibrate import CalibrationOptions, _jsonable, calibrate_sensors  # noqa: E402
from noisetail_addon.core.sensors.evaluate import calibration_errors, marker_errors  # noqa: E402
from noisetail_addon.core.sensors.extract import ExtractOptions, MarkerExtractor  # noqa: E402
from noisetail_addon.core.sensors.fuse import FusionOptions, fuse_frame  # noqa: E402
from noisetail_addon.core.sensors.simulate import SimConfig, Simulator  # noqa: E402

VARIANTS = {
    "default (ring both, ray, 1 cm)": (ExtractOptions(), FusionOptions()),
    "ring inner (paper's contour)": (ExtractOptions(ring="inner"), FusionOptions()),
    "ring outer": (ExtractOptions(ring="outer"), FusionOptions()),
    "position mean (paper's average)": (ExtractOptions(position="mean"), FusionOptions()),
    "no MAD rejection": (ExtractOptions(mad_k=1e6), FusionOptions()),
    "cluster 2 cm": (ExtractOptions(), FusionOptions(radius=0.02)),
    "cluster 1 cm + floor clip": (ExtractOptions(), FusionOptions(floor_clip=-0.005)),
    "cluster 1 cm, >= 2 sensors": (ExtractOptions(), FusionOptions(min_sensors=2)),
}


def retarget_clip(path: str, fps: float) -> str:
    """A raw clip of the shared CMU corpus (``<clip>__<tag>.npz``, skeleton rotations) retargeted
    onto the free body with the training package; returns an AMASS-style .npz for the simulator."""
    import tempfile

    from noisetail_addon.core.body import load_body
    from training.data.retarget import Mapping, retarget
    from training.data.skeleton import load_corpus_clip, resample_motion

    result = retarget(resample_motion(load_corpus_clip(path), fps), Mapping.load(Path(path).stem.rsplit("__", 1)[-1]),
                      load_body())
    out = Path(tempfile.mkdtemp()) / (Path(path).stem + "_retargeted.npz")
    np.savez(out, poses=result.poses, trans=result.trans, fps=result.fps)
    return str(out)


def load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sensors", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--wand-seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", default="nfov_unbinned")
    parser.add_argument("--motion", default="walk")
    parser.add_argument("--variants", action="store_true", help="also score the extraction/fusion variants")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    print(f"load average before: {load()} ({os.cpu_count()} CPUs)")
    motion = args.motion
    if motion.endswith(".npz") and "rotations" in np.load(motion).files:
        motion = retarget_clip(motion, 30.0)
    config = SimConfig(sensors=args.sensors, seconds=args.seconds, wand_seconds=args.wand_seconds, mode=args.mode,
                       motion=motion)
    sim = Simulator(config, args.seed)
    variants = VARIANTS if args.variants else {"default (ring both, ray, 1 cm)": VARIANTS["default (ring both, ray, 1 cm)"]}
    extract_sets = {}
    for name, (ext, _) in variants.items():
        key = repr(ext)
        extract_sets.setdefault(key, (ext, [MarkerExtractor(s.intrinsics, ext) for s in sim.rig]))
    default_ext = [MarkerExtractor(s.intrinsics, ExtractOptions()) for s in sim.rig]

    times = {"render": [], "extract": [], "fuse": []}

    def run(generator):
        frames, truths = [], []
        for ir, depth, truth in generator:
            start = time.perf_counter()
            frames.append([default_ext[k](ir[k], depth[k]) for k in range(len(sim.rig))])
            times["extract"].extend([(time.perf_counter() - start) / len(sim.rig)])
            truths.append(truth)
        return frames, truths

    t0 = time.perf_counter()
    wand, _ = run(sim.wand())
    floor, _ = run(sim.floor())
    t_wand = time.perf_counter() - t0
    start = time.perf_counter()
    calibration = calibrate_sensors(wand, sim.intrinsics, [s.name for s in sim.rig], floor,
                                    CalibrationOptions(seed=args.seed), config.marker_radius)
    t_calib = time.perf_counter() - start
    truth_poses = np.stack([s.world_from_sensor.matrix for s in sim.rig])
    cal = calibration_errors(calibration, truth_poses)

    # The take: render, extract with every option set, fuse.
    per_variant_obs = {key: [] for key in extract_sets}
    truths = []
    render_start = time.perf_counter()
    render_time = 0.0
    generator = sim.take()
    while True:
        start = time.perf_counter()
        try:
            ir, depth, truth = next(generator)
        except StopIteration:
            break
        render_time += time.perf_counter() - start
        truths.append(truth)
        for key, (_, extractors) in extract_sets.items():
            start = time.perf_counter()
            obs = [extractors[k](ir[k], depth[k]) for k in range(len(sim.rig))]
            if key == repr(ExtractOptions()):
                times["extract"].append((time.perf_counter() - start) / len(sim.rig))
            per_variant_obs[key].append(obs)
    take_wall = time.perf_counter() - render_start
    frames = len(truths)
    truth_points = np.stack([t.points for t in truths])
    peaks = np.stack([t.peak for t in truths])
    seen = (peaks >= ExtractOptions().threshold).any(axis=1)
    ghost_frame = np.concatenate([np.full(len(t.ghosts), i) for i, t in enumerate(truths)])
    ghost_points = np.concatenate([t.ghosts for t in truths]).reshape(-1, 3)

    results = {}
    for name, (ext, fus) in variants.items():
        obs_frames = per_variant_obs[repr(ext)]
        clouds, counts = [], []
        for obs in obs_frames:
            start = time.perf_counter()
            fused = fuse_frame(obs, calibration, fus)
            if name.startswith("default"):
                times["fuse"].append(time.perf_counter() - start)
            clouds.append(fused.points)
            counts.append(fused.sensors)
        results[name] = marker_errors(clouds, truth_points, seen, ghost_frame, ghost_points, counts)

    # Per-sensor extraction quality (default options), camera frame.
    per_sensor = {}
    for k, sensor in enumerate(sim.rig):
        inv = sensor.world_from_sensor.inverse()
        clouds = [obs[k].positions for obs in per_variant_obs[repr(ExtractOptions())]]
        truth_cam = np.stack([inv.apply(p) for p in truth_points])
        mine = np.concatenate([t.ghost_sensor for t in truths]) == k if len(ghost_frame) else np.zeros(0, bool)
        per_sensor[sensor.name] = marker_errors(clouds, truth_cam, peaks[:, k] >= ExtractOptions().threshold,
                                                ghost_frame[mine], inv.apply(ghost_points[mine]) if mine.any()
                                                else np.zeros((0, 3)))

    print(f"load average after: {load()}")
    print(f"\nrig: {args.sensors} sensors ({args.mode}), take {frames} frames at {config.fps:g} Hz ({args.motion}), "
          f"wand {len(wand)} frames, seed {args.seed}")
    print(f"calibration: {calibration.report['wand_frames_used']} wand frames used; rotation "
          f"{cal['rotation_deg_mean']:.3f} deg mean / {cal['rotation_deg_max']:.3f} max, translation "
          f"{cal['translation_mm_mean']:.2f} mm mean / {cal['translation_mm_max']:.2f} max; relative (pairs) "
          f"{np.mean([v['rotation_deg'] for v in cal['pairs'].values()]):.4f} deg, "
          f"{np.mean([v['translation_mm'] for v in cal['pairs'].values()]):.2f} mm; gravity tilt "
          f"{cal['gravity_tilt_deg']:.3f} deg; reprojection "
          f"{calibration.report['bundle_adjustment']['reprojection_rms_px']:.3f} px RMS; {t_calib:.2f} s")
    print("\n| per sensor (camera frame) | recall of seen | precision | ghost share | error median | p95 |")
    print("|---|---|---|---|---|---|")
    for name, r in per_sensor.items():
        e = r["error_mm"]
        print(f"| {name} | {100 * r['recall_seen']:.1f} % | {100 * r['precision']:.1f} % | {100 * r['ghost_share']:.1f} % "
              f"| {e.get('median', float('nan')):.1f} mm | {e.get('p95', float('nan')):.1f} mm |")
    print("\n| fused cloud | points/frame | recall (all / seen) | precision | ghosts | duplicates | error median | p95 | RMS |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        e = r["error_mm"]
        print(f"| {name} | {r['points_per_frame']:.1f} | {100 * r['recall_all']:.1f} / {100 * r['recall_seen']:.1f} % "
              f"| {100 * r['precision']:.1f} % | {100 * r['ghost_share']:.1f} % | {100 * r['duplicate_share']:.1f} % "
              f"| {e.get('median', float('nan')):.1f} mm | {e.get('p95', float('nan')):.1f} mm | {e.get('rms', float('nan')):.1f} mm |")
    default = results["default (ring both, ray, 1 cm)"]
    print("\nerror by sensors that saw the point: " + ", ".join(
        f"{k}: {v.get('median', float('nan')):.1f} mm median (n={v['count']})" for k, v in default["error_mm_by_sensors"].items()))
    print(f"true markers/frame {default['true_markers_per_frame']:.1f}, seen by >= 1 sensor {default['seen_markers_per_frame']:.1f}; "
          f"ghosts drawn/frame {default['ghosts_per_frame']:.2f}, of which {100 * default['ghost_recall']:.0f} % reach the cloud")
    ext = np.array(times["extract"]) * 1000
    fus = np.array(times["fuse"]) * 1000
    print(f"\ntimes: render {1000 * render_time / max(frames, 1) / args.sensors:.1f} ms per sensor frame; extraction "
          f"{np.median(ext):.2f} ms median / {np.percentile(ext, 95):.2f} ms p95 per sensor frame; fusion "
          f"{np.median(fus):.3f} ms median per frame; calibration {t_calib:.2f} s; wand+floor simulation and extraction "
          f"{t_wand:.1f} s; take wall {take_wall:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable({"calibration": cal, "calibration_report": calibration.report,
                                                          "fused": results, "per_sensor": per_sensor,
                                                          "times_ms": {"extract_median": float(np.median(ext)),
                                                                       "fuse_median": float(np.median(fus))}}),
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
