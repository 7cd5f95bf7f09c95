"""The tracking solve against the network-only solve and the labeled fit, on real takes.

    python benchmarks/tracking_table.py [TAKE.c3d ...] [--corrupt none paper heavy]
        [--frames a:b] [--json out.json] [--reference] [--pig] [--variants ...]

Without takes: every shared real take (``../shared/data/c3d/01_01.c3d`` and
``../shared/data/c3d-subjects/*.c3d``); ``--pig`` adds the c3d.org suite's Plug-in Gait takes,
solved with the Plug-in Gait model and layout. Judge a change on the subjects other than 01_01
first (the shipped layout was made on 01_01).

For each take and corruption: ``evaluate-real`` (labels stripped, points shuffled, the
corruption applied) with the network only (``--no-track``), tracked (``--no-calibrate``),
tracked + calibrated (the default), and the fitter on the take's own labels (``--labeled``). With
``--reference`` also the fitter on the take's labels with a layout calibrated on those labels
(the best a blind solve can reach). Prints a markdown table: labeled-marker RMSE / median / PCK30,
labeling F1 and accuracy, the share of frames worse than 50 mm, the RMSE over the take's opening
half second (a calibration pose in most takes: CMU 01_01's T-pose), the longest stretch of frames
worse than 50 mm (seconds), frames/s end to end, and the RMSE over the reference's (with
``--reference``: how far the blind solve is from the best it could reach on that take).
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
BAD_FRAME_MM = 50.0
ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
PIG_MODEL = ROOT / "noisetail_addon" / "assets" / "models" / "landmarks_plug_in_gait.onnx"


def shared_real_takes() -> list[Path]:
    """01_01 (the subject the shipped layout was made on) last, the other subjects first."""
    others = sorted((SHARED / "c3d-subjects").glob("*.c3d"))
    first = SHARED / "c3d" / "01_01.c3d"
    return others + ([first] if first.exists() else [])


def longest_bad_stretch_s(report: dict) -> float | None:
    per_frame = report.get("per_frame_rmse_mm")
    fps = report.get("fps")
    if not per_frame or not fps:
        return None
    longest = run = 0
    for value in per_frame:
        run = run + 1 if (value is not None and np.isfinite(value) and value > BAD_FRAME_MM) else 0
        longest = max(longest, run)
    return longest / fps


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
            "opening_rmse_mm": _opening_rmse(report), "longest_bad_s": longest_bad_stretch_s(report),
            "wall_s": wall, "frames": report["frames"], "frames_per_s": report["frames"] / wall if wall > 0 else None,
            "calibration": (report.get("solve") or {}).get("calibration")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("takes", nargs="*", help="labeled takes (default: every shared real take)")
    ap.add_argument("--pig", action="store_true", help="also the suite's Plug-in Gait takes, with the PiG model")
    ap.add_argument("--pig-only", action="store_true", help="only the suite's Plug-in Gait takes (with the PiG model)")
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

    takes = [] if args.pig_only else [(Path(t), None) for t in args.takes] or [(t, None) for t in shared_real_takes()]
    if args.pig or args.pig_only:
        from plug_in_gait_table import DEFAULT_SUITE, find_pig_takes
        takes += [(path, PIG_MODEL) for path, _ in find_pig_takes(Path(DEFAULT_SUITE))[0]]
    models = {}
    rows = []
    for take, model_path in takes:
        model = models.setdefault(model_path, open_landmark_model(model_path))
        take_rows = []
        reference = None
        if args.reference:
            body = load_body(None)
            layout_name = "plug_in_gait" if model_path is not None else "cmu41"
            calibrated = calibrate_layout(body, load_layout(layout_name, body), read_take(take),
                                          CalibrationOptions()).layout
            reference = run(str(take), None, "labeled, layout calibrated on the take's labels", args.frames, model,
                            reference_layout=calibrated)
            print(json.dumps(reference), flush=True)
        for corrupt in args.corrupt:
            for variant in args.variants:
                take_rows.append(run(str(take), None if corrupt == "none" else corrupt, variant, args.frames, model))
                print(json.dumps(take_rows[-1]), flush=True)
        if reference is not None:
            for r in take_rows:
                r["vs_reference"] = r["rmse_mm"] / reference["rmse_mm"] if reference["rmse_mm"] else None
            take_rows.append(reference)
        rows += take_rows

    def fmt(value, spec):
        return "–" if value is None else format(value, spec)

    print("\n| take | corruption | solve | RMSE mm | median mm | PCK30 % | labeling F1 % | accuracy % | "
          "frames > 50 mm % | longest > 50 mm s | opening 0.5 s RMSE mm | x reference | frames/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['take']} | {r['corrupt']} | {r['variant']} | {fmt(r['rmse_mm'], '.1f')} | "
              f"{fmt(r['median_mm'], '.1f')} | {fmt(r['pck30'], '.1f')} | "
              f"{fmt(None if r['f1'] is None else r['f1'] * 100, '.2f')} | "
              f"{fmt(None if r['accuracy'] is None else r['accuracy'] * 100, '.2f')} | "
              f"{fmt(r['frames_over_50mm_pct'], '.1f')} | {fmt(r['longest_bad_s'], '.2f')} | "
              f"{fmt(r['opening_rmse_mm'], '.1f')} | {fmt(r.get('vs_reference'), '.2f')} | "
              f"{fmt(r['frames_per_s'], '.0f')} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
