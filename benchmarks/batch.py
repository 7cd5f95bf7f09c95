"""Batch solving on Dask, measured: a session of >= 20 takes on 1 and 2 worker processes, a run
whose worker is killed mid-take, and a rerun that must redo nothing.

    python benchmarks/batch.py [--frames 300] [--work DIR] [--json results.json]

The session: windows of ``--frames`` frames of the shared real takes (CMU 01_01, CMU 02_05,
HDM05 mm: ../shared/data), labels stripped (the batch solves them as raw clouds), a folder per
subject, so three subjects each calibrated once on their first window. Each run gets its own OUT:
1. clean, 1 worker;  2. clean, 2 workers (speedup = wall 1 / wall 2; CPU share = the tasks' CPU
   seconds / (wall x workers); memory = each worker process's peak RSS);
3. fault, 2 workers: the benchmark kills (SIGKILL) the worker holding a take mid-solve; the run
   must end with every take solved exactly once and the same outputs as run 2;
4. resume: run 2's batch again: nothing may be solved again (its time is the rerun's cost).
Plus the manifest's own cost: appending (with fsync) and reading back 1,000 take rows.
The subject calibration is the light one by default (--full-calibration for the solve's own),
so that the whole benchmark runs in minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SHARED = REPO.parent / "shared" / "data"
SOURCES = {  # subject folder -> the shared real take its windows come from
    "cmu_subject01": SHARED / "c3d" / "01_01.c3d",
    "cmu_subject02": SHARED / "c3d-subjects" / "cmu_02_05.c3d",
    "hdm05_mm": SHARED / "c3d-subjects" / "hdm05_mm_01-02_03_120.c3d",
}
MIN_TAKES = 20
WINDOWS_PER_SOURCE = 8  # at most; a source shorter than 8 windows gives fewer
LIGHT_CALIBRATION = {"calibration_passes": 1, "calibration_rounds": 1, "calibration_frames": 60}
KILL_AT_TAKE = 4  # the fault run kills the worker of the 4th take seen to make progress
MANIFEST_ROWS = 1000  # the "1,000-take session" of the aim


def build_session(work: Path, frames: int) -> list[Path]:
    import warnings

    from noisetail_addon.core.io import read_take, write_take

    takes = []
    for subject, source in SOURCES.items():
        if not source.is_file():
            raise SystemExit(f"{source}: shared take not found (the benchmark needs ../shared/data)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            take = read_take(source)
        (work / subject).mkdir(parents=True, exist_ok=True)
        count = min(WINDOWS_PER_SOURCE, take.num_frames // frames)
        for index in range(count):
            window = take.subset(slice(index * frames, (index + 1) * frames))
            window = replace(window, labels=None, raw_labels=None)  # labels stripped: a raw cloud
            path = work / subject / f"{subject}_{index:02d}.npz"
            if not path.exists():  # kept from an earlier run: a rewrite would change its bytes (zip times)
                write_take(path, window)
            takes.append(path)
    if len(takes) < MIN_TAKES:
        raise SystemExit(f"only {len(takes)} takes of {frames} frames: use a smaller --frames")
    return takes


def run(session: Path, out: Path, workers: int, options: dict, on_event=None) -> dict:
    from noisetail_addon.core.batch.runner import BatchConfig, run_batch

    load_before = os.getloadavg()[0]
    summary = run_batch(BatchConfig(takes=[str(session)], out=out, workers=workers, retries=2,
                                    solve_options=options, quiet=True, on_event=on_event))
    return {**figures(summary["rows"], summary, workers), "load_before": load_before,
            "load_after": os.getloadavg()[0]}


def figures(rows: list[dict], counts: dict, workers: int) -> dict:
    """A run's figures from its take rows (solved in that run) and its counts (its 'end' row)."""
    solved_now = rows if counts["solved"] else []
    done = [r for r in solved_now if r.get("status") == "done"]
    cpu = sum(r["timings"]["cpu_s"] for r in done)
    peaks = {}
    for row in done:
        pid = row["worker"]["pid"]
        peaks[pid] = max(peaks.get(pid, 0.0), row["worker"]["peak_rss_mb"])
    return {"workers": workers, "wall_s": counts["wall_s"], "solved": counts["solved"],
            "skipped": counts["skipped"], "failed": counts["failed"], "retried": counts["retried"],
            "cpu_share": cpu / (counts["wall_s"] * workers) if counts["solved"] else None,
            "task_cpu_s": cpu, "peak_rss_mb_per_worker": sorted(round(v) for v in peaks.values()),
            "load_before": None, "load_after": None}


def figures_of_finished_run(out: Path, workers: int) -> dict:
    """The figures of a clean run made earlier in --work, read back from its manifest."""
    import json as json_module

    lines = [json_module.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines() if line.strip()]
    end = next(line for line in lines if line.get("kind") == "run" and line.get("event") == "end")
    takes = [line for line in lines if line.get("kind") == "take"]
    return {**figures(takes, end, workers), "from_manifest": True}


def same_outputs(out_a: Path, out_b: Path) -> float:
    """The largest difference between two runs' solved poses, translations and shapes."""
    from noisetail_addon.core.pipeline import SolveResult

    worst = 0.0
    for path in sorted((out_a / "takes").rglob("*.npz")):
        other = out_b / path.relative_to(out_a)
        a, b = SolveResult.load(path), SolveResult.load(other)
        for name in ("poses", "trans", "betas"):
            worst = max(worst, float(np.max(np.abs(getattr(a, name) - getattr(b, name)))))
    return worst


def manifest_cost(row: dict, folder: Path) -> dict:
    from noisetail_addon.core.batch.manifest import Manifest

    shutil.rmtree(folder, ignore_errors=True)
    manifest = Manifest(folder)
    started = time.perf_counter()
    for index in range(MANIFEST_ROWS):
        manifest.append({**row, "take": f"subject/take_{index:04d}"})
    append_s = time.perf_counter() - started
    started = time.perf_counter()
    Manifest(folder)
    return {"append_s": append_s, "read_s": time.perf_counter() - started, "rows": MANIFEST_ROWS,
            "bytes": (folder / "manifest.jsonl").stat().st_size}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="frames per take (window)")
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--full-calibration", action="store_true", help="the solve's own subject calibration")
    parser.add_argument("--json", default=None, help="write the figures as JSON here")
    parser.add_argument("--runs", default="clean,fault,resume",
                        help="which runs: clean (1 and 2 workers), fault, resume; fault and resume alone reuse "
                             "the clean runs' OUT folders in --work")
    args = parser.parse_args()
    runs = set(args.runs.split(","))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="noisetail_batch_bench_"))
    session = work / "session"
    takes = build_session(session, args.frames)
    options = {} if args.full_calibration else dict(LIGHT_CALIBRATION)
    print(f"{len(takes)} takes of {args.frames} frames ({len(SOURCES)} subjects) in {session}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}", flush=True)

    results = {"takes": len(takes), "frames_per_take": args.frames, "cpus": os.cpu_count(),
               "calibration": "full" if args.full_calibration else LIGHT_CALIBRATION}
    if "clean" in runs:
        results["one_worker"] = run(session, work / "out_1", 1, options)
        print("1 worker done", flush=True)
        results["two_workers"] = run(session, work / "out_2", 2, options)
        print("2 workers done", flush=True)
        results["two_workers"]["max_difference_to_one_worker"] = same_outputs(work / "out_1", work / "out_2")
    elif (work / "out_1" / "manifest.jsonl").exists() and (work / "out_2" / "manifest.jsonl").exists():
        results["one_worker"] = figures_of_finished_run(work / "out_1", 1)
        results["two_workers"] = figures_of_finished_run(work / "out_2", 2)
        results["two_workers"]["max_difference_to_one_worker"] = same_outputs(work / "out_1", work / "out_2")
    if "one_worker" in results:
        results["speedup_two_workers"] = results["one_worker"]["wall_s"] / results["two_workers"]["wall_s"]
    if "fault" in runs:
        results["fault"] = fault_run(session, work, options, len(takes))
        print("fault run done", flush=True)
    if "resume" in runs:
        results["resume"] = run(session, work / "out_2", 2, options)
    report(results, work, len(takes))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def fault_run(session: Path, work: Path, options: dict, count: int) -> dict:
    """2 workers; the worker of the KILL_AT_TAKE-th take to make progress is killed mid-take."""
    from noisetail_addon.core.batch.manifest import Manifest

    seen, killed = [], []

    def kill_mid_take(event):
        if event.get("event") != "progress" or killed:
            return
        if event["take"] not in seen:
            seen.append(event["take"])
        if len(seen) >= KILL_AT_TAKE:
            killed.append({"take": event["take"], "pid": event["pid"], "frames_done": event["done"]})
            os.kill(event["pid"], signal.SIGKILL)

    shutil.rmtree(work / "out_fault", ignore_errors=True)
    result = run(session, work / "out_fault", 2, options, on_event=kill_mid_take)
    history = Manifest(work / "out_fault").history
    done_counts = {take: sum(r["status"] == "done" for r in rows) for take, rows in history.items()}
    result.update(killed=killed, every_take_done_once=all(c == 1 for c in done_counts.values())
                  and len(done_counts) == count,
                  retry_rows=[{"take": take, "error": r["error"][:80]} for take, rows in history.items()
                              for r in rows if r["status"] == "retry"],
                  max_difference_to_clean=same_outputs(work / "out_2", work / "out_fault"))
    return result


def report(results: dict, work: Path, count: int) -> None:
    from noisetail_addon.core.batch.manifest import Manifest

    sample_row = next(iter(Manifest(work / "out_2").rows.values()))
    cost = manifest_cost(sample_row, work / "manifest_cost")
    # The client appends a row as each take ends, between takes ending every wall / takes seconds
    # (2 workers): at most this share of the batch's time, were the appends on its critical path.
    two_workers = results.get("two_workers") or results.get("fault")
    batch_s_per_take = two_workers["wall_s"] / count
    cost["share_of_batch_per_take"] = cost["append_s"] / MANIFEST_ROWS / batch_s_per_take
    results["manifest"] = cost

    print()
    print(f"{'run':<12}{'workers':>8}{'wall s':>9}{'solved':>8}{'skipped':>8}{'retried':>8}{'CPU share':>10}"
          f"{'peak RSS MB/worker':>22}{'load':>12}")
    for name in [n for n in ("one_worker", "two_workers", "fault", "resume") if n in results]:
        r = results[name]
        share = "-" if r["cpu_share"] is None else f"{100 * r['cpu_share']:.0f} %"
        load = "earlier run" if r["load_before"] is None else f"{r['load_before']:.1f}-{r['load_after']:.1f}"
        print(f"{name:<12}{r['workers']:>8}{r['wall_s']:>9.1f}{r['solved']:>8}{r['skipped']:>8}{r['retried']:>8}"
              f"{share:>10}{str(r['peak_rss_mb_per_worker']):>22}{load:>12}")
    if "speedup_two_workers" in results:
        print(f"speedup, 2 workers / 1: {results['speedup_two_workers']:.2f}x "
              f"(outputs differ by at most {results['two_workers']['max_difference_to_one_worker']:.2g})")
    if "fault" in results:
        fault = results["fault"]
        print(f"fault: killed {fault['killed']}; retry rows {fault['retry_rows']}; every take done once: "
              f"{fault['every_take_done_once']}; outputs vs the clean run differ by at most "
              f"{fault['max_difference_to_clean']:.2g}")
    if "resume" in results:
        print(f"resume: {results['resume']['solved']} solved again, {results['resume']['wall_s']:.2f} s")
    print(f"manifest: {MANIFEST_ROWS} rows appended in {cost['append_s']:.3f} s (fsync each), read in "
          f"{cost['read_s']:.3f} s, {cost['bytes'] / 1e6:.1f} MB; per take "
          f"{100 * cost['share_of_batch_per_take']:.3f} % of the batch's time per take here")


if __name__ == "__main__":
    sys.exit(main())
