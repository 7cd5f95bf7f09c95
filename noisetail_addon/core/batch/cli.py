"""``python -m noisetail_addon batch TAKES... -o OUT`` (hook: ``add_batch_parser(subcommands)``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _solve_option(text: str) -> tuple[str, object]:
    """--option NAME=VALUE: a ``SolveOptions`` field by name; VALUE is JSON (1, 0.5, true, "x")."""
    import argparse
    from dataclasses import fields

    from ..pipeline import SolveOptions

    name, sep, value = text.partition("=")
    known = {f.name for f in fields(SolveOptions)}
    if not sep or name not in known:
        raise argparse.ArgumentTypeError(f"--option takes NAME=VALUE with NAME a solve option "
                                          f"({', '.join(sorted(known))}), got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def add_batch_parser(subcommands):
    p = subcommands.add_parser("batch", help="solve a session's takes on Dask, subject by subject (manifest, "
                               "resume, retries, morning report)")
    p.add_argument("takes", nargs="+", help="folders (a sub-folder per subject), globs, take files or session.json")
    p.add_argument("-o", "--out", required=True, help="output folder: takes/, calibrations/, manifest.jsonl, report.html")
    p.add_argument("--scheduler", default=None, help="an existing Dask scheduler (tcp://HOST:8786); default: a "
                   "LocalCluster on this machine")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--cluster", default=None, choices=("slurm", "pbs"), help="workers from Slurm / PBS jobs "
                   "(dask-jobqueue)")
    p.add_argument("--cluster-config", default=None, help="dask-jobqueue YAML (example: "
                   "noisetail_addon/core/batch/jobqueue_example.yaml)")
    p.add_argument("--jobs", type=int, default=1, help="batch jobs to ask for with --cluster")
    p.add_argument("--retries", type=int, default=2, help="attempts after the first for a take whose worker "
                   "died or failed for a reason other than its input (default 2)")
    p.add_argument("--blend", action="store_true", help="also write a .blend per take, at the end, in a "
                   "Blender-module process (needs the 'blender' extra)")
    p.add_argument("--retarget", default=None, metavar="RIG", help="also bake every take onto this rig (.blend, "
                   ".fbx or .bvh) in its .blend (implies --blend; see blender_cli retarget)")
    p.add_argument("--retarget-preset", default=None, help="the rig's joint -> bone preset (rigify, mixamo, ...; "
                   "default: found from its bone names)")
    p.add_argument("--layout", default=None, help="starting layout for every subject (default: the model's)")
    p.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    p.add_argument("--body", default=None, help="body file or shipped name (default: anny24)")
    p.add_argument("--frames", default=None, help="frames START:STOP of every take (a session file can set its own)")
    p.add_argument("--labeled", action="store_true", help="solve labeled takes from their own markers (no network, "
                   "no calibration)")
    p.add_argument("--subject", default=None, help="the subject of takes that name none (no session entry, "
                   "label prefix or subject folder); default: each such take is its own subject")
    p.add_argument("--calibrate-on", default="first", choices=("first", "best"),
                   help="a subject's calibration take: its range-of-motion or first take, or the best-calibrating "
                   "of its first takes")
    p.add_argument("--recalibrate", action="store_true", help="calibrate again even where OUT holds a calibration")
    p.add_argument("--no-calibrate", action="store_true", help="no subject calibration (the layout as given)")
    p.add_argument("--no-preview", action="store_true", help="no preview PNG per take")
    p.add_argument("--option", type=_solve_option, action="append", default=[], metavar="NAME=VALUE",
                   help="a solve option by name (e.g. calibration_passes=1), for every take")
    p.add_argument("--json", default=None, help="write the batch summary as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(run=run_batch_command)
    return p


def run_batch_command(args) -> int:
    from .runner import BatchConfig, run_batch
    from .session import SessionError

    config = BatchConfig(takes=args.takes, out=Path(args.out), scheduler=args.scheduler, workers=args.workers,
                         cluster=args.cluster, cluster_config=args.cluster_config, jobs=args.jobs,
                         retries=args.retries, blend=args.blend, retarget=args.retarget,
                         retarget_preset=args.retarget_preset, layout=args.layout, model=args.model,
                         body=args.body, frames=args.frames, labeled=args.labeled, subject=args.subject,
                         calibrate=not args.no_calibrate, calibrate_on=args.calibrate_on,
                         recalibrate=args.recalibrate, solve_options=dict(args.option),
                         preview=not args.no_preview, quiet=args.quiet)
    try:
        summary = run_batch(config)
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in summary["notes"]:
        print(f"note: {note}", file=sys.stderr)
    failed = [r for r in summary["rows"] if r.get("status") != "done"]
    print(f"{summary['takes']} takes of {summary['subjects']} subjects: {summary['solved']} solved now, "
          f"{summary['skipped']} done before, {len(failed)} failed, {summary['retried']} retried; "
          f"{summary['wall_s']:.1f} s. Report: {summary['reports']['html']}")
    if args.json:
        Path(args.json).write_text(json.dumps({k: v for k, v in summary.items()}, indent=1, default=str) + "\n")
    return 1 if failed else 0
