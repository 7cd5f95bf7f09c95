"""Throughput of synthesis + rendering: ``python -m training.synth.benchmark [--device cuda]``.

Prints samples/s at 160 x 160 (the paper's size) and 64 x 64 for a batch of 64, with the time
per stage (motion sampling, augmentation, LBS, corruption, normalization, rendering, heatmap
profiles) so we know what to optimize, and separately the time to materialize the dense heatmaps
(B, V, L, R, R), which is pure memory traffic (0.85 GB per batch at 160 px). Defaults to 2 torch
threads (our shared CPU machines).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from noisetail_addon.core.render import PAPER_RESOLUTION, DEFAULT_RESOLUTION

from .cli import add_source_arguments, body_and_layout, motion_from_args
from .config import PRESET_NAMES, preset
from .synth import StageTimer, Synthesizer

BATCH = 64
WARMUP_BATCHES = 2
STAGES = ("motion", "augment", "lbs", "corruption", "normalization", "rendering", "heatmap_profiles")


def measure(body, layout, motion, resolution: int, preset_name: str, batches: int, device: str,
            randomize_layout: bool = False, batch_size: int = BATCH) -> dict:
    """Synthesis + rendering (heatmap profiles included) per batch; ``dense_heatmaps_ms``
    separately: materializing (and freeing) the (B, V, L, R, R) maps, which training does on its
    own device. Medians over the batches, so a neighbour's burst on a shared CPU does not count."""
    config = preset(preset_name, resolution=resolution)
    config.layout_randomization.enabled = randomize_layout
    synth = Synthesizer(body, layout, config, motion=motion, device=device, seed=0)
    for _ in range(WARMUP_BATCHES):
        synth.sample(batch_size).heatmaps
    per_batch = []
    for _ in range(batches):
        timings: dict = {}
        start = time.perf_counter()
        batch = synth.sample(batch_size, timings)
        timings["total"] = time.perf_counter() - start
        with StageTimer(timings, torch.device(device))("dense_heatmaps"):
            dense = batch.heatmaps
            del dense
        per_batch.append(timings)
    median = lambda key: 1e3 * float(np.median([t.get(key, 0.0) for t in per_batch]))  # noqa: E731
    return {"samples_per_s": batch_size / (median("total") / 1e3), "ms_per_batch": median("total"),
            "stages_ms": {k: median(k) for k in STAGES}, "dense_heatmaps_ms": median("dense_heatmaps")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.synth.benchmark", description=__doc__.splitlines()[0])
    add_source_arguments(parser)
    parser.add_argument("--preset", choices=PRESET_NAMES, default="paper")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default %(default)s)")
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=BATCH)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[PAPER_RESOLUTION, DEFAULT_RESOLUTION])
    parser.add_argument("--randomize-layout", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    body, layout = body_and_layout(args)
    motion = motion_from_args(args, body.num_betas)
    print(f"layout {layout.name} ({layout.num_markers} markers + {len(layout.joints)} joints), preset "
          f"'{args.preset}', batch {args.batch_size}, device {args.device}, torch threads {torch.get_num_threads()}"
          f"{', layout randomization' if args.randomize_layout else ''}")
    for resolution in args.resolutions:
        result = measure(body, layout, motion, resolution, args.preset, args.batches, args.device,
                         randomize_layout=args.randomize_layout, batch_size=args.batch_size)
        stages = "  ".join(f"{k} {v:.1f}" for k, v in result["stages_ms"].items())
        print(f"{resolution:4d} px: {result['samples_per_s']:7.0f} samples/s ({result['ms_per_batch']:.1f} ms/batch; "
              f"ms: {stages}); dense heatmaps +{result['dense_heatmaps_ms']:.1f} ms/batch")
    return 0


if __name__ == "__main__":
    sys.exit(main())
