"""The live solver: the shipped model and causal tracker on a take replayed over loopback, the
newest-wins / bridging policy, and the live benchmark end to end (short run)."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stream_helpers import FakeTracker
from noisetail_addon.core.io import read_take
from noisetail_addon.core.stream import CloudFrame, LiveOptions, LiveSolver, Replay, status_line

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


def test_pick_newest_and_bridge_after_a_stall():
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=FakeTracker(),
                        options=LiveOptions(bridge_step_s=0.025, bridge_frames=8))
    frames = [CloudFrame(points=np.ones((3, 3)), sequence=i, capture_time=i / 120) for i in range(40)]
    assert solver._pick(frames) == [frames[-1]]             # not tracking: the newest only
    solver.tracker.state = object()
    solver._last_capture, solver._last_holds = frames[37].capture_time, True
    assert solver._pick(frames) == [frames[-1]]             # a short gap: the newest only
    solver._last_capture = frames[10].capture_time           # a 29-frame stall
    picks = solver._pick(frames)
    seqs = [f.sequence for f in picks]
    assert seqs[-1] == 39 and len(seqs) <= 8 and all(2 <= d <= 4 for d in np.diff(seqs)), seqs
    assert seqs[0] > 10
    solver._last_holds = False                               # a lost track is not bridged
    assert solver._pick(frames) == [frames[-1]]


@pytest.fixture(scope="module")
def live_run():
    take = read_take(EXAMPLE)
    from noisetail_addon.core.pipeline import live_tracker, open_landmark_model

    tracker = live_tracker(open_landmark_model())
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=tracker, options=LiveOptions(record_poses=True))
    solver.receiver.source.open()
    replay = Replay(take, rate=120, loop=True, fmt="noisetail", port=solver.receiver.source.port, shuffle=True)
    solver.start()
    replay.start()
    # Until 160 poses are solved (a few seconds on an idle machine), however busy the machine is:
    # the test checks what is solved, not how fast (benchmarks/live.py measures that).
    deadline = time.monotonic() + 60.0
    while len(solver.recorded_poses()) < 160 and time.monotonic() < deadline:
        time.sleep(0.25)
    stats = solver.stats()
    replay.stop()
    solver.stop()
    return take, solver, stats


def test_live_solver_follows_the_take(live_run):
    take, solver, stats = live_run
    poses = solver.recorded_poses()
    assert not solver.error and len(poses) > 150, (solver.error, len(poses))
    states = [p.state for p in poses]
    assert states[0] == "seed" and states.count("forward") > 0.8 * len(states)
    # the body sits in the cloud it was fitted to: the root near the markers' centre
    for pose in poses[::25]:
        centre = np.nanmean(pose.points, axis=0)  # horizontally (trans is the root's offset from its rest joint)
        assert np.linalg.norm((pose.trans - centre)[[0, 2]]) < 0.4, (pose.trans, centre)
        markers = pose.body_markers[np.isfinite(pose.body_markers).all(1)]
        nearest = np.min(np.linalg.norm(markers[:, None] - pose.points[None][:, np.isfinite(pose.points).all(1)],
                                        axis=-1), axis=1)
        assert np.median(nearest) < 0.06
    lat = np.array([p.latency_s for p in poses[20:]])
    assert np.median(lat) < 1.0 and stats["rate_hz"] is not None and stats["rate_hz"] > 0  # flowing, not stuck
    assert stats["malformed"] == 0 and stats["lost"] == 0
    assert "Hz" in status_line(stats) and "latency" in status_line(stats)
    seqs = np.array([p.sequence for p in poses])
    assert (np.diff(seqs) > 0).all()  # newest wins: never back in time


def test_live_benchmark_runs(tmp_path):
    out = tmp_path / "live.json"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "live.py"), "--duration", "4", "--warmup", "2",
                           "--json", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(out.read_text())
    for key in ("latency_ms", "rate_hz", "dropped", "cpu", "machine", "replay"):
        assert key in report
    assert report["latency_ms"]["median"] is not None and report["latency_ms"]["p99"] is not None
    assert report["rate_hz"] > 10 and report["replay"]["achieved_hz"] > 100
    assert report["solver_error"] == "" and report["malformed"] == 0
