"""Evaluate an ONNX landmark model on a benchmark set.

    python -m training.evaluate --model M.onnx --bench DIR [--json out.json] [--threads 2] [--batch 64]
                                [--frames N] [--latency-frames 100]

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
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from noisetail_addon.core.infer import LandmarkModel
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="ONNX model (training.export)")
    parser.add_argument("--bench", required=True, help="benchset directory (training.data benchset)")
    parser.add_argument("--json", default=None, help="write the report here")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--latency-frames", type=int, default=100, help="frames timed one by one")
    args = parser.parse_args(argv)
    report = evaluate(args.model, args.bench, args.threads, args.batch, args.frames, args.latency_frames)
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
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
