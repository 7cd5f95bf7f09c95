"""End-to-end live benchmark: a take replayed over loopback into the live solver.

    python benchmarks/live.py [--take TAKE.c3d] [--rate 120] [--duration 20] [--format noisetail] [--model M.onnx]
                              [--json OUT]

The replay runs in its own process (``python -m noisetail_addon stream replay --loop --shuffle``,
as a capture system would be another program) and stamps each frame with its send time; the
live solver (receiver thread + solver thread, ``core.stream.LiveSolver`` with the shipped
landmark model and the causal tracker) runs here. After ``--warmup`` seconds (acquisition,
caches) every published pose's latency is kept: capture timestamp -> pose ready, on the same
clock (NoiseTail's own format; QTM and NatNet carry the sender's clock, so there it is arrival
-> pose ready). Reported: latency_ms median/p95/p99/max of the published poses, the sustained
rate_hz of published poses (solves_hz adds the frames solved to bridge a stall), frames
dropped (lost on the way, pushed out of the queue, skipped by newest-wins), CPU of the solver
and receiver threads, this process, the replay process, and how busy the whole machine was
(/proc/stat over the run, load average).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


def _cpu_times():
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
    except OSError:
        return None
    idle = values[3] + (values[4] if len(values) > 4 else 0)
    return sum(values), idle


def _busy(before, after):
    if before is None or after is None or after[0] == before[0]:
        return None
    return round(100.0 * (1.0 - (after[1] - before[1]) / (after[0] - before[0])), 1)


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


WORKER_READY_TIMEOUT_S = 180.0  # a spawned worker loads numpy, ONNX Runtime and the model: slow on a busy machine


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", default=str(EXAMPLE))
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds measured (after the warm-up)")
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--format", choices=("noisetail", "noisetail-tcp", "qtm", "natnet"), default="noisetail")
    ap.add_argument("--smooth", action="store_true", help="One-Euro smoothing on")
    ap.add_argument("--blas-threads", type=int, default=1, help="OpenBLAS threads while solving (0: leave)")
    ap.add_argument("--max-iterations", type=int, default=2)
    ap.add_argument("--full-acquire", action="store_true",
                    help="the offline seed budget for (re-)acquisition instead of the live one")
    ap.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped one)")
    ap.add_argument("--inline-acquire", action="store_true",
                    help="(re-)acquire on the solver thread, as before the background acquirer (the baseline)")
    ap.add_argument("--json", default=None, help="write the report here")
    args = ap.parse_args(argv)

    from noisetail_addon.core.pipeline import live_tracker, open_landmark_model
    from noisetail_addon.core.stream import LiveOptions, LiveSolver
    from noisetail_addon.core.stream.live import LIVE_SEED, attach_background_acquirer, live_track_options

    load_before, stat_before = os.getloadavg(), _cpu_times()
    t0 = time.perf_counter()
    model = open_landmark_model(args.model)
    tracker = live_tracker(model)
    if not args.full_acquire:
        live_track_options(tracker)
    if not args.inline_acquire:
        attach_background_acquirer(tracker, args.model, {} if args.full_acquire else LIVE_SEED)
        if not tracker.acquirer.wait_ready(WORKER_READY_TIMEOUT_S):  # measure the solve, not the worker's start
            raise SystemExit(f"the acquisition worker did not start in {WORKER_READY_TIMEOUT_S:.0f} s: "
                             f"{tracker.acquirer.errors}")
    build_s = time.perf_counter() - t0

    options = LiveOptions(smoothing=args.smooth, blas_threads=args.blas_threads or None,
                          max_iterations=args.max_iterations)
    if args.format == "noisetail":
        source = "noisetail:127.0.0.1:0"
    else:
        port = _free_port(socket.SOCK_DGRAM if args.format == "natnet" else socket.SOCK_STREAM)
        source = f"{args.format}:127.0.0.1:{port}"
    solver = LiveSolver(source, tracker=tracker, options=options)
    if args.format == "noisetail":
        solver.receiver.source.open()  # bind first, so the replay knows where to send
        port = solver.receiver.source.port
    total = args.warmup + args.duration + 1.0
    replay = subprocess.Popen(
        [sys.executable, "-m", "noisetail_addon", "stream", "replay", args.take, "--rate", str(args.rate), "--loop",
         "--shuffle", "--format", args.format, "--port", str(port), "--duration", str(total), "--quiet"],
        cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    solver.start()
    time.sleep(args.warmup)

    # ---------------------------------------------------------------- measured window
    rx, q = solver.receiver.stats, solver.queue
    base = {"received": rx.frames, "lost": rx.lost, "queue_dropped": q.dropped, "skipped": q.skipped,
            "superseded": rx.superseded,
            "solved": solver.counts["solved"], "published": solver.counts["published"], "solver_cpu": solver.cpu_s, "receiver_cpu": solver.receiver.cpu_s,
            "process_cpu": time.process_time(), "malformed": sum(solver.receiver.malformed.values())}
    base_states = dict(solver.counts)
    solver._latency.clear()
    solver._solve.clear()
    stat_start, wall_start = _cpu_times(), time.perf_counter()
    time.sleep(args.duration)
    wall = time.perf_counter() - wall_start
    stat_end = _cpu_times()
    stats, summary = solver.stats(), solver.summary()
    window = {"received": rx.frames - base["received"], "lost": rx.lost - base["lost"],
              "queue_dropped": q.dropped - base["queue_dropped"], "skipped": q.skipped - base["skipped"],
              "superseded": rx.superseded - base["superseded"],
              "solved": solver.counts["solved"] - base["solved"],
              "published": solver.counts["published"] - base["published"],
              "malformed": sum(solver.receiver.malformed.values()) - base["malformed"]}
    cpu = {"solver_thread_pct": round(100 * (solver.cpu_s - base["solver_cpu"]) / wall, 1),
           "receiver_thread_pct": round(100 * (solver.receiver.cpu_s - base["receiver_cpu"]) / wall, 1),
           "process_pct": round(100 * (time.process_time() - base["process_cpu"]) / wall, 1)}
    solver.stop()
    out, err = replay.communicate(timeout=30)
    child = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        replay_report = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        replay_report = {"error": err[-500:]}
    if replay_report.get("seconds"):
        cpu["replay_process_pct"] = round(100 * (child.ru_utime + child.ru_stime) / replay_report["seconds"], 1)

    states = {k[6:]: v - base_states.get(k, 0) for k, v in solver.counts.items() if k.startswith("state_")}
    sent = window["received"] + window["lost"] + window["superseded"]
    dropped = window["lost"] + window["queue_dropped"] + window["skipped"] + window["superseded"]  # never solved
    report = {
        "take": Path(args.take).name, "acquisition": "inline" if args.inline_acquire else "background process",
        "model": Path(model.path).name, "format": args.format,
        "rate_target_hz": args.rate,
        "seconds": round(wall, 2), "warmup_s": args.warmup, "tracker_build_s": round(build_s, 2),
        "smoothing": args.smooth, "blas_threads": args.blas_threads, "full_acquire": args.full_acquire,
        "latency_ms": summary["latency_ms"], "solve_ms": summary["solve_ms"],
        "latency_clock": "capture->pose (same clock)" if args.format in ("noisetail", "noisetail-tcp")
        else "arrival->pose (sender clock differs)",
        "rate_hz": round(window["published"] / wall, 2), "solves_hz": round(window["solved"] / wall, 2),
        "received_hz": round(window["received"] / wall, 2),
        "frames": {"sent_in_window": sent, "received": window["received"], "solved": window["solved"],
                   "published": window["published"]},
        "dropped": {"network": window["lost"], "queue": window["queue_dropped"], "skipped_newest_wins": window["skipped"],
                    "superseded_in_read": window["superseded"],
                    "total": dropped, "fraction": round(dropped / sent, 4) if sent else None},
        "malformed": window["malformed"], "states": states, "iterations_at_end": stats["iterations"],
        "acquisitions": states.get("seed", 0) + states.get("reacquired", 0), "solver_error": solver.error,
        "cpu": cpu,
        "machine": {"cores": os.cpu_count(), "busy_pct_during_run": _busy(stat_start, stat_end),
                    "loadavg_before": [round(v, 2) for v in load_before],
                    "loadavg_after": [round(v, 2) for v in os.getloadavg()],
                    "busy_pct_since_start": _busy(stat_before, stat_end)},
        "replay": replay_report,
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0 if not solver.error and window["published"] > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
