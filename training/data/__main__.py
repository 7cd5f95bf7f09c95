"""``python -m training.data <command>``: training-data tools.

Commands:
  prepare      retarget the shared CMU corpus (and/or AMASS files, a BVH library) onto the body,
               check every clip, write the prepared corpus, splits, report and contact sheets
  root-scale   measure a source convention's root-translation scale from foot skating

Each command is a pair (add its arguments, run it) in ``COMMANDS``; add new ones there.
"""

from __future__ import annotations

import argparse
import re
import sys
from functools import partial
from pathlib import Path

from .corpus import CLIP_ID, CorpusEntry
from .prepare import DEFAULT_FPS, ExtraClip, prepare
from .splits import DEFAULT_SEED
from . import benchset

# A CMU trial id inside a file name (AMASS's CMU subset: ``01_01_poses.npz``), so that such files
# share a split with the corpus's versions of the same take.
CMU_ID_IN_NAME = re.compile(r"(?<!\d)(\d{1,3})_(\d{1,2})(?!\d)")


def _clip_id(stem: str) -> str:
    match = CMU_ID_IN_NAME.search(stem)
    if match:
        candidate = f"{int(match.group(1)):02d}_{int(match.group(2)):02d}"
        if CLIP_ID.match(candidate):
            return candidate
    return stem


# ----------------------------------------------------------------------------- prepare
def add_prepare_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--corpus", type=Path, help="the shared CMU corpus folder (with manifest.csv)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (keep it outside the repository)")
    parser.add_argument("--fps", type=float, default=DEFAULT_FPS, help="output frame rate (default 30: keeps 30)")
    parser.add_argument("--limit", type=int, help="at most N corpus clips, taken across tags in turn")
    parser.add_argument("--inverted", choices=("keep", "exclude"), default="keep",
                        help="clips with upside-down frames (cartwheels, handstands): keep (default) or exclude")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="split seed")
    parser.add_argument("--amass", type=Path, help="a folder of AMASS-style .npz files (searched recursively)")
    parser.add_argument("--source-body", help="the AMASS subjects' SMPL-family body file (for their pelvis and leg length)")
    parser.add_argument("--bvh", type=Path, help="a folder of .bvh files (searched recursively)")
    parser.add_argument("--bvh-mapping", type=Path, help="mapping JSON for the BVH skeleton (see mappings/*.json)")
    parser.add_argument("--bvh-scale", default="auto", help="BVH units to metres ('auto': cm if the skeleton is > 10 units tall)")
    parser.add_argument("--bvh-extra", type=Path,
                        help="a folder of BVH sub-folders in several skeletons (../shared/data/bvh-extra): "
                             "each folder's mapping, units and up axis come from the folder table")
    parser.add_argument("--bvh-extra-table", type=Path, default=None,
                        help="the folder table for --bvh-extra (default training/data/bvh_extra.json)")
    parser.add_argument("--no-sheets", action="store_true", help="skip the contact-sheet PNGs")


def _amass_clip(path: Path, root: Path, source_body, body, fps):
    from .amass import read_amass

    result, meta = read_amass(path, body, source_body=source_body, fps=fps)
    stem = str(path.relative_to(root).with_suffix("")).replace("/", "__")
    # The output name keeps sub-folders apart (AMASS repeats file names across subjects).
    entry = CorpusEntry(file=f"{stem}.npz", clip=_clip_id(path.stem), subject="?", tag="amass",
                        description=f"AMASS {path.relative_to(root)} ({meta['gender']})",
                        seconds=len(result.poses) / result.fps)
    return result, entry


def _bvh_clip(path: Path, root: Path, mapping, scale, body, fps):
    from .bvh import read_bvh
    from .retarget import retarget
    from .skeleton import resample_motion

    motion = resample_motion(read_bvh(path, scale=scale if scale == "auto" else float(scale)), fps)
    stem = str(path.relative_to(root).with_suffix("")).replace("/", "__")
    entry = CorpusEntry(file=f"{stem}__{mapping.tag}.npz", clip=_clip_id(path.stem), subject="?", tag=mapping.tag,
                        description=f"BVH {path.relative_to(root)}", seconds=motion.num_frames / motion.fps)
    return retarget(motion, mapping, body), entry


def run_prepare(args: argparse.Namespace) -> int:
    if args.corpus is None and args.amass is None and args.bvh is None and args.bvh_extra is None:
        print("prepare: give --corpus, --amass, --bvh and/or --bvh-extra", file=sys.stderr)
        return 2
    extra, skipped = [], []
    if args.amass is not None:
        source_body = None
        if args.source_body:
            from noisetail_addon.core.body import load_body

            source_body = load_body(args.source_body)
        extra += [ExtraClip(str(p), "amass", partial(_amass_clip, p, args.amass, source_body), origin="amass")
                  for p in sorted(args.amass.rglob("*.npz"))]
    if args.bvh is not None:
        if args.bvh_mapping is None:
            print("prepare: --bvh needs --bvh-mapping (a JSON like training/data/mappings/*.json)", file=sys.stderr)
            return 2
        if args.bvh_scale != "auto":
            try:
                float(args.bvh_scale)
            except ValueError:
                print(f"prepare: --bvh-scale must be 'auto' or a number, not '{args.bvh_scale}'", file=sys.stderr)
                return 2
        from .retarget import Mapping

        try:
            mapping = Mapping.load(args.bvh_mapping)
        except (OSError, ValueError) as exc:  # the mapping is for every clip: no point going on
            print(f"prepare: cannot use the mapping {args.bvh_mapping}: {exc}", file=sys.stderr)
            return 2
        # One clip at a time: a file that does not parse, or whose skeleton lacks a joint the
        # mapping names, is reported (report.json "failures", report.md) and the others go on.
        extra += [ExtraClip(str(p), mapping.tag, partial(_bvh_clip, p, args.bvh, mapping, args.bvh_scale), origin="bvh")
                  for p in sorted(args.bvh.rglob("*.bvh"))]
    if args.bvh_extra is not None:
        from . import bvh_extra

        try:
            clips, skipped = bvh_extra.extra_clips(args.bvh_extra, args.bvh_extra_table or bvh_extra.TABLE)
        except (OSError, ValueError, KeyError) as exc:  # a folder without a table row, a bad mapping
            print(f"prepare: cannot use --bvh-extra {args.bvh_extra}: {exc}", file=sys.stderr)
            return 2
        extra += clips
    report = prepare(args.out, corpus_dir=args.corpus, fps=args.fps, limit=args.limit,
                     exclude_inverted=args.inverted == "exclude", seed=args.seed, extra_clips=extra,
                     sheets=not args.no_sheets, skipped=skipped)
    tot = report["totals"]
    not_prepared = f", {tot['failed_to_read']} not prepared (unreadable or unmapped)" if tot["failed_to_read"] else ""
    print(f"{tot['passed']}/{tot['files']} clips passed{not_prepared}, {tot['usable_minutes']:.1f} usable minutes; "
          f"report: {args.out / 'report.md'}")
    return 0


# ----------------------------------------------------------------------------- root-scale
def add_root_scale_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--corpus", type=Path, required=True)
    parser.add_argument("--tag", required=True, help="source convention (mappings/<tag>.json)")
    parser.add_argument("--limit", type=int, default=12, help="at most N travelling clips")


def run_root_scale(args: argparse.Namespace) -> int:
    from noisetail_addon.core.body import load_body

    from .corpus import read_manifest
    from .retarget import Mapping
    from .root_scale import MIN_TRAVEL, estimate_root_scale, hip_travel
    from .skeleton import load_corpus_clip

    mapping = Mapping.load(args.tag)
    motions = [load_corpus_clip(args.corpus / e.file) for e in read_manifest(args.corpus) if e.tag == args.tag]
    motions = [m for m in motions if hip_travel(m) >= MIN_TRAVEL][:args.limit]
    median, scales = estimate_root_scale(motions, mapping, load_body())
    print(f"{args.tag}: root-translation scale minimising foot skate: median {median:.3f} over "
          f"{len(scales)} clips (range {min(scales):.3f}-{max(scales):.3f}); "
          f"mapping has {mapping.root_motion_scale:.3f}")
    return 0


COMMANDS = {
    "prepare": (add_prepare_arguments, run_prepare, "retarget, check and split a motion corpus"),
    "root-scale": (add_root_scale_arguments, run_root_scale, "measure a tag's root-translation scale"),
    "benchset": (benchset.add_arguments, benchset.run, "fixed, seeded benchmark set of corrupted clouds"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, _, help_text) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text))
    args = parser.parse_args(argv)
    return COMMANDS[args.command][1](args)


if __name__ == "__main__":
    sys.exit(main())
