"""Evaluate an ONNX landmark model on a benchmark set, and on real labeled takes.

    python -m training.evaluate --model M.onnx --bench DIR [--json out.json] [--threads 2] [--batch 64]
                                [--frames N] [--latency-frames 100]
    python -m training.evaluate --model M.onnx --real-takes [--take T.c3d ...] [--json out.json]

``DIR`` is any directory written by ``python -m training.data benchset`` (``bench.json`` + shards of
input clouds and ground-truth landmarks). The model runs through the run-time path
(``noisetail_addon.core.infer.LandmarkModel``: core normalization and rendering, ONNX Runtime, inverse
normalization), so this measures what users get. Landmarks are matched by label: the metrics cover
the labels the model and the set share, split into markers and joints by the model's layout.

Printed: the metrics table (``training.metrics``: RMSE, JPE, PCK1/3/7, rmse3 for markers, joints,
all) and inference time. JSON keys: ``markers``/``joints``/``all`` -> {rmse_mm, jpe_mm, pck1, pck3,
pck7, rmse3, samples, landmarks}, ``frames``, ``inference_ms`` {per_frame_batched, batch,
batch1_median, batch1_p99, threads}, ``sigma`` (how well the predicted spread ranks the errors),
``labeling`` (``training.metrics.labeling_metrics``: the share of real marker points the predicted
markers label right, ghosts labeled, and for a point model its own assignment's accuracy),
``model``, ``bench``, ``preset``.

Real takes (issue 23: a candidate model is judged on these first): ``--take`` (repeatable) or
``--real-takes`` (every CMU-set take of the shared data, ``shared_real_takes``) runs the network
alone on each (labels stripped, points shuffled, no tracking) and scores it per limb
(``noisetail_addon.core.infer.real_check``): the share of frames whose markers all land on their own
recorded points (within 30 mm), per limb, and the swap rates (legs, arms, feet swapped; turned
half a turn; mirrored). JSON: ``real_takes`` -> {take name: report}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from noisetail_addon.core.infer import LandmarkModel
from noisetail_addon.core.infer.real_check import (
    LANDING_RADIUS_M, LIMBS, limb_groups, limb_report, with_asymmetry_heights_swapped,
)
from training.metrics import format_table, labeling_metrics, landmark_errors_mm, landmark_metrics


def load_bench(directory: str | Path, frames: int | None = None) -> tuple[dict, dict]:
    """(bench.json, arrays) of a benchset, the first ``frames`` frames."""
    from training.data.benchset import load_benchset

    meta, arrays = load_benchset(directory)
    if frames is not None:
        arrays = {k: (v[:frames] if k != "landmark_labels" else v) for k, v in arrays.items()}
    return meta, arrays


def shared_labels(model_labels: list[str], model_markers: int, bench_labels: list[str]):
    """Indices (into model outputs, into bench landmarks) of shared labels, and how many of the
    shared ones are markers (they come first, in the model's order)."""
    bench_index = {label: i for i, label in enumerate(bench_labels)}
    model_idx, bench_idx, markers = [], [], 0
    for i, label in enumerate(model_labels):
        if label in bench_index:
            model_idx.append(i)
            bench_idx.append(bench_index[label])
            markers += i < model_markers
    if not model_idx:
        raise ValueError("the model and the benchmark share no landmark labels")
    return np.asarray(model_idx), np.asarray(bench_idx), markers


def sigma_quality(errors_mm: np.ndarray, sigma_rms_mm: np.ndarray) -> dict:
    """Does the predicted spread rank the errors? Spearman rank correlation over all landmark
    estimates, and the median error of the most / least confident halves."""
    from scipy.stats import spearmanr

    e, s = errors_mm.reshape(-1), sigma_rms_mm.reshape(-1)
    keep = np.isfinite(e) & np.isfinite(s)
    e, s = e[keep], s[keep]
    if len(e) < 3:
        return {}
    split = np.median(s)
    return {"spearman": float(spearmanr(s, e).statistic), "median_sigma_mm": float(np.median(s)),
            "median_error_confident_half_mm": float(np.median(e[s <= split])),
            "median_error_uncertain_half_mm": float(np.median(e[s > split]))}


def evaluate(model_path: str | Path, bench_dir: str | Path, threads: int = 2, batch: int = 64,
             frames: int | None = None, latency_frames: int = 100) -> dict:
    model = LandmarkModel(model_path, threads=threads, batch_size=batch)
    meta, arrays = load_bench(bench_dir, frames)
    bench_labels = [str(x) for x in meta["layout"]["landmark_labels"]]
    model_idx, bench_idx, num_markers = shared_labels(model.labels, model.num_markers, bench_labels)
    cloud, mask, truth = arrays["cloud"], arrays["mask"], arrays["landmarks"]
    model.warmup()
    start = time.perf_counter()
    est = model.predict(cloud, mask)
    batched_s = time.perf_counter() - start
    pred, gt = est.positions[:, model_idx], truth[:, bench_idx].astype(np.float64)
    metrics = landmark_metrics(pred, gt, num_markers)
    latencies = []
    for i in range(min(latency_frames, len(cloud))):
        t0 = time.perf_counter()
        model.predict(cloud[i:i + 1], mask[i:i + 1])
        latencies.append(time.perf_counter() - t0)
    lat = np.asarray(latencies) * 1e3 if latencies else np.array([np.nan])
    errors = landmark_errors_mm(pred, gt)
    labeling = None
    if "cloud_labels" in arrays:  # which model marker each cloud point truly is (-1: ghost/empty)
        input_labels = [str(x) for x in meta["layout"].get("input_labels", bench_labels[:meta["layout"]["num_markers"]])]
        model_marker = {label: i for i, label in enumerate(model.labels[:model.num_markers])}
        lookup = np.array([model_marker.get(label, -1) for label in input_labels] + [-1])
        point_marker = lookup[np.where(arrays["cloud_labels"] >= 0, arrays["cloud_labels"], len(input_labels))]
        masked_cloud = np.where(np.asarray(mask, bool)[..., None], cloud, np.nan)
        labeling = labeling_metrics(est.markers, masked_cloud, point_marker,
                                    assignment=None if est.assignment is None else est.assignment[:, :model.num_markers])
    report = {
        "model": str(model_path), "bench": str(bench_dir), "preset": meta.get("preset"), "split": meta.get("split"),
        "frames": int(len(cloud)), **metrics,
        "inference_ms": {"per_frame_batched": 1e3 * batched_s / max(len(cloud), 1), "batch": batch,
                         "batch1_median": float(np.median(lat)), "batch1_p99": float(np.percentile(lat, 99)),
                         "threads": threads},
        "sigma": sigma_quality(errors, 1e3 * est.sigma_rms[:, model_idx]),
        "labeling": labeling,
        "landmarks": {"shared": int(len(model_idx)), "markers": int(num_markers),
                      "model": len(model.labels), "bench": len(bench_labels)},
        "model_info": {"layout": model.metadata.layout, "resolution": model.resolution, "input": model.metadata.input_kind,
                       "quantization": model.metadata.quantization},
    }
    return report


# The shared real takes with the CMU 41-marker set: CMU subject 1 (the layout was made on it),
# CMU subject 2 and another lab (HDM05; test data only, never trained on).
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SHARED_TAKE_FOLDERS = ("c3d", "c3d-subjects")


def shared_real_takes(root: str | Path = SHARED_DATA) -> list[Path]:
    """Every .c3d take in the shared folders of CMU-set takes (empty where the data is absent)."""
    return sorted(p for folder in SHARED_TAKE_FOLDERS for p in (Path(root) / folder).glob("*.c3d"))


def real_take_report(model, take, layout=None, body=None, frames=None, seed: int = 0,
                     radius: float = LANDING_RADIUS_M, swap_heights: bool = False) -> dict:
    """The landmark model alone on a labeled take (path or ``MarkerTake``; ``model`` a path or a
    ``LandmarkModel``): labels stripped, each frame's points shuffled (``core.evaluate_real``), one
    batched ``predict``, then ``real_check.limb_report`` against the take's labels, plus the
    markers' median error (mm). ``frames``: a "start:stop" range or None (all). ``swap_heights``:
    first move the asymmetry markers to the other side's heights
    (``real_check.with_asymmetry_heights_swapped``; the labels the network is scored on move too)."""
    import warnings

    from noisetail_addon.core.evaluate_real import unlabeled_take
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.io.take import MarkerTake
    from noisetail_addon.core.layouts import LayoutLandmarks
    from noisetail_addon.core.layouts.matching import match_markers
    from noisetail_addon.core.solve.inputs import frame_slice, resolve_body, resolve_layout
    from noisetail_addon.core.track.seed import half_turn_partners

    model = model if isinstance(model, LandmarkModel) else LandmarkModel(model, threads=2)
    name = str(take) if not isinstance(take, MarkerTake) else str(take.source_path or "take")
    if not isinstance(take, MarkerTake):
        with warnings.catch_warnings():  # a take without POINT:Y_SCREEN says so once; the report names it
            warnings.simplefilter("ignore")
            take = read_take(take)
    span = frame_slice(frames, take.num_frames)
    if span != slice(0, take.num_frames):
        take = take.subset(span)
    body = resolve_body(body)
    layout = resolve_layout(layout, body, model)
    truth = match_markers(layout, take)
    if swap_heights:
        truth = with_asymmetry_heights_swapped(truth, layout.marker_labels)
    if not np.isfinite(truth).any():
        raise ValueError(f"{name}: no marker of layout '{layout.name}' is labeled in the take, so the network "
                         f"cannot be scored on it")
    cloud, _ = unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(seed))
    predicted = model.predict(cloud.points).positions[:, :layout.num_markers]
    rest = LayoutLandmarks(body, layout)().reshape(-1, 3)[:layout.num_markers]
    groups = limb_groups(layout.marker_labels, half_turn_partners(rest, layout.num_markers))
    report = limb_report(predicted, truth, groups, radius)
    error = np.linalg.norm(predicted - truth, axis=-1)
    error = error[np.isfinite(error)]
    report.update(take=name, layout=layout.name, model=str(model.path), asymmetry_heights_swapped=swap_heights,
                  median_error_mm=float(np.median(error) * 1e3) if error.size else None)
    return report


def real_takes_table(reports: dict[str, dict]) -> str:
    """Markdown: per take, the markers on their own points, each limb's frames all right, swap rates."""
    swaps = ("legs_swapped", "arms_swapped", "feet_swapped", "half_turn", "mirrored")
    fmt = lambda v: "–" if v is None else f"{v:.1f}"  # noqa: E731
    head = (["take", "frames", "median mm", "markers on own %"] + [f"{limb} %" for limb in LIMBS]
            + [f"{s} %" for s in swaps])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in reports.items():
        cells = [Path(name).name, str(r["frames"]), fmt(r["median_error_mm"]), fmt(r["markers_on_own_pct"])]
        cells += [fmt(r["limbs"][limb]["on_own_pct"]) for limb in LIMBS]
        cells += [fmt(r["swaps_pct"][s]) for s in swaps]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="ONNX model (training.export)")
    parser.add_argument("--bench", default=None, help="benchset directory (training.data benchset)")
    parser.add_argument("--take", action="append", default=[], help="a labeled real take: the network alone, per limb")
    parser.add_argument("--real-takes", action="store_true", help="every shared CMU-set real take (../shared/data)")
    parser.add_argument("--take-swapped", action="append", default=[], metavar="TAKE",
                        help="a labeled real take with its asymmetry markers moved to the other side's heights "
                             "(issue 23's test); its row is named 'TAKE, heights swapped'")
    parser.add_argument("--json", default=None, help="write the report here")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--latency-frames", type=int, default=100, help="frames timed one by one")
    args = parser.parse_args(argv)
    takes = [Path(t) for t in args.take] + (shared_real_takes() if args.real_takes else [])
    swapped = [Path(t) for t in args.take_swapped]
    if args.bench is None and not takes and not swapped:
        parser.error("give --bench DIR, --take TAKE, --take-swapped TAKE or --real-takes")
    if args.real_takes and not shared_real_takes():
        parser.error(f"--real-takes: no .c3d take under {SHARED_DATA} ({', '.join(SHARED_TAKE_FOLDERS)})")
    for take in takes + swapped:
        if not take.exists():
            parser.error(f"--take: {take} does not exist")

    def real_reports() -> dict:
        model = LandmarkModel(args.model, threads=args.threads, batch_size=args.batch)
        reports = {str(t): real_take_report(model, t) for t in takes}
        reports.update({f"{t}, heights swapped": real_take_report(model, t, swap_heights=True) for t in swapped})
        return reports

    if args.bench is None:
        reports = real_reports()
        print(f"{Path(args.model).name}, the network alone on real takes (markers within "
              f"{LANDING_RADIUS_M * 1e3:.0f} mm of their own recorded point):")
        print(real_takes_table(reports))
        if args.json:
            Path(args.json).write_text(json.dumps({"model": args.model, "real_takes": reports}, indent=1) + "\n")
            print(f"wrote {args.json}")
        return 0
    report = evaluate(args.model, args.bench, args.threads, args.batch, args.frames, args.latency_frames)
    if takes or swapped:
        report["real_takes"] = real_reports()
    title = (f"{Path(args.model).name} on {args.bench} ({report['preset']}, {report['frames']} frames, "
             f"{report['landmarks']['shared']} landmarks)")
    print(format_table(report, title))
    inf = report["inference_ms"]
    print(f"inference: {inf['per_frame_batched']:.2f} ms/frame at batch {inf['batch']}, batch 1 "
          f"{inf['batch1_median']:.2f} ms median / {inf['batch1_p99']:.2f} ms p99, {inf['threads']} threads")
    if report.get("labeling"):
        lab = report["labeling"]
        own = f", own assignment {100 * lab['assignment_accuracy']:.1f} %" if "assignment_accuracy" in lab else ""
        print(f"labeling: {100 * lab['accuracy']:.1f} % of {lab['marker_points']} marker points labeled right "
              f"(gated assignment, {100 * lab['gate_m']:.0f} cm){own}; {100 * lab['ghost_labeled']:.1f} % of "
              f"{lab['ghost_points']} ghosts labeled")
    if report["sigma"]:
        s = report["sigma"]
        print(f"sigma: Spearman(sigma, error) {s['spearman']:.2f}; median error {s['median_error_confident_half_mm']:.1f} mm "
              f"(confident half) vs {s['median_error_uncertain_half_mm']:.1f} mm (uncertain half)")
    if report.get("real_takes"):
        print(real_takes_table(report["real_takes"]))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
