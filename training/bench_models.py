"""GFLOPs and ONNX Runtime latency of candidate landmark models (random weights: speed only).

    python -m training.bench_models [--configs rt64_16,rt64_8,...] [--baseline rt64_16] [--threads 2]
                                    [--rounds 15] [--iters 20] [--int8] [--json out.json]

Every config is exported to ONNX exactly as ``training.export`` ships it (softmax, centre of mass
and fusion in the graph) and run at batch 1 (both views) with ``--threads`` intra-op threads. The
machine may be shared: configs are timed in interleaved rounds (round r runs every config once),
so slow spells hit all of them alike, and the table gives each config's median and its ratio to
the baseline's median from the same run. Only the ratios are comparable between runs.
"""

from __future__ import annotations

import os

# Shared CPUs: OpenMP threads that busy-wait for a core another process holds make every op
# wait (10-50x slower steps). Only takes effect when this module is the first to load torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from training.export import INPUT_NAME, export_model, quantize
from training.models import ModelSpec, build_model, gflops, model_config, parameter_count

DEFAULT_CONFIGS = ("rt64_16", "realtime", "rt64_8", "rt64_24", "rt64_16_light", "rt80_16", "rt80_16_light",
                   "rt96_16", "rt96_12_light", "paper")
DEFAULT_LANDMARKS = 65  # cmu41: 41 markers + 24 joints


def make_session(path, threads: int, spinning: bool = True):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def sparse_depth(batch: int, res: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    depth = rng.random((batch, 2, res, res), dtype=np.float32)
    return depth * (rng.random(depth.shape) < 0.03)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.bench_models", description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default=",".join(DEFAULT_CONFIGS), help="comma-separated model presets")
    parser.add_argument("--baseline", default="rt64_16")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--iters", type=int, default=20, help="runs per config per round")
    parser.add_argument("--landmarks", type=int, default=DEFAULT_LANDMARKS)
    parser.add_argument("--int8", default="", help="comma-separated configs to also time as int8 (dynamic, static)")
    parser.add_argument("--no-spinning", action="store_true", help="ORT threads sleep instead of spinning")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    names = [n for n in args.configs.split(",") if n]
    if args.baseline not in names:
        names.insert(0, args.baseline)
    labels = [f"l{i}" for i in range(args.landmarks)]
    rows, sessions, inputs = {}, {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            config = model_config(name)
            net = build_model(ModelSpec(config, labels, 0, "bench"))
            path = export_model(net, Path(tmp) / f"{name}.onnx")
            rows[name] = {"config": name, "resolution": config.resolution, "widths": "-".join(map(str, config.widths)),
                          "decoder": "-".join(map(str, config.decoder)) + f" x{config.decoder_convs}",
                          "norm": config.norm_order, "gflop": gflops(config, args.landmarks),
                          "params_m": parameter_count(net) / 1e6}
            sessions[name] = make_session(path, args.threads, not args.no_spinning)
            inputs[name] = sparse_depth(1, config.resolution)
            for mode in ("dynamic", "static") if name in args.int8.split(",") else ():
                qname = f"{name}+int8{mode[0]}"
                qpath = quantize(path, Path(tmp) / f"{qname}.onnx", mode,
                                 calibration=sparse_depth(32, config.resolution, seed=1))
                rows[qname] = dict(rows[name], config=qname)
                sessions[qname] = make_session(qpath, args.threads, not args.no_spinning)
                inputs[qname] = inputs[name]
        timings = {name: [] for name in sessions}
        for name, session in sessions.items():  # warm-up
            for _ in range(5):
                session.run(None, {INPUT_NAME: inputs[name]})
        for _ in range(args.rounds):
            for name, session in sessions.items():
                feed = {INPUT_NAME: inputs[name]}
                for _ in range(args.iters):
                    start = time.perf_counter()
                    session.run(None, feed)
                    timings[name].append(time.perf_counter() - start)
    base = float(np.median(timings[args.baseline]))
    print(f"ONNX Runtime, batch 1 (both views), {args.threads} threads, {args.rounds} interleaved rounds x "
          f"{args.iters}; ratios vs '{args.baseline}' in this run (machine may be shared)")
    header = f"{'config':22s} {'res':>4s} {'widths':>16s} {'decoder':>14s} {'norm':>8s} {'GFLOP':>7s} {'Mpar':>6s} " \
             f"{'ms med':>7s} {'ms p90':>7s} {'x base':>7s} {'GFLOP x':>7s}"
    print(header)
    base_flop = rows[args.baseline]["gflop"]
    for name, row in rows.items():
        t = np.asarray(timings[name]) * 1e3
        row.update(ms_median=float(np.median(t)), ms_p90=float(np.percentile(t, 90)),
                   latency_ratio=float(np.median(t) / (base * 1e3)), gflop_ratio=row["gflop"] / base_flop)
        print(f"{name:22s} {row['resolution']:4d} {row['widths']:>16s} {row['decoder']:>14s} {row['norm']:>8s} "
              f"{row['gflop']:7.3f} {row['params_m']:6.2f} {row['ms_median']:7.2f} {row['ms_p90']:7.2f} "
              f"{row['latency_ratio']:7.2f} {row['gflop_ratio']:7.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"threads": args.threads, "baseline": args.baseline,
                                               "rows": list(rows.values())}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
