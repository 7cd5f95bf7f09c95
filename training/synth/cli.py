"""Command-line plumbing shared by ``python -m training.synth``, the benchmark and the benchset."""

from __future__ import annotations

import argparse

from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import load_layout

from .config import PRESET_NAMES, preset
from .motion import MotionSource, RandomPoseSource

DEFAULT_LAYOUT = "cmu41"


def add_source_arguments(parser: argparse.ArgumentParser, corpus_required: bool = False) -> None:
    parser.add_argument("--corpus", required=corpus_required,
                        help="prepared motion corpus directory" + ("" if corpus_required else " (default: random poses)"))
    parser.add_argument("--split", default="train", help="corpus split from splits.json (default %(default)s)")
    parser.add_argument("--body", default=None, help="body file or shipped name (default: anny24)")
    parser.add_argument("--layout", default=DEFAULT_LAYOUT,
                        help="target layout, file or shipped name (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0)


def add_synth_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=PRESET_NAMES, default="paper",
                        help="corruption preset (default %(default)s)")
    parser.add_argument("--resolution", type=int, default=None, help="image size in pixels (default 64)")
    parser.add_argument("--randomize-layout", action="store_true",
                        help="draw input markers from a random subset of the 'superset' layout, jittered")


def motion_from_args(args, num_betas: int):
    if args.corpus:
        return MotionSource(args.corpus, split=args.split)
    return RandomPoseSource(num_betas)


def body_and_layout(args):
    body = load_body(args.body)
    return body, load_layout(args.layout, body)


def config_from_args(args):
    config = preset(args.preset, resolution=args.resolution)
    config.layout_randomization.enabled = bool(getattr(args, "randomize_layout", False))
    return config
