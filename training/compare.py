"""A budgeted comparison of trained landmark models: every entry exported to ONNX and measured the
same way, one Markdown table and one curve plot.

    python -m training.compare --out DIR \\
        --entry "UNet 30 CPU-min=RUN_UNET/cpu_30min.pt" --entry "points 100 CPU-min=RUN_PTS/last.pt" \\
        --bench common/paper=VAL_PAPER --bench tail/paper=TAIL_PAPER ... \\
        [--take ../shared/data/c3d/01_01.c3d] [--frames 0:1200] [--curve NAME=RUN_DIR ...]
        [--real-takes] [--real-take T.c3d ...]

Per entry: ``training.evaluate`` on every benchset (joint RMSE, PCK3, marker labeling accuracy),
latency at batch 1 and 64 through the run-time ``LandmarkModel`` (``core.bench``), and, with
``--take``, the blind solve of that real recording (``evaluate-real``: the tracking solve's marker
RMSE and labeling F1, plus the landmark model alone on the take's opening calibration pose).
Writes ``DIR/compare.json``, ``DIR/compare.md`` and, with ``--curve``, ``DIR/curves.png``
(validation joint RMSE against CPU-minutes from each run's ``val_log.csv``). An entry that is
already exported (``.onnx``) is evaluated as it is.

``--real-takes`` (every shared CMU-set take) / ``--real-take`` (repeatable): the network alone on
each real take, per limb (``training.evaluate.real_take_report``: markers on their own points,
legs / arms / feet swapped, half turn, mirrored). Issue 23: a candidate is judged on these before
the synthetic figures, so their table comes first in ``compare.md``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import sys
from pathlib import Path


def export_entry(checkpoint: Path, out: Path) -> Path:
    """A checkpoint -> ONNX (with its training record); an .onnx path is used as it is."""
    if checkpoint.suffix == ".onnx":
        return checkpoint
    from training.export import export_model, load_checkpoint_model, parity_error, training_summary

    net, ckpt = load_checkpoint_model(checkpoint)
    path = export_model(net, out, training=training_summary(ckpt))
    error = parity_error(net, path)
    if error > 1e-4:
        raise RuntimeError(f"{checkpoint}: torch vs ONNX Runtime differ by {error:.2e}")
    return path


def measure(name: str, model_path: Path, benches: dict[str, str], take: str | None, frames: str | None,
            out: Path, threads: int, real_takes=()) -> dict:
    from noisetail_addon.core.bench import run_bench
    from training.evaluate import evaluate, real_take_report

    row: dict = {"name": name, "model": str(model_path), "benches": {}, "real_takes": {}}
    for real in real_takes:
        report = real_take_report(model_path, real)
        row["real_takes"][Path(real).name] = report
        print(f"  {name} / {Path(real).name} (network alone): markers on own {_mm(report['markers_on_own_pct'])} %, "
              f"legs swapped {_mm(report['swaps_pct']['legs_swapped'])} %", flush=True)
    for bench_name, bench_dir in benches.items():
        report = evaluate(model_path, bench_dir, threads=threads, latency_frames=0)
        row["benches"][bench_name] = {
            "joints_rmse_mm": report["joints"]["rmse_mm"], "joints_pck3": report["joints"]["pck3"],
            "markers_rmse_mm": report["markers"]["rmse_mm"], "markers_pck3": report["markers"]["pck3"],
            "labeling_accuracy": (report.get("labeling") or {}).get("accuracy"),
            "frames": report["frames"]}
        print(f"  {name} / {bench_name}: joints {report['joints']['rmse_mm']:.1f} mm, PCK3 "
              f"{100 * report['joints']['pck3']:.1f} %", flush=True)
    bench = run_bench(model_path, threads=threads, frames=300, batch=64)
    row["latency"] = {"batch1_median_ms": bench["latency_batch1_ms"]["median"],
                      "batch1_p99_ms": bench["latency_batch1_ms"]["p99"],
                      "batch64_ms_per_frame": 1e3 / bench["throughput"]["frames_per_s"],
                      "threads": threads, "load_average": bench["machine"].get("load_average")}
    if take:
        from noisetail_addon.core.evaluate_real import evaluate_real
        from noisetail_addon.core.pipeline import open_landmark_model

        report = evaluate_real(take, open_landmark_model(model_path), frames=frames)
        (out / f"{_slug(name)}_take.json").write_text(json.dumps(report, indent=1) + "\n")
        net = report.get("network", {})
        row["take"] = {"path": take, "frames": report["frames"],
                       "rmse_mm": report["all_recorded"].get("rmse_mm"),
                       "median_mm": report["all_recorded"].get("median_mm"),
                       "labeling_f1": (report.get("labeling") or {}).get("f1"),
                       "network_rmse_mm": (net.get("markers") or {}).get("rmse_mm"),
                       "opening_max_frame_rmse_mm": net.get("opening_max_frame_rmse_mm")}
        print(f"  {name} / {Path(take).name}: RMSE {row['take']['rmse_mm']:.1f} mm, labeling F1 "
              f"{100 * (row['take']['labeling_f1'] or 0):.1f} %", flush=True)
    return row


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")


def _pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def _mm(value) -> str:
    return "–" if value is None else f"{value:.1f}"


def real_takes_markdown(rows: list[dict]) -> str:
    """One table per entry of the network alone on the real takes (empty without real takes)."""
    from training.evaluate import real_takes_table

    parts = [f"**{row['name']}**, the network alone on real takes:\n\n{real_takes_table(row['real_takes'])}\n"
             for row in rows if row.get("real_takes")]
    return "\n".join(parts)


def markdown(rows: list[dict]) -> str:
    bench_names = list(rows[0]["benches"]) if rows else []
    real = real_takes_markdown(rows)
    lines = [real] if real else []
    head = ["model"] + [f"{b} joint RMSE / PCK3 / label acc" for b in bench_names]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for row in rows:
        cells = [row["name"]]
        for b in bench_names:
            m = row["benches"][b]
            cells.append(f"{_mm(m['joints_rmse_mm'])} / {_pct(m['joints_pck3'])} / {_pct(m['labeling_accuracy'])}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| model | batch 1 median / p99 ms | batch 64 ms/frame | take | blind solve RMSE / median mm | "
                 "labeling F1 % | model alone: marker RMSE mm, worst opening frame mm |")
    lines.append("|---|---|---|---|---|---|---|")
    for row in rows:
        lat, take = row["latency"], row.get("take") or {}
        lines.append(f"| {row['name']} | {lat['batch1_median_ms']:.2f} / {lat['batch1_p99_ms']:.2f} | "
                     f"{lat['batch64_ms_per_frame']:.2f} | {Path(take.get('path', '–')).name} "
                     f"({take.get('frames', '–')} frames) | {_mm(take.get('rmse_mm'))} / {_mm(take.get('median_mm'))} | "
                     f"{_pct(take.get('labeling_f1'))} | {_mm(take.get('network_rmse_mm'))}, "
                     f"{_mm(take.get('opening_max_frame_rmse_mm'))} |")
    return "\n".join(lines) + "\n"


def plot_curves(curves: dict[str, str], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.trainer import read_val_log

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for name, run in curves.items():
        rows = read_val_log(run)
        if not rows or "cpu_s" not in rows[0]:
            continue
        cpu = [float(r["cpu_s"]) / 60 for r in rows]
        axes[0].plot(cpu, [float(r["joints_rmse_mm"]) for r in rows], marker=".", label=name)
        axes[1].plot(cpu, [100 * float(r["joints_pck3"]) for r in rows], marker=".", label=name)
    axes[0].set_yscale("log"), axes[0].set_ylabel("validation joint RMSE (mm)")
    axes[1].set_ylabel("validation joint PCK3 (%)")
    for ax in axes:
        ax.set_xlabel("CPU-minutes (process CPU time)"), ax.grid(alpha=0.3), ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _pairs(values: list[str], what: str) -> dict[str, str]:
    out = {}
    for value in values:
        if "=" not in value:
            raise SystemExit(f"--{what} takes NAME=PATH, got {value!r}")
        name, path = value.split("=", 1)
        out[name.strip()] = path.strip()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.compare", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--entry", action="append", default=[], help="NAME=CHECKPOINT.pt or NAME=MODEL.onnx")
    parser.add_argument("--bench", action="append", default=[], help="NAME=BENCHSET_DIR")
    parser.add_argument("--curve", action="append", default=[], help="NAME=RUN_DIR (its val_log.csv)")
    parser.add_argument("--take", default=None, help="a labeled real recording to solve blind")
    parser.add_argument("--frames", default=None, help="frame range of the take (start:stop); all by default")
    parser.add_argument("--real-takes", action="store_true", help="every shared CMU-set real take: the network alone")
    parser.add_argument("--real-take", action="append", default=[], help="a labeled real take: the network alone")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    from training.evaluate import shared_real_takes

    real_takes = [Path(t) for t in args.real_take] + (shared_real_takes() if args.real_takes else [])
    missing = [str(t) for t in real_takes if not t.exists()]
    if missing or (args.real_takes and not shared_real_takes()):
        raise SystemExit(f"--real-take(s): not found: {', '.join(missing) or 'no shared .c3d take'}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    entries, benches = _pairs(args.entry, "entry"), _pairs(args.bench, "bench")
    rows = []
    for name, checkpoint in entries.items():
        print(f"{name}: {checkpoint}", flush=True)
        model = export_entry(Path(checkpoint), out / f"{_slug(name)}.onnx")
        rows.append(measure(name, model, benches, args.take, args.frames, out, args.threads, real_takes))
        (out / "compare.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "compare.md").write_text(markdown(rows))
    print(markdown(rows))
    if args.curve:
        print(f"wrote {plot_curves(_pairs(args.curve, 'curve'), out / 'curves.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
