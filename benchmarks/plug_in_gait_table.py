"""Plug-in Gait takes of the c3d.org sample suite: the labeled reference and the blind solve, per layout.

    python benchmarks/plug_in_gait_table.py [TAKE.c3d ...] [--suite ../shared/data/c3d-suite]
        [--model M.onnx] [--layout cmu41 plug_in_gait] [--frames 0:600] [--out DIR]
        [--min-pig 30] [--no-cross-score] [--timeout 1200]

Without takes, finds the suite's full-body Plug-in Gait (PiG) takes by their labels: at least
``--min-pig`` of PiG's 39 full-body markers (LFRA/RFRA count for LFRM/RFRM). For each take and
layout it runs ``python -m noisetail_addon evaluate-real`` twice, each in its own process (a take
that fails is a row with the error, not a crash):

* the labeled reference: ``--labeled --layout L`` (the fitter alone on the take's own labels);
* the blind solve: ``--layout L [--model M]`` (labels stripped, points shuffled, the tracking solve).

A landmark model predicts its own layout's landmarks, and the solve refuses a layout other than the
model's (``core.pipeline.model_landmarks``: "the model's landmarks (65) do not match layout ...").
For such a layout the table then also gives (unless ``--no-cross-score``) the blind solve made with
the model's own layout, scored at layout L's marker sites on the solved body (same input cloud and
seed as evaluate-real; the labeling F1 is that solve's, over the model layout's markers).

Prints a Markdown table (take, lab/system, frames, markers matched, labeled RMSE/median, blind
RMSE/median/PCK30, labeling F1, the network alone's worst-frame RMSE over the take's opening) and
writes every evaluate-real JSON, the rows (``table.json``) and the table (``table.md``) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SUITE = REPO.parent / "shared" / "data" / "c3d-suite"
# Vicon Plug-in Gait full body (39 markers, the UPA/FRM variant).
PIG_LABELS = ("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAK LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM "
              "RWRA RWRB RFIN LASI RASI LPSI RPSI LTHI LKNE LTIB LANK LHEE LTOE RTHI RKNE RTIB RANK RHEE RTOE").split()
PIG_ALTERNATIVES = {"LFRM": ("LFRA",), "RFRM": ("RFRA",)}
MIN_PIG = 30


def pig_count(labels) -> int:
    """How many of the 39 PiG full-body markers a take's labels name."""
    names = {str(label).upper() for label in labels or []}
    return sum(1 for m in PIG_LABELS if m in names or any(a in names for a in PIG_ALTERNATIVES.get(m, ())))


def find_pig_takes(suite: Path, min_pig: int = MIN_PIG) -> tuple[list[tuple[Path, int]], list[tuple[Path, str]]]:
    """([(path, PiG markers named)], [(path, read error)]) over every .c3d under ``suite``."""
    from noisetail_addon.core.io import read_take

    found, unreadable = [], []
    for path in sorted(p for p in suite.rglob("*") if p.suffix.lower() == ".c3d"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                take = read_take(path)
        except Exception as exc:  # noqa: BLE001 - a file the reader refuses is simply not a candidate
            unreadable.append((path, f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"))
            continue
        count = pig_count(take.labels)
        if count >= min_pig:
            found.append((path, count))
    return found, unreadable


def lab_system(path: Path, suite: Path | None) -> str:
    """Who wrote the file: MANUFACTURER:COMPANY/SOFTWARE/VERSION_LABEL and SUBJECTS:MARKER_SETS
    when the file has them, else the suite folder (sample_00's folders are named by vendor)."""
    parts = []
    try:
        import os

        from noisetail_addon.core.io import c3d

        with open(path, "rb") as handle:
            head, number_format, start = c3d._read_head(handle, os.path.getsize(path), path)
        params = c3d._read_parameters(head, start, number_format, path)

        def text(key):
            p = params.get(key)
            if p is None or p.type_code != -1:
                return ""
            return " ".join(p.raw.decode("latin-1").split())

        company, software, version = text("MANUFACTURER:COMPANY"), text("MANUFACTURER:SOFTWARE"), \
            text("MANUFACTURER:VERSION_LABEL")
        maker = software if company and software.startswith(company) else " ".join(s for s in (company, software) if s)
        writer = " ".join(s for s in (maker, version) if s)
        if writer:
            parts.append(writer)
        marker_set = text("SUBJECTS:MARKER_SETS")
        if marker_set:
            parts.append(f"marker set {marker_set}")
    except Exception:  # noqa: BLE001 - the column is informative only
        pass
    try:
        rel = path.relative_to(suite) if suite else path
        folder = " / ".join(rel.parts[:-1])
    except ValueError:
        folder = path.parent.name
    return f"{folder}: " + ", ".join(parts) if parts else folder


def run_cli(take: Path, out_json: Path, *, labeled: bool, layout: str, frames: str | None, model: str | None,
            timeout: float) -> dict:
    """One ``evaluate-real`` in its own process: the report, or {"error": ...}."""
    cmd = [sys.executable, "-m", "noisetail_addon", "evaluate-real", str(take), "--json", str(out_json),
           "--layout", layout, "--quiet"]
    if frames:
        cmd += ["--frames", frames]
    if labeled:
        cmd.append("--labeled")
    elif model:
        cmd += ["--model", model]
    out_json.unlink(missing_ok=True)
    started = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "wall_s": time.perf_counter() - started}
    wall = time.perf_counter() - started
    if proc.returncode != 0 or not out_json.exists():
        lines = [ln for ln in (proc.stderr + "\n" + proc.stdout).splitlines() if ln.strip()]
        message = next((ln for ln in reversed(lines) if "error" in ln.lower()), lines[-1] if lines else "")
        return {"error": f"exit {proc.returncode}: {message.strip()[:300]}", "wall_s": wall}
    report = json.loads(out_json.read_text())
    report["_wall_s"] = wall
    return report


def cross_score(take_path: Path, layout_name: str, model_path: str | None, frames: str | None, out_json: Path,
                seed: int = 0) -> dict:
    """The blind solve with the model's own layout (exactly evaluate-real's input: the take's
    points matched to that layout, labels stripped, shuffled with ``seed``), its solved body
    scored at ``layout_name``'s marker sites against the take's labels."""
    import numpy as np

    from noisetail_addon.core.evaluate_real import (frame_error_shares, labeling_metrics, marker_metrics,
                                                    unlabeled_take)
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import LayoutLandmarks, load_layout
    from noisetail_addon.core.layouts.matching import marker_columns, match_markers
    from noisetail_addon.core.pipeline import (SolveOptions, frame_slice, resolve_body, resolve_layout,
                                               open_landmark_model, solve_take)

    started = time.perf_counter()
    model = open_landmark_model(model_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        take = read_take(take_path)
    sl = frame_slice(frames, take.num_frames)
    if sl != slice(0, take.num_frames):
        take = take.subset(sl)
    body = resolve_body(None)
    model_layout = resolve_layout(None, body, model)
    scored_layout = load_layout(layout_name, body)
    model_truth = match_markers(model_layout, take)
    rng = np.random.default_rng(seed)
    ghosts = [np.zeros((0, 3))] * take.num_frames
    solve_input, point_truth = unlabeled_take(take, model_truth, ghosts, rng)
    result = solve_take(solve_input, model, body, model_layout, None, SolveOptions())
    solved = result.solved[:, None]
    landmarks = LayoutLandmarks(body, scored_layout)
    pred = landmarks.compute(np.asarray(result.betas)[None], result.poses, result.trans).markers
    truth = match_markers(scored_layout, take)
    recorded = np.isfinite(truth).all(-1)
    # The same solve scored with its own layout: must equal evaluate-real's blind row for it.
    own = marker_metrics(result.fitted_landmarks[:, :model_layout.num_markers], model_truth,
                         np.isfinite(model_truth).all(-1) & solved, model_layout.marker_labels)
    report = {"take": str(take_path), "mode": f"blind solve with the model's layout '{model_layout.name}', "
                                              f"scored at layout '{scored_layout.name}''s marker sites",
              "layout": scored_layout.name, "solve_layout": model_layout.name, "frames": int(take.num_frames),
              "frames_solved": int(result.solved.sum()),
              "markers_matched": int((np.array(marker_columns(scored_layout, take.labels)) >= 0).sum()),
              "all_recorded": marker_metrics(pred, truth, recorded & solved, scored_layout.marker_labels),
              "solve_layout_all_recorded": own,
              "frame_errors": frame_error_shares(pred, truth, recorded & solved), "fps": float(take.fps)}
    if result.point_labels is not None:
        report["labeling"] = labeling_metrics(result.point_labels, point_truth)
    report["_wall_s"] = time.perf_counter() - started
    out_json.write_text(json.dumps(report, indent=1) + "\n")
    return report


def _short(text: str, limit: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _metric(report: dict | None, key: str):
    if not report or "error" in report:
        return None
    return (report.get("all_recorded") or {}).get(key)


def make_row(take: Path, suite: Path | None, layout: str, labeled: dict, blind: dict, cross: dict | None,
             matched_fallback: tuple[int, int] | None) -> dict:
    from noisetail_addon.core.layouts import load_layout

    num_markers = load_layout(layout).num_markers
    blind_used = blind if "error" not in blind else (cross or blind)
    matched = next((r.get("markers_matched") for r in (labeled, blind, cross or {}) if r and "markers_matched" in r),
                   None)
    if matched is None and matched_fallback:
        matched = matched_fallback[0]
    network = blind.get("network") if "error" not in blind else None
    notes = []
    for name, r in (("labeled", labeled), ("blind", blind)):
        if "error" in r:
            notes.append(f"{name}: {_short(r['error'])}")
    if cross is not None and "error" not in blind:
        cross = None
    if cross is not None:
        if "error" in cross:
            notes.append(f"cross-scored: {_short(cross['error'])}")
        else:
            notes.append(f"blind = the '{cross['solve_layout']}' blind solve scored at {layout}'s sites "
                         f"(own-layout RMSE {cross['solve_layout_all_recorded'].get('rmse_mm', float('nan')):.1f} mm)")
    frames = next((r.get("frames") for r in (labeled, blind, cross or {}) if r and "frames" in r), None)
    fps = next((r.get("fps") for r in (labeled, blind, cross or {}) if r and "fps" in r), None)
    lab = (blind_used or {}).get("labeling") or {}
    return {"take": take.name, "path": str(take), "lab_system": lab_system(take, suite), "layout": layout,
            "frames": frames, "fps": fps, "markers_matched": matched, "layout_markers": num_markers,
            "labeled_rmse_mm": _metric(labeled, "rmse_mm"), "labeled_median_mm": _metric(labeled, "median_mm"),
            "blind_rmse_mm": _metric(blind_used, "rmse_mm"), "blind_median_mm": _metric(blind_used, "median_mm"),
            "blind_pck30": _metric(blind_used, "pck30mm"), "labeling_f1": lab.get("f1"),
            "network_opening_max_frame_rmse_mm": (network or {}).get("opening_max_frame_rmse_mm"),
            "network_opening_frames": (network or {}).get("opening_frames"),
            "blind_is_cross_scored": cross is not None and "error" not in cross, "notes": "; ".join(notes)}


def markdown(rows: list[dict]) -> str:
    def f(value, spec=".1f", scale=1.0):
        return "–" if value is None else format(value * scale, spec)

    lines = ["| take | lab / system | layout | frames | markers matched | labeled RMSE / median mm | "
             "blind RMSE / median mm | blind PCK30 % | labeling F1 % | network opening worst-frame RMSE mm | notes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        frames = "–" if r["frames"] is None else f"{r['frames']}" + (f" @ {r['fps']:g} Hz" if r.get("fps") else "")
        matched = "–" if r["markers_matched"] is None else f"{r['markers_matched']}/{r['layout_markers']}"
        blind_mark = "*" if r.get("blind_is_cross_scored") else ""
        lines.append(
            f"| {r['take']} | {r['lab_system']} | {r['layout']} | {frames} | {matched} | "
            f"{f(r['labeled_rmse_mm'])} / {f(r['labeled_median_mm'])} | "
            f"{f(r['blind_rmse_mm'])} / {f(r['blind_median_mm'])}{blind_mark} | {f(r['blind_pck30'])}{blind_mark} | "
            f"{f(r['labeling_f1'], '.2f', 100)}{blind_mark} | {f(r['network_opening_max_frame_rmse_mm'])} | "
            f"{r['notes'].replace('|', '/')} |")
    if any(r.get("blind_is_cross_scored") for r in rows):
        lines.append("")
        lines.append("\\* the model's layout differs from the row's: the blind solve was made with the model's own "
                     "layout and its solved body scored at the row layout's marker sites (F1: that solve's labeling).")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("takes", nargs="*", help="takes to run (default: the suite's full-body PiG takes)")
    ap.add_argument("--suite", default=str(DEFAULT_SUITE), help="the c3d.org sample suite folder")
    ap.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    ap.add_argument("--layout", "--layouts", dest="layouts", nargs="+", default=["cmu41", "plug_in_gait"],
                    help="layouts to run (default: cmu41 plug_in_gait)")
    ap.add_argument("--frames", default="0:600", help="frame range start:stop (default 0:600; '' = all)")
    ap.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "noisetail_plug_in_gait_table"),
                    help="folder for the JSONs and the table (default: a folder in the temp dir)")
    ap.add_argument("--min-pig", type=int, default=MIN_PIG, help="PiG markers a take must name (of 39)")
    ap.add_argument("--no-cross-score", action="store_true",
                    help="do not score the model-layout blind solve at another layout's sites")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per evaluate-real run")
    args = ap.parse_args(argv)

    sys.path.insert(0, str(REPO))
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts import load_layout
    from noisetail_addon.core.layouts.matching import marker_columns

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suite = Path(args.suite)
    if args.takes:
        takes = [(Path(t), None) for t in args.takes]
    else:
        if not suite.is_dir():
            print(f"error: no takes given and the suite folder {suite} is absent", file=sys.stderr)
            return 2
        found, unreadable = find_pig_takes(suite, args.min_pig)
        takes = [(p, n) for p, n in found]
        print(f"{len(found)} full-body Plug-in Gait take(s) (>= {args.min_pig} of 39 PiG markers) in {suite}; "
              f"{len(unreadable)} file(s) the reader refuses", flush=True)
        for p, n in found:
            print(f"  {p.relative_to(suite)}: {n}/39", flush=True)
    frames = args.frames or None
    model_layout = None
    if not args.no_cross_score:
        try:
            from noisetail_addon.core.pipeline import open_landmark_model

            meta = getattr(open_landmark_model(args.model), "metadata", None)
            model_layout = getattr(meta, "layout", None)
        except Exception as exc:  # noqa: BLE001
            print(f"warning: cannot open the model to read its layout ({exc})", file=sys.stderr)

    rows = []
    for take, _ in takes:
        stem = take.stem.replace(" ", "_")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                labels = read_take(take).labels
        except Exception as exc:  # noqa: BLE001
            labels = None
            print(f"{take}: unreadable ({exc})", flush=True)
        for layout in args.layouts:
            matched = None
            try:
                lay = load_layout(layout)
                if labels is not None:
                    matched = (int(sum(i >= 0 for i in marker_columns(lay, labels))), lay.num_markers)
            except Exception as exc:  # noqa: BLE001
                rows.append({"take": take.name, "path": str(take), "lab_system": lab_system(take, suite),
                             "layout": layout, "frames": None, "fps": None, "markers_matched": None,
                             "layout_markers": None, "labeled_rmse_mm": None, "labeled_median_mm": None,
                             "blind_rmse_mm": None, "blind_median_mm": None, "blind_pck30": None, "labeling_f1": None,
                             "network_opening_max_frame_rmse_mm": None, "network_opening_frames": None,
                             "blind_is_cross_scored": False, "notes": f"layout: {exc}"})
                continue
            base = out / f"{stem}.{layout}"
            labeled = run_cli(take, Path(f"{base}.labeled.json"), labeled=True, layout=layout, frames=frames,
                              model=args.model, timeout=args.timeout)
            print(f"{take.name} [{layout}] labeled: {labeled.get('error') or 'ok'} "
                  f"({labeled.get('_wall_s', labeled.get('wall_s', 0)):.0f} s)", flush=True)
            blind = run_cli(take, Path(f"{base}.blind.json"), labeled=False, layout=layout, frames=frames,
                            model=args.model, timeout=args.timeout)
            print(f"{take.name} [{layout}] blind: {blind.get('error') or 'ok'} "
                  f"({blind.get('_wall_s', blind.get('wall_s', 0)):.0f} s)", flush=True)
            cross = None
            if "error" in blind and model_layout and layout != model_layout and not args.no_cross_score:
                try:
                    cross = cross_score(take, layout, args.model, frames,
                                        Path(f"{base}.blind_scored_on_{model_layout}_solve.json"))
                except Exception as exc:  # noqa: BLE001
                    cross = {"error": f"{type(exc).__name__}: {str(exc)[:300]}"}
                print(f"{take.name} [{layout}] cross-scored on the {model_layout} solve: "
                      f"{cross.get('error') or 'ok'}", flush=True)
            try:
                rows.append(make_row(take, suite, layout, labeled, blind, cross, matched))
            except Exception as exc:  # noqa: BLE001
                rows.append({"take": take.name, "path": str(take), "lab_system": "", "layout": layout,
                             "frames": None, "fps": None, "markers_matched": None, "layout_markers": None,
                             "labeled_rmse_mm": None, "labeled_median_mm": None, "blind_rmse_mm": None,
                             "blind_median_mm": None, "blind_pck30": None, "labeling_f1": None,
                             "network_opening_max_frame_rmse_mm": None, "network_opening_frames": None,
                             "blind_is_cross_scored": False, "notes": f"row: {type(exc).__name__}: {exc}"})
    table = markdown(rows)
    print()
    print(table)
    (out / "table.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "table.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
