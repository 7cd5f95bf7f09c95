"""The tracking stage: label the raw points by seeding and tracking the body (core.track),
with subject calibration passes between labelings (solve.calibration); and the causal tracker
of the live path."""

from __future__ import annotations

import time

import numpy as np

from ..body import BodyModel
from ..fit.noise_aware import BodyFitter
from ..io.take import MarkerTake
from ..layouts import Layout
from .calibration import (
    Calibration, calibrate_subject, confident_frames, handedness_relabeling, midline_relabeling, side_relabeling,
    swap_labels,
)
from .inputs import make_fitter, model_landmarks, resolve_body, resolve_layout
from .result import SolveOptions


def track_stage(take: MarkerTake, model, body: BodyModel, layout: Layout, fitter: BodyFitter,
                opts: "SolveOptions", timings: dict, progress, cancel):
    """Label the raw points by tracking (core.track); with ``opts.calibrate``, calibrate the
    subject's marker placement on the confidently labeled frames and label again with it.
    Returns (TrackResult, layout, fitter, calibration or None, the calibration's report: what
    it learned from, or why it was skipped)."""
    from ..track import TrackOptions, Tracker, track_take
    from ..track.tracker import relabel_take

    points = np.asarray(take.points, dtype=np.float64)
    visible_count = np.isfinite(points).all(-1).sum(1)
    usable = np.asarray(take.valid, dtype=bool) & (visible_count >= TrackOptions().min_points)
    start_layout = layout  # the sides of the body are read from it (a calibration may move sites across)

    def network(idx):
        targets, sigma, _ = model_landmarks(model, points[idx], np.ones(len(idx), bool), opts.inference_batch, layout)
        return targets, sigma

    track_options = TrackOptions(**(opts.track_options or {}))
    # Calibration learns from the take's opening stretch (a take opens with the subject's
    # calibration and range-of-motion poses); the whole take is then labeled once with the
    # subject's placement. A take no longer than the stretch is labeled whole every pass.
    window = take.num_frames
    if opts.calibrate and opts.calibration_window_s > 0:
        window = min(take.num_frames, max(1, int(round(opts.calibration_window_s * take.fps))))
    calibration = None
    note = {"skipped": "off (the solve was asked not to calibrate the subject)"}
    betas = opts.betas
    tracked = None
    passes = opts.calibration_passes if opts.calibrate else 0
    done_passes = 0
    final = passes == 0
    while True:
        span = take.num_frames if final else window
        if cancel is not None and cancel.is_set():
            break
        t0 = time.perf_counter()
        tracker = Tracker(fitter, track_options)
        # Every pass is tracked afresh (new seeds with the subject's placement): relabeling each
        # frame from the last pass's body (``relabel_take``) keeps that pass's mistakes (CMU 02_05
        # blind: 30.3 mm tracked afresh, 54.6 mm relabeled; the first pass's feet stay wrong).
        tracked_span = track_take(points[:span], usable[:span], take.fps, tracker, network, betas=betas,
                                  progress=progress if final else None, cancel=cancel)
        for k, v in tracked_span.timings.items():
            timings[f"track_{k}"] = timings.get(f"track_{k}", 0.0) + v
        timings["track_total_s"] = timings.get("track_total_s", 0.0) + time.perf_counter() - t0
        tracked = tracked_span
        if final:
            break
        t0 = time.perf_counter()
        calibrated, pass_note = calibrate_subject(take.subset(slice(0, span)), tracked, body, layout, opts)
        timings["calibrate_s"] = timings.get("calibrate_s", 0.0) + time.perf_counter() - t0
        done_passes += 1
        if calibration is None:  # a later pass that is skipped keeps the earlier pass's calibration
            note = pass_note
        if calibrated is None:
            if span == take.num_frames:  # the whole take is labeled already
                break
            final = True  # label the whole take once, with what was learned so far
            continue
        layout, betas, summary = calibrated
        # Markers tracking never assigned: look for them among the leftover points.
        from ..track.discover import discover_markers
        confident = np.flatnonzero(tracked.holds)
        layout, summary["discovered"] = discover_markers(body, layout, betas, tracked.rot[confident],
                                                         tracked.trans[confident], points[confident],
                                                         tracked.point_of_marker[confident])
        summary["window_frames"] = int(span)
        summary["passes"] = done_passes
        fitter = make_fitter(body, layout, opts)
        calibration = Calibration(betas, summary)
        note = summary
        final = done_passes >= passes
    if passes == 0 and not (cancel is not None and cancel.is_set()):
        # Without calibration, a marker worn far from its layout site (beyond every gate) would
        # stay unlabeled for the whole take: look for it among the leftover points once, and
        # label the take again if one is found (the placement is the only thing that changes).
        from ..track.discover import discover_markers

        confident = np.flatnonzero(tracked.holds)
        found_layout, found = discover_markers(body, layout, tracked.betas, tracked.rot[confident],
                                               tracked.trans[confident], points[confident],
                                               tracked.point_of_marker[confident])
        if found:
            layout, fitter = found_layout, make_fitter(body, found_layout, opts)
            t0 = time.perf_counter()
            tracked = relabel_take(points, usable, take.fps, Tracker(fitter, track_options), network, tracked,
                                   tracked.betas, progress=progress, cancel=cancel)
            timings["track_total_s"] = timings.get("track_total_s", 0.0) + time.perf_counter() - t0
            tracked.discovered = list(found)
    if cancel is not None and cancel.is_set() and calibration is None:
        note = {"skipped": "the solve was cancelled before the subject was calibrated"}
    elif tracked is not None and not (cancel is not None and cancel.is_set()):
        # The last labeling's names checked against the sides of the body (left/right partners each
        # on the other's side: the Plug-in Gait takes' toes) and the layout's midline markers (a lab
        # that wears a back marker elsewhere: HDM05's T10 and RBAC the wrong way round throughout)
        # and the handedness of pairs across a segment (zerowire's left wrist bar).
        # Only the names of the two are swapped, with their placements: the tracking is kept as
        # it is (fed into a calibration pass instead, the swap sent HDM05's next labeling 15 mm
        # worse elsewhere).
        labeled, confident = tracked.labeled_points(points), confident_frames(tracked)
        swaps = side_relabeling(body, start_layout, layout, tracked, labeled, confident)
        for a, b in swaps:
            labeled[:, [a, b]] = labeled[:, [b, a]]
        midline = midline_relabeling(body, layout, tracked, labeled, confident)
        for a, b in midline:
            labeled[:, [a, b]] = labeled[:, [b, a]]
        swaps += midline
        swapped = {m for pair in swaps for m in pair}
        swaps += [pair for pair in handedness_relabeling(body, start_layout, layout, tracked.betas, labeled, confident)
                  if not swapped & set(pair)]
        if swaps:
            layout = swap_labels(tracked, layout, swaps)
            fitter = make_fitter(body, layout, opts)
            if calibration is not None:
                calibration.report_summary["names_swapped"] = [
                    [layout.marker_labels[a], layout.marker_labels[b]] for a, b in swaps]
            note = dict(note, names_swapped=[[layout.marker_labels[a], layout.marker_labels[b]] for a, b in swaps])
    return tracked, layout, fitter, calibration, note



def live_tracker(model, body=None, layout=None, betas=None, options=None, fps: float = 120.0):
    """A ``core.track.CausalTracker`` for live frames: the tracking solve's step, forward only.

        tracker = live_tracker(open_landmark_model())      # free body, the model's layout
        frame = tracker.step(points)                       # (N, 3) metres, Y up -> CausalFrame
        pose = frame.rot, frame.trans                      # the body's local rotations and root translation

    ``betas``: the subject's shape (e.g. from a calibrated solve of an earlier take; default the
    mean shape); ``layout``: their calibrated layout, if any (default: the model's)."""
    from ..track import CausalTracker, TrackOptions, Tracker

    opts = SolveOptions.from_any(options)
    body = resolve_body(body)
    layout = resolve_layout(layout, body, model)
    fitter = make_fitter(body, layout, opts)

    def network(points):
        targets, sigma, _ = model_landmarks(model, np.asarray(points, dtype=np.float64)[None], np.ones(1, bool), 1,
                                            layout)
        return targets, sigma

    betas = np.zeros(body.num_betas) if betas is None else np.asarray(betas, dtype=np.float64)
    return CausalTracker(Tracker(fitter, TrackOptions()), betas, network=network, fps=fps)
