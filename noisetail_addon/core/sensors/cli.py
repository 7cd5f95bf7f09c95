"""``python -m noisetail_addon sensors ...``: simulate a ToF rig, calibrate it, extract and fuse
markers, score against a simulation's truth. Registered from ``noisetail_addon/cli.py``.

The two working commands: ``sensors calibrate DIR -o calibration.json [--json report.json]``
(blind: the truth of a simulated capture is read only for the report) and ``sensors run DIR
--calib calibration.json -o take.c3d | --stream HOST:PORT``. ``fuse`` and ``stream`` are the
older names of ``run -o`` and ``run --stream`` and stay."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .camera import SensorDataError


def _extract_options(args, capture):
    from .extract import ExtractOptions

    return ExtractOptions(threshold=args.threshold, ring=args.ring, position=args.position,
                          marker_radius=capture.marker_radius, depth_unit=capture.depth_unit)


def _progress(quiet: bool):
    if quiet:
        return None
    state = {"last": 0.0}

    def report(name, index):
        now = time.perf_counter()
        if now - state["last"] > 2.0:
            state["last"] = now
            print(f"  {name}: frame {index + 1}", file=sys.stderr)
    return report


def preview_image(ir: np.ndarray, depth: np.ndarray, step: int = 1) -> np.ndarray:
    """(H', W', 3) uint8: per sensor a row of [IR (log scale) | depth (near bright, none black)]."""
    rows = []
    for k in range(ir.shape[0]):
        a = np.log1p(ir[k].astype(np.float64)) / np.log(65536.0)
        d = depth[k].astype(np.float64)
        b = np.where(d > 0, 1.0 - (d - 500.0) / 4000.0, 0.0)
        rows.append(np.concatenate([a, np.clip(b, 0.05, 1.0) * (d > 0)], axis=1)[::step, ::step])
    grey = (np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def _simulate(args) -> int:
    from .simulate import SimConfig, simulate_capture

    out = Path(args.output)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise SensorDataError("output", f"{out} exists and is not empty (use --overwrite)")
    config = SimConfig(sensors=args.sensors, mode=args.mode, seconds=args.seconds, fps=args.fps, motion=args.motion,
                       wand_seconds=args.wand_seconds, ghost_rate=0.0 if args.no_ghosts else args.ghost_rate)
    start = time.perf_counter()
    summary = simulate_capture(out, config, seed=args.seed, wand=args.wand, floor=args.wand,
                               progress=_progress(args.quiet))
    if args.preview:
        from ..preview import write_png
        from .capture import open_capture

        ir, depth, _ = open_capture(out).read_frame("take", 0)
        write_png(args.preview, preview_image(ir, depth, 2 if ir.shape[2] > 400 else 1))
    seqs = ", ".join(f"{name} {info['frames']} frames" for name, info in summary["sequences"].items())
    print(f"wrote {out}: {args.sensors} sensors ({args.mode}), {seqs}; truth.npz; {time.perf_counter() - start:.1f} s")
    return 0


def _calibrate(args) -> int:
    from .calibrate import CalibrationOptions, calibrate_sensors
    from .capture import extract_sequence, open_capture
    from .evaluate import calibration_report, load_truth

    capture = open_capture(args.capture)
    if not capture.has("wand"):
        raise SensorDataError("wand", f"{capture.path} has no wand capture to calibrate from")
    options = _extract_options(args, capture)
    start = time.perf_counter()
    wand = extract_sequence(capture, "wand", options)
    floor = extract_sequence(capture, "floor", options) if capture.has("floor") and not args.no_floor else None
    extract_s = time.perf_counter() - start
    calibration = calibrate_sensors(wand, capture.intrinsics, capture.names, floor,
                                    CalibrationOptions(seed=args.seed), capture.marker_radius)
    calibration.report["extract_seconds"] = extract_s
    calibration.save(args.output)
    rep = calibration.report
    ba = rep["bundle_adjustment"]
    print(f"wrote {args.output}: {calibration.num_sensors} sensors from {rep['wand_frames_used']} of "
          f"{rep['wand_frames']} wand frames; reprojection {ba['reprojection_rms_px']:.3f} px RMS, depth "
          f"{ba['depth_rms_mm']:.2f} mm RMS, 3D {ba['residual_3d_rms_mm']:.2f} mm RMS; "
          f"gravity: {'Γ' if calibration.gravity else 'none (world = reference camera)'}")
    if calibration.gravity:
        g = calibration.gravity
        print(f"  Γ: long {1000 * g['long_length_m']:.1f} mm, short {1000 * g['short_length_m']:.1f} mm, "
              f"angle {g['angle_deg']:.2f} deg" + "".join(f"; warning: {w}" for w in g["warnings"]))
    truth = load_truth(capture.path) if (capture.path / "truth.npz").exists() else None
    report = calibration_report(calibration, truth, wand)
    report["capture"] = str(capture.path)
    report["calibration_file"] = str(args.output)
    if report["truth_known"]:
        err = report["errors_vs_truth"]
        print("  vs the simulator's truth (" + err["frame"] + "): " + "; ".join(
            f"{name} {v['rotation_deg']:.3f} deg, {v['translation_mm']:.1f} mm" for name, v in err["sensors"].items())
            + (f"; wand marker {err['wand_marker']['error_mm'].get('median', float('nan')):.1f} mm median"
               if "wand_marker" in err else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable(report), indent=1) + "\n")
    return 0


def _jsonable(value):
    from .calibrate import _jsonable as convert

    return convert(value)


def _load_or_extract(args, capture, sequence):
    from .capture import extract_sequence, load_markers

    if getattr(args, "markers", None):
        frames, names, _ = load_markers(args.markers)
        if len(names) != capture.num_sensors or len(frames) != capture.num_frames(sequence):
            raise SensorDataError("markers", f"{args.markers} holds {len(frames)} frames of {len(names)} sensors; "
                                             f"the capture's {sequence} has {capture.num_frames(sequence)} of "
                                             f"{capture.num_sensors}")
        return frames, []
    timings: list = []
    return extract_sequence(capture, sequence, _extract_options(args, capture), timings), timings


def _extract(args) -> int:
    from .capture import open_capture, save_markers

    capture = open_capture(args.capture)
    frames, timings = _load_or_extract(args, capture, args.sequence)
    save_markers(args.output, frames, capture.names, capture.fps(args.sequence))
    counts = np.array([[len(o) for o in f] for f in frames]).reshape(len(frames), -1)
    per_sensor = ", ".join(f"{n} {c:.1f}" for n, c in zip(capture.names, counts.mean(axis=0))) if len(frames) else ""
    timing = f"; extraction {1000 * np.median(timings):.2f} ms median per sensor frame" if timings else ""
    print(f"wrote {args.output}: {len(frames)} frames; markers per frame: {per_sensor}{timing}")
    return 0


def _fuse_capture(args, capture, calibration):
    from .fuse import FusionOptions, fuse_frame

    frames, timings = _load_or_extract(args, capture, args.sequence)
    options = FusionOptions(radius=args.radius, min_sensors=args.min_sensors, floor_clip=args.floor_clip)
    fps = capture.fps(args.sequence)
    fused, fuse_times = [], []
    for i, frame in enumerate(frames):
        start = time.perf_counter()
        fused.append(fuse_frame(frame, calibration, options, i / fps))
        fuse_times.append(time.perf_counter() - start)
    return frames, fused, timings, fuse_times


def _check_calibration(calibration, capture):
    if calibration.num_sensors != capture.num_sensors:
        raise SensorDataError("calib", f"calibration has {calibration.num_sensors} sensors, capture {capture.num_sensors}")
    for k, (a, b) in enumerate(zip(calibration.intrinsics, capture.intrinsics)):
        if a.shape != b.shape:
            raise SensorDataError(f"calib: sensors[{k}].intrinsics", f"image size {a.shape} differs from the capture's {b.shape}")


def _fuse(args) -> int:
    from ..io import write_take
    from .calibrate import SensorCalibration
    from .capture import open_capture
    from .fuse import fused_take

    capture = open_capture(args.capture)
    calibration = SensorCalibration.load(args.calib)
    _check_calibration(calibration, capture)
    _, fused, timings, fuse_times = _fuse_capture(args, capture, calibration)
    take, confidence, spread = fused_take(fused, capture.fps(args.sequence), str(capture.path))
    out = Path(args.output)
    options = {}
    if out.suffix.lower() == ".c3d":
        options["residuals"] = np.where(np.isnan(spread), -1.0, np.maximum(spread * 1000.0, 1e-3))
    write_take(out, take, **options)
    side = out.with_suffix(".fusion.npz")
    np.savez_compressed(side, confidence=confidence, spread=spread,
                        sensors=np.rint(confidence * calibration.num_sensors), fps=take.fps)
    per_frame = np.array([len(f) for f in fused])
    print(f"wrote {out} ({take.num_frames} frames, {per_frame.mean():.1f} points per frame, up to {take.num_points}) "
          f"and {side.name} (per-point confidence)"
          + (f"; extraction {1000 * np.median(timings):.2f} ms per sensor frame" if timings else "")
          + f", fusion {1000 * np.median(fuse_times):.2f} ms per frame")
    return 0


def _evaluate(args) -> int:
    from .calibrate import SensorCalibration
    from .capture import open_capture
    from .evaluate import calibration_errors, extraction_errors, load_truth, marker_errors, truth_poses

    capture = open_capture(args.capture)
    truth = load_truth(capture.path)
    calibration = SensorCalibration.load(args.calib)
    _check_calibration(calibration, capture)
    frames, fused, timings, fuse_times = _fuse_capture(args, capture, calibration)
    seq = args.sequence
    seen = (truth[f"{seq}_peak"] >= args.threshold).any(axis=1)
    # Without a Γ the calibrated world is the reference camera's: the truth is moved there.
    _, calib_from_truth, _ = truth_poses(calibration, truth["world_from_sensor"])
    points = calib_from_truth.apply(truth[f"{seq}_points"].reshape(-1, 3)).reshape(truth[f"{seq}_points"].shape)
    ghost_points = calib_from_truth.apply(truth[f"{seq}_ghost_points"].reshape(-1, 3))
    report = {
        "calibration": calibration_errors(calibration, truth["world_from_sensor"]),
        "extraction": extraction_errors(frames, truth, seq, args.threshold),
        "fused": marker_errors([f.points for f in fused], points, seen, truth[f"{seq}_ghost_frame"],
                               ghost_points, [f.sensors for f in fused]),
        "times_ms": {"extract_per_sensor_frame_median": 1000 * float(np.median(timings)) if timings else None,
                     "fuse_per_frame_median": 1000 * float(np.median(fuse_times))},
    }
    cal, fus = report["calibration"], report["fused"]
    print(f"calibration: rotation {cal['rotation_deg_mean']:.3f} deg mean ({cal['rotation_deg_max']:.3f} max), "
          f"translation {cal['translation_mm_mean']:.1f} mm mean ({cal['translation_mm_max']:.1f} max); between sensors "
          f"{max(v['rotation_deg'] for v in cal['pairs'].values()):.3f} deg, "
          f"{max(v['translation_mm'] for v in cal['pairs'].values()):.1f} mm max; "
          + (f"gravity tilt {cal['gravity_tilt_deg']:.3f} deg" if cal["gravity_tilt_deg"] is not None
             else "no gravity (relative to the reference sensor)"))
    print(f"fused: recall {100 * fus['recall_all']:.1f} % of all markers, {100 * fus['recall_seen']:.1f} % of seen; "
          f"precision {100 * fus['precision']:.1f} % (ghosts {100 * fus['ghost_share']:.1f} %, duplicates "
          f"{100 * fus['duplicate_share']:.1f} %); error median {fus['error_mm'].get('median', float('nan')):.1f} mm, "
          f"p95 {fus['error_mm'].get('p95', float('nan')):.1f} mm")
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable(report), indent=1) + "\n")
    return 0


def _host_port(text: str, field: str) -> tuple[str, int]:
    host, _, port = (text or "").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SensorDataError(field, f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _stream(args, field: str = "to") -> int:
    from .calibrate import SensorCalibration
    from .capture import open_capture
    from .fuse import FusionOptions
    from .source import send_capture

    host, port = _host_port(args.to, field)
    capture = open_capture(args.capture)
    calibration = SensorCalibration.load(args.calib)
    _check_calibration(calibration, capture)
    options = FusionOptions(radius=args.radius, min_sensors=args.min_sensors, floor_clip=args.floor_clip)
    print(f"streaming {capture.path} ({args.sequence}) as NoiseTail UDP to {host}:{port} ...", file=sys.stderr)
    stats = send_capture(capture, calibration, host, int(port), args.sequence, args.rate, args.loop, args.frames,
                         options, _extract_options(args, capture))
    print(f"sent {stats['sent']} frames at {stats['achieved_hz']:.1f} Hz ({stats['late']} late), "
          f"{stats['points_per_frame']:.1f} points per frame, extraction + fusion "
          f"{stats['chain_ms_median'] or 0:.2f} ms median per frame")
    return 0


def _run(args) -> int:
    """``sensors run``: a capture -> fused clouds, to a take file (``fuse``) or to a live
    receiver (``stream``)."""
    if args.output:
        for flag, value in (("--rate", args.rate), ("--frames", args.frames), ("--loop", args.loop or None)):
            if value is not None:
                raise SensorDataError(flag.lstrip("-"), f"{flag} goes with --stream, not with -o")
        return _fuse(args)
    args.to = args.stream
    return _stream(args, "stream")


def _add_stream_arguments(parser) -> None:
    parser.add_argument("--rate", type=float, default=None, help="frames per second (default: the capture's)")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")


def _add_extract_arguments(parser) -> None:
    parser.add_argument("--threshold", type=float, default=16000.0, help="IR threshold for marker pixels (counts)")
    parser.add_argument("--ring", choices=("inner", "outer", "both"), default="both",
                        help="contour pixels that sample the depth (default both)")
    parser.add_argument("--position", choices=("ray", "mean"), default="ray",
                        help="marker from the sub-pixel centre's ray (default) or the mean of the samples (paper)")


def _add_fuse_arguments(parser) -> None:
    parser.add_argument("--calib", required=True, help="calibration JSON from 'sensors calibrate'")
    parser.add_argument("--markers", default=None, help="reuse markers from 'sensors extract' instead of extracting")
    parser.add_argument("--sequence", default="take", help="sequence to fuse (default take)")
    parser.add_argument("--radius", type=float, default=0.01, help="clustering radius in metres (default 0.01)")
    parser.add_argument("--min-sensors", type=int, default=1, help="drop points seen by fewer sensors")
    parser.add_argument("--floor-clip", type=float, default=None,
                        help="drop points below this height in metres (floor reflections), e.g. -0.005")
    _add_extract_arguments(parser)


def add_sensors_parser(commands) -> None:
    group = commands.add_parser("sensors", help="ToF depth-sensor rig: simulate, calibrate, extract, fuse")
    group.set_defaults(group=group)
    sub = group.add_subparsers(dest="sensors_command", metavar="ACTION")

    sim = sub.add_parser("simulate", help="render a simulated K-sensor capture (frames, truth, wand, floor Γ)")
    sim.add_argument("--sensors", type=int, default=3, help="number of sensors K (default 3)")
    sim.add_argument("--wand", action="store_true", help="also record the calibration wand and the floor Γ")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--seconds", type=float, default=3.0, help="length of the take (default 3 s)")
    sim.add_argument("--fps", type=float, default=30.0)
    sim.add_argument("--wand-seconds", type=float, default=20.0, help="length of the wand capture (10 fps)")
    sim.add_argument("--mode", default="nfov_unbinned", help="nfov_unbinned (640x576) or nfov_binned (320x288)")
    sim.add_argument("--motion", default="walk", help="'walk' or an AMASS-style .npz (poses, trans[, betas, fps]): a "
                     "solved take, a clip from 'python -m training.data prepare'")
    sim.add_argument("--ghost-rate", type=float, default=0.5, help="multipath ghosts per sensor and frame")
    sim.add_argument("--no-ghosts", action="store_true")
    sim.add_argument("--overwrite", action="store_true")
    sim.add_argument("--quiet", action="store_true")
    sim.add_argument("--preview", default=None, help="PNG of the take's first frame (IR | depth per sensor)")
    sim.add_argument("-o", "--output", required=True, help="capture folder to write")
    sim.set_defaults(run=_simulate)

    cal = sub.add_parser("calibrate", help="extrinsics from the wand (bundle adjustment) and gravity from the Γ")
    cal.add_argument("capture", help="capture folder")
    cal.add_argument("-o", "--output", required=True, help="calibration JSON to write")
    cal.add_argument("--json", "--report", dest="json", default=None, metavar="REPORT.json",
                     help="also write the report as JSON: per sensor its residuals (reprojection, depth, 3D) and, "
                          "for a simulated capture, its rotation (deg) and translation (mm) error against the truth")
    cal.add_argument("--no-floor", action="store_true", help="ignore the floor Γ (world = the reference camera)")
    cal.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    _add_extract_arguments(cal)
    cal.set_defaults(run=_calibrate)

    ext = sub.add_parser("extract", help="markers per sensor and frame (camera frame) to an .npz")
    ext.add_argument("capture", help="capture folder")
    ext.add_argument("--sequence", default="take")
    ext.add_argument("-o", "--output", required=True, help="markers .npz to write")
    _add_extract_arguments(ext)
    ext.set_defaults(run=_extract)

    run = sub.add_parser("run", help="a capture -> fused clouds: a take file (-o take.c3d) or the live stream "
                                     "(--stream HOST:PORT, NTLC over UDP to 'stream ... --source noisetail')")
    run.add_argument("capture", help="capture folder")
    target = run.add_mutually_exclusive_group(required=True)
    target.add_argument("-o", "--output", default=None, help="take to write (.c3d, .trc, .csv, .npz) and "
                                                             "TAKE.fusion.npz beside it (per-point confidence)")
    target.add_argument("--stream", default=None, metavar="HOST:PORT", help="send the clouds to a receiver")
    _add_stream_arguments(run)
    _add_fuse_arguments(run)
    run.set_defaults(run=_run)

    fuse = sub.add_parser("fuse", help="= run -o: fuse all sensors' markers into one cloud per frame and write a take")
    fuse.add_argument("capture", help="capture folder")
    fuse.add_argument("-o", "--output", required=True, help="take to write (.c3d, .trc, .csv, .npz)")
    _add_fuse_arguments(fuse)
    fuse.set_defaults(run=_fuse)

    stream = sub.add_parser("stream", help="= run --stream: run the live chain on a capture and send the clouds to "
                                           "a NoiseTail receiver (NTLC over UDP; 'stream' commands with source noisetail)")
    stream.add_argument("capture", help="capture folder")
    stream.add_argument("--to", default="127.0.0.1:9763", help="receiver HOST:PORT (default 127.0.0.1:9763)")
    _add_stream_arguments(stream)
    _add_fuse_arguments(stream)
    stream.set_defaults(run=_stream)

    ev = sub.add_parser("evaluate", help="score calibration, extraction and fusion against a simulation's truth")
    ev.add_argument("capture", help="simulated capture folder (with truth.npz)")
    ev.add_argument("--json", default=None, help="write the full report as JSON")
    _add_fuse_arguments(ev)
    ev.set_defaults(run=_evaluate)
