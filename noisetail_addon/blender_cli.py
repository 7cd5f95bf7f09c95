"""Solve takes into .blend files without the UI: one take or a folder of takes (batch).

Entry points (all run this module's ``main``):
- ``blender -b --factory-startup --python-exit-code 1 -P scripts/blender_solve.py -- solve TAKE --blend OUT``
- ``blender -c noisetail solve TAKE --blend OUT`` where the extension is enabled
- ``python -m noisetail_addon.blender_cli solve ...`` with the bpy module

Importing this module never loads Blender's Python module; the Blender layer is loaded when a
.blend is written. The solve runs synchronously through the same ``SolveJob`` the modal operator drives
(``bpy.app.timers`` and modal operators do not run in the bpy module).
Exit status: 0 when every take succeeded, 1 when any failed, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

TAKE_PATTERNS = ("*.c3d", "*.trc", "*.csv", "*.npz")


def _frames(text: str | None):
    if not text:
        return None
    try:
        start, _, stop = text.partition(":")
        return slice(int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames takes START:STOP take frame indices, got {text!r}") from None


def _add_solve_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--body", default=None, help="body file (default: the free body anny24)")
    parser.add_argument("--layout", default=None, help="marker layout (shipped name or JSON; default: the model's, else CMU-41)")
    parser.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    parser.add_argument("--frames", type=_frames, default=None, help="take frames START:STOP (default: all)")
    parser.add_argument("--units", default=None, help="override the recording's units (mm/cm/m)")
    parser.add_argument("--up-axis", default=None, help="override the recording's up axis (y/z)")
    parser.add_argument("--fps", type=float, default=None, help="frame rate for CSV takes")
    parser.add_argument("--labeled", action="store_true",
                        help="solve labeled takes from their own markers (no landmark model)")
    parser.add_argument("--method", default="noise_aware", choices=("noise_aware", "plain", "barron"),
                        help="fitting method (default: noise_aware)")
    parser.add_argument("--smooth", type=float, default=0.0, help="temporal smoothness weight (0: off)")
    parser.add_argument("--no-shape", action="store_true", help="do not fit the body shape (mean shape)")
    from .core.pipeline import add_stage_arguments
    add_stage_arguments(parser)
    parser.add_argument("--compress", action="store_true", help="write compressed .blend files")
    parser.add_argument("--synthetic-motion", action="store_true",
                        help="testing aid: bake a synthetic random-walk motion instead of solving")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="noisetail", description="Solve mocap takes into .blend files.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    solve = commands.add_parser("solve", help="solve one take into a .blend")
    solve.add_argument("take", help="recording (.c3d/.trc/.csv/.npz)")
    solve.add_argument("--blend", required=True, help="output .blend")
    solve.add_argument("--npz", default=None, help="also write the AMASS-style .npz here")
    solve.add_argument("--report", default=None, help="JSON report")
    _add_solve_options(solve)
    batch = commands.add_parser("batch", help="solve every take in a folder (one report)")
    batch.add_argument("folder", help="folder of recordings")
    batch.add_argument("--out", required=True, help="output folder (one .blend per take)")
    batch.add_argument("--npz", action="store_true", help="also write an AMASS-style .npz per take")
    batch.add_argument("--report", default=None, help="JSON report (default: OUT/noisetail_batch.json)")
    batch.add_argument("--recursive", action="store_true", help="look in sub-folders too")
    _add_solve_options(batch)
    preview = commands.add_parser("preview", help="render a frame of a .blend (or a synthetic scene) to PNG")
    preview.add_argument("blend", nargs="?", default=None, help=".blend to render (default: a synthetic solve)")
    preview.add_argument("-o", "--output", required=True, help="output PNG")
    preview.add_argument("--frame", type=int, default=None, help="scene frame (default: the current one)")
    preview.add_argument("--size", default="960x720", help="WIDTHxHEIGHT in pixels")
    retarget = commands.add_parser("retarget", help="bake a solve onto your own rig (every take of a .blend)")
    retarget.add_argument("result", help="the solve: its .blend or its result .npz")
    retarget.add_argument("--target", required=True, help="the rig: .blend, .fbx or .bvh")
    retarget.add_argument("--preset", default=None,
                          help="bone mapping: a shipped preset (rigify, rigify_metarig, mixamo, unreal, smpl) "
                               "or a JSON file (default: found from the rig's bone names)")
    retarget.add_argument("--rig", default=None, help="which armature of the target file (default: the one that maps)")
    retarget.add_argument("--target-scale", type=float, default=1.0,
                          help="scale the imported rig (e.g. 0.01 for a BVH in centimetres)")
    retarget.add_argument("--no-contacts", action="store_true", help="do not hold planted feet")
    retarget.add_argument("--no-match-hands-feet", action="store_true",
                          help="do not bring wrists and ankles onto the solve's (scaled by leg length) with arm and "
                               "leg IK: bones only turn as the solve's do")
    retarget.add_argument("--preview", default=None, help="also a PNG: the solve beside the rig at three frames")
    retarget.add_argument("-o", "--output", required=True, help="output .blend (the solve and the animated rig)")
    return parser


def _retarget(args) -> int:
    from .blender.retarget import retarget_files
    from .core.retarget import MappingError, RigError

    try:
        summary = retarget_files(args.result, args.target, args.output, preset=args.preset, rig_name=args.rig,
                                 target_scale=args.target_scale, contacts=not args.no_contacts,
                                 match_hands_feet=not args.no_match_hands_feet,
                                 preview=args.preview)
    except (MappingError, RigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for row in summary["takes"]:
        print(f"ok      {row['take']} -> {summary['rig']} ({summary['preset']}): action '{row['action']}', "
              f"{row['frames']} frames, {row['contact_frames']} contact frames")
    print(f"wrote {summary['out']}" + (f" and {args.preview}" if args.preview else "") + f" in {summary['seconds']:.1f} s")
    return 0


def _progress_printer(name: str, quiet: bool):
    state = {"last": -1.0}

    def progress(done: int, total: int) -> None:
        if quiet or not total:
            return
        fraction = done / total
        if fraction - state["last"] >= 0.1 or done == total:
            state["last"] = fraction
            print(f"  {name}: {done}/{total} frames", flush=True)

    return progress


def solve_one(take_path: Path, blend_path: Path, args, npz_path: Path | None = None) -> dict:
    """Read, solve, write. Never raises: failures come back as {"status": "failed", ...}."""
    from .blender.solve_job import SolveJob, SolveRequest, summarize
    from .core.body import load_body
    from .core.io import read_take

    started = time.perf_counter()
    row = {"take": str(take_path), "status": "failed"}
    try:
        overrides = {key: value for key, value in (("units", args.units), ("up_axis", args.up_axis))
                     if value is not None}
        if take_path.suffix.lower() == ".csv":  # only CSV has no frame rate of its own
            overrides["fps"] = args.fps or 120.0
        take = read_take(take_path, **overrides)
        from .core.pipeline import stage_options
        options = {"method": args.method, "smooth_weight": args.smooth, **stage_options(args)}
        if args.no_shape:
            options["betas"] = [0.0]
        request = SolveRequest(take=take, body_path=args.body, model_path=args.model, frames=args.frames,
                               layout=args.layout, options=options,
                               landmarks="LABELS" if args.labeled else "AUTO")
        job = SolveJob(request, solve=_synthetic_solve if args.synthetic_motion else None,
                       listener=_progress_printer(take_path.name, args.quiet))
        job.run()
        if job.error is not None:
            row["error"] = f"{type(job.error).__name__}: {job.error}"
            row["traceback"] = job.error_traceback
            return row
        from .blender.motion import as_solved_motion

        motion = as_solved_motion(job.result, first_frame=take.first_frame)
        body = job.body or load_body(args.body)
        summary = summarize(motion, take, job.elapsed, False)
        from .blender.headless import write_blend

        written = write_blend(motion, blend_path,
                              take=take, body=body, compress=args.compress,
                              layout_name=getattr(job.result, "layout_name", "") or Path(request.layout or "").stem,
                              report={**motion.report, "summary": summary})
        row.update(summary)
        row.update({"status": "ok", "blend": written["path"], "blend_seconds": written["seconds"]})
        calibrated = getattr(job.result, "calibrated_layout", None)
        if calibrated is not None:  # the subject's placement, for their next take (--layout)
            layout_path = Path(written["path"]).with_name(Path(written["path"]).stem + "_layout.json")
            calibrated.save(layout_path)
            row["layout"] = str(layout_path)
        if npz_path is not None:
            from .core.export_amass import write_amass_npz

            row["npz"] = str(write_amass_npz(npz_path, motion, body))
        if args.synthetic_motion:
            row["synthetic_motion"] = True
    except Exception as exc:  # noqa: BLE001 - one bad take must not stop a batch
        import traceback

        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc()
    finally:
        row["total_seconds"] = round(time.perf_counter() - started, 3)
    return row


def _synthetic_solve(request, progress, cancel):
    """Testing aid (``--synthetic-motion``): a random-walk motion over the requested frames."""
    import numpy as np

    from .blender.motion import synthetic_motion
    from .core.body import load_body

    body = load_body(request.body_path or None)
    frames = np.arange(request.take.num_frames)[request.frames or slice(None)]
    motion = synthetic_motion(body, num_frames=len(frames), fps=request.take.fps, num_landmarks=30)
    motion.frames = frames
    progress(len(frames), len(frames))
    return motion, body


def _preview(args) -> int:
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size takes WIDTHxHEIGHT, got {args.size!r}", file=sys.stderr)
        return 2
    from .blender.headless import preview

    print(f"wrote {preview(args.output, blend=args.blend, frame=args.frame, resolution=size)}")
    return 0


def _print_row(row: dict) -> None:
    if row["status"] == "ok":
        from .blender.solve_job import summary_line

        print(f"ok      {row['take']} -> {row['blend']}: {summary_line(row)}", flush=True)
    else:
        print(f"FAILED  {row['take']}: {row.get('error')}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help / bad arguments; Blender must not quit here
        return int(exc.code or 0) if exc.code in (0, None) else 2
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if args.command == "preview":
        return _preview(args)
    if args.command == "retarget":
        return _retarget(args)
    if args.command == "solve":
        row = solve_one(Path(args.take), Path(args.blend), args, Path(args.npz) if args.npz else None)
        _print_row(row)
        if args.report:
            Path(args.report).write_text(json.dumps(row, indent=1) + "\n")
        return 0 if row["status"] == "ok" else 1

    folder, out = Path(args.folder), Path(args.out)
    if not folder.is_dir():
        print(f"error: {folder} is not a folder", file=sys.stderr)
        return 2
    glob = folder.rglob if args.recursive else folder.glob
    takes = sorted({p for pattern in TAKE_PATTERNS for p in glob(pattern) if p.is_file()})
    if not takes:
        print(f"error: no recordings ({', '.join(TAKE_PATTERNS)}) in {folder}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    rows = []
    for take_path in takes:
        stem = take_path.relative_to(folder).with_suffix("").as_posix().replace("/", "__")
        row = solve_one(take_path, out / f"{stem}.blend", args, out / f"{stem}.npz" if args.npz else None)
        _print_row(row)
        rows.append(row)
    report = {
        "takes": len(rows),
        "succeeded": sum(r["status"] == "ok" for r in rows),
        "failed": sum(r["status"] != "ok" for r in rows),
        "seconds": round(time.perf_counter() - started, 3),
        "results": rows,
    }
    report_path = Path(args.report) if args.report else out / "noisetail_batch.json"
    report_path.write_text(json.dumps(report, indent=1) + "\n")
    print(f"{report['succeeded']}/{report['takes']} takes solved in {report['seconds']:.1f} s; report {report_path}")
    return 0 if report["failed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
