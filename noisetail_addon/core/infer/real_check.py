"""The landmark network alone on a real labeled take, per limb (issue 23): does each limb's markers
land on their own recorded points, and when not, is it a swap of the sides, a half turn or a mirror?

Correspondence: in each frame, every predicted layout marker ``m`` whose own point is recorded
*lands on* the nearest recorded labeled point of that frame if it lies within ``radius`` (default
``LANDING_RADIUS_M``), else on nothing. From these label -> point correspondences:

* ``on_own_pct`` (per limb): share of frames in which *every* recorded marker of the limb lands on
  its own point; ``markers_on_own_pct``: the same per (frame, marker);
* ``legs_swapped`` / ``arms_swapped`` / ``feet_swapped``: share of frames in which more than half
  of the pair's recorded markers (both sides together) land on a point of the *other* side's limb
  (LKNE on RKNE, LTOE on RANK: the sides are swapped even where a foot is also turned);
* ``mirrored``: more than half of the torso/head markers that have a left/right partner (LFHD,
  LSHO, LFWT, ...) land on that partner: the body is read as its mirror image;
* ``half_turn``: more than half of the torso/head markers whose half-turn partner (the marker a
  turn by pi about the vertical takes it to on the rest body, ``core.track.seed.half_turn_partners``,
  passed in by the caller) is neither itself nor its mirror partner land on it (LFHD on RBHD, CLAV
  on C7): the body is read from behind.

Running the network on a take and scoring it is ``training.evaluate.real_take_report``.

Limbs (``limb_groups``) by label: the side from the L/R prefix, the limb from the suffix
(``LEG_SUFFIXES``, ``ARM_SUFFIXES``; ``FOOT_SUFFIXES`` the feet within the legs); every other
marker is torso/head. This covers the CMU 41-marker set and Plug-in Gait.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A predicted marker within 30 mm of a recorded point is on it: half the spacing of neighbouring
# markers on a limb (LANK-LHEE ~ 6-8 cm), well above the network's error on its own layout (~10 mm).
LANDING_RADIUS_M = 0.03
NOWHERE = -1  # landing of a marker that is within the radius of no recorded point
UNSCORED = -2  # landing of a marker whose own point is not recorded in the frame

LEG_SUFFIXES = ("THI", "KNE", "SHN", "TIB", "ANK", "HEE", "TOE", "MT5", "MT1", "MT2")
FOOT_SUFFIXES = ("ANK", "HEE", "TOE", "MT5", "MT1", "MT2")
ARM_SUFFIXES = ("UPA", "ELB", "FRM", "WRA", "WRB", "FIN", "WRI", "HND")
LIMBS = ("left_leg", "right_leg", "left_arm", "right_arm", "torso_head")
LIMB_PAIRS = {"legs": ("left_leg", "right_leg"), "arms": ("left_arm", "right_arm"), "feet": ("left_foot", "right_foot")}
SIDE_PREFIXES = (("left_", "right_"), ("Left", "Right"), ("L", "R"))  # longest first: "Left..." is not "L" + "eft..."


def mirror_partners(labels) -> np.ndarray:
    """(N,) index of each label's left/right partner by name, itself if it has none: joints
    ``left_*``/``right_*``, markers ``L*``/``R*`` (LFHD <-> RFHD). A label is paired only if its
    partner exists, so an unpaired side marker (CMU's RBAC) maps to itself."""
    labels = list(labels)
    where = {label: i for i, label in enumerate(labels)}
    out = np.arange(len(labels))
    for i, label in enumerate(labels):
        for left, right in SIDE_PREFIXES:
            hit = [where[other + label[len(mine):]] for mine, other in ((left, right), (right, left))
                   if label.startswith(mine) and other + label[len(mine):] in where]
            if hit:
                out[i] = hit[0]
                break
    return out


def _side_and_suffix(label: str) -> tuple[str | None, str]:
    if len(label) > 1 and label[0] in "LR":
        return ("left" if label[0] == "L" else "right"), label[1:]
    return None, label


@dataclass(frozen=True)
class LimbGroups:
    """Marker indices per limb (``LIMBS`` plus ``left_foot``/``right_foot``), the mirror partner and
    the half-turn partner of each marker (``half_turn`` None where no rest body was given)."""

    labels: tuple[str, ...]
    groups: dict
    mirror: np.ndarray
    half_turn: np.ndarray | None

    def pair(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The left and the right limb of a limb pair (``LIMB_PAIRS``)."""
        left, right = LIMB_PAIRS[name]
        return self.groups[left], self.groups[right]


def limb_groups(labels, half_turn: np.ndarray | None = None) -> LimbGroups:
    """Limbs of a marker layout by label (module docstring); ``half_turn`` (M,) the half-turn
    partner of each marker (``core.track.seed.half_turn_partners`` of the layout's rest markers;
    without it ``limb_report`` gives no half-turn rate)."""
    labels = tuple(labels)
    members = {name: [] for name in LIMBS + ("left_foot", "right_foot")}
    for i, label in enumerate(labels):
        side, suffix = _side_and_suffix(label)
        if side is not None and suffix in LEG_SUFFIXES:
            members[f"{side}_leg"].append(i)
            if suffix in FOOT_SUFFIXES:
                members[f"{side}_foot"].append(i)
        elif side is not None and suffix in ARM_SUFFIXES:
            members[f"{side}_arm"].append(i)
        else:
            members["torso_head"].append(i)
    if half_turn is not None:
        half_turn = np.asarray(half_turn, dtype=np.int64)
        if half_turn.shape != (len(labels),) or half_turn.min() < 0 or half_turn.max() >= len(labels):
            raise ValueError(f"limb_groups: half_turn must be ({len(labels)},) marker indices, got shape "
                             f"{half_turn.shape}")
    return LimbGroups(labels, {k: np.asarray(v, dtype=np.int64) for k, v in members.items()},
                      mirror_partners(labels), half_turn)


def landings(predicted: np.ndarray, truth: np.ndarray, radius: float = LANDING_RADIUS_M) -> np.ndarray:
    """(F, M) index of the recorded point each predicted marker lands on (module docstring),
    ``NOWHERE`` or ``UNSCORED``. predicted / truth (F, M, 3) in metres, truth NaN where not recorded."""
    predicted, truth = np.asarray(predicted, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if predicted.shape != truth.shape or predicted.ndim != 3:
        raise ValueError(f"landings: predicted {predicted.shape} and truth {truth.shape} must both be (F, M, 3)")
    recorded = np.isfinite(truth).all(-1)
    distance = np.linalg.norm(predicted[:, :, None] - truth[:, None], axis=-1)  # (F, M, M)
    distance = np.where(recorded[:, None, :] & np.isfinite(distance), distance, np.inf)
    nearest = distance.argmin(axis=-1)
    near = np.take_along_axis(distance, nearest[..., None], -1)[..., 0] <= radius
    out = np.where(near, nearest, NOWHERE)
    return np.where(recorded, out, UNSCORED)


def _share_of_frames(hit: np.ndarray, counted: np.ndarray) -> float | None:
    return float(100.0 * hit[counted].mean()) if counted.any() else None


def _majority_on(landed: np.ndarray, markers: np.ndarray, partner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) more than half of the frame's scored ``markers`` land on their ``partner``; (F,) any scored."""
    sub = landed[:, markers]
    scored = sub != UNSCORED
    on = (sub == partner[markers][None]) & scored
    count = scored.sum(1)
    return on.sum(1) * 2 > count, count > 0


def _majority_on_other_side(landed: np.ndarray, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) more than half of the frame's scored markers of both limbs land on the other limb; (F,) any scored."""
    side = np.full(landed.shape[1] + 2, -1)  # the last two entries: NOWHERE (-1) and UNSCORED (-2)
    side[left], side[right] = 0, 1
    markers = np.concatenate([left, right])
    sub = landed[:, markers]
    scored = sub != UNSCORED
    other = (side[sub] == 1 - side[markers][None]) & scored
    count = scored.sum(1)
    return other.sum(1) * 2 > count, count > 0


def limb_report(predicted: np.ndarray, truth: np.ndarray, groups: LimbGroups,
                radius: float = LANDING_RADIUS_M) -> dict:
    """Per-limb landing shares and swap rates (module docstring) of predicted markers (F, M, 3)
    against the recorded ones (F, M, 3, NaN = not recorded); percentages of frames."""
    landed = landings(predicted, truth, radius)
    own = np.arange(landed.shape[1])[None]
    scored = landed != UNSCORED
    right = (landed == own) & scored
    report = {"frames": int(landed.shape[0]), "radius_mm": radius * 1e3, "limbs": {}, "swaps_pct": {}}
    for name in LIMBS:
        idx = groups.groups[name]
        counted = scored[:, idx].any(1)
        all_right = (right[:, idx] | ~scored[:, idx]).all(1)
        samples = int(scored[:, idx].sum())
        report["limbs"][name] = {
            "frames": int(counted.sum()), "on_own_pct": _share_of_frames(all_right, counted),
            "markers_on_own_pct": float(100.0 * right[:, idx].sum() / samples) if samples else None,
            "markers_nowhere_pct": float(100.0 * (landed[:, idx] == NOWHERE).sum() / samples) if samples else None}
    samples = int(scored.sum())
    report["markers_on_own_pct"] = float(100.0 * right.sum() / samples) if samples else None
    for pair in LIMB_PAIRS:
        swapped, counted = _majority_on_other_side(landed, *groups.pair(pair))
        report["swaps_pct"][f"{pair}_swapped"] = _share_of_frames(swapped, counted)
    torso = groups.groups["torso_head"]
    paired = torso[groups.mirror[torso] != torso]
    mirrored, counted = _majority_on(landed, paired, groups.mirror)
    report["swaps_pct"]["mirrored"] = _share_of_frames(mirrored, counted) if len(paired) else None
    report["swaps_pct"]["half_turn"] = None
    if groups.half_turn is not None:
        turning = torso[(groups.half_turn[torso] != torso) & (groups.half_turn[torso] != groups.mirror[torso])]
        if len(turning):
            turned, counted = _majority_on(landed, turning, groups.half_turn)
            report["swaps_pct"]["half_turn"] = _share_of_frames(turned, counted)
    return report


# The asymmetry markers of the CMU set and the recorded markers that stand for their segment's ends
# in a take without joints: (marker, segment start markers, segment end markers). The hip's proxy
# is the side's two waist markers, the wrist's the two wrist markers.
ASYMMETRY_SEGMENTS = {"THI": (("FWT", "BWT"), ("KNE",)), "SHN": (("KNE",), ("ANK",)),
                      "FRM": (("ELB",), ("WRA", "WRB"))}


def with_asymmetry_heights_swapped(points: np.ndarray, labels) -> np.ndarray:
    """Recorded markers (F, M, 3) with each asymmetry marker (``ASYMMETRY_SEGMENTS``: LTHI/RTHI,
    LSHN/RSHN, LFRM/RFRM) moved along its segment to the fraction its other-side partner sits at:
    the same subject wearing the layout's asymmetry the other way round (issue 23's test).
    Fractions along the segment between the proxies' centres, measured per frame; a frame missing
    any of a pair's markers or proxies keeps that pair as recorded."""
    labels = list(labels)
    points = np.asarray(points, dtype=np.float64)
    out = points.copy()
    where = {label: i for i, label in enumerate(labels)}

    def centre(side: str, names) -> np.ndarray:
        missing = [side + n for n in names if side + n not in where]
        if missing:
            raise ValueError(f"with_asymmetry_heights_swapped: the layout has no {', '.join(missing)}")
        return np.mean([points[:, where[side + n]] for n in names], axis=0)

    for marker, (start, end) in ASYMMETRY_SEGMENTS.items():
        sides = {}
        for side in "LR":
            if side + marker not in where:
                raise ValueError(f"with_asymmetry_heights_swapped: the layout has no {side + marker}")
            a, b = centre(side, start), centre(side, end)
            axis = b - a
            t = np.einsum("fc,fc->f", points[:, where[side + marker]] - a, axis) / np.einsum("fc,fc->f", axis, axis)
            sides[side] = (axis, t)
        for side, other in (("L", "R"), ("R", "L")):
            axis, t = sides[side]
            moved = points[:, where[side + marker]] + (sides[other][1] - t)[:, None] * axis
            ok = np.isfinite(moved).all(-1)
            out[ok, where[side + marker]] = moved[ok]
    return out
