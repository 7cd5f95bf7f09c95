"""Derive NoiseTail's free default body, ``anny24``, from the Anny body model.

Anny (NAVER Corp., Apache-2.0 code) is a parametric human body built on the CC0
MakeHuman/MPFB2 assets, with a 104-bone rig and "phenotype" controls (age, gender,
weight, ...). NoiseTail solves onto an SMPL-format body (24 joints, linear shape space,
linear blend skinning), so this script turns Anny into exactly that:

1. Sample adult phenotypes with Anny's own calibrated shape distribution and evaluate
   Anny's rest mesh and bone heads for each of them.
2. Convert Anny's axes (Z up, facing -Y) to NoiseTail's (Y up, facing +Z, metres) and
   re-pose Anny's A-pose (arms ~48 degrees down, elbows bent ~42 degrees) to a T-pose
   with palms down, skinning with Anny's own 104-bone weights. This happens per
   sample, so the shape space below is learnt over T-posed bodies.
3. Stand every sample on y = 0.
4. Collapse the 104 bones onto the 24 SMPL joints (``SMPL_JOINT_BONES``): a joint sits
   at the head of its main Anny bone (or a mean of heads, ``SMPL_JOINT_LOCATION_BONES``)
   and takes over the skinning weights of all the bones mapped to it.
5. PCA of the T-posed vertices over the training samples: ``shapedirs`` holds the
   components scaled by their standard deviation, so beta ~ N(0, I) gives plausible
   bodies; the joints are fit as linear in beta (``J_template + jointdirs . beta``).
6. Report held-out errors and save a quick-look picture.

Run from the repository root (needs the ``anny`` package; NVIDIA Warp is not needed,
the plain PyTorch skinning is used):

    python -m training.bodies.anny_to_smpl --out noisetail_addon/assets/bodies/anny24.npz
"""

from __future__ import annotations

import argparse
import importlib.metadata
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

# --------------------------------------------------------------------------------------
# Output format
# --------------------------------------------------------------------------------------

FORMAT_TAG = "noisetail-body-1"
MODEL_NAME = "anny24"
NOTICE_LINE = (
    "anny24: derived from Anny (c) 2025 NAVER Corp. (Apache-2.0) and the MakeHuman/MPFB2 "
    "assets (CC0 1.0); see NOTICE.md"
)

SMPL_JOINT_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# --------------------------------------------------------------------------------------
# Anny model and phenotype sampling
# --------------------------------------------------------------------------------------

ANNY_RIG = "anny"  # the 104-bone rig
ANNY_TOPOLOGY = "anny"  # the MakeHuman base mesh, 13,718 vertices
# "all" also varies the ethnic mixture, cup size and firmness, which Anny's "default"
# phenotype set pins at 0.5: more of the real adult variation for the PCA to see.
ANNY_PHENOTYPES = "all"
# Plain PyTorch LBS: runs on CPU and does not need NVIDIA Warp.
ANNY_SKINNING = "lbs"

# Morphological age in years (Anny's calibration maps it to its own age parameter and
# conditions height/weight/muscle/proportions on it). Adults of working age only.
ADULT_AGE_RANGE_YEARS = (18.0, 65.0)

DEFAULT_SAMPLE_COUNT = 1500
DEFAULT_COMPONENT_COUNT = 16
DEFAULT_HELD_OUT_FRACTION = 0.1
DEFAULT_SEED = 20250
# Samples evaluated per Anny forward pass: bounds memory (a batch of 100 is ~0.3 GB).
EVALUATION_BATCH_SIZE = 100

# --------------------------------------------------------------------------------------
# Geometry conventions
# --------------------------------------------------------------------------------------

# Anny is Z up and faces -Y; NoiseTail is Y up and faces +Z. (x, y, z) -> (x, z, -y) is
# a proper rotation (det +1, so triangle winding is kept) and keeps +X on the body's left
# in both frames (left = up x forward).
ANNY_TO_NOISETAIL_AXES = np.array(
    [
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, -1.0, 0.0],
    ]
)
UP_AXIS = 1
FORWARD_AXIS = 2
LATERAL_AXIS = 0

# Direction each arm points to in the T-pose: along the body's left (+X) or right (-X).
SIDE_LATERAL_SIGN = {"L": 1.0, "R": -1.0}
SMPL_SIDE_PREFIX = {"L": "left_", "R": "right_"}
ANNY_SIDES = ("L", "R")

# --------------------------------------------------------------------------------------
# Bone mapping (data tables)
# --------------------------------------------------------------------------------------

# SMPL joint -> the Anny bones whose skinning weights the joint takes over; the first one
# is the joint's main bone, whose head is the joint position unless
# SMPL_JOINT_LOCATION_BONES says otherwise. "{s}" is the Anny side letter (L/R); a sided
# entry's key is the SMPL name without its left_/right_ prefix.
CENTRAL_JOINT_BONES: dict[str, tuple[str, ...]] = {
    # Anny's lowest spine bones sit inside the pelvis (spine05 shares the root's head).
    "pelvis": ("root", "pelvis.L", "pelvis.R", "spine05", "spine04"),
    "spine1": ("spine03",),
    "spine2": ("spine02",),
    "spine3": ("spine01",),
    "neck": ("neck01", "neck02", "neck03"),
    "head": ("head", "eye.L", "eye.R"),
}
SIDED_JOINT_BONES: dict[str, tuple[str, ...]] = {
    "hip": ("upperleg01.{s}", "upperleg02.{s}"),
    "knee": ("lowerleg01.{s}", "lowerleg02.{s}"),
    "ankle": ("foot.{s}",),
    "foot": (
        "toe1-1.{s}", "toe1-2.{s}",
        "toe2-1.{s}", "toe2-2.{s}", "toe2-3.{s}",
        "toe3-1.{s}", "toe3-2.{s}", "toe3-3.{s}",
        "toe4-1.{s}", "toe4-2.{s}", "toe4-3.{s}",
        "toe5-1.{s}", "toe5-2.{s}", "toe5-3.{s}",
    ),
    "collar": ("clavicle.{s}", "shoulder01.{s}"),
    "shoulder": ("upperarm01.{s}", "upperarm02.{s}"),
    "elbow": ("lowerarm01.{s}", "lowerarm02.{s}"),
    "wrist": (
        "wrist.{s}",
        "metacarpal1.{s}", "metacarpal2.{s}", "metacarpal3.{s}", "metacarpal4.{s}",
    ),
    "hand": (
        "finger1-1.{s}", "finger1-2.{s}", "finger1-3.{s}",
        "finger2-1.{s}", "finger2-2.{s}", "finger2-3.{s}",
        "finger3-1.{s}", "finger3-2.{s}", "finger3-3.{s}",
        "finger4-1.{s}", "finger4-2.{s}", "finger4-3.{s}",
        "finger5-1.{s}", "finger5-2.{s}", "finger5-3.{s}",
    ),
}
# Joints placed at the mean of several bone heads, where SMPL's joint has no single
# Anny counterpart: SMPL's foot joint is at the ball of the foot (the toe bases), its
# hand joint at the knuckles of the four fingers.
TOE_BASE_BONES = ("toe1-1.{s}", "toe2-1.{s}", "toe3-1.{s}", "toe4-1.{s}", "toe5-1.{s}")
KNUCKLE_BONES = ("finger2-1.{s}", "finger3-1.{s}", "finger4-1.{s}", "finger5-1.{s}")
SIDED_JOINT_LOCATION_BONES: dict[str, tuple[str, ...]] = {
    "foot": TOE_BASE_BONES,
    "hand": KNUCKLE_BONES,
}

# --------------------------------------------------------------------------------------
# A-pose -> T-pose
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AimStep:
    """Rotate ``bone`` and its subtree about the bone's head, by the smallest rotation
    that points the segment from the mean head of ``aim_from`` to the mean head of
    ``aim_to`` along the arm's lateral direction."""

    bone: str
    aim_from: tuple[str, ...]
    aim_to: tuple[str, ...]


# Shoulder, then elbow, then wrist: each straightens one segment of the arm onto the
# horizontal lateral line. The smallest rotation at the elbow is about its hinge axis.
ARM_AIM_STEPS = (
    AimStep("upperarm01.{s}", ("upperarm01.{s}",), ("lowerarm01.{s}",)),
    AimStep("lowerarm01.{s}", ("lowerarm01.{s}",), ("wrist.{s}",)),
    AimStep("wrist.{s}", ("wrist.{s}",), KNUCKLE_BONES),
)
# Palms down: after the aiming, twist the forearm about the arm's line until the line
# from the index knuckle to the little-finger knuckle is horizontal and points backwards
# (-Z), i.e. the thumb side of the hand forward and the palm facing the floor. The twist
# is applied at Anny's forearm twist bone (lowerarm02, mid-forearm), where pronation
# happens, rather than at the wrist.
PALM_TWIST_BONE = "lowerarm02.{s}"
INDEX_KNUCKLE_BONE = "finger2-1.{s}"
LITTLE_KNUCKLE_BONE = "finger5-1.{s}"
KNUCKLE_LINE_TARGET = np.array([0.0, 0.0, -1.0])

# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------

METRES_TO_MM = 1000.0
PLAUSIBLE_STATURE_RANGE_M = (1.60, 1.85)
# A rotation this close to identity or half-turn is not defined by its two vectors.
DEGENERATE_ROTATION_SINE = 1e-9
CHECK_PICTURE = Path("/tmp/anny24_check.png")


def sided(name: str, side: str) -> str:
    return name.format(s=side)


def smpl_joint_bone_table() -> dict[str, tuple[str, ...]]:
    """SMPL joint name -> Anny bones it takes over, for all 24 joints."""
    table = dict(CENTRAL_JOINT_BONES)
    for side in ANNY_SIDES:
        for joint, bones in SIDED_JOINT_BONES.items():
            table[SMPL_SIDE_PREFIX[side] + joint] = tuple(sided(b, side) for b in bones)
    missing = set(SMPL_JOINT_NAMES) - set(table)
    extra = set(table) - set(SMPL_JOINT_NAMES)
    if missing or extra:
        raise ValueError(f"Bone table does not cover the SMPL joints: {missing=} {extra=}")
    return table


def smpl_joint_location_table() -> dict[str, tuple[str, ...]]:
    """SMPL joint name -> Anny bones whose heads are averaged to place the joint."""
    table = {joint: bones[:1] for joint, bones in smpl_joint_bone_table().items()}
    for side in ANNY_SIDES:
        for joint, bones in SIDED_JOINT_LOCATION_BONES.items():
            table[SMPL_SIDE_PREFIX[side] + joint] = tuple(sided(b, side) for b in bones)
    return table


def bone_to_joint_matrix(bone_labels: list[str]) -> np.ndarray:
    """(bones, 24) one-hot matrix sending each Anny bone to its SMPL joint.

    Fails on an Anny bone mapped to no joint or to several, and on a mapped bone that
    Anny does not have: a rig change must be reflected in the table, not ignored."""
    owner: dict[str, str] = {}
    for joint, bones in smpl_joint_bone_table().items():
        for bone in bones:
            if bone in owner:
                raise ValueError(f"Anny bone {bone!r} is mapped to both {owner[bone]!r} and {joint!r}")
            owner[bone] = joint
    unmapped = [b for b in bone_labels if b not in owner]
    unknown = sorted(set(owner) - set(bone_labels))
    if unmapped or unknown:
        raise ValueError(f"Bone mapping out of date: unmapped Anny bones {unmapped}, unknown bones {unknown}")
    matrix = np.zeros((len(bone_labels), len(SMPL_JOINT_NAMES)))
    for bone_index, bone in enumerate(bone_labels):
        matrix[bone_index, SMPL_JOINT_NAMES.index(owner[bone])] = 1.0
    return matrix


def joint_location_matrix(bone_labels: list[str]) -> np.ndarray:
    """(24, bones) averaging matrix: joint positions = matrix @ bone heads."""
    matrix = np.zeros((len(SMPL_JOINT_NAMES), len(bone_labels)))
    for joint, bones in smpl_joint_location_table().items():
        for bone in bones:
            matrix[SMPL_JOINT_NAMES.index(joint), bone_labels.index(bone)] = 1.0 / len(bones)
    return matrix


def check_hierarchy_matches_smpl(bone_labels: list[str], bone_parents: list[int]) -> None:
    """The collapsed tree must be SMPL's: every Anny bone's parent belongs to the same
    SMPL joint or to that joint's SMPL parent."""
    bone_joint = bone_to_joint_matrix(bone_labels).argmax(axis=1)
    for bone_index, parent in enumerate(bone_parents):
        if parent < 0:
            continue
        joint, parent_joint = bone_joint[bone_index], bone_joint[parent]
        if parent_joint not in (joint, SMPL_PARENTS[joint]):
            raise ValueError(
                f"Anny bone {bone_labels[bone_index]!r} ({SMPL_JOINT_NAMES[joint]}) hangs from "
                f"{bone_labels[parent]!r} ({SMPL_JOINT_NAMES[parent_joint]}), which is not its SMPL parent"
            )


# --------------------------------------------------------------------------------------
# Rotations and re-posing (batched, float64 torch)
# --------------------------------------------------------------------------------------

def rotation_aligning(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) smallest rotations taking the directions ``source`` (B, 3) to ``target``
    (B, 3) (Rodrigues' formula)."""
    source = source / source.norm(dim=-1, keepdim=True)
    target = target / target.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(source, target)
    sine = axis.norm(dim=-1)
    cosine = (source * target).sum(-1)
    if bool(((sine < DEGENERATE_ROTATION_SINE) & (cosine < 0)).any()):
        raise ValueError("Cannot align opposite directions: the rotation axis is undefined")
    axis = axis / sine.clamp_min(DEGENERATE_ROTATION_SINE)[:, None]
    angle = torch.atan2(sine, cosine)
    skew = torch.zeros(source.shape[0], 3, 3, dtype=source.dtype)
    skew[:, 0, 1], skew[:, 0, 2] = -axis[:, 2], axis[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = axis[:, 2], -axis[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -axis[:, 1], axis[:, 0]
    eye = torch.eye(3, dtype=source.dtype).expand_as(skew)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return eye + s * skew + (1 - c) * skew @ skew


class Skeleton:
    """Anny's bone hierarchy, with helpers to pose whole subtrees rigidly."""

    def __init__(self, bone_labels: list[str], bone_parents: list[int]):
        self.labels = list(bone_labels)
        self.parents = list(bone_parents)
        # subtree() collects descendants in one pass over the bones, in index order.
        if any(parent >= child for child, parent in enumerate(self.parents)):
            raise ValueError("Anny's bones are expected to be listed parents first")

    def index(self, bone: str) -> int:
        return self.labels.index(bone)

    def subtree(self, bone: str) -> list[int]:
        """Indices of ``bone`` and all its descendants (parents precede children)."""
        members = {self.index(bone)}
        for bone_index, parent in enumerate(self.parents):
            if parent in members:
                members.add(bone_index)
        return sorted(members)


class BonePose:
    """World-space rigid transforms x -> R x + t of every bone for a batch of bodies,
    relative to the rest pose (identity = rest)."""

    def __init__(self, rest_heads: torch.Tensor):
        batch, bones, _ = rest_heads.shape
        self.rest_heads = rest_heads
        self.rotations = torch.eye(3, dtype=rest_heads.dtype).repeat(batch, bones, 1, 1)
        self.translations = torch.zeros_like(rest_heads)

    def heads(self) -> torch.Tensor:
        """(B, bones, 3) posed bone heads (a bone's head moves rigidly with the bone)."""
        return torch.einsum("bkij,bkj->bki", self.rotations, self.rest_heads) + self.translations

    def rotate_subtree(self, members: list[int], rotation: torch.Tensor, pivot: torch.Tensor) -> None:
        """Apply x -> rotation (x - pivot) + pivot on top of the current pose of ``members``."""
        self.rotations[:, members] = rotation[:, None] @ self.rotations[:, members]
        offset = self.translations[:, members] - pivot[:, None]
        self.translations[:, members] = torch.einsum("bij,bkj->bki", rotation, offset) + pivot[:, None]

    def skin(self, rest_vertices: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Linear blend skinning of (B, V, 3) rest vertices with (V, bones) weights."""
        batch, bones = self.rotations.shape[:2]
        transforms = torch.cat([self.rotations, self.translations[..., None]], dim=-1)
        blended = torch.einsum("vk,bkm->bvm", weights, transforms.reshape(batch, bones, 12))
        blended = blended.reshape(batch, -1, 3, 4)
        return torch.einsum("bvij,bvj->bvi", blended[..., :3], rest_vertices) + blended[..., 3]


def mean_head(heads: torch.Tensor, skeleton: Skeleton, bones: tuple[str, ...], side: str) -> torch.Tensor:
    return heads[:, [skeleton.index(sided(b, side)) for b in bones]].mean(dim=1)


def pose_arms_to_t_pose(
    vertices: torch.Tensor, heads: torch.Tensor, weights: torch.Tensor, skeleton: Skeleton
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-pose A-posed bodies (in NoiseTail axes) to a T-pose with palms down, skinning
    with Anny's bone weights. Returns the re-posed (B, V, 3) vertices and (B, bones, 3)
    bone heads."""
    pose = BonePose(heads)
    batch = heads.shape[0]
    for side in ANNY_SIDES:
        lateral = torch.zeros(batch, 3, dtype=heads.dtype)
        lateral[:, LATERAL_AXIS] = SIDE_LATERAL_SIGN[side]
        for step in ARM_AIM_STEPS:
            posed = pose.heads()
            segment = mean_head(posed, skeleton, step.aim_to, side) - mean_head(posed, skeleton, step.aim_from, side)
            bone = sided(step.bone, side)
            pose.rotate_subtree(
                skeleton.subtree(bone), rotation_aligning(segment, lateral), posed[:, skeleton.index(bone)]
            )
        posed = pose.heads()
        knuckle_line = (
            posed[:, skeleton.index(sided(LITTLE_KNUCKLE_BONE, side))]
            - posed[:, skeleton.index(sided(INDEX_KNUCKLE_BONE, side))]
        )
        # Only the part across the arm's line can be changed by a twist about that line.
        knuckle_line[:, LATERAL_AXIS] = 0.0
        target = torch.as_tensor(KNUCKLE_LINE_TARGET, dtype=heads.dtype).expand(batch, 3)
        twist_bone = sided(PALM_TWIST_BONE, side)
        pose.rotate_subtree(
            skeleton.subtree(twist_bone),
            rotation_aligning(knuckle_line, target),
            posed[:, skeleton.index(twist_bone)],
        )
    return pose.skin(vertices, weights), pose.heads()


# --------------------------------------------------------------------------------------
# Anny evaluation
# --------------------------------------------------------------------------------------

@dataclass
class AnnyBodies:
    """T-posed, grounded Anny bodies in NoiseTail axes."""

    vertices: np.ndarray  # (N, V, 3) float32
    bone_heads: np.ndarray  # (N, bones, 3) float64
    phenotypes: np.ndarray  # (N, phenotype count)


def load_anny():
    import anny

    return anny.Anny(
        rig=ANNY_RIG, topology=ANNY_TOPOLOGY, phenotypes=ANNY_PHENOTYPES, skinning_method=ANNY_SKINNING
    )


def sample_adult_phenotypes(model, count: int) -> torch.Tensor:
    """(count, phenotype count) phenotypes from Anny's calibrated shape distribution,
    restricted to adult ages, in ``model.phenotype_labels`` order."""
    from anny.shape_distribution import SimpleShapeDistribution

    low, high = ADULT_AGE_RANGE_YEARS
    ages = torch.distributions.Uniform(
        torch.tensor(low, dtype=model.dtype), torch.tensor(high, dtype=model.dtype)
    )
    distribution = SimpleShapeDistribution(model, morphological_age_distribution=ages)
    _, phenotype_kwargs = distribution.sample(count)
    return torch.stack([phenotype_kwargs[label] for label in model.phenotype_labels], dim=1)


def evaluate_bodies(model, phenotypes: torch.Tensor, skeleton: Skeleton) -> AnnyBodies:
    axes = torch.as_tensor(ANNY_TO_NOISETAIL_AXES, dtype=model.dtype)
    weights = model.dense_vertex_bone_weights
    vertex_batches, head_batches = [], []
    with torch.no_grad():
        for start in range(0, phenotypes.shape[0], EVALUATION_BATCH_SIZE):
            rest = model(phenotype_kwargs=phenotypes[start : start + EVALUATION_BATCH_SIZE])
            vertices = rest["rest_vertices"] @ axes.T
            heads = rest["rest_bone_heads"] @ axes.T
            vertices, heads = pose_arms_to_t_pose(vertices, heads, weights, skeleton)
            floor = vertices[..., UP_AXIS].amin(dim=1)
            vertices[..., UP_AXIS] -= floor[:, None]
            heads[..., UP_AXIS] -= floor[:, None]
            vertex_batches.append(vertices.to(torch.float32).numpy())
            head_batches.append(heads.numpy())
    return AnnyBodies(np.concatenate(vertex_batches), np.concatenate(head_batches), phenotypes.numpy())


# --------------------------------------------------------------------------------------
# Shape space
# --------------------------------------------------------------------------------------

@dataclass
class ShapeSpace:
    mean: np.ndarray  # (V*3,)
    components: np.ndarray  # (S, V*3), orthonormal rows
    stddev: np.ndarray  # (S,) standard deviation of each component's coefficient
    explained_variance: float

    def betas(self, flat_vertices: np.ndarray) -> np.ndarray:
        return (flat_vertices - self.mean) @ self.components.T / self.stddev

    def vertices(self, betas: np.ndarray) -> np.ndarray:
        return self.mean + (betas * self.stddev) @ self.components


def fit_shape_space(flat_vertices: np.ndarray, component_count: int, up_coordinates: np.ndarray) -> ShapeSpace:
    """PCA through the (samples x samples) Gram matrix, cheaper than an SVD of the
    (samples x 3V) data. Component signs are fixed so that a positive coefficient makes
    the body taller (``up_coordinates`` indexes the y of each vertex)."""
    data = torch.as_tensor(flat_vertices, dtype=torch.float64)
    mean = data.mean(dim=0)
    centered = data - mean
    eigenvalues, eigenvectors = torch.linalg.eigh(centered @ centered.T)
    order = torch.argsort(eigenvalues, descending=True)[:component_count]
    singular_values = eigenvalues[order].clamp_min(0).sqrt()
    components = (eigenvectors[:, order].T @ centered) / singular_values[:, None]
    stddev = singular_values / np.sqrt(data.shape[0] - 1)
    explained = float(eigenvalues[order].sum() / eigenvalues.clamp_min(0).sum())

    up = components[:, up_coordinates]
    mean_up = mean[up_coordinates]
    stature_change = up[:, int(mean_up.argmax())] - up[:, int(mean_up.argmin())]
    components *= torch.where(stature_change < 0, -1.0, 1.0)[:, None]
    return ShapeSpace(mean.numpy(), components.numpy(), stddev.numpy(), explained)


def fit_linear_joints(betas: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares joints = J_template + jointdirs . beta. Returns (24, 3) and (24, 3, S)."""
    design = np.concatenate([np.ones((betas.shape[0], 1)), betas], axis=1)
    solution, *_ = np.linalg.lstsq(design, joints.reshape(joints.shape[0], -1), rcond=None)
    template = solution[0].reshape(-1, 3)
    directions = solution[1:].reshape(betas.shape[1], -1, 3).transpose(1, 2, 0)
    return template, directions


def predict_joints(template: np.ndarray, directions: np.ndarray, betas: np.ndarray) -> np.ndarray:
    return template[None] + np.einsum("jcs,ns->njc", directions, betas)


# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------

def outward_normal_score(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean of unit face normal . unit (face centroid - body centre): > 0 when the
    right-hand-rule normals point out of the body."""
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    outward = corners.mean(axis=1) - vertices.mean(axis=0)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True).clip(1e-12)
    return float((normals * outward).sum(axis=1).mean())


def save_check_picture(path: Path, vertices: np.ndarray, joints: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = (("front (x right = body's left, y up)", LATERAL_AXIS), ("side (z = forward, y up)", FORWARD_AXIS))
    figure, axes = plt.subplots(1, len(views), figsize=(14, 8))
    for axis, (title, horizontal) in zip(axes, views):
        axis.scatter(vertices[:, horizontal], vertices[:, UP_AXIS], s=0.2, c="0.75")
        for child, parent in enumerate(SMPL_PARENTS):
            if parent >= 0:
                axis.plot(joints[[parent, child], horizontal], joints[[parent, child], UP_AXIS], "b-", lw=1.5)
        axis.scatter(joints[:, horizontal], joints[:, UP_AXIS], s=14, c="r", zorder=3)
        for name, joint in zip(SMPL_JOINT_NAMES, joints):
            if not name.startswith("right_"):
                axis.annotate(name, (joint[horizontal], joint[UP_AXIS]), fontsize=6)
        axis.set_title(title)
        axis.set_aspect("equal")
        axis.grid(True, lw=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


# --------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------

def build(sample_count: int, component_count: int, held_out_fraction: float, seed: int, out: Path) -> None:
    started = time.perf_counter()
    torch.manual_seed(seed)
    model = load_anny()
    skeleton = Skeleton(model.bone_labels, model.bone_parents)
    collapse = bone_to_joint_matrix(skeleton.labels)
    locate = joint_location_matrix(skeleton.labels)
    check_hierarchy_matches_smpl(skeleton.labels, skeleton.parents)

    phenotypes = sample_adult_phenotypes(model, sample_count)
    bodies = evaluate_bodies(model, phenotypes, skeleton)
    vertex_count = bodies.vertices.shape[1]
    flat_vertices = bodies.vertices.reshape(sample_count, -1).astype(np.float64)
    joints = np.einsum("jk,nkc->njc", locate, bodies.bone_heads)

    split = np.random.default_rng(seed).permutation(sample_count)
    held_out_count = int(round(held_out_fraction * sample_count))
    held_out, train = split[:held_out_count], split[held_out_count:]

    up_coordinates = np.arange(vertex_count) * 3 + UP_AXIS
    space = fit_shape_space(flat_vertices[train], component_count, up_coordinates)
    train_betas = space.betas(flat_vertices[train])
    joint_template, joint_directions = fit_linear_joints(train_betas, joints[train])

    held_out_betas = space.betas(flat_vertices[held_out])
    reconstruction = space.vertices(held_out_betas).reshape(held_out_count, vertex_count, 3)
    vertex_error = np.linalg.norm(reconstruction - bodies.vertices[held_out], axis=-1) * METRES_TO_MM
    joint_error = (
        np.linalg.norm(predict_joints(joint_template, joint_directions, held_out_betas) - joints[held_out], axis=-1)
        * METRES_TO_MM
    )

    v_template = space.mean.reshape(vertex_count, 3)
    shapedirs = (space.components * space.stddev[:, None]).reshape(component_count, vertex_count, 3)
    shapedirs = shapedirs.transpose(1, 2, 0)
    weights = model.dense_vertex_bone_weights.numpy() @ collapse
    weights /= weights.sum(axis=1, keepdims=True)
    faces = model.get_triangular_faces().numpy()
    normal_score = outward_normal_score(v_template, faces)
    if normal_score <= 0:
        raise ValueError(f"Faces wind inwards (outward normal score {normal_score:.3f})")

    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out,
        format=np.array(FORMAT_TAG),
        model_name=np.array(MODEL_NAME),
        notice=np.array(NOTICE_LINE),
        v_template=v_template.astype(np.float32),
        faces=faces.astype(np.int32),
        shapedirs=shapedirs.astype(np.float32),
        J_template=joint_template.astype(np.float32),
        jointdirs=joint_directions.astype(np.float32),
        weights=weights.astype(np.float32),
        parents=np.array(SMPL_PARENTS, dtype=np.int32),
        joint_names=np.array(SMPL_JOINT_NAMES),
        shape_mean_phenotype=bodies.phenotypes[train].mean(axis=0).astype(np.float32),
        shape_phenotype_labels=np.array(model.phenotype_labels),
    )
    save_check_picture(CHECK_PICTURE, v_template, joint_template)
    report(
        out=out,
        model=model,
        v_template=v_template,
        joint_template=joint_template,
        faces=faces,
        normal_score=normal_score,
        space=space,
        vertex_error=vertex_error,
        joint_error=joint_error,
        sample_count=sample_count,
        held_out_count=held_out_count,
        elapsed=time.perf_counter() - started,
    )


def report(*, out, model, v_template, joint_template, faces, normal_score, space, vertex_error, joint_error,
           sample_count, held_out_count, elapsed) -> None:
    names = list(SMPL_JOINT_NAMES)
    stature = v_template[:, UP_AXIS].max() - v_template[:, UP_AXIS].min()
    low, high = PLAUSIBLE_STATURE_RANGE_M

    def joint(name: str) -> np.ndarray:
        return joint_template[names.index(name)]

    print(f"anny {importlib.metadata.version('anny')}: rig {ANNY_RIG!r} ({len(model.bone_labels)} bones), "
          f"topology {ANNY_TOPOLOGY!r}, phenotypes {ANNY_PHENOTYPES!r}")
    print(f"samples: {sample_count} adults aged {ADULT_AGE_RANGE_YEARS[0]:g}-{ADULT_AGE_RANGE_YEARS[1]:g}, "
          f"{held_out_count} held out")
    print(f"shape components: {space.components.shape[0]}, explaining {100 * space.explained_variance:.2f}% "
          f"of the training variance")
    print(f"held-out PCA vertex error: mean {vertex_error.mean():.2f} mm, max {vertex_error.max():.2f} mm")
    print(f"held-out joint-linear error: mean {joint_error.mean():.2f} mm, max {joint_error.max():.2f} mm")
    print(f"height at beta=0: {stature:.3f} m{'' if low <= stature <= high else '  (OUT OF PLAUSIBLE RANGE)'}")
    print(f"lowest vertex at beta=0: y = {v_template[:, UP_AXIS].min() * METRES_TO_MM:.1f} mm")
    print(f"vertices: {v_template.shape[0]}, faces: {faces.shape[0]}, joints: {joint_template.shape[0]}")
    print(f"outward normal score: {normal_score:.3f} (> 0: normals point out)")
    for side in ("left", "right"):
        wrist_drop = joint(f"{side}_shoulder")[UP_AXIS] - joint(f"{side}_wrist")[UP_AXIS]
        print(f"{side} arm: wrist {wrist_drop * METRES_TO_MM:+.1f} mm below shoulder; "
              f"hand x = {joint(f'{side}_hand')[LATERAL_AXIS]:+.3f} m; "
              f"foot ahead of ankle by {(joint(f'{side}_foot') - joint(f'{side}_ankle'))[FORWARD_AXIS] * METRES_TO_MM:.0f} mm")
    print(f"file: {out} ({out.stat().st_size / 1e6:.2f} MB); check picture: {CHECK_PICTURE}")
    print(f"elapsed: {elapsed:.1f} s")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output .npz")
    parser.add_argument("--samples", type=int, default=DEFAULT_SAMPLE_COUNT, help="phenotype samples")
    parser.add_argument("--components", type=int, default=DEFAULT_COMPONENT_COUNT, help="shape components")
    parser.add_argument("--held-out-fraction", type=float, default=DEFAULT_HELD_OUT_FRACTION)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    build(args.samples, args.components, args.held_out_fraction, args.seed, args.out)


if __name__ == "__main__":
    main()
