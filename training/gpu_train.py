"""Train the paper and the realtime models on one GPU in a fixed wall-time budget (default 10 min).

    python -m training.gpu_train --out DIR [--corpus DIR] [--val-bench DIR] [--budget-s 600] [--resume]
    python -m training.gpu_train --out DIR --smoke          # a few CPU steps of the same code path (tests)

Runs ``training.train.Trainer`` twice (``gpu_realtime`` then ``gpu_paper`` configs) with synthesis on
the GPU (``training.synth`` builds batches on the training device), bf16 autocast, cuDNN autotuning,
and each run's ``max_time_s`` cut from the budget (``--split`` gives the realtime share; the rest,
less ``--reserve-s`` for start-up, export and evaluation, goes to the paper model). Each run
checkpoints as it goes (``DIR/<name>/last.pt``, ``best.pt``; ``--resume`` continues both) and
writes its logs and curves; at the end every model is exported to ``DIR/<name>.onnx`` with its
card, evaluated with ONNX Runtime on ``--val-bench`` when given, and ``DIR/gpu_train.json``
summarizes it all.

Not run in development (no GPU there); ``--smoke`` runs the same path on the CPU with tiny models
for a few steps, and ``tests/test_train.py`` runs it.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from training.configs import load_config
from training.export import export_model, load_checkpoint_model, parity_error, training_summary, write_model_card
from training.train import BEST, LAST, Trainer

RUNS = ("gpu_realtime", "gpu_paper")
SMOKE = {"model": "tiny", "batch_size": 2, "max_steps": 2, "epoch_samples": 4, "val.frames": 8, "val.batch_size": 8,
         "log_every": 1, "checkpoint_every": 2, "device": "cpu", "amp": "bf16", "threads": 1}


def budgets(total_s: float, reserve_s: float, realtime_share: float) -> dict[str, float]:
    train_s = max(total_s - reserve_s, 1.0)
    return {"gpu_realtime": train_s * realtime_share, "gpu_paper": train_s * (1.0 - realtime_share)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.gpu_train", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--corpus", default=None, help="prepared motion corpus (default: random poses)")
    parser.add_argument("--val-bench", default=None, help="fixed validation benchset (default: synthetic val)")
    parser.add_argument("--budget-s", type=float, default=600.0, help="wall seconds for everything")
    parser.add_argument("--reserve-s", type=float, default=75.0, help="of the budget: start-up, export, evaluation")
    parser.add_argument("--split", type=float, default=0.35, help="share of the training time for the realtime model")
    parser.add_argument("--runs", default=",".join(RUNS), help="which configs to train")
    parser.add_argument("--eval-frames", type=int, default=400, help="benchset frames for the ONNX evaluation")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--smoke", action="store_true", help="tiny models, a few CPU steps (tests)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override every run's config")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.smoke and not torch.cuda.is_available():
        print("error: no CUDA device (use --smoke for a CPU check of the code path)", file=sys.stderr)
        return 1
    from training.configs import parse_override

    common = dict(parse_override(s) for s in args.set)
    if args.corpus:
        common["source.corpus"] = args.corpus
    if args.val_bench:
        common["val.bench"] = args.val_bench
    shares = budgets(args.budget_s, args.reserve_s, args.split)
    report = {"device": torch.cuda.get_device_name(0) if torch.cuda.is_available() and not args.smoke else "cpu",
              "budget_s": args.budget_s, "runs": {}}
    for name in [r for r in args.runs.split(",") if r]:
        overrides = dict(common)
        if args.smoke:
            overrides.update(SMOKE)
        else:
            # Whatever time earlier sessions used counts (max_time_s is over resumes).
            overrides["max_time_s"] = shares.get(name, shares["gpu_paper"])
        cfg = load_config(name, overrides)
        run_dir = out / name
        print(f"== {name}: model {cfg.model}, batch {cfg.batch_size}, amp {cfg.amp}, "
              f"budget {cfg.max_time_s or 0:.0f} s, device {cfg.device}", flush=True)
        trainer = Trainer(cfg, run_dir, resume=args.resume, progress=not args.smoke)
        summary = trainer.run()
        ckpt_path = run_dir / (BEST if (run_dir / BEST).exists() else LAST)
        net, ckpt = load_checkpoint_model(ckpt_path)
        onnx_path = export_model(net, out / f"{name}.onnx", training=training_summary(ckpt))
        parity = parity_error(net, onnx_path)
        entry = {"summary": summary, "onnx": str(onnx_path), "parity_max_abs": parity, "checkpoint": str(ckpt_path)}
        evaluations = []
        if args.val_bench:
            from training.evaluate import evaluate

            # ONNX Runtime on the host's CPUs: 400 frames of the 22-GFLOP paper model take ~10 s on 16 cores.
            evaluation = evaluate(onnx_path, args.val_bench, threads=min(os.cpu_count() or 2, 16),
                                  frames=args.eval_frames, latency_frames=20)
            (out / f"{name}_eval.json").write_text(json.dumps(evaluation, indent=1) + "\n")
            entry["evaluation"] = {g: evaluation[g] for g in ("markers", "joints", "all") if g in evaluation}
            evaluations.append(evaluation)
        write_model_card(out / f"{name}_MODEL_CARD.md", net.spec, training_summary(ckpt), onnx_path.name,
                         evaluations=evaluations)
        report["runs"][name] = entry
        best = summary["best"].get("rmse3")
        print(f"== {name}: {summary['steps']} steps, {summary['samples_seen']} samples, {summary['wall_time_s']:.0f} s, "
              f"best val rmse3 {best if best is None else round(best, 2)}, parity {parity:.1e} -> {onnx_path}",
              flush=True)
        del trainer, net
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    report["wall_time_s"] = time.perf_counter() - started
    (out / "gpu_train.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(f"done in {report['wall_time_s']:.0f} s -> {out / 'gpu_train.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
