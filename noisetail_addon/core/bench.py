"""Inference speed of a landmark model: ``python -m noisetail_addon bench --json out.json [--model M]``.

Reports, for the shipped model (or ``--model``):

* latency at batch 1 (one live frame: normalize + render + ONNX Runtime + denormalize), median and
  p99 over ``--frames`` frames, plus the ONNX Runtime share alone and the numpy preparation alone;
* throughput at batch ``--batch`` (offline takes), frames per second end to end.

The clouds are the model's own layout skinned on the free body in random poses, with a few
markers dropped and a couple of ghosts, so rendering does the work a real frame costs. Numbers
depend on the machine and on what else runs on it (the load average is reported beside them).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from .infer import LandmarkModel, default_model_path

DEFAULT_FRAMES = 200
DEFAULT_BATCH = 64
DEFAULT_THREADS = 2
POSE_SIGMA = 0.3  # radians per joint axis: varied but human-ish clouds


def bench_clouds(model: LandmarkModel, frames: int, seed: int = 0) -> np.ndarray:
    """(frames, N, 3) NaN-padded clouds of the model's layout in random poses (metres, Y up)."""
    from .body import load_body
    from .layouts import load_layout

    rng = np.random.default_rng(seed)
    body = load_body()
    try:
        layout = load_layout(model.metadata.layout or "cmu41", body)
    except Exception:  # a layout this build does not ship: any marker set costs about the same
        layout = load_layout("cmu41_anatomical", body)
    from .layouts import LayoutLandmarks

    pose = rng.normal(0.0, POSE_SIGMA, (frames, body.num_joints, 3))
    pose[:, 0] = 0.0
    pose[:, 0, 1] = rng.uniform(-np.pi, np.pi, frames)
    markers = LayoutLandmarks(body, layout).compute(np.zeros((frames, body.num_betas)), pose).markers
    m = markers.shape[1]
    ghosts = 2
    clouds = np.full((frames, m + ghosts, 3), np.nan)
    clouds[:, :m] = markers
    drop = rng.random((frames, m)) < 0.05
    clouds[:, :m][drop] = np.nan
    clouds[:, m:] = markers.mean(axis=1, keepdims=True) + rng.normal(0.0, 0.3, (frames, ghosts, 3))
    return clouds


def _stats_ms(times: list[float]) -> dict:
    t = np.asarray(times) * 1e3
    return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "mean": float(np.mean(t)),
            "min": float(np.min(t))}


def run_bench(model_path: str | Path | None = None, threads: int = DEFAULT_THREADS, frames: int = DEFAULT_FRAMES,
              batch: int = DEFAULT_BATCH, throughput_rounds: int = 5, spinning: bool = False, seed: int = 0) -> dict:
    path = Path(model_path) if model_path else default_model_path()
    model = LandmarkModel(path, threads=threads, batch_size=batch, spinning=spinning)
    clouds = bench_clouds(model, max(frames, batch), seed)
    model.warmup(5)

    total, ort_only, prep = [], [], []
    for i in range(frames):
        frame = clouds[i % len(clouds)]
        start = time.perf_counter()
        if model.is_point_model:  # the same split: input preparation (numpy), then the graph
            points, keep, params = model.prepare_points(frame[None])
            mid = time.perf_counter()
            lm = model.run_points(points, keep)[0]
        else:
            depth, params = model.prepare(frame[None])
            mid = time.perf_counter()
            lm, sg = model.run_depth(depth)
        params.invert(lm.astype(np.float64))
        end = time.perf_counter()
        total.append(end - start)
        prep.append(mid - start)
        ort_only.append(end - mid)

    chunk = clouds[:batch]
    model.predict(chunk)  # warm the batch shape
    rounds = []
    for _ in range(throughput_rounds):
        start = time.perf_counter()
        model.predict(chunk)
        rounds.append(time.perf_counter() - start)
    best = float(np.median(rounds))
    meta = model.metadata
    return {
        "model": str(path), "layout": meta.layout, "landmarks": len(meta.landmark_labels),
        "resolution": meta.resolution, "input": meta.input_kind, "quantization": meta.quantization,
        "gflop": json.loads(meta.raw.get("noisetail.io", "{}")).get("gflop"),
        "threads": threads, "spinning": spinning,
        "latency_batch1_ms": _stats_ms(total), "ort_batch1_ms": _stats_ms(ort_only),
        "prepare_batch1_ms": _stats_ms(prep), "frames": frames,
        "throughput": {"batch": batch, "frames_per_s": batch / best, "ms_per_frame": 1e3 * best / batch},
        "machine": {"cpu": _cpu_name(), "cpu_count": os.cpu_count(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                    "python": platform.python_version()},
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def format_report(report: dict) -> str:
    lat, ort, prep, thr = (report["latency_batch1_ms"], report["ort_batch1_ms"], report["prepare_batch1_ms"],
                           report["throughput"])
    return "\n".join([
        f"model       {report['model']} ({report['layout']}, {report['landmarks']} landmarks, "
        f"{report['resolution']}^2, {report['gflop']} GFLOP, quantization {report['quantization']})",
        f"threads     {report['threads']} (spinning {'on' if report['spinning'] else 'off'})   load average "
        f"{[round(x, 2) for x in report['machine']['load_average'] or []]}",
        f"batch 1     {lat['median']:.2f} ms median, {lat['p99']:.2f} ms p99 (end to end, {report['frames']} frames)",
        f"  of which  ONNX Runtime {ort['median']:.2f} ms median / {ort['p99']:.2f} p99; "
        f"normalize + render {prep['median']:.2f} ms median",
        f"batch {thr['batch']:<4d}  {thr['frames_per_s']:.0f} frames/s ({thr['ms_per_frame']:.2f} ms per frame)",
    ])


def _run_cli(args) -> int:
    report = run_bench(args.model, threads=args.threads, frames=args.frames, batch=args.batch,
                       spinning=args.spinning)
    print(format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def add_bench_parser(subcommands) -> None:
    """Register ``bench`` on the CLI's subcommands (``noisetail_addon.cli.build_parser``)."""
    parser = subcommands.add_parser("bench", help="landmark model inference latency and throughput")
    parser.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    parser.add_argument("--json", default=None, help="write the report here")
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS, help="ONNX Runtime threads")
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="batch-1 frames to time")
    parser.add_argument("--batch", type=int, default=DEFAULT_BATCH, help="batch size for throughput")
    parser.add_argument("--spinning", action="store_true", help="ORT threads busy-wait between ops (idle machines)")
    parser.set_defaults(run=_run_cli)
