"""Retarget a source skeleton's motion onto the SMPL-topology body (24 joints, T-pose rest).

Method (per clip):

1. **Alignment.** Every mapped SMPL joint k takes the world rotation ``G`` of one source joint
   (rotations relative to the source's zero pose) and composes it with a constant alignment
   ``A_k`` (target rest frame -> that source joint's frame): ``world_target[k] = G @ A_k``, so the
   target's bones point where the source's bones point, in world space. ``A_k`` takes the target
   rest bone direction to the source rest bone direction (the source zero pose is generally not a
   T-pose: arms down, legs abducted, or every bone along one axis), and fixes the roll about the
   bone from an anatomical reference measured on the motion (knee/elbow hinge axes, the body's
   lateral and forward axes; see ``ROLL_REFERENCE``). A bone the source gives no direction (a leaf
   such as a toe-less ankle) keeps its parent's alignment, or on a rig with a meaningless zero pose
   sits on average at rest on its parent. Local rotations on the SMPL tree follow:
   ``local[k] = world[parent]^T world[k] = A_p^T G_p^T G_k A_k`` (the conjugation).
2. **Root.** The target hip centre follows the source hip centre (the mean of the two mapped hip
   joints, not the source root, which sits ~10 cm above the hips on CMU skeletons), scaled by the
   ratio of leg lengths (target / source).
3. **Floor.** The target soles are put on the floor (y = 0) at the frames where the source feet are
   planted, so the contact the source has with its floor is kept; toes that would dip into the
   floor are bent up, as real toes do on the ball of the foot (``ground_toes``).

Source directions are measured in the source joint's own frame and averaged over the clip; for a
rigid source segment that is exactly the zero-pose direction, and it stays right where a source
chain has an extra joint in between (CMU's ``LowerBack``/``LHipJoint``) or a degenerate zero pose.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel
from noisetail_addon.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

from .skeleton import SourceMotion

MAPPINGS_DIR = Path(__file__).resolve().parent / "mappings"
# Skeletons of inputs beyond the shared corpus (``bvh_extra.py``): loadable by tag, but not listed
# by ``list_mappings`` (which lists the corpus's own conventions).
EXTRA_MAPPINGS = "bvh_extra"
NUM_JOINTS = len(SMPL_JOINT_NAMES)
JOINT_INDEX = {name: j for j, name in enumerate(SMPL_JOINT_NAMES)}
CHILDREN = {j: [c for c in range(NUM_JOINTS) if SMPL_PARENTS[c] == j] for j in range(NUM_JOINTS)}
# The bone each SMPL joint's rotation carries: its only child, or for spine3 the neck (the collars
# branch sideways). The pelvis is aligned by the hips and the trunk instead.
PRIMARY_CHILD = {j: (kids[0] if len(kids) == 1 else None) for j, kids in CHILDREN.items()}
PRIMARY_CHILD[JOINT_INDEX["spine3"]] = JOINT_INDEX["neck"]
# Rest bone directions for leaves (T-pose: toes forward, head up, hands out).
LEAF_DIRECTION = {"left_foot": (0, 0, 1), "right_foot": (0, 0, 1), "head": (0, 1, 0),
                  "left_hand": (1, 0, 0), "right_hand": (-1, 0, 0)}
# Hinge axes of the target in its T-pose: a knee folds the shin backwards (about +X on both legs),
# an elbow folds the forearm forwards (about -Y on the left arm, which points +X; +Y on the right).
HINGES = {
    "left_leg": (("left_hip", "left_knee", "left_ankle"), (1.0, 0.0, 0.0)),
    "right_leg": (("right_hip", "right_knee", "right_ankle"), (1.0, 0.0, 0.0)),
    "left_arm": (("left_shoulder", "left_elbow", "left_wrist"), (0.0, -1.0, 0.0)),
    "right_arm": (("right_shoulder", "right_elbow", "right_wrist"), (0.0, 1.0, 0.0)),
}
# Which anatomical reference fixes each joint's bone roll (twist about the bone): a limb's hinge
# axis, the body's lateral axis at the hips / shoulders, or its forward axis. Every bone gets one:
# on a rig whose zero pose has every bone along one axis (FBX/CC rigs) the zero pose says nothing
# about how one bone is rolled against the next, so rolls cannot be inherited down the chain.
ROLL_REFERENCE = {
    "spine1": "hips_lateral", "spine2": "trunk_lateral", "spine3": "shoulder_lateral",
    "neck": "shoulder_lateral", "head": "shoulder_lateral",
    "left_collar": "forward", "right_collar": "forward",
    **{f"{side}_{j}": f"{side}_leg" for side in ("left", "right") for j in ("hip", "knee", "ankle", "foot")},
    **{f"{side}_{j}": f"{side}_arm" for side in ("left", "right") for j in ("shoulder", "elbow", "wrist")},
}
# A limb held straight throughout leaves its hinge undefined: legs fall back to the hips' lateral
# axis, arms to the forward axis (each perpendicular to the limb's T-pose bones).
HINGE_FALLBACK = {"left_leg": "hips_lateral", "right_leg": "hips_lateral",
                  "left_arm": "forward", "right_arm": "forward"}
# Spine joints are aligned by the direction to the neck rather than to the next spine joint: rigs
# place their spine joints differently (CC_Base's short, tilted waist bone), and matching each short
# segment would kink the target's spine; the line to the neck is what every rig agrees on.
CHAIN_END = {"spine1": "neck", "spine2": "neck"}
# A hinge axis is trusted when the joint swings about it by at least this much (rms, radians);
# a clip that keeps a limb still falls back to HINGE_FALLBACK.
MIN_HINGE_SWING = 0.1
# ... and when turning about it folds and unfolds the limb (correlation with the angle between the
# two bones); a joint swinging about the limb's own line has no hinge to read.
MIN_HINGE_CORRELATION = 0.3
# A roll reference closer than this (sine of the angle) to the bone cannot fix the roll about it.
MIN_REFERENCE_SINE = 0.25
# Source segments shorter than this (metres) carry no direction (zero-offset helper joints).
MIN_SEGMENT_LENGTH = 0.01
# A direction averaged in the joint's frame must be this consistent (norm of the mean of unit
# vectors) to be used; below it the segment is not rigid enough in that frame to say anything.
MIN_DIRECTION_CONSISTENCY = 0.5
# Contact detection for the floor: frames whose lowest source foot point lies within this height
# (metres, after scaling) of the clip's low percentile and moves slower than CONTACT_SPEED (m/s).
CONTACT_HEIGHT_BAND = 0.03
CONTACT_LOW_PERCENTILE = 10
CONTACT_SPEED = 0.4
MIN_CONTACT_FRAMES = 5
# Which percentile of the target's sole height over the planted frames goes to y = 0. Proportions
# differ between skeletons, so a planted target foot still bobs by a couple of centimetres; a low
# percentile keeps most planted frames from sinking into the floor.
CONTACT_SOLE_PERCENTILE = 25
# Plantar vertices of the target: foot-skinned vertices this close (metres) to the rest sole, one
# per floor-plan cell this wide (metres).
SOLE_VERTEX_HEIGHT = 0.03
SOLE_GRID = 0.015
_SOLE_CACHE: dict[int, tuple] = {}  # id(body) -> (body, ids); the body is kept so the id stays its own
# The feet: the target's sole vertices are skinned to these, and the source joints mapped to them
# tell where the source's feet are.
FOOT_JOINTS = ("left_ankle", "right_ankle", "left_foot", "right_foot")
ZERO_POSE_KINDS = ("anatomical", "degenerate")
# Toe grounding: the toe joints, the axis that lifts the toes (in their joint's frame: the toes
# point +Z at rest, a negative turn about +X raises them), the most a toe bends up, and the
# bisection depth (60 degrees / 2^12: well under a tenth of a degree).
TOE_JOINTS = ("left_foot", "right_foot")
TOE_LIFT_AXIS = np.array([1.0, 0.0, 0.0])
MAX_TOE_LIFT = np.radians(60.0)
TOE_BISECTION_STEPS = 12


# --------------------------------------------------------------------------- mapping tables
@dataclass
class Mapping:
    """A source convention's joint table (``mappings/<tag>.json``).

    ``joints``: SMPL joint -> source joint whose world rotation (and position) it takes;
    ``ends``: SMPL joint -> source joint or end site where its bone ends, for bones whose SMPL
    child is a leaf or unmapped (toes, head top, fingers); ``rest``: mapped joints whose rotation is
    not usable (fixed wrists) - their positions still give the parent bone's direction;
    ``root_motion_scale``: a correction for sources whose root translation is out of scale with
    their skeleton (measured from foot skating); ``zero_pose``: ``"anatomical"`` when the source's
    zero pose is a real posture whose bone frames agree with one another (a bone with no direction
    of its own - a leaf - keeps its parent's alignment), ``"degenerate"`` when every bone lies along
    one axis and the frames mean nothing relative to each other (such a leaf is aligned so that, on
    average over the clip, it sits at rest on its parent); ``assumed_capture_fps``: the capture
    rate the source pipeline took for granted when it resampled (CMU's usual 120 Hz) - a take
    really captured at another rate plays at the wrong speed and is retimed (``corpus.py``).
    """

    tag: str
    joints: dict[str, str]
    ends: dict[str, str] = field(default_factory=dict)
    rest: tuple[str, ...] = ()
    root_motion_scale: float = 1.0
    zero_pose: str = "anatomical"
    assumed_capture_fps: float | None = None
    description: str = ""

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<mapping>") -> "Mapping":
        joints = dict(doc.get("joints", {}))
        unknown = [k for k in list(joints) + list(doc.get("ends", {})) + list(doc.get("rest", []))
                   if k not in JOINT_INDEX]
        if unknown:
            raise ValueError(f"{source}: unknown SMPL joint names {unknown}")
        for need in ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "neck"):
            if need not in joints:
                raise ValueError(f"{source}: mapping must name a source joint for '{need}'")
        zero_pose = str(doc.get("zero_pose", "anatomical"))
        if zero_pose not in ZERO_POSE_KINDS:
            raise ValueError(f"{source}: 'zero_pose' must be one of {ZERO_POSE_KINDS}, not '{zero_pose}'")
        return cls(tag=str(doc.get("tag", Path(source).stem)), joints=joints, ends=dict(doc.get("ends", {})),
                   rest=tuple(doc.get("rest", ())), root_motion_scale=float(doc.get("root_motion_scale", 1.0)),
                   zero_pose=zero_pose, assumed_capture_fps=doc.get("assumed_capture_fps"),
                   description=str(doc.get("description", "")))

    @classmethod
    def load(cls, tag_or_path: str | Path) -> "Mapping":
        """A shipped mapping by tag (``iclone``) or a user's JSON file."""
        path = Path(tag_or_path)
        if not path.suffix:
            path = MAPPINGS_DIR / f"{tag_or_path}.json"
            if not path.exists() and (MAPPINGS_DIR / EXTRA_MAPPINGS / f"{tag_or_path}.json").exists():
                path = MAPPINGS_DIR / EXTRA_MAPPINGS / f"{tag_or_path}.json"
        return cls.from_dict(json.loads(path.read_text()), str(path))

    @property
    def missing_joints(self) -> list[str]:
        """SMPL joints left at rest: unmapped, fixed, or the hands (finger roots: we use no fingers)."""
        return [n for n in SMPL_JOINT_NAMES if n not in self.joints or n in self.rest
                or n in ("left_hand", "right_hand")]

    def check(self, motion: SourceMotion) -> None:
        names = set(motion.joint_names) | set(motion.end_sites)
        absent = sorted({v for v in list(self.joints.values()) + list(self.ends.values()) if v not in names})
        if absent:
            raise KeyError(f"mapping '{self.tag}' names source joints the clip lacks: {absent}")


def list_mappings() -> list[str]:
    return sorted(p.stem for p in MAPPINGS_DIR.glob("*.json"))


# --------------------------------------------------------------------------- small geometry
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction a to direction b (3,) -> (3, 3)."""
    a, b = _unit(np.asarray(a, float)), _unit(np.asarray(b, float))
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        # Opposite directions: half a turn about any axis perpendicular to a.
        other = np.eye(3)[np.argmin(np.abs(a))]
        axis = _unit(np.cross(a, other))
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / sin
    return np.eye(3) + sin * k + (1 - cos) * (k @ k)


def frame_alignment(target_dir, target_ref, source_dir, source_ref) -> np.ndarray:
    """The rotation taking target_dir exactly to source_dir, with target_ref (projected off the
    bone) going to source_ref (projected the same way): fixes the roll about the bone."""
    def frame(d, r):
        d = _unit(np.asarray(d, float))
        r = _unit(np.asarray(r, float) - (np.asarray(r, float) @ d) * d)
        return np.stack([d, r, np.cross(d, r)], axis=1)
    return frame(source_dir, source_ref) @ frame(target_dir, target_ref).T


def _in_frame(world_rot: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """World vectors (F, 3) expressed in the frames (F, 3, 3)."""
    return np.einsum("fji,fj->fi", world_rot, vectors)


# --------------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    """Per-clip constants of the retarget: alignments (24, 3, 3), scales, and diagnostics."""

    alignment: np.ndarray
    leg_scale: float
    roll_source: dict[str, str]


@dataclass
class _SourceView:
    """Source FK of one clip with lookups by SMPL joint."""

    motion: SourceMotion
    mapping: Mapping
    world_rot: np.ndarray
    world_pos: np.ndarray

    @classmethod
    def build(cls, motion: SourceMotion, mapping: Mapping) -> "_SourceView":
        mapping.check(motion)
        world_rot, world_pos = motion.forward()
        return cls(motion, mapping, world_rot, world_pos)

    def rot(self, smpl: str) -> np.ndarray:
        return self.world_rot[:, self.motion.index(self.mapping.joints[smpl])]

    def pos(self, smpl_or_source: str) -> np.ndarray:
        name = self.mapping.joints.get(smpl_or_source, smpl_or_source)
        return self.motion.point_positions(self.world_rot, self.world_pos, name)

    def hip_centre(self) -> np.ndarray:
        return 0.5 * (self.pos("left_hip") + self.pos("right_hip"))


def _bone_end(j: int, mapping: Mapping) -> tuple[int | None, str | None]:
    """(SMPL joint whose rest position ends bone j, source point ending it) or (None, None).

    Walks down the SMPL chain past unmapped joints (a source with one chest joint gives SMPL
    spine1 the direction abdomen -> chest); falls back to the mapping's ``ends``."""
    name = SMPL_JOINT_NAMES[j]
    if name in CHAIN_END and CHAIN_END[name] in mapping.joints:
        return JOINT_INDEX[CHAIN_END[name]], mapping.joints[CHAIN_END[name]]
    child = PRIMARY_CHILD[j]
    while child is not None:
        child_name = SMPL_JOINT_NAMES[child]
        if child_name in mapping.joints:
            return child, mapping.joints[child_name]
        child = PRIMARY_CHILD[child]
    if name in mapping.ends:
        return PRIMARY_CHILD[j], mapping.ends[name]
    return None, None


def _averaged_direction(frames: np.ndarray, vectors: np.ndarray):
    """Mean of world directions (F, 3) in the joint frames (F, 3, 3), and its consistency (the
    norm of the mean of unit vectors: 1 when the direction is fixed in the frame)."""
    local = _in_frame(frames, _unit(vectors))
    mean = local.mean(axis=0)
    norm = np.linalg.norm(mean)
    return mean / norm if norm > 1e-9 else None, norm


def calibrate(motion: SourceMotion, mapping: Mapping, body: BodyModel, betas=None,
              view: _SourceView | None = None) -> Calibration:
    """Constant alignments of the target rest frame to the source joints' frames for one clip."""
    view = view or _SourceView.build(motion, mapping)
    rest = body.rest_joints(betas)[0]
    rest_hips = 0.5 * (rest[JOINT_INDEX["left_hip"]] + rest[JOINT_INDEX["right_hip"]])
    references = _roll_references(view, rest, rest_hips)

    alignment = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
    roll_source: dict[str, str] = {}
    hips_t, hips_w = references["hips_lateral"]
    up_t = rest[JOINT_INDEX["neck"]] - rest_hips
    up_w = view.pos("neck") - view.hip_centre()
    pelvis_rot = view.rot("pelvis")
    alignment[0] = frame_alignment(hips_t, up_t, _averaged_direction(pelvis_rot, hips_w)[0],
                                   _averaged_direction(pelvis_rot, up_w)[0])
    roll_source["pelvis"] = "hips_lateral+trunk"

    for j in range(1, NUM_JOINTS):
        name = SMPL_JOINT_NAMES[j]
        ancestor = SMPL_PARENTS[j]
        while SMPL_JOINT_NAMES[ancestor] not in mapping.joints:
            ancestor = SMPL_PARENTS[ancestor]
        if name not in mapping.joints:
            alignment[j] = alignment[ancestor]  # at rest: its children see the ancestor's frame
            continue
        frames = view.rot(name)
        direction_s, direction_t = _bone_direction(j, view, rest, frames)
        if direction_s is None:
            if mapping.zero_pose == "anatomical":
                alignment[j] = alignment[ancestor]
                roll_source[name] = "parent"
            else:
                alignment[j] = _closest_constant_rotation(frames, view.rot(SMPL_JOINT_NAMES[ancestor]) @ alignment[ancestor])
                roll_source[name] = "mean pose of the clip"
            continue
        alignment[j], roll_source[name] = _roll_alignment(name, frames, direction_t, direction_s,
                                                          references, alignment[ancestor])
    leg_scale = rest_leg_length(rest) / leg_length(view.pos)
    return Calibration(alignment=alignment, leg_scale=float(leg_scale), roll_source=roll_source)


def _roll_alignment(name: str, frames, direction_t, direction_s, references, inherited):
    """(alignment, what fixed its roll) for one bone: its anatomical reference, that reference's
    fallback, or - when neither is usable (missing, or along the bone) - the inherited alignment
    turned by the smallest rotation onto the bone."""
    reference = ROLL_REFERENCE[name]
    candidates = [reference, HINGE_FALLBACK[reference]] if reference in HINGES else [reference]
    for candidate in candidates:
        if references.get(candidate) is None:
            continue
        target_ref, world_ref = references[candidate]
        source_ref, _ = _averaged_direction(frames, world_ref)
        if source_ref is None:
            continue
        if (np.linalg.norm(np.cross(_unit(direction_s), source_ref)) >= MIN_REFERENCE_SINE
                and np.linalg.norm(np.cross(_unit(direction_t), _unit(target_ref))) >= MIN_REFERENCE_SINE):
            return frame_alignment(direction_t, target_ref, direction_s, source_ref), candidate
    return rotation_between(inherited @ direction_t, direction_s) @ inherited, "parent"


def _roll_references(view: _SourceView, rest: np.ndarray, rest_hips: np.ndarray) -> dict:
    """name -> (target rest axis, source world axis per frame (F, 3)), or None for a limb whose
    hinge the clip does not show."""
    def lateral(a, b):
        return (rest[JOINT_INDEX[a]] - rest[JOINT_INDEX[b]], _unit(view.pos(a) - view.pos(b)))

    hips_t, hips_w = lateral("left_hip", "right_hip")
    refs = {"hips_lateral": (hips_t, hips_w)}
    if "left_shoulder" in view.mapping.joints and "right_shoulder" in view.mapping.joints:
        shoulders_t, shoulders_w = lateral("left_shoulder", "right_shoulder")
    else:
        shoulders_t, shoulders_w = hips_t, hips_w
    refs["shoulder_lateral"] = (shoulders_t, shoulders_w)
    refs["trunk_lateral"] = (_unit(hips_t) + _unit(shoulders_t), hips_w + shoulders_w)
    up_t = rest[JOINT_INDEX["neck"]] - rest_hips
    up_w = _unit(view.pos("neck") - view.hip_centre())
    refs["forward"] = (np.cross(hips_t, up_t), np.cross(hips_w, up_w))
    for limb, ((a, b, c), axis_t) in HINGES.items():
        refs[limb] = None
        if all(n in view.mapping.joints for n in (a, b, c)):
            axis_w = _hinge_axis(view, a, b, c)
            if axis_w is not None:
                refs[limb] = (np.asarray(axis_t), axis_w)
    return refs


def _hinge_axis(view: _SourceView, a: str, b: str, c: str) -> np.ndarray | None:
    """World axis (F, 3) the middle joint b of limb a-b-c folds about, or None if the clip does
    not show it.

    The axis is the principal direction of b's rotation relative to its clip mean, in a's frame:
    exact for a true hinge whatever frames the rig uses (a constant roll between a's and b's frames
    cancels), the dominant folding axis of a 3-DoF joint. Its sign is the one that increases the
    angle between the two bones (folding)."""
    upper = view.rot(a)
    local = np.einsum("fji,fjk->fik", upper, view.rot(b))
    mean = _closest_constant_rotation(np.broadcast_to(np.eye(3), local.shape), local)  # chordal mean
    swing = matrix_to_axis_angle(local @ mean.T)  # (F, 3) rotation vectors in a's frame
    eigval, eigvec = np.linalg.eigh(swing.T @ swing)
    if np.sqrt(eigval[-1] / len(swing)) < MIN_HINGE_SWING:
        return None
    axis = eigvec[:, -1]
    bend = np.arccos(np.clip(np.sum(_unit(view.pos(b) - view.pos(a)) * _unit(view.pos(c) - view.pos(b)), 1), -1, 1))
    turn = swing @ axis
    if np.std(bend) < 1e-9 or np.std(turn) < 1e-9:
        return None
    correlation = np.corrcoef(turn, bend)[0, 1]
    if abs(correlation) < MIN_HINGE_CORRELATION:
        return None  # the joint turns, but not so as to fold the limb: no hinge to read
    return upper @ (axis if correlation > 0 else -axis)


def _bone_direction(j: int, view: _SourceView, rest: np.ndarray, frames: np.ndarray):
    """(source direction in the joint's frame, target rest direction) of SMPL joint j's bone, or
    (None, None) when the source has no usable segment there."""
    name = SMPL_JOINT_NAMES[j]
    end_joint, end_source = _bone_end(j, view.mapping)
    if end_source is None:
        return None, None
    segment = view.pos(end_source) - view.pos(name)
    if np.median(np.linalg.norm(segment, axis=1)) <= MIN_SEGMENT_LENGTH:
        return None, None
    direction_s, consistency = _averaged_direction(frames, segment)
    if consistency < MIN_DIRECTION_CONSISTENCY:
        return None, None
    direction_t = (rest[end_joint] - rest[j]) if end_joint is not None else np.asarray(LEAF_DIRECTION[name], float)
    return direction_s, direction_t


def _closest_constant_rotation(frames: np.ndarray, parent_world: np.ndarray) -> np.ndarray:
    """The constant A with frames @ A closest (chordal L2 mean) to ``parent_world``, both (F, 3, 3)."""
    mean = np.einsum("fji,fjk->ik", frames, parent_world)
    u, _, vt = np.linalg.svd(mean)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def leg_length(position) -> float:
    """Hip-knee plus knee-ankle length averaged over both legs; ``position(smpl_name)`` gives a
    joint's positions (F, 3) (the median over frames is used: constant on a rigid skeleton)."""
    total = 0.0
    for side in ("left", "right"):
        hip, knee, ankle = (np.atleast_2d(position(f"{side}_{j}")) for j in ("hip", "knee", "ankle"))
        total += np.median(np.linalg.norm(knee - hip, axis=1)) + np.median(np.linalg.norm(ankle - knee, axis=1))
    return float(total / 2)


def rest_leg_length(rest: np.ndarray) -> float:
    """Leg length of SMPL-ordered rest joints (24, 3)."""
    return leg_length(lambda name: rest[JOINT_INDEX[name]])


# --------------------------------------------------------------------------- retarget
@dataclass
class Retargeted:
    """Motion on the target body: ``poses`` (F, 24, 3) axis-angle local, ``trans`` (F, 3)."""

    poses: np.ndarray
    trans: np.ndarray
    fps: float
    missing_joints: list[str]
    calibration: Calibration | None = None
    floor_offset: float = 0.0
    source_floor_gap: float = 0.0
    source_joints: np.ndarray | None = None  # (F, K, 3) source points, scaled, for checks/previews
    source_names: tuple[str, ...] = ()
    toe_lifted_frames: int = 0


def sole_vertex_ids(body: BodyModel) -> np.ndarray:
    """Vertices of the plantar surface: skinned mostly to a foot joint, near the rest sole, thinned
    to the lowest vertex per SOLE_GRID cell of the floor plan (the lowest point of the feet is
    then found to a few millimetres at a fraction of the skinning cost). Cached per body."""
    key = id(body)
    if key not in _SOLE_CACHE:
        foot = [JOINT_INDEX[n] for n in FOOT_JOINTS]
        dominant = np.argmax(body.weights, axis=1)
        verts = body.v_template
        on_foot = np.isin(dominant, foot)
        sole = np.flatnonzero(on_foot & (verts[:, 1] < verts[on_foot, 1].min() + SOLE_VERTEX_HEIGHT))
        cells = np.floor(verts[sole][:, [0, 2]] / SOLE_GRID).astype(np.int64)
        order = np.lexsort((verts[sole, 1], cells[:, 1], cells[:, 0]))  # by cell, lowest first
        cells = cells[order]
        first = np.concatenate([[True], np.any(cells[1:] != cells[:-1], axis=1)])
        _SOLE_CACHE[key] = (body, np.sort(sole[order][first]))
    return _SOLE_CACHE[key][1]


def world_to_local(world: np.ndarray) -> np.ndarray:
    """World rotations (F, 24, 3, 3) on the SMPL tree -> local rotations."""
    local = np.empty_like(world)
    local[:, 0] = world[:, 0]
    for j in range(1, NUM_JOINTS):
        local[:, j] = np.swapaxes(world[:, SMPL_PARENTS[j]], -1, -2) @ world[:, j]
    return local


def retarget(motion: SourceMotion, mapping: Mapping, body: BodyModel, betas=None,
             calibration: Calibration | None = None, floor: bool = True) -> Retargeted:
    """Retarget one clip (see the module docstring). ``calibration`` from another clip of the same
    skeleton may be passed (e.g. to retarget a single pose)."""
    if mapping.root_motion_scale != 1.0:
        motion = replace(motion, root_translation=motion.root_translation * mapping.root_motion_scale)
    view = _SourceView.build(motion, mapping)
    calibration = calibration or calibrate(motion, mapping, body, betas, view)
    frames = motion.num_frames
    world = np.empty((frames, NUM_JOINTS, 3, 3))
    missing = set(mapping.missing_joints)
    for j, name in enumerate(SMPL_JOINT_NAMES):
        if name in missing:
            world[:, j] = world[:, SMPL_PARENTS[j]]
        else:
            world[:, j] = view.rot(name) @ calibration.alignment[j]
    local = world_to_local(world)
    poses = matrix_to_axis_angle(local)

    rest = body.rest_joints(betas)[0]
    scale = calibration.leg_scale
    rest_hips = 0.5 * (rest[JOINT_INDEX["left_hip"]] + rest[JOINT_INDEX["right_hip"]])
    # Posed pelvis = rest pelvis + trans (rotation about the rest pelvis); place the hip centre.
    trans = scale * view.hip_centre() - rest[0] - np.einsum("fij,j->fi", world[:, 0], rest_hips - rest[0])

    source_points, source_names = _source_points(view, scale)
    shift, gap, toe_frames = 0.0, 0.0, 0
    if floor:
        feet = [k for k, n in enumerate(source_names) if n in FOOT_JOINTS]
        poses, trans, shift, gap, toe_frames = place_on_floor(source_points[:, feet], motion.fps, body, betas, poses, trans)
        source_points[..., 1] += shift
    return Retargeted(poses=poses, trans=trans, fps=motion.fps, missing_joints=mapping.missing_joints,
                      calibration=calibration, floor_offset=shift, source_floor_gap=gap,
                      source_joints=source_points, source_names=source_names, toe_lifted_frames=toe_frames)


def _source_points(view: _SourceView, scale: float) -> tuple[np.ndarray, tuple[str, ...]]:
    """The mapped source joints (scaled to the target) in SMPL order, for checks and previews."""
    names = tuple(n for n in SMPL_JOINT_NAMES if n in view.mapping.joints)
    return scale * np.stack([view.pos(n) for n in names], axis=1), names


def floor_shift(foot_points: np.ndarray, fps: float, body: BodyModel, betas, poses, trans) -> tuple[float, float]:
    """Vertical shift putting the target soles on y = 0 at the frames where the feet are planted.

    ``foot_points`` (F, K, 3): the feet of the motion's own skeleton (ankles, toes), at the target's
    scale; a frame is planted where its lowest foot point is near the clip's low band and still.
    Returns (shift, floor gap): the gap is how high that lowest foot point stays above the source's
    own floor (5th percentile); a large gap means the source never stands on it."""
    heights = foot_points[..., 1]
    lowest = heights.min(axis=1)
    lowest_xz = foot_points[np.arange(len(lowest)), heights.argmin(axis=1)][:, [0, 2]]
    speed = np.zeros(len(lowest))
    if len(lowest) > 1:
        step = np.linalg.norm(np.diff(lowest_xz, axis=0), axis=1) * fps
        speed[1:], speed[0] = step, step[0]
    contact = (lowest <= np.percentile(lowest, CONTACT_LOW_PERCENTILE) + CONTACT_HEIGHT_BAND) & (speed < CONTACT_SPEED)
    sole = body.forward(betas, poses, trans, vertex_ids=sole_vertex_ids(body)).vertices[..., 1].min(axis=1)
    if contact.sum() >= MIN_CONTACT_FRAMES:
        shift = -float(np.percentile(sole[contact], CONTACT_SOLE_PERCENTILE))
    else:
        shift = -float(np.percentile(sole, 5))
    return shift, float(np.percentile(lowest, 5))


def place_on_floor(foot_points: np.ndarray, fps: float, body: BodyModel, betas, poses, trans):
    """Shift the clip onto the floor and keep the toes out of it.

    Returns (poses, trans, total shift, source floor gap, frames whose toes were lifted). The toes
    are grounded between two floor shifts: the first shift is measured with toes that may dip into
    the floor (a source's toe bone pointing down, or rest toes of a source without toes while the
    foot stands on its ball), the second with the toes where a planted foot has them."""
    trans = trans.copy()
    shift, gap = floor_shift(foot_points, fps, body, betas, poses, trans)
    trans[:, 1] += shift
    poses, lifted = ground_toes(body, betas, poses, trans)
    again, _ = floor_shift(foot_points + [0.0, shift, 0.0], fps, body, betas, poses, trans)
    trans[:, 1] += again
    poses, lifted_again = ground_toes(body, betas, poses, trans)
    return poses, trans, shift + again, gap, int(np.count_nonzero(lifted | lifted_again))


def ground_toes(body: BodyModel, betas, poses: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bend the toes up (about their joint's lateral axis) just enough that no toe vertex is below
    y = 0, as real toes do when the foot stands on its ball. Returns (poses, frames changed)."""
    poses = poses.copy()
    changed = np.zeros(len(poses), dtype=bool)
    dominant = np.argmax(body.weights, axis=1)
    sole = sole_vertex_ids(body)  # the toes' underside: what can touch the floor
    for name in TOE_JOINTS:
        j = JOINT_INDEX[name]
        toe_ids = sole[dominant[sole] == j]
        base = axis_angle_to_matrix(poses[:, j])

        def lowest(angle: np.ndarray, frames: np.ndarray) -> np.ndarray:
            trial = poses[frames].copy()
            lift = axis_angle_to_matrix(np.outer(-angle, TOE_LIFT_AXIS))
            trial[:, j] = matrix_to_axis_angle(base[frames] @ lift)
            return body.forward(betas, trial, trans[frames], vertex_ids=toe_ids).vertices[..., 1].min(axis=1)

        frames = np.flatnonzero(lowest(np.zeros(len(poses)), np.arange(len(poses))) < 0)
        if not len(frames):
            continue
        lo, hi = np.zeros(len(frames)), np.full(len(frames), MAX_TOE_LIFT)
        for _ in range(TOE_BISECTION_STEPS):
            mid = (lo + hi) / 2
            above = lowest(mid, frames) >= 0
            hi = np.where(above, mid, hi)
            lo = np.where(above, lo, mid)
        poses[frames, j] = matrix_to_axis_angle(base[frames] @ axis_angle_to_matrix(np.outer(-hi, TOE_LIFT_AXIS)))
        changed[frames] = True
    return poses, changed
