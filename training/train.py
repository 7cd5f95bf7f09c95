"""Train a landmark model on synthetic samples.

    python -m training.train --config cpu_default --out runs/cpu [--corpus DIR] [--val-bench DIR]
                             [--resume] [--max-steps N] [--max-time S] [--set key=value ...]
    torchrun --nproc_per_node 2 -m training.train --config ... --out ...     (DDP: gloo on CPU, nccl on GPU)

Loss (paper, Eq. 3 and the supplement's Eq. 1), per sample, summed over landmarks:

    rho * ( lambda * JS(H_gt, softmax(H_est)) + Welsch_nu(l_gt, l_est) ),
    Welsch_nu(x) = 1 - exp(-|x|^2 / (2 nu^2))  on normalized 3D coordinates, nu = 0.05,

with the JS divergence of each landmark averaged over the two views and ``rho`` the sample's weight
(``SynthBatch.weights``: 1 for the "synth" source, the pose's relevance for the "balanced" source of
``training/balance``), the batch loss the mean over samples; ``loss.bmse_weight`` > 0 adds Balanced
MSE (``training/balance/bmse.py``, its learnable sigma_n optimized and checkpointed with the model).
Adam, lr 2e-4 x 0.95 every 4 epochs, batch 16, fixed seed (the ``paper`` config; ``cpu_default``
uses lr 1e-3, see ``training/models/README.md``); an "epoch" is ``epoch_samples`` synthetic samples
(all in ``training/configs``).

The shipped CPU model (about 2 hours on 2 cores, resumable: rerun the same command with --resume):

    python -m training.data benchset --corpus CORPUS --out VAL --noise paper --frames 1000 --split val
    python -m training.train --config cpu_default --out RUN --corpus CORPUS --val-bench VAL --resume

Samples come from a pluggable source (``SAMPLE_SOURCES``; "synth" wraps ``training.synth.Synthesizer``,
"balanced" is ``training/balance/source.py``): anything with ``sample(batch_size) -> SynthBatch``,
``state_dict()`` and ``load_state_dict()``.

Checkpoints (``last.pt`` every ``checkpoint_every`` steps and at the end, ``best.pt`` at the best
validation rmse3 = (1 - PCK3) x RMSE over all landmarks) hold the model (and BMSE's sigma_n),
optimizer, scheduler, the torch/numpy/python RNG states, the sample source's generators and the
sample counter: a resumed run continues bit for bit as if never stopped. Logs in ``--out``:
``train_log.csv``, ``val_log.csv``, ``curves.png`` (TensorBoard too when installed), ``summary.json``.
"""

from __future__ import annotations

import os

# Shared CPUs: OpenMP threads that busy-wait for a core another process holds make every op
# wait (10-50x slower steps). Only takes effect when this module is the first to load torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import sys
from pathlib import Path

import torch

from training.configs import TrainConfig, load_config, parse_override
from training.metrics import format_table
# The pieces live in their own modules (a new model family adds a model file and a config); the
# names stay importable from here.
from training.losses import js_divergence, js_from_profiles, landmark_loss, welsch  # noqa: F401
from training.sources import (  # noqa: F401
    SAMPLE_SOURCES, SOURCE_MODULES, SynthSource, make_synth_source, motion_for, register_source, source_factory,
    synth_config_for,
)
from training.trainer import (  # noqa: F401
    BEST, CURVES, LAST, LAYOUT_FALLBACKS, SUMMARY, TRAIN_LOG, VAL_LOG, Trainer, autocast, pick_device, read_val_log,
    resolve_layout, rng_states, seed_everything, set_rng_states, write_curves,
)
from training.validation import (  # noqa: F401
    FLAT_LANDMARK_STD, ValSet, align_landmarks, evaluate_val, flat_landmarks, load_val_set, predict_norm,
)


# ----------------------------------------------------------------------------------------- CLI
def build_arg_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu_default", help="config name (training/configs) or JSON path")
    parser.add_argument("--out", required=True, help="run directory (checkpoints, logs, curves)")
    parser.add_argument("--corpus", default=None, help="prepared motion corpus (sets source.corpus)")
    parser.add_argument("--val-bench", default=None, help="fixed validation benchset directory (sets val.bench)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if present")
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--max-time", type=float, default=None, help="wall seconds in total (over resumes)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value (dotted keys, JSON values), e.g. --set loss.js_weight=0.5")
    parser.add_argument("--export", default=None, help="export the best checkpoint to this ONNX file at the end")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--save-rank-weights", action="store_true", help=argparse.SUPPRESS)  # DDP test
    return parser


def config_from_args(args) -> TrainConfig:
    overrides = dict(parse_override(s) for s in args.set)
    if args.corpus:
        overrides["source.corpus"] = args.corpus
    if args.val_bench:
        overrides["val.bench"] = args.val_bench
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.max_time is not None:
        overrides["max_time_s"] = args.max_time
    return load_config(args.config, overrides)


def main(argv=None) -> int:
    args = build_arg_parser().parse_args(argv)
    cfg = config_from_args(args)
    trainer = Trainer(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    summary = trainer.run()
    if args.save_rank_weights:
        torch.save({k: v.detach().cpu() for k, v in trainer.net.state_dict().items()},
                   Path(args.out) / f"rank{trainer.rank}_weights.pt")
    if trainer.is_main:
        best = summary["best"]
        if "metrics" in best:
            print(format_table(best["metrics"], f"best validation ({trainer.val_set.name}) at step {best['step']}:"))
        print(f"{summary['steps']} steps, {summary['samples_seen']} samples in {summary['wall_time_s']:.0f} s "
              f"(synthesis {summary['synth_ms_per_step']:.1f} ms + network {summary['net_ms_per_step']:.1f} ms per step)")
        if args.export:
            from training.export import export_model, load_checkpoint_model, training_summary

            ckpt_path = Path(args.out) / (BEST if (Path(args.out) / BEST).exists() else LAST)
            net, ckpt = load_checkpoint_model(ckpt_path)
            print(f"wrote {export_model(net, args.export, training=training_summary(ckpt))}")
    if trainer.distributed:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
