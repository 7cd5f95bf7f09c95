"""The live solver: the shipped model and causal tracker on a take sent over loopback frame by
frame, the newest-wins / bridging policy, and the live benchmark end to end (short run). No test
here asserts a time: benchmarks/live.py measures latency and rates."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stream_helpers import FakeTracker, wait_for
from noisetail_addon.core.io import read_take
from noisetail_addon.core.stream import CloudFrame, LiveOptions, LiveSolver, status_line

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


LIVE_RUN_FRAMES = 160
NO_TIME_BUDGET_MS = 1e6  # the per-frame budget the solver adapts its iterations to: never binding


@pytest.fixture(scope="module")
def live_run():
    """The take sent over loopback one frame at a time, each once the solver has handled the one
    before, stamped with the take's own clock (source_clock): the solver sees the take at 120 Hz
    however fast or busy the machine is. With a real-time replay a busy machine solves every
    fourth frame or fewer and the track is lost and re-seeded (63 poses in 60 s, 45 % tracked,
    under a load of 7 on 2 cores), so what the test saw depended on the machine's speed; the
    real-time figures are benchmarks/live.py's (test_live_benchmark_runs runs it). The time
    budget (which adapts the warm iterations to the solve's cost) is lifted for the same reason."""
    import socket

    from noisetail_addon.core.pipeline import live_tracker, open_landmark_model
    from noisetail_addon.core.stream import noisetail_format

    take = read_take(EXAMPLE)
    tracker = live_tracker(open_landmark_model())
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=tracker,
                        options=LiveOptions(record_poses=True, budget_ms=NO_TIME_BUDGET_MS))
    solver.receiver.source.open()
    address = ("127.0.0.1", solver.receiver.source.port)
    solver.start()
    rng = np.random.default_rng(0)
    send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def handled():
        return solver.counts["solved"] + solver.counts["unusable"] + solver.counts["errors"]

    for k in range(LIVE_RUN_FRAMES):
        frame = take.points[k % take.num_frames]
        cloud = frame[np.isfinite(frame).all(1)]
        cloud = cloud[rng.permutation(len(cloud))]  # an unlabeled cloud keeps no slot order
        before = handled()
        send.sendto(noisetail_format.encode_frame(cloud, k, timestamp_us=round(k * 1e6 / take.fps),
                                                  source_clock=True), address)
        if not wait_for(lambda: handled() > before, timeout=60.0, step=0.002):  # a lost datagram or a hang
            break
    send.close()
    stats = solver.stats()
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
    # Latency is measured (benchmarks/live.py reports it), not bounded here: its size depends on
    # the machine's load. What holds anywhere: each pose is ready after its frame arrived (the
    # source's own clock: latency is arrival -> ready), and poses keep coming (a rate exists;
    # the sequences below advance).
    lat = np.array([p.latency_s for p in poses[20:]])
    assert np.isfinite(lat).all() and (lat > 0).all()
    assert stats["rate_hz"] is not None and stats["rate_hz"] > 0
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
    # The figures exist and are rates; how high they are is the benchmark's finding, not a test's.
    assert report["rate_hz"] > 0 and report["replay"]["achieved_hz"] > 0
    assert report["solver_error"] == "" and report["malformed"] == 0
