"""A solve's SMPL motion onto a rig's bones: rest-pose alignment, root scaling, local rotations.

Everything happens in world space, on rest frames, so bone rolls and axis conventions of the rig
never matter. For SMPL joint k played by bone b (rest axes ``Q_b``, head ``h_b``):

1. **Alignment** (constant, from the two rest poses): ``A_b`` turns the rig's rest bone onto the
   source's rest bone, ``A_b (h_c - h_b) || (rest_c - rest_k)`` for the next mapped joint c along
   the chain. The pelvis is aligned by the hips' lateral axis and the trunk; every other bone
   starts from its parent's alignment and swings onto its own direction (so a twist is carried
   down the chain, and an A-pose arm is turned up into the T-pose once). A bone with no next
   joint (head, hands, toes) keeps its parent's alignment: its rest angle to the parent stays.
2. **World rotation per frame**: ``P_b = S_b G_k A_b Q_b`` with ``G_k`` the source joint's world
   rotation relative to its (T-pose) rest; where SMPL joints between k and c are unmapped on the
   rig, ``S_b`` swings the bone onto the source's current k -> c direction (one rig bone standing
   for spine1..3 points where the chest is). The first frame of a T-pose take is a T-pose.
3. **Local rotation** for Blender's pose bone: ``L_b = Q_b^T Q_p P_p^T P_b`` with p the bone's
   driving parent (the bone of the nearest mapped SMPL ancestor; rig bones in between stay at rest).
4. **Root**: the rig's hip centre follows the source's, scaled by the ratio of leg lengths; the
   pelvis bone's head follows from its rotation.

The passes after it (``proportions``: hands and feet onto the scaled solve; ``contacts``: planted
feet held) turn limb bones in ``world`` and recompute the heads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..body import SMPL_JOINT_NAMES, SMPL_PARENTS
from ..rotations import matrix_to_quaternion, quaternion_to_matrix
from .mapping import BoneMapping, smpl_ancestor
from .rig import RigError, RigRest

JOINT = {name: k for k, name in enumerate(SMPL_JOINT_NAMES)}
# The SMPL joint whose position ends each joint's bone: its only child, or the neck for spine3
# (the collars branch sideways). Leaves (head, hands, toes) and the pelvis (aligned by the hips)
# have none.
BONE_END = {name: None for name in SMPL_JOINT_NAMES}
for _k, _name in enumerate(SMPL_JOINT_NAMES):
    _kids = [SMPL_JOINT_NAMES[c] for c, p in enumerate(SMPL_PARENTS) if p == _k]
    if len(_kids) == 1:
        BONE_END[_name] = _kids[0]
BONE_END["spine3"] = "neck"
LEG_CHAINS = {"left": ("left_hip", "left_knee", "left_ankle"), "right": ("right_hip", "right_knee", "right_ankle")}
# Rig segments shorter than this (metres) give no direction to align.
MIN_SEGMENT = 1e-3
# Below this |sin| two directions count as parallel in a swing.
PARALLEL_SINE = 1e-9
# Frames per block of the body's forward pass: a long take in blocks that stay in the CPU's cache
# (measured on a 72,000-frame take: 2x faster than in one pass).
BLOCK_FRAMES = 2048


def frame_blocks(frames: int) -> list[slice]:
    return [slice(start, min(start + BLOCK_FRAMES, frames)) for start in range(0, frames, BLOCK_FRAMES)]


# ---------------------------------------------------------------------------- rotations
def swing_rotations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3) smallest rotations taking directions ``a`` onto ``b`` (both (..., 3)).

    The half-way quaternion (1 + a.b, a x b), normalised; opposite directions turn half a turn
    about an axis perpendicular to ``a``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    a, b = np.broadcast_arrays(a, b)
    q = np.concatenate([1.0 + np.sum(a * b, axis=-1, keepdims=True), np.cross(a, b)], axis=-1)
    opposite = q[..., 0] < PARALLEL_SINE
    if np.any(opposite):
        helper = np.where(np.abs(a[opposite, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        q[opposite] = np.concatenate([np.zeros((int(opposite.sum()), 1)), np.cross(a[opposite], helper)], axis=-1)
    return quaternion_to_matrix(q)


def frame_from_axes(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed frame: column 0 along ``primary``, column 1 the part of ``secondary``
    perpendicular to it."""
    x = primary / np.linalg.norm(primary)
    y = secondary - (secondary @ x) * x
    y = y / np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


# ---------------------------------------------------------------------------- source
@dataclass
class SourcePose:
    """The solve, posed: ``rest`` (24, 3) T-pose joints, ``joints`` (F, 24, 3) world positions,
    ``rotations`` (F, 24, 3, 3) world rotations relative to the rest, core axes, metres."""

    rest: np.ndarray
    joints: np.ndarray
    rotations: np.ndarray
    fps: float

    @classmethod
    def from_body(cls, body, betas, poses, trans, fps: float) -> "SourcePose":
        if tuple(body.joint_names) != SMPL_JOINT_NAMES:
            raise RigError(f"body '{body.name}' is not SMPL-topology (24 joints in SMPL order)")
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (24, 3):
            raise RigError(f"poses have shape {poses.shape}; expected (F, 24, 3) axis-angle")
        trans = np.broadcast_to(np.asarray(trans, dtype=np.float64).reshape(-1, 3), (len(poses), 3))
        joints = np.empty(poses.shape)
        rotations = np.empty(poses.shape + (3,))
        for block in frame_blocks(len(poses)):
            out = body.forward(betas, poses[block], trans[block])
            joints[block], rotations[block] = out.joints, out.rotations
        return cls(rest=body.rest_joints(betas)[0], joints=joints, rotations=rotations, fps=float(fps))

    @property
    def num_frames(self) -> int:
        return self.joints.shape[0]


def leg_length(points: np.ndarray) -> float:
    """Mean over both legs of hip-knee + knee-ankle for SMPL-ordered points (24, 3) (rest)."""
    total = 0.0
    for hip, knee, ankle in LEG_CHAINS.values():
        total += np.linalg.norm(points[JOINT[knee]] - points[JOINT[hip]])
        total += np.linalg.norm(points[JOINT[ankle]] - points[JOINT[knee]])
    return float(total / len(LEG_CHAINS))


# ---------------------------------------------------------------------------- plan
@dataclass
class RetargetPlan:
    """The constant part of a retarget (rig, mapping, alignments), reused for every take."""

    rig: RigRest
    mapping: BoneMapping
    joints: tuple[str, ...]            # mapped SMPL joints, SMPL order (parents before children)
    bones: np.ndarray                  # (K,) rig bone index of each
    parents: np.ndarray                # (K,) index into ``joints`` of each bone's driving parent, -1 root
    ends: tuple[str | None, ...]       # next mapped joint ending each bone (None: leaf)
    alignment: np.ndarray              # (K, 3, 3)
    rest_heads: np.ndarray             # (K, 3) rig rest heads (core axes, metres)
    rest_axes: np.ndarray              # (K, 3, 3) rig rest orientations
    scale: float                       # rig leg length / source leg length
    source_rest: np.ndarray            # (24, 3)
    rig_hip_centre: np.ndarray         # (3,) rest

    def slot(self, joint: str) -> int:
        return self.joints.index(joint)


def _rig_leg_length(rig_points: dict) -> float:
    total = 0.0
    for hip, knee, ankle in LEG_CHAINS.values():
        total += np.linalg.norm(rig_points[knee] - rig_points[hip]) + np.linalg.norm(rig_points[ankle] - rig_points[knee])
    return float(total / len(LEG_CHAINS))


def plan_retarget(rig: RigRest, mapping: BoneMapping, source_rest: np.ndarray) -> RetargetPlan:
    """Alignments of the rig's rest pose to the source's (``source_rest`` (24, 3) T-pose joints)."""
    mapping.validate(rig.bone_names, rig.name)
    joints = tuple(j for j in SMPL_JOINT_NAMES if mapping.bones.get(j))
    bones = np.array([rig.index[mapping.bones[j]] for j in joints])
    heads_all, axes_all = rig.heads, rig.orientations
    heads, axes = heads_all[bones], axes_all[bones]
    slot_of_bone = {int(b): s for s, b in enumerate(bones)}

    # The driving parent of each bone: the bone of its nearest mapped SMPL ancestor. On a plain rig
    # that bone is above it in the rig's tree (bones in between are held at rest); on a control rig
    # the controls hang off mechanism bones that follow it (Rigify: an FK upper arm's parent copies
    # the shoulder control), so it moves rigidly with it all the same.
    parents = np.array([joints.index(a) if (a := smpl_ancestor(j, joints)) is not None else -1 for j in joints])
    pelvis = joints.index("pelvis")
    above_pelvis = [rig.bone_names[a] for a in rig.ancestors(int(bones[pelvis])) if a in slot_of_bone]
    if above_pelvis:
        raise RigError(f"{rig.name}: the pelvis bone '{mapping.bones['pelvis']}' hangs below the mapped bone "
                       f"'{above_pelvis[0]}'; map the bone that carries the hips (and the rest below it) to 'pelvis'")
    if rig.connected[bones[pelvis]]:
        raise RigError(f"{rig.name}: the pelvis bone '{mapping.bones['pelvis']}' is connected to its parent and "
                       "cannot move; disconnect it or map the bone that carries the root motion")

    rig_points = {j: heads[s] for s, j in enumerate(joints)}
    ends = []
    for joint in joints:
        end = BONE_END[joint]
        while end is not None and end not in rig_points:
            end = BONE_END[end]
        ends.append(end)

    alignment = np.empty((len(joints), 3, 3))
    hips_t = rig_points["left_hip"] - rig_points["right_hip"]
    hips_s = source_rest[JOINT["left_hip"]] - source_rest[JOINT["right_hip"]]
    top = next(j for j in ("neck", "head", "spine3", "spine2") if j in rig_points)
    up_t = rig_points[top] - 0.5 * (rig_points["left_hip"] + rig_points["right_hip"])
    up_s = source_rest[JOINT[top]] - 0.5 * (source_rest[JOINT["left_hip"]] + source_rest[JOINT["right_hip"]])
    alignment[pelvis] = frame_from_axes(hips_s, up_s) @ frame_from_axes(hips_t, up_t).T
    for s, joint in enumerate(joints):
        if s == pelvis:
            continue
        ancestor = smpl_ancestor(joint, joints)
        inherited = alignment[joints.index(ancestor)] if ancestor is not None else alignment[pelvis]
        end = ends[s]
        direction_t = rig_points[end] - heads[s] if end is not None else None
        if direction_t is None or np.linalg.norm(direction_t) < MIN_SEGMENT:
            alignment[s] = inherited
            continue
        direction_s = source_rest[JOINT[end]] - source_rest[JOINT[joint]]
        alignment[s] = swing_rotations(inherited @ direction_t, direction_s) @ inherited

    source_legs = leg_length(source_rest)
    if source_legs <= MIN_SEGMENT:
        raise RigError("the source body has no leg length (degenerate rest joints)")
    return RetargetPlan(
        rig=rig, mapping=mapping, joints=joints, bones=bones, parents=parents, ends=tuple(ends),
        alignment=alignment, rest_heads=heads, rest_axes=axes, scale=_rig_leg_length(rig_points) / source_legs,
        source_rest=np.asarray(source_rest, dtype=np.float64),
        rig_hip_centre=0.5 * (rig_points["left_hip"] + rig_points["right_hip"]))


# ---------------------------------------------------------------------------- motion
@dataclass
class RigMotion:
    """The take on the rig: per mapped bone a world rotation and a head position per frame, the
    pose-bone channels Blender keys, and what the contact pass did."""

    plan: RetargetPlan
    world: np.ndarray            # (K, F, 3, 3) world bone axes (core axes), bone-major
    heads: np.ndarray            # (K, F, 3) world heads, metres
    quaternions: np.ndarray = None   # (F, K, 4) pose-bone rotation_quaternion (wxyz), continuous
    root_location: np.ndarray = None  # (F, 3) pelvis bone location (armature units, bone axes)
    contacts: dict = field(default_factory=dict)  # side -> (F,) bool planted frames of the source
    root_shift: np.ndarray | None = None  # (F, 3) how far the contact pass moved the rig (m); None without it
    matched_limbs: tuple[str, ...] = ()  # limbs the proportion pass brought onto the scaled solve (ik.LIMBS)

    @property
    def bone_names(self) -> list[str]:
        return [self.plan.rig.bone_names[b] for b in self.plan.bones]

    def place_heads(self, source: "SourcePose") -> None:
        """Recompute ``heads`` from ``world`` (after a pass turned bones), the root where the
        contact pass shifted it."""
        shift = 0.0 if self.root_shift is None else self.root_shift / self.plan.scale
        self.heads = forward_heads(self.plan, self.world, source_hip_centre(source) + shift)

    def joint_positions(self) -> np.ndarray:
        """(F, 24, 3) rig joint positions in SMPL order (NaN for unmapped joints)."""
        out = np.full((self.heads.shape[1], 24, 3), np.nan)
        for s, joint in enumerate(self.plan.joints):
            out[:, JOINT[joint]] = self.heads[s]
        return out


def pose_world(plan: RetargetPlan, source: SourcePose) -> tuple[np.ndarray, np.ndarray]:
    """World bone axes (K, F, 3, 3) and heads (K, F, 3) of the rig for every frame (bone-major:
    each bone's frames lie together, so the per-bone products stream through memory)."""
    world = np.empty((len(plan.joints), source.num_frames, 3, 3))
    for s, joint in enumerate(plan.joints):
        k = JOINT[joint]
        rotations = np.ascontiguousarray(source.rotations[:, k])
        np.matmul(rotations, plan.alignment[s] @ plan.rest_axes[s], out=world[s])
        end = plan.ends[s]
        if end is not None and BONE_END[joint] != end:  # SMPL joints skipped on the rig: aim at the end joint
            predicted = rotations @ (plan.source_rest[JOINT[end]] - plan.source_rest[k])
            actual = source.joints[:, JOINT[end]] - source.joints[:, k]
            world[s] = swing_rotations(predicted, actual) @ world[s]
    return world, forward_heads(plan, world, source_hip_centre(source))


def source_hip_centre(source: SourcePose) -> np.ndarray:
    return 0.5 * (source.joints[:, JOINT["left_hip"]] + source.joints[:, JOINT["right_hip"]])


def height_scaled(plan: RetargetPlan, points: np.ndarray) -> np.ndarray:
    """Source points (..., 3) where the rig plays them: scaled by ``plan.scale`` (the ratio of leg
    lengths, the root's scale) about the armature's origin. The one scale of the retarget: the root,
    the proportion pass's hand and foot targets and the tests' comparison all use it."""
    return plan.rig.origin + plan.scale * np.asarray(points)


def forward_heads(plan: RetargetPlan, world: np.ndarray, source_hip_centre: np.ndarray) -> np.ndarray:
    """Heads (K, F, 3) of the mapped bones: the pelvis placed so that the rig's hip centre is the
    source's scaled by ``plan.scale`` (about the armature's origin), the rest rigidly down the tree."""
    pelvis = plan.slot("pelvis")
    heads = np.empty(world.shape[:2] + (3,))
    hips_offset = plan.rest_axes[pelvis].T @ (plan.rig_hip_centre - plan.rest_heads[pelvis])  # pelvis axes
    heads[pelvis] = height_scaled(plan, source_hip_centre) - world[pelvis] @ hips_offset
    for s in range(len(plan.joints)):
        p = plan.parents[s]
        if s != pelvis:  # every other mapped joint has a mapped SMPL ancestor (the pelvis at least)
            offset = plan.rest_axes[p].T @ (plan.rest_heads[s] - plan.rest_heads[p])  # in the parent's axes
            heads[s] = heads[p] + world[p] @ offset
    return heads


def pose_channels(plan: RetargetPlan, world: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender pose-bone quaternions (F, K, 4) and the pelvis location (F, 3) for world axes (K, F, 3, 3)."""
    local = np.empty_like(world)
    for s in range(len(plan.joints)):
        p = plan.parents[s]
        if p < 0:
            np.matmul(plan.rest_axes[s].T, world[s], out=local[s])
        else:
            np.matmul(plan.rest_axes[s].T @ plan.rest_axes[p], np.swapaxes(world[p], -1, -2) @ world[s], out=local[s])
    quats = matrix_to_quaternion(local)  # (K, F, 4)
    flips = np.cumsum(np.einsum("kfc,kfc->kf", quats[:, 1:], quats[:, :-1]) < 0, axis=1) % 2
    quats[:, 1:] *= np.where(flips[..., None] == 1, -1.0, 1.0)  # one hemisphere frame to frame (Blender lerps channels)
    pelvis = plan.slot("pelvis")
    location = plan.rig.root_locations(int(plan.bones[pelvis]), heads[pelvis])
    return np.swapaxes(quats, 0, 1), location


def retarget_motion(plan: RetargetPlan, source: SourcePose, contacts: bool = True,
                    match_hands_feet: bool = True) -> RigMotion:
    """The take on the rig (see the module docstring). ``match_hands_feet``: the proportion pass
    (``proportions``) brings the ankles and wrists onto the solve's, height-scaled, by leg and arm
    IK; ``contacts`` keeps planted feet planted. The legs are matched first, so the contact pass
    holds feet that already stand where the scaled solve's do (on planted frames the contact
    wins); the arms last, so the root correction does not carry the hands off their targets."""
    world, heads = pose_world(plan, source)
    motion = RigMotion(plan=plan, world=world, heads=heads)
    if match_hands_feet:
        from .proportions import ARMS, LEGS, match_hands_and_feet

        match_hands_and_feet(motion, source, LEGS)
    if contacts:
        from .contacts import plant_feet

        plant_feet(motion, source)
    if match_hands_feet:
        match_hands_and_feet(motion, source, ARMS)
    motion.quaternions, motion.root_location = pose_channels(plan, motion.world, motion.heads)
    return motion
