"""The tracking solve against the network-only solve and the labeled fit, on real takes.

    python benchmarks/tracking_table.py TAKE.c3d [TAKE2.c3d ...] [--corrupt none paper heavy]
        [--frames a:b] [--json out.json] [--reference]

For each take and corruption: ``evaluate-real`` (labels stripped, points shuffled, the
corruption applied) with the network only (``--no-track``), tracked (``--no-calibrate``),
tracked + calibrated (the default), and the fitter on the take's own labels (``--labeled``). With
``--reference`` also the fitter on the take's labels with a layout calibrated on those labels
(the best a blind solve can reach). Prints a markdown table: labeled-marker RMSE / median / PCK30,
labeling F1 and accuracy, the share of frames worse than 50 mm, the RMSE over the take's opening
half second (a calibration pose in most takes: CMU 01_01's T-pose), and the wall time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

VARIANTS = {
    "network only": dict(labeled=False, track=False, calibrate=False),
    "tracked": dict(labeled=False, track=True, calibrate=False),
    "tracked + calibrated": dict(labeled=False, track=True, calibrate=True),
    "labeled": dict(labeled=True, track=False, calibrate=False),
}
OPENING_S = 0.5


def _opening_rmse(report: dict) -> float | None:
    per_frame = report.get("per_frame_rmse_mm")
    fps = report.get("fps")
    if not per_frame or not fps:
        return None
    n = max(1, int(round(OPENING_S * fps)))
    values = np.array(per_frame[:n], dtype=float)
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values ** 2))) if values.size else None


def run(take_path: str, corrupt: str | None, variant: str, frames, model, reference_layout=None) -> dict:
    from noisetail_addon.core.evaluate_real import evaluate_real
    from noisetail_addon.core.pipeline import SolveOptions

    v = VARIANTS[variant] if variant in VARIANTS else dict(labeled=True, track=False, calibrate=False)
    started = time.perf_counter()
    report = evaluate_real(take_path, None if v["labeled"] else model, labeled=v["labeled"], corrupt=corrupt,
                           frames=frames, layout=reference_layout,
                           options=SolveOptions(track=v["track"], calibrate=v["calibrate"]))
    wall = time.perf_counter() - started
    a = report["all_recorded"]
    lab = report.get("labeling", {})
    return {"take": Path(take_path).name, "corrupt": corrupt or "none", "variant": variant,
            "rmse_mm": a.get("rmse_mm"), "median_mm": a.get("median_mm"), "pck30": a.get("pck30mm"),
            "f1": lab.get("f1"), "accuracy": lab.get("accuracy"),
            "frames_over_50mm_pct": report["frame_errors"].get("frames_over_50mm_pct"),
            "opening_rmse_mm": _opening_rmse(report), "wall_s": wall, "frames": report["frames"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("takes", nargs="+")
    ap.add_argument("--corrupt", nargs="+", default=["none"], choices=("none", "paper", "heavy"))
    ap.add_argument("--frames", default=None)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--reference", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import load_layout
    from noisetail_addon.core.layouts.calibrate import CalibrationOptions, calibrate_layout
    from noisetail_addon.core.pipeline import open_landmark_model

    model = open_landmark_model()
    rows = []
    for take in args.takes:
        for corrupt in args.corrupt:
            for variant in args.variants:
                rows.append(run(take, None if corrupt == "none" else corrupt, variant, args.frames, model))
                print(json.dumps(rows[-1]), flush=True)
        if args.reference:
            body = load_body(None)
            calibrated = calibrate_layout(body, load_layout("cmu41", body), read_take(take), CalibrationOptions()).layout
            rows.append(run(take, None, "labeled, layout calibrated on the take's labels", args.frames, model,
                            reference_layout=calibrated))
            print(json.dumps(rows[-1]), flush=True)

    def fmt(value, spec):
        return "–" if value is None else format(value, spec)

    print("\n| take | corruption | solve | RMSE mm | median mm | PCK30 % | labeling F1 % | accuracy % | "
          "frames > 50 mm % | opening 0.5 s RMSE mm | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['take']} | {r['corrupt']} | {r['variant']} | {fmt(r['rmse_mm'], '.1f')} | "
              f"{fmt(r['median_mm'], '.1f')} | {fmt(r['pck30'], '.1f')} | "
              f"{fmt(None if r['f1'] is None else r['f1'] * 100, '.2f')} | "
              f"{fmt(None if r['accuracy'] is None else r['accuracy'] * 100, '.2f')} | "
              f"{fmt(r['frames_over_50mm_pct'], '.1f')} | {fmt(r['opening_rmse_mm'], '.1f')} | {r['wall_s']:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
