"""C3D read benchmark (not a test): a take the size of ezc3d issue #369 (a 300 MB, 17,000-frame,
1,300-marker C3D that ezc3d reads in ~44 s), read by our reader and by ezc3d.

    python benchmarks/c3d_read_benchmark.py                         # write, read with both, delete
    python benchmarks/c3d_read_benchmark.py --frames 2000 --skip-ezc3d
    python benchmarks/c3d_read_benchmark.py --stage write --file /tmp/big.c3d   # one stage at a time
    python benchmarks/c3d_read_benchmark.py --stage ours --file /tmp/big.c3d
    python benchmarks/c3d_read_benchmark.py --stage ezc3d --file /tmp/big.c3d

The file is written with our own writer (``write_c3d``, Intel float32, mm, Z up) into a temp
directory: markers on a walking-like motion with about 2% of the samples missing. Each reader
runs in a fresh Python process, so its peak resident memory (``ru_maxrss``) is its own; the
figure printed is that peak minus the process's resident size just before the read (imports
done). Our reader is also run once under ``tracemalloc`` for its peak of Python/numpy
allocations. One float64 copy of the points is frames x markers x 3 x 8 bytes (530 MB here):
the reader should stay near it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MB = 1024 * 1024


def synthetic_take(frames: int, markers: int, fps: float = 120.0):
    """A walking-like cloud in metres, Y up: markers on a 1.8 m body moving along X, 2% missing."""
    import numpy as np

    from noisetail_addon.core.io import MarkerTake

    rng = np.random.default_rng(369)
    base = rng.uniform([-0.25, 0.0, -0.15], [0.25, 1.8, 0.15], size=(markers, 3))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=markers)
    points = np.empty((frames, markers, 3))
    chunk = 1000
    for start in range(0, frames, chunk):  # in chunks: no frames x markers temporaries
        t = np.arange(start, min(start + chunk, frames))[:, None] / fps
        points[start:start + len(t), :, 0] = base[:, 0] + 1.2 * t + 0.05 * np.sin(2 * np.pi * t + phase)
        points[start:start + len(t), :, 1] = base[:, 1] + 0.02 * np.sin(4 * np.pi * t + phase)
        points[start:start + len(t), :, 2] = base[:, 2] + 0.03 * np.cos(2 * np.pi * t + phase)
    missing = rng.random((frames, markers)) < 0.02
    points[missing] = np.nan
    labels = [f"M{index:04d}" for index in range(markers)]
    return MarkerTake(points=points, fps=fps, labels=labels, first_frame=1)


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes


def current_rss_mb() -> float:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / MB


def stage_write(path: Path, frames: int, markers: int) -> dict:
    from noisetail_addon.core.io import write_c3d

    take = synthetic_take(frames, markers)
    start = time.perf_counter()
    write_c3d(path, take, units="mm", up_axis="z")
    return {"stage": "write", "seconds": time.perf_counter() - start, "bytes": path.stat().st_size,
            "frames": frames, "markers": markers, "peak_rss_mb": peak_rss_mb()}


def stage_ours(path: Path, traced: bool) -> dict:
    import warnings

    import numpy as np  # noqa: F401  (imported before the baseline)

    from noisetail_addon.core.io import read_c3d

    before = current_rss_mb()
    if traced:
        import tracemalloc

        tracemalloc.start()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        take = read_c3d(path)
    seconds = time.perf_counter() - start
    result = {"stage": "ours" + (" (tracemalloc)" if traced else ""), "seconds": seconds,
              "frames": take.num_frames, "markers": take.num_points,
              "points_float64_mb": take.points.nbytes / MB,
              "peak_rss_mb": peak_rss_mb(), "rss_before_mb": before, "peak_rss_increase_mb": peak_rss_mb() - before}
    if traced:
        import tracemalloc

        result["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / MB
        tracemalloc.stop()
    return result


def stage_ezc3d(path: Path) -> dict:
    import ezc3d

    before = current_rss_mb()
    start = time.perf_counter()
    recording = ezc3d.c3d(str(path))
    points = recording["data"]["points"]
    seconds = time.perf_counter() - start
    return {"stage": "ezc3d", "seconds": seconds, "frames": int(points.shape[2]), "markers": int(points.shape[1]),
            "peak_rss_mb": peak_rss_mb(), "rss_before_mb": before, "peak_rss_increase_mb": peak_rss_mb() - before}


def run_stage(stage: str, path: Path, args) -> dict:
    """Run one stage in a fresh interpreter (so ru_maxrss is that stage's alone)."""
    command = [sys.executable, __file__, "--stage", stage, "--file", str(path), "--frames", str(args.frames),
               "--markers", str(args.markers), "--json-line"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        return {"stage": stage, "error": (done.stderr or done.stdout).strip().splitlines()[-1:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def report(result: dict) -> None:
    if "error" in result:
        print(f"{result['stage']:>20}: failed: {result['error']}")
        return
    parts = [f"{result['seconds']:7.2f} s"]
    if "bytes" in result:
        parts.append(f"{result['bytes'] / MB:7.1f} MB file")
    if "peak_rss_increase_mb" in result:
        parts.append(f"peak RSS +{result['peak_rss_increase_mb']:7.1f} MB (peak {result['peak_rss_mb']:.0f} MB)")
    else:
        parts.append(f"peak RSS {result['peak_rss_mb']:7.1f} MB")
    if "tracemalloc_peak_mb" in result:
        parts.append(f"tracemalloc peak {result['tracemalloc_peak_mb']:.1f} MB")
    if "points_float64_mb" in result:
        parts.append(f"(one float64 copy of the points: {result['points_float64_mb']:.1f} MB)")
    print(f"{result['stage']:>20}: " + ", ".join(parts))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=17_000)
    parser.add_argument("--markers", type=int, default=1_300)
    parser.add_argument("--stage", choices=["all", "write", "ours", "ours-traced", "ezc3d"], default="all")
    parser.add_argument("--file", default=None, help="the C3D to write / read (default: a temp file, deleted)")
    parser.add_argument("--skip-ezc3d", action="store_true")
    parser.add_argument("--json-line", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.stage != "all":
        path = Path(args.file or Path(tempfile.gettempdir()) / "c3d_read_benchmark.c3d")
        result = {"write": lambda: stage_write(path, args.frames, args.markers),
                  "ours": lambda: stage_ours(path, traced=False),
                  "ours-traced": lambda: stage_ours(path, traced=True),
                  "ezc3d": lambda: stage_ezc3d(path)}[args.stage]()
        print(json.dumps(result) if args.json_line else "", end="\n" if args.json_line else "")
        if not args.json_line:
            report(result)
        return 0

    with tempfile.TemporaryDirectory(prefix="c3d_bench_") as folder:
        path = Path(args.file) if args.file else Path(folder) / "big.c3d"
        print(f"{args.frames} frames x {args.markers} markers -> {path}")
        stages = ["write", "ours", "ours-traced"]
        try:
            import ezc3d  # noqa: F401
            if not args.skip_ezc3d:
                stages.append("ezc3d")
        except ImportError:
            print("ezc3d not installed: our reader only")
        for stage in stages:
            report(run_stage(stage, path, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
