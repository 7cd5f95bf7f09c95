"""Fixed, seeded benchmark sets of corrupted marker clouds with ground truth.

    python -m training.data benchset --corpus DIR --out DIR --noise {clean,paper,heavy}
                                     [--frames N] [--split val] [--seed 0] [--layout cmu41]

Takes ``--frames`` frames (without replacement, seeded) from one split of a prepared corpus
(``training/synth/motion.py`` describes the format; without ``splits.json`` every clip is used),
skins the layout on the clip's own body parameters with *no* augmentation (the benchmark is the
corpus as it is: shape, handedness and facing untouched) and corrupts the input with the noise
preset. The output directory holds

* ``frames_NNN.npz`` (one per ``SHARD_FRAMES`` frames):

  ==============  =================  ==================================================
  cloud           (N, P, 3) float32  input cloud, world metres, shuffled, NaN padding
  mask            (N, P) bool        real points of the cloud
  cloud_labels    (N, P) int16       input marker index, -1 ghost, -2 padding
  landmarks       (N, L, 3) float32  ground truth: layout markers then joints, world
  poses           (N, 24, 3) float32 axis-angle; ``trans`` (N, 3); ``betas`` (N, S)
  clip_ids        (N,) str           clip of each frame; ``frame_ids`` (N,) int32 in the clip
  occluded, ghosts, shifted  (N,)    what the corruption did
  ==============  =================  ==================================================

* ``bench.json``: format, preset, seed, the full synthesis config, layout (name, path, labels),
  body, corpus path and split, frame count, how the frames were selected (``selection``: random, or
  e.g. the tail benchmark's highest-relevance frames) and file list.

The same arguments (and torch version) give the same files: frames are drawn with a numpy
generator, the corruption with a torch generator, both seeded, in chunks of a fixed size.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import load_layout
from training.synth.config import PRESET_NAMES, AugmentConfig, preset
from training.synth.motion import MotionSource
from training.synth.synth import Synthesizer

BENCH_FORMAT = "noisetail-bench-1"
BENCH_FILE = "bench.json"
DEFAULT_FRAMES = 2000
DEFAULT_SPLIT = "val"
DEFAULT_SEED = 0
DEFAULT_LAYOUT = "cmu41"
# Frames synthesized per batch. Part of the random stream, hence fixed (not an option).
CHUNK_FRAMES = 256
SHARD_FRAMES = 50_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--corpus", required=True, help="prepared motion corpus directory")
    parser.add_argument("--out", required=True, help="output directory (created)")
    parser.add_argument("--noise", choices=PRESET_NAMES, required=True, help="corruption preset")
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames to draw (default %(default)s; "
                        "all frames if the split has fewer)")
    parser.add_argument("--split", default=DEFAULT_SPLIT, help="split of splits.json (default %(default)s)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--layout", default=DEFAULT_LAYOUT, help="layout file or shipped name (default %(default)s)")
    parser.add_argument("--body", default=None, help="body file or shipped name (default anny24)")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``benchset`` on a parent CLI's subparsers; dispatch with ``args.func(args)``."""
    parser = subparsers.add_parser("benchset", help="fixed, seeded benchmark set of corrupted clouds",
                                   description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.data benchset", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


def run(args) -> int:
    meta = build_benchset(args.corpus, args.out, args.noise, frames=args.frames, split=args.split,
                          seed=args.seed, layout=args.layout, body=args.body)
    print(f"wrote {meta['frames']} frames ({args.noise}) from {meta['corpus']} [{meta['split']}] to {args.out}: "
          f"{', '.join(meta['files'])} + {BENCH_FILE}")
    return 0


def build_benchset(corpus, out, noise: str, frames: int = DEFAULT_FRAMES, split: str | None = DEFAULT_SPLIT,
                   seed: int = DEFAULT_SEED, layout: str = DEFAULT_LAYOUT, body: str | None = None,
                   select=None, selection: dict | None = None) -> dict:
    """Write a benchset (module text). ``select``: which frames, as a function of the split's
    ``MotionSource`` (every frame) returning indices into it (e.g. the highest-relevance frames:
    ``training/balance`` tail-bench), instead of ``frames`` drawn at random; ``selection``: a record
    of how they were chosen, kept in bench.json."""
    body_model = load_body(body)
    layout_obj = load_layout(layout, body_model)
    source = MotionSource(corpus, split=split)
    if select is None:
        rng = np.random.default_rng(seed)
        count = min(int(frames), len(source))
        picked = np.sort(rng.choice(len(source), size=count, replace=False))
        selection = {"kind": "random", **(selection or {})}
    else:
        picked = np.unique(np.asarray(select(source), dtype=np.int64))
        count = len(picked)
        if not count or picked[0] < 0 or picked[-1] >= len(source):
            raise ValueError(f"frame selection gives {count} frames, indices must lie in [0, {len(source)})")
    config = preset(noise, augment=AugmentConfig.none())
    synth = Synthesizer(body_model, layout_obj, config, motion=source, seed=seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    files, pending = [], []
    with torch.no_grad():
        for start in range(0, count, CHUNK_FRAMES):
            pending.append(_frame_arrays(synth, source, picked[start:start + CHUNK_FRAMES]))
            written = sum(len(p["frame_ids"]) for p in pending)
            if written >= SHARD_FRAMES or start + CHUNK_FRAMES >= count:
                files.append(_write_shard(out, len(files), pending, layout_obj))
                pending = []
    meta = {
        "format": BENCH_FORMAT, "preset": noise, "seed": int(seed), "config": config.to_dict(),
        "layout": {"name": layout_obj.name, "path": layout_obj.source_path,
                   "landmark_labels": layout_obj.landmark_labels, "num_markers": layout_obj.num_markers,
                   "input_labels": synth.input_labels},
        "body": {"name": body_model.name, "path": body_model.source_path},
        "corpus": str(Path(corpus).resolve()), "split": split, "clips": len(source.clip_ids),
        "frames": int(count), "selection": selection or {}, "cloud_capacity": synth.cloud_capacity,
        "chunk_frames": CHUNK_FRAMES,
        "files": files, "torch": torch.__version__,
    }
    (out / BENCH_FILE).write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def load_benchset(directory) -> tuple[dict, dict]:
    """-> (bench.json contents, arrays of all shards concatenated)."""
    directory = Path(directory)
    meta = json.loads((directory / BENCH_FILE).read_text())
    parts = []
    for name in meta["files"]:
        with np.load(directory / name, allow_pickle=False) as data:
            parts.append({k: data[k] for k in data.files})
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "landmark_labels"}
    arrays["landmark_labels"] = parts[0]["landmark_labels"]
    return meta, arrays


def _frame_arrays(synth: Synthesizer, source: MotionSource, indices: np.ndarray) -> dict:
    frames = source.frames(indices)
    batch = synth.synthesize(frames)
    numpy = lambda t, dtype: t.cpu().numpy().astype(dtype)  # noqa: E731
    return {
        "cloud": numpy(batch.cloud, np.float32), "mask": numpy(batch.mask, bool),
        "cloud_labels": numpy(batch.cloud_labels, np.int16), "landmarks": numpy(batch.targets_world, np.float32),
        "poses": numpy(batch.poses, np.float32), "trans": numpy(batch.trans, np.float32),
        "betas": numpy(batch.betas, np.float32),
        "clip_ids": np.array([source.clip_ids[c] for c in frames.clip]), "frame_ids": frames.frame.astype(np.int32),
        "occluded": numpy(batch.occluded, np.int16), "ghosts": numpy(batch.ghosts, np.int16),
        "shifted": numpy(batch.shifted, np.int16),
    }


def _write_shard(out: Path, index: int, parts: list[dict], layout) -> str:
    name = f"frames_{index:03d}.npz"
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    np.savez_compressed(out / name, landmark_labels=np.array(layout.landmark_labels), **arrays)
    return name


if __name__ == "__main__":
    sys.exit(main())
