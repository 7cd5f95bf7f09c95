"""Command line: ``python -m noisetail_addon <command> ...`` (bpy-free; sits on ``core``)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__

PREVIEW_SHAPE_SIGMA = 2.0  # the two extra shapes in `body preview`: beta_0 = +-2 standard deviations


def _body_info(args) -> int:
    from .core.body import load_body

    body = load_body(args.path)
    joints = body.rest_joints()[0]
    print(f"body        {body.name}  ({body.source_path})")
    print(f"joints      {body.num_joints}: {', '.join(body.joint_names)}")
    print(f"vertices    {body.num_vertices}")
    print(f"faces       {body.faces.shape[0]}")
    print(f"shape dims  {body.num_betas}")
    print(f"pose dirs   {'yes' if body.posedirs is not None else 'no'}")
    print(f"height      {body.height():.3f} m at zero shape")
    print(f"pelvis      {np.round(joints[0], 3).tolist()} m (rest, zero shape)")
    if body.notice:
        print(f"notice      {body.notice}")
    return 0


def _body_preview(args) -> int:
    from .core.body import load_body
    from .core.layouts import LayoutLandmarks, load_layout
    from .core.preview import MARKER_COLOUR, Panel, render_panels, write_png

    body = load_body(args.path)
    layout = load_layout(args.layout, body) if args.layout else None
    shapes = [np.zeros(body.num_betas)]
    for sign in (+1, -1):
        beta = np.zeros(body.num_betas)
        beta[0] = sign * PREVIEW_SHAPE_SIGMA
        shapes.append(beta)
    panels = []
    for i, beta in enumerate(shapes):
        out = body.forward(beta, vertex_ids="all")
        bones = (out.joints[0, body.parents[1:]], out.joints[0, 1:])
        points = [(out.joints[0], (20, 20, 20))]
        if layout is not None:
            points.append((LayoutLandmarks(body, layout).compute(beta).markers[0], MARKER_COLOUR))
        views = ("front", "back", "side") if i == 0 else ("front",)
        for view in views:
            panels.append(Panel(out.vertices[0], body.faces, [bones], points, view=view))
    write_png(args.output, render_panels(panels, panel_size=args.size))
    print(f"wrote {args.output}: zero shape (front, back, side), beta_0 = +{PREVIEW_SHAPE_SIGMA:g}, "
          f"-{PREVIEW_SHAPE_SIGMA:g} (front); markers: {layout.name if layout else 'none'}")
    return 0


def _layout_check(args) -> int:
    from .core.body import load_body
    from .core.layouts import load_layout

    body = load_body(args.body)
    layout = load_layout(args.layout, body)
    print(f"layout {layout.name}: {layout.num_markers} markers, {len(layout.joints)} joints, "
          f"body {layout.body}; fits body '{body.name}' ({body.num_vertices} vertices)")
    return 0


def _layout_place(args) -> int:
    from .core.body import load_body
    from .core.layouts.sites import place_layout

    body = load_body(args.body)
    layout = place_layout(body, args.set)
    if args.name:
        layout.name = args.name
    layout.save(args.output)
    print(f"wrote {args.output}: {layout.num_markers} '{args.set}' markers placed by anatomical rule on "
          f"body '{body.name}' ({body.num_vertices} vertices); refine with `layout calibrate` on a labeled take")
    return 0


def _layout_calibrate(args) -> int:
    from .core.body import load_body
    from .core.io import read_take
    from .core.layouts import load_layout
    from .core.layouts.calibrate import CalibrationOptions, calibrate_layout

    body = load_body(args.body)
    layout = load_layout(args.layout, body)
    take = read_take(args.take)
    options = CalibrationOptions(rounds=args.rounds, frame_step=args.frame_step, frame_offset=args.frame_offset)
    started = time.perf_counter()
    result = calibrate_layout(body, layout, take, options, progress=not args.quiet)
    result.layout.save(args.output)
    print(result.table())
    print(f"wrote {args.output} in {time.perf_counter() - started:.1f} s")
    if args.report:
        Path(args.report).write_text(json.dumps(result.report(), indent=1) + "\n")
        print(f"wrote {args.report}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m noisetail_addon",
                                     description="NoiseTail: solve raw optical mocap onto an SMPL armature.")
    parser.add_argument("--version", action="version", version=f"NoiseTail {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    body_group = commands.add_parser("body", help="inspect body models")
    body_group.set_defaults(group=body_group)
    body = body_group.add_subparsers(dest="body_command", metavar="ACTION")
    info = body.add_parser("info", help="joint/vertex counts, shape dims, height")
    info.add_argument("path", help="body file (.npz/.pkl) or shipped body name")
    info.set_defaults(run=_body_info)
    preview = body.add_parser("preview", help="PNG of the body at zero pose and two shapes")
    preview.add_argument("path", help="body file (.npz/.pkl) or shipped body name")
    preview.add_argument("-o", "--output", required=True, help="output PNG")
    preview.add_argument("--layout", default="cmu41", help="layout whose markers to draw ('' for none)")
    preview.add_argument("--size", type=int, default=420, help="panel size in pixels")
    preview.set_defaults(run=_body_preview)

    layout_group = commands.add_parser("layout", help="marker layouts")
    layout_group.set_defaults(group=layout_group)
    layout = layout_group.add_subparsers(dest="layout_command", metavar="ACTION")
    check = layout.add_parser("check", help="validate a layout against a body")
    check.add_argument("layout", help="layout JSON or shipped name")
    check.add_argument("--body", default=None, help="body file (default: the free body)")
    check.set_defaults(run=_layout_check)
    place = layout.add_parser("place", help="place a marker set on any body by anatomical rule")
    place.add_argument("--set", default="cmu41", help="marker set: cmu41 or superset")
    place.add_argument("--body", default=None, help="body file (default: the free body)")
    place.add_argument("--name", default="", help="layout name (default: the set's name)")
    place.add_argument("-o", "--output", required=True, help="layout JSON to write")
    place.set_defaults(run=_layout_place)
    calibrate = layout.add_parser("calibrate", help="fit marker placements to a labeled take (MoSh-style)")
    calibrate.add_argument("take", help="labeled recording (.c3d/.trc/.csv/.npz)")
    calibrate.add_argument("--layout", default="cmu41", help="starting layout (JSON or shipped name)")
    calibrate.add_argument("--body", default=None, help="body file (default: the free body)")
    calibrate.add_argument("-o", "--output", required=True, help="calibrated layout JSON")
    calibrate.add_argument("--report", default=None, help="JSON report of per-marker residuals")
    calibrate.add_argument("--rounds", type=int, default=6, help="placement/pose alternation rounds (0: only fit and report)")
    calibrate.add_argument("--frame-step", type=int, default=4, help="use every n-th frame")
    calibrate.add_argument("--frame-offset", type=int, default=0,
                           help="first sampled frame; with --rounds 0, evaluates a layout on frames it was not calibrated on")
    calibrate.add_argument("--quiet", action="store_true", help="no progress output")
    calibrate.set_defaults(run=_layout_calibrate)

    # The main job and its companions live beside the code they drive.
    from .core.bench import add_bench_parser
    from .core.evaluate_real import add_evaluate_real_parser
    from .core.pipeline import add_solve_parser

    add_solve_parser(commands).set_defaults(run=_solve)
    add_evaluate_real_parser(commands)
    add_bench_parser(commands)
    from .core.stream.cli import add_stream_parser

    add_stream_parser(commands)
    from .core.sensors.cli import add_sensors_parser

    add_sensors_parser(commands)
    from .core.batch import add_batch_parser

    add_batch_parser(commands)
    return parser


def _solve(args) -> int:
    """``solve``: the core command, then ``--blend`` through the Blender layer (when bpy is here)."""
    from .core.pipeline import run_solve_command

    status = run_solve_command(args)
    if not args.blend or getattr(args, "solved", None) is None:
        return status
    result, take = args.solved
    try:
        from .blender import headless
    except ImportError as exc:
        print(f"note: Blender output is not available here ({exc}); install the 'blender' extra "
              f"(pip install -e \".[blender]\") or import the .npz result in Blender with the NoiseTail add-on. "
              f"{args.blend} was not written.", file=sys.stderr)
        return status
    headless.write_blend(result, args.blend, take=take, body=args.body, layout_name=result.layout_name,
                         report=result.report)
    print(f"wrote {args.blend}")
    return status


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    run = getattr(args, "run", None)
    if run is None:
        # A command group without its action (`body`, `layout`) or nothing at all: show its help.
        getattr(args, "group", parser).print_help(sys.stderr)
        return 2
    try:
        return run(args)
    except (ValueError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
