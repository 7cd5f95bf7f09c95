"""``python -m training.synth preview -o grid.png [--corpus DIR] [--preset paper]``
and ``python -m training.synth benchmark`` (same as ``python -m training.synth.benchmark``)."""

from __future__ import annotations

import argparse
import sys

import torch

from .cli import add_source_arguments, add_synth_arguments, body_and_layout, config_from_args, motion_from_args

PREVIEW_SAMPLES = 4


def _preview(args) -> int:
    from .preview import preview_figure
    from .synth import Synthesizer

    body, layout = body_and_layout(args)
    config = config_from_args(args)
    synth = Synthesizer(body, layout, config, motion=motion_from_args(args, body.num_betas), seed=args.seed)
    batch = synth.sample(args.samples)
    source = args.corpus or "random poses"
    preview_figure(batch, args.output, title=f"{layout.name}, preset '{args.preset}', {source}, "
                                             f"{config.render.resolution} px, seed {args.seed}")
    print(f"wrote {args.output}: {args.samples} samples, preset '{args.preset}', layout {layout.name}, "
          f"{config.render.resolution} px")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.synth", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    preview = sub.add_parser("preview", help="PNG grid of a few synthesized samples")
    preview.add_argument("-o", "--output", required=True)
    preview.add_argument("--samples", type=int, default=PREVIEW_SAMPLES)
    add_source_arguments(preview)
    add_synth_arguments(preview)
    preview.set_defaults(func=_preview)
    bench = sub.add_parser("benchmark", help="samples/s of synthesis + rendering, with a breakdown")
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(func=lambda a: __import__("training.synth.benchmark", fromlist=["main"]).main(a.rest))
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
