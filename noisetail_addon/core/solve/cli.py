"""The solve's command line: ``python -m noisetail_addon solve ...`` (see core.pipeline)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .inputs import open_landmark_model, resolve_body
from .report import format_report, write_preview
from .result import SolveError, SolveOptions


class Progress:
    """tqdm when installed, else one refreshed stderr line."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.last = 0.0
        self.started = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if self.quiet:
            return
        if self.bar is None:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit="frame", desc="solving", file=sys.stderr)
            except ImportError:
                self.bar = False
        if self.bar:
            self.bar.update(done - self.bar.n)
            return
        now = time.perf_counter()
        if now - self.last > 0.5 or done == total:
            self.last = now
            rate = done / max(now - self.started, 1e-9)
            print(f"\rsolving {done}/{total} frames ({rate:.0f} frames/s)", end="" if done < total else "\n",
                  file=sys.stderr, flush=True)

    def close(self):
        if self.bar:
            self.bar.close()


def add_solve_parser(subcommands):
    """Register ``solve`` on the CLI's subparsers (``args.run(args)`` runs it)."""
    p = subcommands.add_parser("solve", help="solve a recording onto the body (landmarks -> noise-aware fit)")
    p.add_argument("input", help="recording (.c3d/.trc/.csv/.npz)")
    p.add_argument("-o", "--output", default=None, help="result .npz (default: INPUT stem + _solved.npz)")
    p.add_argument("--blend", default=None, help="also write a .blend (needs Blender's bpy: the 'blender' extra)")
    p.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    p.add_argument("--labeled", action="store_true", help="use the take's own labeled markers (no network)")
    p.add_argument("--body", default=None, help="body file or shipped name (default: anny24)")
    p.add_argument("--layout", default=None, help="layout JSON or shipped name (default: the model's, else cmu41)")
    p.add_argument("--frames", default=None, help="frame range start:stop of the take")
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.add_argument("--bvh", default=None, help="also write the solved skeleton as BVH")
    p.add_argument("--amass", default=None, help="also write an AMASS-convention .npz (Z up, solved frames only)")
    p.add_argument("--preview", default=None, help="PNG of a few solved frames (mesh + landmarks)")
    p.add_argument("--method", default="noise_aware", choices=("noise_aware", "plain", "barron"))
    p.add_argument("--use", default="both", choices=("both", "markers", "joints"))
    p.add_argument("--prior", default=None, help="pose prior: .npz, a shipped name ('pose_gmm', 'rvposer': the VAE) "
                   "or 'isotropic' (default: pose_gmm)")
    p.add_argument("--window", type=int, default=1, help="frames sharing one sigma per landmark")
    p.add_argument("--smooth", type=float, default=0.0, help="temporal smoothness weight (0: off)")
    add_stage_arguments(p)
    p.add_argument("--save-layout", default=None,
                   help="where to write the subject's calibrated layout (default: OUT stem + _layout.json; "
                        "reuse it for the next take of the same subject with --layout)")
    p.add_argument("--labeled-out", default=None, help="also write the take with the solved labels, gaps filled "
                   "from the body and flagged (.c3d, .trc or .csv)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(run=run_solve_command)
    return p


def add_stage_arguments(p) -> None:
    """The flags that switch the tracking solve's stages off (solve and evaluate-real share them)."""
    p.add_argument("--no-track", action="store_true",
                   help="fit the network's landmarks frame by frame (no labeling of the raw points)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="keep the layout as given (no subject calibration after the first labeling)")
    p.add_argument("--network-joints", action="store_true",
                   help="also fit the network's joint landmarks (holds limbs whose markers stay hidden; runs the "
                        "network on every frame)")


def stage_options(args) -> dict:
    return {"track": not getattr(args, "no_track", False), "calibrate": not getattr(args, "no_calibrate", False),
            "network_joints": bool(getattr(args, "network_joints", False))}



def command_model(args):
    """(the landmark model ``--model`` names, or None with ``--labeled``; True where it could not
    be opened, the reason printed)."""
    if args.labeled:
        return None, False
    try:
        return open_landmark_model(args.model), False
    except SolveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None, True


def run_solve_command(args) -> int:
    from ..io import read_take
    from ..pipeline import solve_take

    model, failed = command_model(args)
    if failed:
        return 2
    take = read_take(args.input)
    options = SolveOptions(method=args.method, use=args.use, prior=args.prior, window=args.window,
                           smooth_weight=args.smooth, interruptible=True, **stage_options(args))
    progress = Progress(args.quiet)
    try:
        result = solve_take(take, model, args.body, args.layout, args.frames, options, progress=progress)
    finally:
        progress.close()
    output = Path(args.output) if args.output else Path(args.input).with_name(Path(args.input).stem + "_solved.npz")
    result.save(output)
    print(format_report(result.report))
    print(f"wrote {output}")
    if result.calibrated_layout is not None:
        layout_path = Path(args.save_layout) if args.save_layout else output.with_name(output.stem + "_layout.json")
        result.calibrated_layout.save(layout_path)
        print(f"wrote {layout_path} (this subject's marker placement: pass it with --layout for their next take)")
    if args.labeled_out:
        from ..io.labeled import write_labeled_take
        written = write_labeled_take(args.labeled_out, result)
        print("wrote " + ", ".join(str(w) for w in written) + " (solved labels; gap-filled samples flagged)")
    if args.json:
        Path(args.json).write_text(json.dumps(result.report, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.amass:
        from ..export_amass import write_amass_npz
        write_amass_npz(args.amass, result, resolve_body(args.body if args.body else (result.body_path or None)))
        print(f"wrote {args.amass}")
    if args.bvh:
        from ..export_bvh import write_bvh
        write_bvh(args.bvh, result, body=args.body)
        print(f"wrote {args.bvh}")
    if args.preview:
        frames = write_preview(result, args.preview, body=args.body)
        print(f"wrote {args.preview} (frames {', '.join(str(int(result.frames[f])) for f in frames)})")
    # ``--blend`` is written by the command line's own solve wrapper (noisetail_addon.cli): core
    # never imports the Blender layer. It finds what it needs here.
    args.solved = (result, take)
    return 130 if result.report.get("interrupted") else 0
