"""The ToF chain on the simulator, in memory, against the simulator's truth; prints markdown tables
(those in docs/sensors.md) and optionally writes the full report as JSON:

(a) calibration: per sensor the rotation (deg) and translation (mm) error of the blind wand + Γ
    calibration, its 3D residual (bundle adjustment) and the fused wand marker vs its true path;
(b) per-sensor extraction and fused-cloud recall / precision / error, ghosts;
(c) the fused clouds' noise in the terms of the training corruption
    (``core.evaluate_real.CORRUPTIONS``): per frame the share of markers missing, the extra points
    (ghosts, duplicates), the displacement of the matched markers - beside the same statistics of
    the 'paper' and 'heavy' presets applied to the same true markers;
(d) ``--solve``: the end-to-end solve of the fused take with the shipped landmark model
    (``solve_take``: default = the tracking solve; ``track=False`` = the network alone), scored
    against the true markers (labeled-marker RMSE / median / PCK30) and, for the tracking solve,
    the labeling of the fused points; ``--solve-presets paper,heavy`` also solves the true markers
    corrupted by those presets (what ``evaluate-real --corrupt`` does) for comparison.

    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 10 --seed 0
    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 3 --solve          # + (d), ~1.5 min
    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 3 --solve --solve-presets paper
    python benchmarks/sensors_pipeline.py --sensors 3 --seconds 4 --variants   # extraction/fusion options
    python benchmarks/sensors_pipeline.py --motion noisetail_addon/assets/examples/cmu_01_01_10s.c3d --solve
        # CMU 01_01: the example's labeled markers solved onto the body (fitter only), then simulated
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
from noisetail_addon.core.sensors.evaluate import (calibration_errors, displacement_stats, marker_errors,  # noqa: E402
                                                   noise_statistics, point_truth_labels, wand_errors)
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


def solved_motion(path: str, seconds: float, fps: float) -> str:
    """A labeled recording (the CMU 01_01 example C3D) onto the free body: its first ``seconds``
    at ``fps`` solved by the fitter alone from its own labels (``solve_take(take, None)``);
    returns the AMASS-style .npz the simulator reads (poses, trans, betas, fps)."""
    import tempfile

    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.pipeline import solve_take

    take = read_take(path)
    step = max(1, int(round(take.fps / fps)))
    take = take.subset(slice(0, int(round(seconds * take.fps)) + step, step))
    start = time.perf_counter()
    result = solve_take(take, None)
    print(f"motion: {path}, its first {take.num_frames} frames at {take.fps:g} Hz (every {step}th), solved onto "
          f"{result.body_name} from its labels ({int(result.solved.sum())}/{take.num_frames} frames, fit residual median "
          f"{result.report.get('residual_median_mm', float('nan')):.1f} mm, {time.perf_counter() - start:.1f} s)")
    out = Path(tempfile.mkdtemp()) / (Path(path).stem + "_solved.npz")
    np.savez(out, poses=result.poses, trans=result.trans, betas=result.betas, fps=take.fps)
    return str(out)


# --- (c) noise statistics vs the training corruption ---------------------------------------

def preset_statistics(truth_points: np.ndarray, name: str, seed: int, repeats: int) -> dict:
    """The preset applied to the true markers ``repeats`` times: measured like the fused clouds
    (3 cm matching) and exactly, from the corruption's own bookkeeping."""
    from noisetail_addon.core.evaluate_real import CORRUPTIONS, corrupt_frames

    rng = np.random.default_rng(seed)
    clouds, truths, missing, ghosts, moves = [], [], [], [], []
    for _ in range(repeats):
        corrupted, occluded, extra = corrupt_frames(truth_points, CORRUPTIONS[name], rng)
        for f in range(len(truth_points)):
            keep = ~occluded[f] & np.isfinite(corrupted[f]).all(axis=1)
            clouds.append(np.concatenate([corrupted[f][keep], extra[f]]))
            truths.append(truth_points[f])
            missing.append(occluded[f].mean())
            ghosts.append(len(extra[f]))
            moves.append(corrupted[f][keep] - truth_points[f][keep])
    measured = noise_statistics(clouds, np.stack(truths))
    measured["exact"] = {"missing_share": float(np.mean(missing)), "frames_with_missing": float(np.mean(np.asarray(missing) > 0)),
                         "ghosts_per_frame": float(np.mean(ghosts)), "frames_with_ghosts": float(np.mean(np.asarray(ghosts) > 0)),
                         "displacement_mm": displacement_stats(np.concatenate(moves))}
    measured["preset"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(CORRUPTIONS[name]).items()}
    return measured


def print_noise_table(rows: dict) -> None:
    print("\n| clouds | markers missing per frame (mean share / frames with any / p95 count) | extra points per frame "
          "(ghosts + duplicates; frames with any) | matched-marker displacement median / p95 / max | > 10 mm | "
          "per-axis σ (robust) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        d = r["displacement_mm"]
        print(f"| {name} | {100 * r['missing_share']:.1f} % / {100 * r['frames_with_missing']:.0f} % / "
              f"{r['missing_per_frame']['p95']:.0f} | {r['extra_per_frame']['mean']:.2f} ({r['ghosts_per_frame']:.2f} + "
              f"{r['duplicates_per_frame']:.2f}; {100 * r['frames_with_extra']:.0f} %) | {d.get('median', 0):.1f} / "
              f"{d.get('p95', 0):.1f} / {d.get('max', 0):.1f} mm | {100 * d.get('share_over_10mm', 0):.1f} % | "
              f"{d.get('axis_sigma_robust', 0):.1f} mm |")
    exact = {n: r["exact"] for n, r in rows.items() if "exact" in r}
    if exact:
        print("\nthe presets by their own bookkeeping (no matching gate): " + "; ".join(
            f"{n}: missing {100 * e['missing_share']:.1f} % (frames {100 * e['frames_with_missing']:.0f} %), ghosts "
            f"{e['ghosts_per_frame']:.2f}/frame (frames {100 * e['frames_with_ghosts']:.0f} %), displacement median "
            f"{e['displacement_mm']['median']:.1f} / p95 {e['displacement_mm']['p95']:.1f} / max "
            f"{e['displacement_mm']['max']:.1f} mm, > 10 mm {100 * e['displacement_mm']['share_over_10mm']:.1f} %"
            for n, e in exact.items()))


# --- (d) the end-to-end solve ----------------------------------------------------------------

def _truth_labels(take_points: np.ndarray, truth_points: np.ndarray, one_to_one: bool) -> np.ndarray:
    from noisetail_addon.core.evaluate_real import PADDING

    out = np.full(take_points.shape[:2], PADDING, dtype=np.int64)
    for f in range(len(take_points)):
        present = np.flatnonzero(np.isfinite(take_points[f]).all(axis=1))
        out[f, present] = point_truth_labels(take_points[f, present], truth_points[f], 0.03, one_to_one)
    return out


def score_solve(result, truth_points: np.ndarray, labels: list, point_truth: dict | None, wall: float) -> dict:
    from noisetail_addon.core.evaluate_real import labeling_metrics, marker_metrics

    num = len(labels)
    if list(result.landmark_labels[:num]) != list(labels):
        raise SystemExit(f"the solve's layout markers {result.landmark_labels[:5]}... are not the simulator's "
                         f"{labels[:5]}...: the truth would not correspond")
    pred = result.fitted_landmarks[:, :num]
    solved = result.solved
    scored = solved[:, None] & np.isfinite(truth_points).all(-1)
    metrics = marker_metrics(pred, truth_points, scored, labels)
    metrics.pop("per_marker", None)
    out = {"frames": int(len(solved)), "frames_solved": int(solved.sum()), "mode": result.report.get("mode"),
           "wall_s": wall, "markers": metrics}
    if point_truth is not None and result.point_labels is not None:
        out["labeling"] = {name: labeling_metrics(result.point_labels, truth, solved) for name, truth in point_truth.items()}
    return out


def run_solves(take, truth_points: np.ndarray, labels: list, presets: list, seed: int, fused: bool = True) -> dict:
    from noisetail_addon.core.evaluate_real import CORRUPTIONS, corrupt_frames, unlabeled_take
    from noisetail_addon.core.io import MarkerTake
    from noisetail_addon.core.pipeline import SolveOptions, open_landmark_model, solve_take

    model = open_landmark_model()
    inputs = {}
    if fused:
        inputs["ToF fused"] = (take, {"nearest within 3 cm": _truth_labels(take.points, truth_points, False),
                                      "one-to-one within 3 cm": _truth_labels(take.points, truth_points, True)})
    for name in presets:
        rng = np.random.default_rng(seed)
        corrupted, _, ghosts = corrupt_frames(truth_points, CORRUPTIONS[name], rng)
        clean = MarkerTake(points=truth_points.copy(), fps=take.fps, source_path=f"simulated truth + {name}")
        unlabeled, point_truth = unlabeled_take(clean, corrupted, ghosts, rng)
        inputs[f"truth + '{name}' preset"] = (unlabeled, {"by construction": point_truth})
    out = {}
    for name, (solve_input, point_truth) in inputs.items():
        for mode, options in (("tracking", SolveOptions()), ("network only", SolveOptions(track=False))):
            if name != "ToF fused" and mode != "tracking":
                continue
            start = time.perf_counter()
            result = solve_take(solve_input, model, options=options)
            out[f"{name}, {mode}"] = score_solve(result, truth_points, labels, point_truth, time.perf_counter() - start)
    return out


def print_solve_table(rows: dict) -> None:
    print("\n| input, solve | frames solved | RMSE | median | p95 | PCK30 | PCK10 | time |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        m = r["markers"]
        print(f"| {name} | {r['frames_solved']}/{r['frames']} | {m['rmse_mm']:.1f} mm | {m['median_mm']:.1f} mm | "
              f"{m['p95_mm']:.1f} mm | {m['pck30mm']:.1f} % | {m['pck10mm']:.1f} % | {r['wall_s']:.1f} s |")
    labeled = {n: r["labeling"] for n, r in rows.items() if "labeling" in r}
    if labeled:
        print("\n| input (tracking solve) | truth labels | points | accuracy | precision | recall | F1 | ghosts (assigned) "
              "| wrong marker |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, per_truth in labeled.items():
            for truth_name, lab in per_truth.items():
                print(f"| {name} | {truth_name} | {lab['points']} | {100 * lab['accuracy']:.1f} % | "
                      f"{100 * lab['precision']:.1f} % | {100 * lab['recall']:.1f} % | {100 * lab['f1']:.1f} % | "
                      f"{lab['ghosts']} ({lab['ghosts_assigned']}) | {lab['wrong_marker']} |")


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
    parser.add_argument("--presets", default="paper,heavy", help="corruption presets to compare the noise with ('' none)")
    parser.add_argument("--preset-repeats", type=int, default=10, help="draws of each preset over the take")
    parser.add_argument("--solve", action="store_true", help="(d): solve the fused take with the shipped model")
    parser.add_argument("--solve-presets", default="", help="solve the true markers corrupted by these presets too "
                        "(e.g. paper; with or without --solve)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    wall_start = time.perf_counter()
    print(f"load average before: {load()} ({os.cpu_count()} CPUs)")
    motion = args.motion
    if motion.endswith(".npz") and "rotations" in np.load(motion).files:
        motion = retarget_clip(motion, 30.0)
    elif motion.lower().endswith(".c3d"):
        motion = solved_motion(motion, args.seconds, 30.0)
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
    cal["wand_marker"] = wand_errors(calibration, wand, {"world_from_sensor": truth_poses,
                                                         "wand_points": sim.wand_positions})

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

    print(f"load average after the take: {load()}")
    print(f"\nrig: {args.sensors} sensors ({args.mode}), take {frames} frames at {config.fps:g} Hz ({args.motion}), "
          f"wand {len(wand)} frames, seed {args.seed}")
    print(f"calibration: {calibration.report['wand_frames_used']} wand frames used; rotation "
          f"{cal['rotation_deg_mean']:.3f} deg mean / {cal['rotation_deg_max']:.3f} max, translation "
          f"{cal['translation_mm_mean']:.2f} mm mean / {cal['translation_mm_max']:.2f} max; relative (pairs) "
          f"{np.mean([v['rotation_deg'] for v in cal['pairs'].values()]):.4f} deg, "
          f"{np.mean([v['translation_mm'] for v in cal['pairs'].values()]):.2f} mm; gravity tilt "
          f"{cal['gravity_tilt_deg']:.3f} deg; reprojection "
          f"{calibration.report['bundle_adjustment']['reprojection_rms_px']:.3f} px RMS; {t_calib:.2f} s")
    print("\n| sensor | rotation error | translation error | BA 3D residual RMS / median | reprojection RMS | "
          "depth offset (estimated / true) |")
    print("|---|---|---|---|---|---|")
    for k, (name, err) in enumerate(cal["sensors"].items()):
        rep = calibration.report["sensors"][name]
        print(f"| {name} | {err['rotation_deg']:.3f} deg | {err['translation_mm']:.1f} mm | "
              f"{rep['residual_3d_rms_mm']:.2f} / {rep['residual_3d_median_mm']:.2f} mm | {rep['reprojection_rms_px']:.3f} px "
              f"| {1000 * calibration.depth_offsets[k]:.1f} / {1000 * sim.rig[k].depth_bias:.1f} mm |")
    ba = calibration.report["bundle_adjustment"]
    wand_err = cal["wand_marker"]["error_mm"]
    print(f"all sensors: BA 3D residual {ba['residual_3d_rms_mm']:.2f} mm RMS / {ba['residual_3d_median_mm']:.2f} mm "
          f"median; fused wand marker vs its true path {wand_err['median']:.1f} mm median / {wand_err['p95']:.1f} mm p95 "
          f"/ {wand_err['rms']:.1f} mm RMS ({100 * cal['wand_marker']['found']:.0f} % of {len(wand)} frames within 3 cm)")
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

    # (c) the noise of the fused clouds vs the training corruption presets.
    default_clouds = []
    for obs in per_variant_obs[repr(ExtractOptions())]:
        default_clouds.append(fuse_frame(obs, calibration).points)
    noise = {f"ToF simulator, K={args.sensors}": noise_statistics(default_clouds, truth_points)}
    for name in [p for p in args.presets.split(",") if p]:
        noise[f"'{name}' preset"] = preset_statistics(truth_points, name, args.seed, args.preset_repeats)
    print_noise_table(noise)

    solves = None
    solve_presets = [p for p in args.solve_presets.split(",") if p]
    if args.solve or solve_presets:
        from noisetail_addon.core.sensors.fuse import fused_take

        fused = [fuse_frame(obs, calibration) for obs in per_variant_obs[repr(ExtractOptions())]]
        take, _, _ = fused_take(fused, config.fps, "simulated ToF capture")
        solves = run_solves(take, truth_points, sim.trajectory.labels, solve_presets, args.seed, args.solve)
        print_solve_table(solves)

    ext = np.array(times["extract"]) * 1000
    fus = np.array(times["fuse"]) * 1000
    print(f"\ntimes: render {1000 * render_time / max(frames, 1) / args.sensors:.1f} ms per sensor frame; extraction "
          f"{np.median(ext):.2f} ms median / {np.percentile(ext, 95):.2f} ms p95 per sensor frame; fusion "
          f"{np.median(fus):.3f} ms median per frame; calibration {t_calib:.2f} s; wand+floor simulation and extraction "
          f"{t_wand:.1f} s; take wall {take_wall:.1f} s; whole run {time.perf_counter() - wall_start:.0f} s")
    print(f"load average after: {load()}")
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable({"calibration": cal, "calibration_report": calibration.report,
                                                          "fused": results, "per_sensor": per_sensor, "noise": noise,
                                                          "solve": solves, "args": vars(args),
                                                          "times_ms": {"extract_median": float(np.median(ext)),
                                                                       "fuse_median": float(np.median(fus))}}),
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
