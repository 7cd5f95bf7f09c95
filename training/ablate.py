"""The balanced-regression ablation: every variant trained with the same budget and seed, exported
and evaluated on a common and a tail benchmark.

    python -m training.ablate --bench-common DIR --bench-tail DIR --json out.json --corpus DIR
        --prior CKPT --relevance REL.npz (--budget-steps N | --budget-minutes M) [--init CHECKPOINT]
        [--variants base,sampling,relevance,ours,bmse,random,lerp,slerp] [--out DIR]
        [--config cpu_default] [--eval-frames N] [--threads 2] [--set KEY=VALUE ...]

Variants (``VARIANTS``; each is a config file ``training/configs/balanced_<name>.json`` whose
``source``/``loss`` sections are applied on top of ``--config``, so the same variants run on the
``smoke`` config in tests): base (rho = 1, no oversampling), relevance (rho weights), sampling (SLERP
oversampling), ours (both), bmse (Balanced MSE), random / lerp (the other oversampling methods);
slerp is sampling (one run). Every variant draws from the same frames (the training split less its
tail anchors), from the same seed, for the same budget: ``--budget-steps`` (the fair one: equal
samples) or ``--budget-minutes`` (equal wall time; oversampling costs a little synthesis time).

``--init CHECKPOINT`` (a ``training.train`` checkpoint of the same model) starts every variant from
its weights, with a fresh optimizer and schedule: a short budget then measures how each method
*moves* a trained model (towards the tail or not) instead of how fast each gets off the ground from
random weights, which a CPU-sized budget cannot tell apart. With ``cpu_default`` (lr 1e-3) a warm
start may first lose some accuracy; ``--set lr=0.0002`` (the paper's) is gentler.

Each variant trains through ``training.train.Trainer`` in ``OUT/<run>/`` (validation on the first
``val.frames`` of the common benchmark, as in training; resumable), its *last* checkpoint (the
budget's end, not a checkpoint selected on the common benchmark) is exported to
``OUT/<run>/model.onnx`` (``training.export``) and evaluated with ``training.evaluate`` on both
benchmarks; ``OUT/<run>/result.json`` marks it done (a rerun skips it). At the end: a table on
stdout and in ``OUT/ablation.md``, bars in ``OUT/ablation.png``, everything in ``--json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # shared CPUs (see training/train.py)

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from training.configs import CONFIG_DIR, load_config, parse_override
from training.train import LAST, Trainer

VARIANTS = ("base", "sampling", "relevance", "ours", "bmse", "random", "lerp", "slerp")
DEFAULT_VARIANTS = ("base", "sampling", "relevance", "ours", "bmse", "random", "lerp")
RUN_OF_VARIANT = {"slerp": "sampling"}  # the same training run under two names
CONFIG_PREFIX = "balanced_"
RESULT = "result.json"
MODEL = "model.onnx"
TABLE_MD = "ablation.md"
CHART = "ablation.png"
BENCHES = ("common", "tail")
GROUPS = ("joints", "all")
METRICS = (("rmse_mm", "RMSE mm"), ("pck1", "PCK1"), ("pck3", "PCK3"), ("pck7", "PCK7"))
VARIANT_SECTIONS = ("source", "loss")  # what a variant's config file may change


def run_name(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant '{variant}' (one of {', '.join(VARIANTS)})")
    return RUN_OF_VARIANT.get(variant, variant)


def _flatten(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def variant_overrides(run: str) -> dict:
    """Dotted overrides of a run's config file (its ``source`` and ``loss`` sections)."""
    data = json.loads((CONFIG_DIR / f"{CONFIG_PREFIX}{run}.json").read_text())
    return _flatten({k: v for k, v in data.items() if k in VARIANT_SECTIONS})


def variant_config(run: str, args, extra: dict):
    overrides = variant_overrides(run)
    overrides.update({"source.corpus": args.corpus, "source.balance.relevance": args.relevance,
                      "source.balance.prior": args.prior, "val.bench": args.bench_common})
    if args.budget_steps is not None:
        overrides.update(max_steps=args.budget_steps, max_time_s=None)
    else:
        overrides.update(max_steps=None, max_time_s=60.0 * args.budget_minutes)
    overrides.update(extra)
    cfg = load_config(args.config, overrides)
    cfg.name = f"ablation_{run}"
    return cfg


def warm_start(trainer: Trainer, checkpoint: str | Path) -> None:
    """The model weights of ``checkpoint`` (optimizer, schedule and generators stay fresh)."""
    ckpt = torch.load(str(checkpoint), map_location="cpu", weights_only=False)
    if ckpt.get("model_spec") != trainer.spec.to_dict():
        raise ValueError(f"{checkpoint}: its model ({ckpt.get('model_spec', {}).get('config')}) is not the config's "
                         f"({trainer.spec.config.to_dict()})")
    trainer.net.load_state_dict(ckpt["model"])


def train_and_evaluate(run: str, args, extra: dict) -> dict:
    from training.evaluate import evaluate
    from training.export import export_model, load_checkpoint_model, training_summary

    run_dir = Path(args.out) / run
    cfg = variant_config(run, args, extra)
    started = time.perf_counter()
    trainer = Trainer(cfg, run_dir, resume=True, progress=not args.no_progress)
    warm = args.init is not None and trainer.step == 0
    if warm:
        warm_start(trainer, args.init)
    summary = trainer.run()
    source = trainer.source.describe() if hasattr(trainer.source, "describe") else {}
    del trainer
    net, ckpt = load_checkpoint_model(run_dir / LAST)
    onnx = export_model(net, run_dir / MODEL, training=training_summary(ckpt))
    result = {"run": run, "config": cfg.to_dict(), "init": args.init, "source": source,
              "summary": {k: summary[k] for k in ("steps", "samples_seen", "wall_time_s", "synth_ms_per_step",
                                                  "net_ms_per_step")},
              "onnx": str(onnx)}
    for bench, directory in zip(BENCHES, (args.bench_common, args.bench_tail)):
        report = evaluate(onnx, directory, threads=args.threads, frames=args.eval_frames, latency_frames=0)
        result[bench] = {"bench": str(directory), "frames": report["frames"],
                         **{g: report[g] for g in ("markers", "joints", "all")}}
    result["total_s"] = time.perf_counter() - started
    (run_dir / RESULT).write_text(json.dumps(result, indent=1, default=str) + "\n")
    return result


def table_rows(results: dict) -> list[dict]:
    rows = []
    for variant, result in results.items():
        row = {"variant": variant}
        for bench in BENCHES:
            for group in GROUPS:
                for key, _ in METRICS:
                    row[f"{bench}_{group}_{key}"] = result[bench][group][key]
        rows.append(row)
    return rows


def _cell(key: str, value: float) -> str:
    return f"{value:.1f}" if key.endswith("rmse_mm") else f"{100 * value:.1f}"


def format_markdown(rows: list[dict], title: str) -> str:
    heads = [f"{bench} {group} {label}" for bench in BENCHES for group in GROUPS for _, label in METRICS]
    keys = [f"{bench}_{group}_{key}" for bench in BENCHES for group in GROUPS for key, _ in METRICS]
    lines = [f"**{title}** (RMSE in mm, PCK in % of landmarks within 10 / 30 / 70 mm)", "",
             "| variant | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
    for row in rows:
        lines.append(f"| {row['variant']} | " + " | ".join(_cell(k, row[k]) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def format_text(rows: list[dict]) -> str:
    heads = ["variant"] + [f"{b[:3]}/{g[:3]} {label}" for b in BENCHES for g in GROUPS for _, label in METRICS]
    keys = [f"{b}_{g}_{k}" for b in BENCHES for g in GROUPS for k, _ in METRICS]
    width = max(len(h) for h in heads) + 1
    lines = ["".join(h.rjust(width) for h in heads)]
    for row in rows:
        lines.append(row["variant"].rjust(width) + "".join(_cell(k, row[k]).rjust(width) for k in keys))
    return "\n".join(lines)


def write_chart(rows: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    names = [r["variant"] for r in rows]
    x = np.arange(len(rows))
    width = 0.38
    for col, bench in enumerate(BENCHES):
        for row_index, (key, label, scale) in enumerate((("rmse_mm", "RMSE (mm)", 1.0), ("pck3", "PCK3 (%)", 100.0))):
            ax = axes[row_index, col]
            for k, group in enumerate(GROUPS):
                values = [scale * r[f"{bench}_{group}_{key}"] for r in rows]
                ax.bar(x + (k - 0.5) * width, values, width, label=group)
            ax.set_xticks(x, names, rotation=30)
            ax.set_title(f"{bench} benchmark: {label}")
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m training.ablate", description=__doc__.splitlines()[0])
    parser.add_argument("--bench-common", required=True, help="benchset of the held-out split (training.data benchset)")
    parser.add_argument("--bench-tail", required=True, help="tail benchset (python -m training.balance tail-bench)")
    parser.add_argument("--json", required=True, help="write every result here")
    parser.add_argument("--corpus", required=True)
    parser.add_argument("--prior", required=True, help="RVPoser checkpoint (oversampling decodes with it)")
    parser.add_argument("--relevance", required=True, help="relevance table of the training split")
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument("--budget-steps", type=int, default=None, help="training steps per variant")
    budget.add_argument("--budget-minutes", type=float, default=None, help="training wall minutes per variant")
    parser.add_argument("--init", default=None, help="training.train checkpoint every variant starts from")
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--out", default="runs/ablation", help="run directories, table, chart")
    parser.add_argument("--config", default="cpu_default", help="base training config")
    parser.add_argument("--eval-frames", type=int, default=None, help="only the first N frames of each benchmark")
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads for the evaluation")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override every variant's config")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    runs = {v: run_name(v) for v in variants}
    extra = dict(parse_override(s) for s in args.set)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[str, dict] = {}
    results: dict[str, dict] = {}
    for variant in variants:
        run = runs[variant]
        result_path = out / run / RESULT
        if run not in done and result_path.exists():
            print(f"== {variant}: done earlier ({result_path})", flush=True)
            done[run] = json.loads(result_path.read_text())
        if run not in done:
            print(f"== {variant}: training run '{run}'", flush=True)
            done[run] = train_and_evaluate(run, args, extra)
        results[variant] = done[run]
        r = done[run]
        print(f"== {variant}: {r['summary']['steps']} steps; joints RMSE common {r['common']['joints']['rmse_mm']:.1f} mm, "
              f"tail {r['tail']['joints']['rmse_mm']:.1f} mm", flush=True)
    budget = f"{args.budget_steps} steps" if args.budget_steps is not None else f"{args.budget_minutes:g} min"
    title = f"balanced-regression ablation ({args.config}, {budget}{', warm start' if args.init else ''})"
    rows = table_rows(results)
    (out / TABLE_MD).write_text(format_markdown(rows, title))
    write_chart(rows, out / CHART, title)
    report = {"title": title, "budget": {"steps": args.budget_steps, "minutes": args.budget_minutes},
              "init": args.init, "config": args.config, "benches": {"common": args.bench_common, "tail": args.bench_tail},
              "relevance": args.relevance, "prior": args.prior, "variants": results, "table": rows,
              "files": {"table": str(out / TABLE_MD), "chart": str(out / CHART)}}
    Path(args.json).write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(title)
    print(format_text(rows))
    print(f"wrote {args.json}, {out / TABLE_MD}, {out / CHART}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
