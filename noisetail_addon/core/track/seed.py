"""Seeds: where the tracking solve starts. A few candidate frames per lane are run through the
landmark network; the body is fitted to its landmarks from several starts (hypotheses) and the
start that explains the recorded points best seeds the lane. Re-acquisition (a track that lost
hold asks the network again) goes through the same ``seed_frames``."""

from __future__ import annotations

import numpy as np

from .frames import TRACK_SEED, Frames


def seed_frames(tracker, points, network_targets, network_sigma, betas, frames: Frames, idx, init=None):
    """Network landmarks -> body fits from several starts (hypotheses) -> (associate -> refit to
    the assigned points) rounds; each frame keeps the hypothesis with the best ``seed_score``
    (points explained, then the body's plausibility). The starts:
    - the body fitted to the network's landmarks;
    - that body turned half a turn about its own vertical axis: a marker cloud is nearly
      front/back symmetric and the network sometimes faces the body the wrong way (a turned
      body labels every marker as its mirror partner and still explains the cloud);
    - the rest pose (a T-pose) rigidly aligned to the network's landmarks: every take opens
      in a calibration pose, where a weak network is worst (arms bent at the face where the
      actor holds them out) but its torso is right;
    - the body fitted to the network's landmarks relabeled by each of ``RELABELINGS`` (the whole
      body, the lower or the upper body turned half a turn; legs, feet or arms swapped left for
      right): where the network labeled a part the wrong way its points are right but their
      labels are not, and relabeling keeps the limbs where the points are (turning or mirroring
      the fitted body would move a limb the network placed right). NexGen test1, a subject the
      shipped network faces backwards, is solved by the whole turn; CMU 02_05, whose lower body
      it sees from behind, by the lower one.
    ``init``: (rot, trans) to start the fits from (a re-acquired frame starts from its track's
    last pose: a few iterations instead of a cold fit), and only the relabelings in
    ``tracker.reacquire_relabelings`` are tried (by default those that won a seed of the take:
    the network's mistakes on a subject repeat; the whole-body half turn never, a track already
    faces the right way)."""
    chunk = tracker.options.chunk
    count = len(idx)
    names = [name for name in tracker.relabelings if init is None or name in tracker.reacquire_relabelings]
    # The network's self-check (core.infer.selfcheck): a relabeling that swaps a limb pair is tried
    # only on frames whose landmarks put that pair on the wrong sides of the body (or cross it);
    # where the network's limbs sit on their own sides it is trusted (HDM05, another lab: trying
    # every swap everywhere let a wrong one win stretches of the take and the calibration learn it).
    flagged = relabeling_flags(tracker, network_targets, names)
    names = [name for name in names if flagged[name].any()]
    maps = [tracker.relabelings[name] for name in names]
    allowed = np.concatenate([np.ones((len(SEED_STARTS), count), dtype=bool)] + [flagged[n][None] for n in names])
    names = list(SEED_STARTS) + names
    num_hypotheses = len(names)
    # One row per (hypothesis, frame) that may win: a relabeling is fitted, associated and refitted
    # only on the frames it is tried on (the fits are per frame, so a row's result does not depend
    # on which others share its batch).
    row_hypothesis, row_frame = np.nonzero(allowed)
    row_of = np.full((num_hypotheses, count), -1, dtype=np.int64)
    row_of[row_hypothesis, row_frame] = np.arange(len(row_frame))
    hypotheses = Frames(len(row_frame), tracker.num_markers, tracker.num_landmarks, frames.rot.shape[1])
    hypotheses.state[:] = frames.state[idx][row_frame]
    gates = np.full((len(row_frame), tracker.num_markers), tracker.options.gate_body)
    options = tracker.seed_fit if init is None else tracker.refit
    for start in range(0, count, chunk):
        span = np.arange(start, min(start + chunk, count))

        def fit(order, frames_in=span):
            start_pose = None if init is None else (init[0][frames_in], init[1][frames_in])
            return tracker.fitter.fit(network_targets[frames_in][:, order], betas=betas, options=options,
                                      init=start_pose,
                                      sigma_seed=None if network_sigma is None else network_sigma[frames_in][:, order])

        own = fit(slice(None))
        turned = own.rot_local.copy()
        turned[:, 0] = _half_turn_about(own.rot_local[:, 0] @ np.array([0.0, 1.0, 0.0])) @ own.rot_local[:, 0]
        rest_rot, rest_trans = tracker.fitter.initial_alignment(network_targets[span], np.broadcast_to(
            tracker.fitter.body._betas(betas), (len(own.trans), tracker.fitter.num_betas)))
        starts = [(span, own.rot_local, own.trans, own.sigma), (span, turned, own.trans, own.sigma),
                  (span, rest_rot, rest_trans, own.sigma)]
        for h, order in enumerate(maps, start=len(SEED_STARTS)):
            tried = span[allowed[h, span]]
            if len(tried):
                relabeled = fit(order, tried)
                starts.append((tried, relabeled.rot_local, relabeled.trans, relabeled.sigma))
            else:
                starts.append((tried, None, None, None))
        for h, (frames_in, rot, trans, sigma) in enumerate(starts):
            if not len(frames_in):
                continue
            rows = row_of[h, frames_in]
            hypotheses.rot[rows], hypotheses.trans[rows], hypotheses.sigma[rows] = rot, trans, sigma
            hypotheses.body[rows] = tracker.body_markers(betas, rot, trans)
            gates[rows] = tracker.body_gate(sigma)
    all_points = points[row_frame]
    rows_all = np.arange(len(row_frame))
    for _ in range(tracker.options.seed_rounds):
        tracker.associate_batch(hypotheses.body, gates, all_points, hypotheses, rows_all)
        tracker.fit_assigned(all_points, hypotheses, rows_all, betas, (hypotheses.rot, hypotheses.trans), tracker.refit)
        gates = tracker.body_gate(hypotheses.sigma)
    hypotheses.hypothesis[:] = np.array(names, dtype=object)[row_hypothesis]
    # A relabeling overrules the network's own labels only by a clear margin: on a subject the
    # network reads right its swaps explain the points about as well (HDM05: within a marker).
    margin = np.array([0.0 if name in SEED_STARTS else RELABEL_MARGIN for name in names])
    score = np.full((num_hypotheses, count), -np.inf)
    score[row_hypothesis, row_frame] = seed_score(tracker, hypotheses) - margin[row_hypothesis]
    pick = row_of[np.argmax(score, axis=0), np.arange(count)]
    frames.copy_rows(hypotheses, idx, pick)


# A seed's plausibility: a body fitted to a network that mislabeled a part explains the points
# it was pulled onto as well as the right body explains them (tens of markers each way), but it
# needs a pose the prior finds unlikely (a pelvis turned against the chest, legs crossed through
# each other). The pose prior's energy (a squared Mahalanobis distance over the body's 63 pose
# coordinates: about 63 for a typical pose) above ``PLAUSIBLE_POSE_ENERGY`` costs one explained
# marker per ``POSE_ENERGY_PER_MARKER``. Measured on CMU 02_05 (31 frames, every 60th): the right
# relabeling's body had 100-200 less energy than the network's own in most frames.
PLAUSIBLE_POSE_ENERGY = 100.0
POSE_ENERGY_PER_MARKER = 50.0


def pose_energy(fitter, rot: np.ndarray) -> np.ndarray:
    """(B,) the pose prior's energy of local rotations (B, J, 3, 3); zeros without a prior."""
    prior = getattr(fitter, "prior", None)
    if prior is None or not hasattr(prior, "energy"):
        return np.zeros(len(rot))
    from ..rotations import matrix_to_axis_angle

    return np.asarray(prior.energy(prior.body_pose(matrix_to_axis_angle(rot))), dtype=np.float64)


def implausibility(energy: np.ndarray) -> np.ndarray:
    """A pose's energy above ``PLAUSIBLE_POSE_ENERGY`` in explained markers."""
    return np.clip(np.asarray(energy) - PLAUSIBLE_POSE_ENERGY, 0, None) / POSE_ENERGY_PER_MARKER


def seed_score(tracker, frames: Frames, idx=slice(None)) -> np.ndarray:
    """The tracker's score (points explained less the pose's implausibility), less the residual
    in metres (which breaks ties)."""
    return tracker.score(frames, idx) - np.clip(frames.residual[idx], 0, 1)


SEED_STARTS = ("own", "turned", "rest")  # the hypotheses besides the relabelings, in seed_frames' order
# The limb pair of the network's self-check that gates each relabeling; the half turns of the whole
# body and of the upper body are always tried (they turn the torso the check reads its facing from).
RELABELING_CHECK = {"lower_half_turn": "legs", "legs_swapped": "legs", "feet_swapped": "feet",
                    "arms_swapped": "arms"}
# What a relabeled start must score above the network's own starts to win (explained markers).
RELABEL_MARGIN = 1.0
# A limb pair is flagged where the check's ambiguity reaches this: its limbs cross (0.5) or sit on
# the wrong sides of the body (towards 1).
AMBIGUOUS = 0.5


def relabeling_flags(tracker, network_targets: np.ndarray, names) -> dict[str, np.ndarray]:
    """For each relabeling in ``names`` a (B,) bool: the frames it is tried on."""
    count = len(network_targets)
    check = getattr(tracker, "side_check", None)
    ambiguity = None if check is None else check.ambiguity(network_targets)
    flags = {}
    for name in names:
        pair = RELABELING_CHECK.get(name)
        if ambiguity is None or pair is None or pair not in ambiguity:
            flags[name] = np.ones(count, dtype=bool)
        else:
            flags[name] = ambiguity[pair] >= AMBIGUOUS
            if pair == "feet" and "legs" in ambiguity:
                # The legs' markers include the feet's: where a whole leg is on the wrong side both
                # checks read ~1 and the legs swap is the one that explains it; a feet-only swap
                # there leaves the thighs and shins crossed, yet its body can win on a lower pose
                # energy (the shipped model's legs relabeled on 01_01: LKNE read as LSHN for the
                # whole take). It is tried where the feet are more clearly wrong than the legs.
                flags[name] &= ambiguity[pair] > ambiguity["legs"]
    return flags


def half_turn_partners(rest_landmarks: np.ndarray, num_markers: int, members=None) -> np.ndarray:
    """(L,) for each landmark of a rest-pose body (Y up) the one nearest where a half turn about
    the vertical axis through the markers' centre takes it: markers among markers, joints among
    joints (LFHD -> RBHD, CLAV -> C7, left_knee -> right_knee), searched among ``members``
    (default: all; the others keep their own index). A body seen from behind is this relabeling
    of the body seen from the front."""
    rest = np.asarray(rest_landmarks, dtype=np.float64)
    centre = rest[:num_markers].mean(axis=0)
    turned = rest * np.array([-1.0, 1.0, -1.0]) + 2.0 * centre * np.array([1.0, 0.0, 1.0])
    return _nearest_partners(rest, turned, num_markers, members)


def mirror_partners(rest_landmarks: np.ndarray, num_markers: int, members=None) -> np.ndarray:
    """(L,) for each landmark of a rest-pose body (Y up, X lateral) the one nearest its mirror
    image across the body's sagittal plane, among ``members`` as in ``half_turn_partners``
    (LKNE -> RKNE, left_knee -> right_knee)."""
    rest = np.asarray(rest_landmarks, dtype=np.float64)
    centre_x = rest[:num_markers, 0].mean()
    mirrored = rest * np.array([-1.0, 1.0, 1.0]) + np.array([2.0 * centre_x, 0.0, 0.0])
    return _nearest_partners(rest, mirrored, num_markers, members)


def _nearest_partners(rest: np.ndarray, moved: np.ndarray, num_markers: int, members) -> np.ndarray:
    """Each member's partner: the member nearest where ``moved`` takes it. Not always one to one,
    and meant so: the CMU set has markers without a partner (RBAC), whose turned image is nearest
    another's (CLAV), and a network that turned the body puts both predictions there."""
    partner = np.arange(len(rest))
    members = np.ones(len(rest), dtype=bool) if members is None else np.asarray(members, dtype=bool)
    for group in (np.arange(num_markers), np.arange(num_markers, len(rest))):
        group = group[members[group]]
        if len(group):
            distance = np.linalg.norm(moved[group][:, None] - rest[group][None], axis=-1)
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
        score = seed_score(tracker, frames, c)
        seeds.append(int(c[np.argmax(score)]))
    seeds = np.array(seeds)
    # Re-acquisition tries the relabelings that explained a seed of this take best: the network's
    # mistake on a subject repeats (CMU 02_05: the lower body turned); on a take it labels right,
    # a re-acquisition costs what it did before the relabelings existed.
    won = {str(h) for h in frames.hypothesis[seeds]}
    tracker.reacquire_relabelings = won & set(tracker.relabelings) - {"half_turn"}
    typical = max(1, int(np.median(frames.count(seeds))))
    kept = Frames(num_frames, tracker.num_markers, tracker.num_landmarks, fitter.body.num_joints)
    kept.copy_rows(frames, seeds)
    kept.state[seeds] = TRACK_SEED
    return kept, seeds, betas, typical


# Relabelings of the network's landmarks that a seed tries besides its own labels, each a
# mistake the network makes on a subject it was not trained on while the rest of the body is
# right (the CMU set tells a new subject's left from right by asymmetry markers that labs place
# differently; on CMU 02_05 the shipped network sees the lower body from behind while the upper
# body faces it: LTHI on RTHI, LTOE on RANK, LFWT on RBWT). Each: (how the landmarks are moved:
# "half_turn" about the vertical or "mirror" left/right, the body joints whose landmarks move; a
# marker belongs to the joint that drives its skin most; None: every landmark).
LOWER_BODY = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
              "left_foot", "right_foot")
ARMS = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
        "left_hand", "right_hand")
RELABELINGS = {
    "half_turn": ("half_turn", None),
    "lower_half_turn": ("half_turn", LOWER_BODY),
    "upper_half_turn": ("half_turn", "not lower"),
    "legs_swapped": ("mirror", LOWER_BODY[1:]),
    "feet_swapped": ("mirror", LOWER_BODY[5:]),
    "arms_swapped": ("mirror", ARMS),
}


def landmark_joints(body, layout) -> np.ndarray:
    """(L,) the body joint of each landmark: a marker's is the joint that drives its skin vertex
    most, a joint landmark's its own."""
    weights = np.asarray(body.weights)
    markers = [int(np.argmax(weights[m.vertex])) for m in layout.markers]
    return np.array(markers + [body.joint_index(name) for name in layout.joints], dtype=np.int64)


def relabelings(body, layout, rest_landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """``RELABELINGS`` as index maps (L,): landmark i takes the network's prediction of map[i]."""
    names = np.array(body.joint_names)[landmark_joints(body, layout)]
    lower = np.isin(names, LOWER_BODY)
    out = {}
    for name, (kind, joints) in RELABELINGS.items():
        members = None if joints is None else (~lower if joints == "not lower" else np.isin(names, joints))
        partners = half_turn_partners if kind == "half_turn" else mirror_partners
        partner = partners(rest_landmarks, layout.num_markers, members)
        if (partner != np.arange(len(partner))).any():
            out[name] = partner
    return out
