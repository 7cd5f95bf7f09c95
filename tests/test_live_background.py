"""Live re-acquisition in a background process: a tracked frame never waits for the network;
the seeded body, tracked by the worker through the clouds sent meanwhile, is carried to the
newest frame and replaces a lost track."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.evaluate_real import PADDING, unlabeled_take
from noisetail_addon.core.io import read_take
from noisetail_addon.core.layouts import load_layout
from noisetail_addon.core.layouts.matching import match_markers
from noisetail_addon.core.pipeline import live_tracker, open_landmark_model
from noisetail_addon.core.stream.live import LIVE_SEED, attach_background_acquirer, live_track_options
from noisetail_addon.core.track import point_labels

EXAMPLE_C3D = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"
WORKER_START_S = 120.0  # a spawned worker imports numpy, onnxruntime and builds the fitter: slow on a busy machine
ANSWER_WAIT_S = 0.02  # between frames while waiting for the worker: a stream's frames keep coming


@pytest.fixture(scope="module")
def stream():
    take = read_take(EXAMPLE_C3D).subset(slice(300, 480))
    body = load_body(None)
    layout = load_layout("cmu41", body)
    raw, truth = unlabeled_take(take, match_markers(layout, take), [np.zeros((0, 3))] * take.num_frames,
                                np.random.default_rng(3))
    return raw, truth, body, layout


def _accuracy(frame, points, truth) -> float:
    labels = point_labels(frame.point_of_marker, points.shape[0])
    real = truth != PADDING
    return float((labels[real] == truth[real]).mean())


def test_background_acquisition_never_runs_the_network_on_the_real_time_step(stream):
    raw, truth, body, layout = stream
    model = open_landmark_model()
    tracker = live_tracker(model, body, layout)
    live_track_options(tracker)
    inline_calls = []
    network = tracker.network
    tracker.network = lambda points: inline_calls.append(1) or network(points)
    attach_background_acquirer(tracker, None, LIVE_SEED)
    try:
        deadline = time.monotonic() + WORKER_START_S
        while not tracker.acquirer.ready:  # until then the tracker acquires inline (as without a worker)
            assert time.monotonic() < deadline, ("the acquisition worker never started", tracker.acquirer.errors)
            tracker.acquirer.poll()
            time.sleep(ANSWER_WAIT_S)
        frame = tracker.step(raw.points[0])  # no track to keep in time yet: acquired inline
        assert frame.state == "seed" and len(inline_calls) == 1
        accuracy, states = [], []
        for f in range(1, 90):
            frame = tracker.step(raw.points[f])
            states.append(frame.state)
            accuracy.append(_accuracy(frame, raw.points[f], truth[f]))
        assert states.count("forward") > 80 and np.mean(accuracy) > 0.97, (states, np.mean(accuracy))

        # The subject jumps half a metre between two frames: tracking cannot follow, the frame is
        # sent to the worker while the stream goes on, and its answer replaces the lost track.
        jump = np.array([0.5, 0.0, 0.0])
        reacquired_at = None
        for f in range(90, raw.num_frames):
            frame = tracker.step(raw.points[f] + jump)
            if frame.state == "reacquired":
                reacquired_at = f
                break
            time.sleep(ANSWER_WAIT_S)
        assert reacquired_at is not None, "the lost track was never re-acquired"
        later = [tracker.step(raw.points[f] + jump) for f in range(reacquired_at + 1, min(reacquired_at + 20,
                                                                                         raw.num_frames))]
        assert all(f.holds for f in later)
        assert np.mean([_accuracy(f, raw.points[k] + jump, truth[k])
                        for f, k in zip(later, range(reacquired_at + 1, raw.num_frames))]) > 0.97
        assert len(inline_calls) == 1  # a tracked frame's re-acquisition never ran on the real-time step
        assert tracker.acquirer.requests >= 1 and tracker.acquirer.results >= 1 and not tracker.acquirer.errors
    finally:
        tracker.close()
    assert not tracker.acquirer._process.is_alive()
