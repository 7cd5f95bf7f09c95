"""The balanced-regression ablation: every variant trained with the same budget and seed, exported
and evaluated on a common and a tail benchmark.

    python -m training.ablate --bench-common DIR --bench-tail DIR --json out.json --corpus DIR
        --prior CKPT --relevance REL.npz (--budget-steps N | --budget-minutes M | --budget-cpu-minutes M)
        [--init CHECKPOINT] [--variants base,sampling,relevance,ours,bmse,random,lerp,slerp] [--seeds 0,1]
        [--out DIR] [--config cpu_default] [--eval-frames N] [--threads 2] [--set KEY=VALUE ...]

Variants (``VARIANTS``; each is a config file ``training/configs/balanced_<name>.json`` whose
``source``/``loss`` sections are applied on top of ``--config``, so the same variants run on the
``smoke`` config in tests): base (rho = 1, no oversampling), relevance (rho weights), sampling (SLERP
oversampling), ours (both), bmse (Balanced MSE), random / lerp (the other oversampling methods);
slerp is sampling (one run). Every variant draws from the same frames (the training split less its
tail anchors), from the same seed, for the same budget: ``--budget-steps`` (the fair one: equal
samples), ``--budget-cpu-minutes`` (equal process CPU time: what a budget buys does not depend on how
busy the machine is) or ``--budget-minutes`` (equal wall time; oversampling costs a little synthesis
time).

``--seeds 0,1`` trains every variant once per seed (``OUT/seed<k>/<run>/``; each seed run can be
started as its own process with ``--seeds k`` and the same ``--out``, and a last call with all seeds
collects them). The table then gives each metric as mean ± spread, the spread being half the range
of the seeds (every seed lies within mean ± spread); the report adds, for base against ours, the
difference of the means on both benchmarks beside the seeds' combined spread, and how much each
run's validation curve still fell over the last fifth of its budget (the budget is only "flat" where
that is small). ``OUT/ablation_curves.png`` plots every run's validation curve.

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
from training.train import LAST, Trainer, read_val_log

VARIANTS = ("base", "sampling", "relevance", "ours", "bmse", "random", "lerp", "slerp")
DEFAULT_VARIANTS = ("base", "sampling", "relevance", "ours", "bmse", "random", "lerp")
RUN_OF_VARIANT = {"slerp": "sampling"}  # the same training run under two names
CONFIG_PREFIX = "balanced_"
RESULT = "result.json"
MODEL = "model.onnx"
TABLE_MD = "ablation.md"
CHART = "ablation.png"
CURVES = "ablation_curves.png"
CURVE_METRIC = "joints_rmse_mm"  # the validation column the curves and the flatness use
LATE_FRACTION = 0.2  # "the last fifth of the budget" for the flatness figure
CLAIM_PAIR = ("base", "ours")  # the paper's claim compares these two
RUN_NAME_PREFIX, SEED_SUFFIX = "ablation_", "_seed"  # a run's config name: ablation_<run>[_seed<k>]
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


def variant_config(run: str, args, extra: dict, seed: int | None = None):
    overrides = variant_overrides(run)
    overrides.update({"source.corpus": args.corpus, "source.balance.relevance": args.relevance,
                      "source.balance.prior": args.prior, "val.bench": args.bench_common})
    if args.budget_steps is not None:
        overrides.update(max_steps=args.budget_steps, max_time_s=None, max_cpu_s=None)
    elif args.budget_cpu_minutes is not None:
        overrides.update(max_steps=None, max_time_s=None, max_cpu_s=60.0 * args.budget_cpu_minutes)
    else:
        overrides.update(max_steps=None, max_time_s=60.0 * args.budget_minutes, max_cpu_s=None)
    overrides.update(extra)
    if seed is not None:
        overrides["seed"] = seed
    cfg = load_config(args.config, overrides)
    cfg.name = f"{RUN_NAME_PREFIX}{run}" if seed is None else f"{RUN_NAME_PREFIX}{run}{SEED_SUFFIX}{seed}"
    return cfg


def variant_of_run_name(name: str | None) -> str | None:
    """The run (variant config ``balanced_<run>``) an ablation run's config name stands for
    (``ablation_ours_seed1`` -> ``ours``); None for a name ``variant_config`` did not make."""
    if not name or not name.startswith(RUN_NAME_PREFIX):
        return None
    return name[len(RUN_NAME_PREFIX):].split(SEED_SUFFIX)[0]


def run_directory(out: Path, run: str, seed: int | None) -> Path:
    return Path(out) / run if seed is None else Path(out) / f"seed{seed}" / run


def warm_start(trainer: Trainer, checkpoint: str | Path) -> None:
    """The model weights of ``checkpoint`` (optimizer, schedule and generators stay fresh)."""
    ckpt = torch.load(str(checkpoint), map_location="cpu", weights_only=False)
    if ckpt.get("model_spec") != trainer.spec.to_dict():
        raise ValueError(f"{checkpoint}: its model ({ckpt.get('model_spec', {}).get('config')}) is not the config's "
                         f"({trainer.spec.config.to_dict()})")
    trainer.net.load_state_dict(ckpt["model"])


def train_and_evaluate(run: str, args, extra: dict, seed: int | None = None) -> dict:
    from training.evaluate import evaluate
    from training.export import export_model, load_checkpoint_model, training_summary

    run_dir = run_directory(args.out, run, seed)
    cfg = variant_config(run, args, extra, seed)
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
    result = {"run": run, "seed": cfg.seed, "config": cfg.to_dict(), "init": args.init, "source": source,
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


def metric_keys() -> list[tuple[str, str]]:
    """(row key, column head) of every table metric, in table order."""
    return [(f"{bench}_{group}_{key}", f"{bench} {group} {label}")
            for bench in BENCHES for group in GROUPS for key, label in METRICS]


def mean_and_spread(values) -> tuple[float, float]:
    """The mean, and half the range (every value lies within mean ± spread; 0 for one value)."""
    values = [float(v) for v in values]
    return sum(values) / len(values), (max(values) - min(values)) / 2.0


def table_rows(results: dict[str, list[dict]]) -> list[dict]:
    """One row per variant: each metric's mean over the variant's seed runs, and ``<key>_spread``."""
    rows = []
    for variant, runs in results.items():
        row = {"variant": variant, "seeds": [r.get("seed") for r in runs]}
        for bench in BENCHES:
            for group in GROUPS:
                for key, _ in METRICS:
                    name = f"{bench}_{group}_{key}"
                    row[name], row[f"{name}_spread"] = mean_and_spread(r[bench][group][key] for r in runs)
        late = [r["late_change"] for r in runs if r.get("late_change") is not None]
        row["late_change"], row["late_change_spread"] = mean_and_spread(late) if late else (None, None)
        rows.append(row)
    return rows


def validation_curve(run_dir: Path, metric: str = CURVE_METRIC) -> tuple[list[float], list[float]]:
    """(samples, metric) of a run's validation log (empty where there is none)."""
    rows = [r for r in read_val_log(run_dir) if r.get(metric) not in (None, "")]
    return [float(r["samples"]) for r in rows], [float(r[metric]) for r in rows]


def late_change(samples: list[float], values: list[float], fraction: float = LATE_FRACTION) -> float | None:
    """How much a validation curve still fell over the last ``fraction`` of its samples: the change of a
    straight-line fit over that stretch, relative to the fit's end value (-0.05: still 5 % better at the
    end than at the stretch's start). A line fit, because single validations of a few hundred frames are
    noisy. None with fewer than 3 validations in the stretch."""
    import numpy as np

    if not samples:
        return None
    x, y = np.asarray(samples), np.asarray(values)
    start = x[-1] - fraction * x[-1]
    keep = x >= start
    if keep.sum() < 3:
        return None
    slope, intercept = np.polyfit(x[keep], y[keep], 1)
    end_value = slope * x[-1] + intercept
    return float(slope * (x[-1] - start) / end_value)


def _cell(key: str, value: float | None, spread: float | None = None) -> str:
    if value is None:
        return "–"
    scale = 1.0 if key.endswith("rmse_mm") else 100.0
    text = f"{scale * value:.1f}"
    return text if not spread else f"{text} ± {scale * spread:.1f}"


def claim_lines(rows: list[dict]) -> list[dict]:
    """For the paper's pair (base, ours): the difference of the means of the joints' RMSE and PCK3 on
    each benchmark, beside the seeds' combined spread (both variants' spreads added)."""
    by_name = {r["variant"]: r for r in rows}
    if not all(name in by_name for name in CLAIM_PAIR):
        return []
    base, ours = (by_name[name] for name in CLAIM_PAIR)
    lines = []
    for bench in BENCHES:
        for key in ("rmse_mm", "pck3"):
            name = f"{bench}_joints_{key}"
            diff = ours[name] - base[name]
            spread = ours[f"{name}_spread"] + base[f"{name}_spread"]
            better = diff < 0 if key.endswith("rmse_mm") else diff > 0
            if min(len(base["seeds"]), len(ours["seeds"])) < 2:
                verdict = "one seed: no spread to judge by"
            else:
                verdict = ("within the seeds' spread" if abs(diff) <= spread
                           else "ours better" if better else "ours worse")
            lines.append({"bench": bench, "metric": f"joints {key}", "ours_minus_base": diff,
                          "combined_spread": spread, "verdict": verdict})
    return lines


def format_markdown(rows: list[dict], title: str, claims: list[dict] | None = None) -> str:
    keys = metric_keys()
    seeds = max(len(r["seeds"]) for r in rows) if rows else 1
    note = " mean ± spread (half the range) over the seeds" if seeds > 1 else ""
    lines = [f"**{title}** (RMSE in mm, PCK in % of landmarks within 10 / 30 / 70 mm;{note}; "
             f"'late' is how much the validation joints RMSE still changed over the last fifth of the budget)", "",
             "| variant | seeds | " + " | ".join(head for _, head in keys) + " | late % |",
             "|---|---|" + "---:|" * (len(keys) + 1)]
    for row in rows:
        cells = [_cell(k, row[k], row.get(f"{k}_spread")) for k, _ in keys]
        late = _cell("late", row["late_change"], row["late_change_spread"])
        lines.append(f"| {row['variant']} | {','.join(str(s) for s in row['seeds'])} | " + " | ".join(cells) + f" | {late} |")
    if claims:
        lines += ["", "ours − base (joints): " + "; ".join(
            f"{c['bench']} {c['metric'].split()[-1]} {_cell(c['metric'], c['ours_minus_base'])} "
            f"(spread {_cell(c['metric'], c['combined_spread'])}: {c['verdict']})" for c in claims)]
    return "\n".join(lines) + "\n"


def format_text(rows: list[dict]) -> str:
    heads = ["variant"] + [f"{b[:3]}/{g[:3]} {label}" for b in BENCHES for g in GROUPS for _, label in METRICS]
    width = max(len(h) for h in heads) + 1
    lines = ["".join(h.rjust(width) for h in heads)]
    for row in rows:
        lines.append(row["variant"].rjust(width) + "".join(
            _cell(k, row[k], row.get(f"{k}_spread")).rjust(width) for k, _ in metric_keys()))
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
                spreads = [scale * r.get(f"{bench}_{group}_{key}_spread", 0.0) for r in rows]
                ax.bar(x + (k - 0.5) * width, values, width, yerr=spreads, capsize=3, label=group)
            ax.set_xticks(x, names, rotation=30)
            ax.set_title(f"{bench} benchmark: {label}")
            ax.legend(fontsize=8)
    fig.suptitle(title + ("; bars: mean, whiskers: seeds' range" if any(len(r["seeds"]) > 1 for r in rows) else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_curves(curves: list[tuple[str, str, list[float], list[float]]], path: Path, title: str) -> Path:
    """Every run's validation joints RMSE against samples seen: ``curves`` holds (variant, label,
    samples, values), a line per run, a colour per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    colours: dict[str, str] = {}
    runs_drawn: dict[str, int] = {}  # a variant's second seed dashed, its third dotted, ...
    for variant, label, samples, values in curves:
        colour = colours.setdefault(variant, f"C{len(colours)}")
        style = ("-", "--", ":", "-.")[runs_drawn.get(variant, 0) % 4]
        runs_drawn[variant] = runs_drawn.get(variant, 0) + 1
        ax.plot([s / 1e6 for s in samples], values, color=colour, alpha=0.85, linestyle=style, label=label)
    ax.set_xlabel("samples seen (millions)")
    ax.set_ylabel("validation joints RMSE (mm)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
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
    budget.add_argument("--budget-cpu-minutes", type=float, default=None, help="training process CPU minutes per variant")
    parser.add_argument("--init", default=None, help="training.train checkpoint every variant starts from")
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--seeds", default=None,
                        help="comma-separated training seeds, a run of every variant per seed (default: the config's seed)")
    parser.add_argument("--out", default="runs/ablation", help="run directories, table, chart")
    parser.add_argument("--config", default="cpu_default", help="base training config")
    parser.add_argument("--eval-frames", type=int, default=None, help="only the first N frames of each benchmark")
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads for the evaluation")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override every variant's config")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def parse_seeds(text: str | None) -> list[int | None]:
    if text is None:
        return [None]
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds: '{text}' is not a comma-separated list of integers") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"--seeds: '{text}' must name at least one seed, each once")
    return seeds


def budget_text(args) -> str:
    if args.budget_steps is not None:
        return f"{args.budget_steps} steps"
    if args.budget_cpu_minutes is not None:
        return f"{args.budget_cpu_minutes:g} CPU-min"
    return f"{args.budget_minutes:g} min"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    runs = {v: run_name(v) for v in variants}
    seeds = parse_seeds(args.seeds)
    extra = dict(parse_override(s) for s in args.set)
    if "seed" in extra and args.seeds is not None:
        raise SystemExit("give the seeds with --seeds, not --set seed=...")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[tuple[str, int | None], dict] = {}
    results: dict[str, list[dict]] = {v: [] for v in variants}
    curves: list[tuple[str, str, list[float], list[float]]] = []
    for seed in seeds:
        for variant in variants:
            run = runs[variant]
            tag = variant if seed is None else f"{variant} (seed {seed})"
            run_dir = run_directory(out, run, seed)
            result_path = run_dir / RESULT
            if (run, seed) not in done and result_path.exists():
                print(f"== {tag}: done earlier ({result_path})", flush=True)
                done[run, seed] = json.loads(result_path.read_text())
            if (run, seed) not in done:
                print(f"== {tag}: training run '{run_dir}'", flush=True)
                done[run, seed] = train_and_evaluate(run, args, extra, seed)
            r = dict(done[run, seed])
            r.setdefault("seed", r["config"].get("seed"))  # results written before --seeds carry it in the config
            samples, values = validation_curve(run_dir)
            r["late_change"] = late_change(samples, values)
            curves.append((variant, tag, samples, values))
            results[variant].append(r)
            print(f"== {tag}: {r['summary']['steps']} steps; joints RMSE common {r['common']['joints']['rmse_mm']:.1f} mm, "
                  f"tail {r['tail']['joints']['rmse_mm']:.1f} mm", flush=True)
    title = f"balanced-regression ablation ({args.config}, {budget_text(args)}{', warm start' if args.init else ''})"
    rows = table_rows(results)
    claims = claim_lines(rows)
    (out / TABLE_MD).write_text(format_markdown(rows, title, claims))
    write_chart(rows, out / CHART, title)
    write_curves(curves, out / CURVES, title)
    report = {"title": title, "budget": {"steps": args.budget_steps, "minutes": args.budget_minutes,
                                         "cpu_minutes": args.budget_cpu_minutes},
              "seeds": seeds, "init": args.init, "config": args.config,
              "benches": {"common": args.bench_common, "tail": args.bench_tail},
              "relevance": args.relevance, "prior": args.prior, "variants": results, "table": rows, "claim": claims,
              "files": {"table": str(out / TABLE_MD), "chart": str(out / CHART), "curves": str(out / CURVES)}}
    Path(args.json).write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(title)
    print(format_text(rows))
    for c in claims:
        print(f"ours - base, {c['bench']} {c['metric']}: {_cell(c['metric'], c['ours_minus_base'])} "
              f"(combined spread {_cell(c['metric'], c['combined_spread'])}): {c['verdict']}")
    print(f"wrote {args.json}, {out / TABLE_MD}, {out / CHART}, {out / CURVES}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
