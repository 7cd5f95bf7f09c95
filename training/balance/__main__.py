"""Balanced-regression data: relevance tables and the tail benchmark.

    python -m training.balance relevance --corpus DIR --prior CKPT --out relevance.npz [--split train]
        [--fps F | --config cpu_default] [--sigma S | --sigma-from TRAIN_REL.npz] [--no-plots]
    python -m training.balance tail-bench --corpus DIR --relevance REL.npz --out DIR --noise paper
        [--frames 500] [--split val] [--seed 0] [--layout cmu41] [--max-per-clip N]

``relevance``: ``training/balance/relevance.py`` (rho per frame, histogram, extremes contact sheet);
``tail-bench``: ``training/balance/tail_bench.py``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # shared CPUs (see training/train.py)

import argparse
import json
import sys


def run_relevance(args) -> int:
    import torch

    from training.balance.relevance import (
        RelevanceTable, compute_relevance, output_paths, write_extremes_sheet, write_histogram,
    )
    from training.configs import load_config
    from training.prior.rvposer import load_rvposer

    torch.set_num_threads(args.threads)
    fps = args.fps if args.fps is not None else load_config(args.config).source.fps
    sigma = args.sigma
    if args.sigma_from:
        sigma = RelevanceTable.load(args.sigma_from).sigma
    prior = load_rvposer(args.prior)
    table = compute_relevance(args.corpus, prior, split=args.split, fps=fps, sigma=sigma, prior_path=args.prior)
    if args.sigma_from:
        table.meta["sigma_from"] = args.sigma_from
    path = table.save(args.out)
    print(f"wrote {path}: {len(table)} frames of {len(table.files)} clips ({args.split}, fps {fps})")
    print(json.dumps(table.meta["statistics"], indent=1))
    if not args.no_plots:
        hist, sheet = output_paths(path)
        write_histogram(table, hist)
        write_extremes_sheet(table, args.corpus, prior, sheet)
        print(f"wrote {hist} and {sheet}")
    return 0


def run_tail_bench(args) -> int:
    from training.balance.tail_bench import build_tail_bench

    meta = build_tail_bench(args.corpus, args.relevance, args.out, args.noise, frames=args.frames, split=args.split,
                            seed=args.seed, layout=args.layout, body=args.body, max_per_clip=args.max_per_clip)
    sel = meta["selection"]
    print(f"wrote {meta['frames']} tail frames ({args.noise}, {args.split}; rho {sel['rho_min']:.2f}-{sel['rho_max']:.2f}, "
          f"{100 * sel['share_of_split']:.1f} % of the split, {sel['clips']} clips) to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from training.balance.tail_bench import DEFAULT_TAIL_FRAMES, DEFAULT_TAIL_SPLIT
    from training.data.benchset import DEFAULT_LAYOUT, DEFAULT_SEED
    from training.synth.config import PRESET_NAMES

    parser = argparse.ArgumentParser(prog="python -m training.balance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rel = sub.add_parser("relevance", help="per-frame relevance rho of a corpus split under the VAE prior")
    rel.add_argument("--corpus", required=True)
    rel.add_argument("--prior", required=True, help="RVPoser checkpoint (training.prior.rvposer)")
    rel.add_argument("--out", required=True, help="relevance table (.npz); PNGs beside it")
    rel.add_argument("--split", default="train")
    rel.add_argument("--fps", type=float, default=None, help="frames per second kept (default: the config's source.fps)")
    rel.add_argument("--config", default="cpu_default", help="training config whose source.fps to match")
    scale = rel.add_mutually_exclusive_group()
    scale.add_argument("--sigma", type=float, default=None, help="relevance scale (default: mean of eps over the split)")
    scale.add_argument("--sigma-from", default=None, help="take sigma from this relevance table (the training split's)")
    rel.add_argument("--no-plots", action="store_true")
    rel.add_argument("--threads", type=int, default=1, help="torch threads")
    rel.set_defaults(func=run_relevance)
    tail = sub.add_parser("tail-bench", help="benchset of the highest-relevance frames of a held-out split")
    tail.add_argument("--corpus", required=True)
    tail.add_argument("--relevance", required=True, help="relevance table of --split")
    tail.add_argument("--out", required=True)
    tail.add_argument("--noise", choices=PRESET_NAMES, required=True)
    tail.add_argument("--frames", type=int, default=DEFAULT_TAIL_FRAMES)
    tail.add_argument("--split", default=DEFAULT_TAIL_SPLIT)
    tail.add_argument("--seed", type=int, default=DEFAULT_SEED)
    tail.add_argument("--layout", default=DEFAULT_LAYOUT)
    tail.add_argument("--body", default=None)
    tail.add_argument("--max-per-clip", type=int, default=None, help="at most this many frames of one clip")
    tail.set_defaults(func=run_tail_bench)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
