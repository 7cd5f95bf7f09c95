"""Seeds: where the tracking solve starts. A few candidate frames per lane are run through the
landmark network; the body is fitted to its landmarks from several starts (hypotheses) and the
start that explains the recorded points best seeds the lane. Re-acquisition (a track that lost
hold asks the network again) goes through the same ``seed_frames``."""

from __future__ import annotations

import numpy as np

from .frames import TRACK_SEED, Frames


def seed_frames(tracker, points, network_targets, network_sigma, betas, frames: Frames, idx, init=None):
    """Network landmarks -> cold fit -> (associate -> refit to the assigned points) rounds,
    from three starting bodies per frame, keeping the one that explains most recorded points:
    - the body fitted to the network's landmarks;
    - that body turned half a turn about its own vertical axis: a marker cloud is nearly
      front/back symmetric and the network sometimes faces the body the wrong way (a turned
      body labels every marker as its mirror partner and still explains the cloud);
    - the rest pose (a T-pose) rigidly aligned to the network's landmarks: every take opens
      in a calibration pose, where a weak network is worst (arms bent at the face where the
      actor holds them out) but its torso is right;
    - (cold seeds only) the body fitted to the network's landmarks relabeled by that half
      turn (each landmark takes its ``turn_partner``'s prediction): where the network faced
      the body the wrong way its points are right but its labels turned, and turning the
      labels keeps the limbs where the points are (turning the fitted body puts an arm the
      network placed right on the wrong side). NexGen test1, a subject the shipped network
      faces backwards, is solved only this way.
    ``init``: (rot, trans) to start the network fit from (a re-acquired frame starts from its
    track's last pose: a few iterations instead of a cold fit)."""
    chunk = tracker.options.chunk
    count = len(idx)
    # A re-acquired frame starts from its track's pose, which already faces the right way.
    relabel = init is None
    num_hypotheses = 4 if relabel else 3
    hypotheses = Frames(num_hypotheses * count, tracker.num_markers, tracker.num_landmarks, frames.rot.shape[1])
    hypotheses.state[:] = np.tile(frames.state[idx], num_hypotheses)
    rows_all = np.arange(num_hypotheses * count)
    gates = np.full((num_hypotheses * count, tracker.num_markers), tracker.options.gate_body)
    for start in range(0, count, chunk):
        sl = slice(start, start + chunk)
        fit = tracker.fitter.fit(network_targets[sl], betas=betas,
                              options=tracker.seed_fit if init is None else tracker.refit,
                              init=None if init is None else (init[0][sl], init[1][sl]),
                              sigma_seed=None if network_sigma is None else network_sigma[sl])
        turned = fit.rot_local.copy()
        turned[:, 0] = _half_turn_about(fit.rot_local[:, 0] @ np.array([0.0, 1.0, 0.0])) @ fit.rot_local[:, 0]
        rest_rot, rest_trans = tracker.fitter.initial_alignment(network_targets[sl], np.broadcast_to(
            tracker.fitter.body._betas(betas), (len(fit.trans), tracker.fitter.num_betas)))
        starts = [(fit.rot_local, fit.trans, fit.sigma), (turned, fit.trans, fit.sigma),
                  (rest_rot, rest_trans, fit.sigma)]
        if relabel:
            partner = tracker.turn_partner
            relabeled = tracker.fitter.fit(network_targets[sl][:, partner], betas=betas, options=tracker.seed_fit,
                                        sigma_seed=None if network_sigma is None else network_sigma[sl][:, partner])
            starts.append((relabeled.rot_local, relabeled.trans, relabeled.sigma))
        for h, (rot, trans, sigma) in enumerate(starts):
            rows = np.arange(start, min(start + chunk, count)) + h * count
            hypotheses.rot[rows], hypotheses.trans[rows], hypotheses.sigma[rows] = rot, trans, sigma
            hypotheses.body[rows] = tracker.body_markers(betas, rot, trans)
            gates[rows] = tracker.body_gate(sigma)
    all_points = np.concatenate([points] * num_hypotheses)
    for _ in range(tracker.options.seed_rounds):
        tracker.associate_batch(hypotheses.body, gates, all_points, hypotheses, rows_all)
        tracker.fit_assigned(all_points, hypotheses, rows_all, betas, (hypotheses.rot, hypotheses.trans), tracker.refit)
        gates = tracker.body_gate(hypotheses.sigma)
    score = (tracker.score(hypotheses) - np.clip(hypotheses.residual, 0, 1)).reshape(num_hypotheses, count)
    pick = np.argmax(score, axis=0) * count + np.arange(count)
    frames.copy_rows(hypotheses, idx, pick)



def half_turn_partners(rest_landmarks: np.ndarray, num_markers: int) -> np.ndarray:
    """(L,) for each landmark of a rest-pose body (Y up) the one nearest where a half turn about
    the vertical axis through the markers' centre takes it: markers among markers, joints among
    joints (LFHD -> RBHD, CLAV -> C7, left_knee -> right_knee). A body seen from behind is this
    relabeling of the body seen from the front."""
    rest = np.asarray(rest_landmarks, dtype=np.float64)
    centre = rest[:num_markers].mean(axis=0)
    turned = rest * np.array([-1.0, 1.0, -1.0]) + 2.0 * centre * np.array([1.0, 0.0, 1.0])
    partner = np.empty(len(rest), dtype=np.int64)
    for group in (np.arange(num_markers), np.arange(num_markers, len(rest))):
        if len(group):
            distance = np.linalg.norm(turned[group][:, None] - rest[group][None], axis=-1)
            partner[group] = group[np.argmin(distance, axis=1)]
    return partner


def _half_turn_about(axis: np.ndarray) -> np.ndarray:
    """(B, 3) unit axes -> (B, 3, 3) rotations by pi about them: 2 a a^T - I."""
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    return 2.0 * axis[:, :, None] * axis[:, None, :] - np.eye(3)



def lane_bounds(usable: np.ndarray, fps: float, options) -> list[tuple[int, int]]:
    """[start, stop) of each lane: the take's usable frames cut into about ``seed_spacing_s`` each."""
    frames = np.flatnonzero(usable)
    if len(frames) == 0:
        return []
    spacing = max(1, int(round(options.seed_spacing_s * fps)))
    count = int(np.clip(len(frames) // spacing, 1, options.max_lanes))
    parts = [p for p in np.array_split(frames, count) if len(p)]
    return [(int(p[0]), int(p[-1]) + 1) for p in parts]


def seed_lanes(tracker, points: np.ndarray, usable: np.ndarray, fps: float, lanes, run_network, betas,
               shape_frames: int):
    """One seed per lane: the best of ``seed_candidates`` frames over the lane's first
    ``seed_window_s`` (network -> ``seed_frames``; best = most points explained, residual breaks
    ties). With ``betas`` None the shape is fitted to the candidates' network landmarks first.
    Returns (frames with the seeds' rows filled, seed frame indices, betas, typical count)."""
    o = tracker.options
    fitter = tracker.fitter
    num_frames = len(points)
    frames = Frames(num_frames, tracker.num_markers, tracker.num_landmarks, fitter.body.num_joints)
    window = max(1, int(round(o.seed_window_s * fps)))
    candidates = []
    for a, b in lanes:
        span = np.flatnonzero(usable[a:min(b, a + window)]) + a
        pick = span[np.linspace(0, len(span) - 1, min(o.seed_candidates, len(span))).round().astype(int)]
        candidates.append(np.unique(pick))
    cand = np.concatenate(candidates)
    net_targets, net_sigma = run_network(cand)
    if betas is None:
        count = min(shape_frames, len(cand))
        counts = np.isfinite(net_targets).all(-1).sum(1)
        pick = np.array_split(np.arange(len(cand)), count)
        shape_rows = np.array([p[np.argmax(counts[p])] for p in pick if len(p)])
        betas, _ = fitter.fit_shared_shape(net_targets[shape_rows], rounds=4, options=tracker.seed_fit,
                                           sigma_seed=None if net_sigma is None else net_sigma[shape_rows])
    betas = np.asarray(betas, dtype=np.float64)
    seed_frames(tracker, points[cand], net_targets, net_sigma, betas, frames, cand)
    seeds = []
    for c in candidates:
        score = tracker.score(frames, c) - np.clip(frames.residual[c], 0, 1)  # score first, residual breaks ties
        seeds.append(int(c[np.argmax(score)]))
    seeds = np.array(seeds)
    typical = max(1, int(np.median(frames.count(seeds))))
    kept = Frames(num_frames, tracker.num_markers, tracker.num_landmarks, fitter.body.num_joints)
    kept.copy_rows(frames, seeds)
    kept.state[seeds] = TRACK_SEED
    return kept, seeds, betas, typical
