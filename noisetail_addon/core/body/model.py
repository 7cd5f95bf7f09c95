"""SMPL-format linear blend skinning body model (numpy only).

One class serves a user's own SMPL / SMPL+H / SMPL-X file (reduced to the SMPL 24-joint tree) and
the free default body shipped in ``assets/bodies``. Conventions: metres, Y up, the body faces +Z,
T-pose rest.

NoiseTail's body file (``.npz``, ``format = "noisetail-body-1"``) holds:

=================  ==================  =====================================================
key                shape               meaning
=================  ==================  =====================================================
v_template         (V, 3) float32      rest vertices at zero shape
faces              (F, 3) int32        triangles, outward by the right-hand rule
shapedirs          (V, 3, S) float32   shape blend shapes (beta ~ N(0, I) is plausible)
posedirs           (V, 3, 9(J-1))      optional pose correctives (SMPL order: joint-major)
J_regressor        (J, V) float32      joints from the shaped mesh, *or* ...
J_template         (J, 3) float32      ... shape-linear joints ``J_template + jointdirs @ beta``
jointdirs          (J, 3, S) float32
weights            (V, J) float32      skinning weights, rows sum to 1
parents            (J,) int32          kinematic tree, -1 for the root, parents[j] < j
joint_names        (J,) str            SMPL names and order
model_name/notice  str                 provenance
=================  ==================  =====================================================

A regressor is linear in the shaped mesh, so it is folded into ``J_template``/``jointdirs`` at load
time: joints never need the full mesh, and the forward pass can skin just the vertices a marker
layout needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..rotations import as_rotation_matrices

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)
BODY_FILE_FORMAT = "noisetail-body-1"
WEIGHT_SUM_TOLERANCE = 1e-3


class BodyFileError(ValueError):
    """A body-model file is missing a field or holds inconsistent arrays."""


@dataclass
class BodyOutput:
    """Result of a forward pass for B frames.

    ``joints`` (B, J, 3) world positions; ``vertices`` (B, K, 3) for ``vertex_ids`` (or None);
    ``rotations`` (B, J, 3, 3) world (global) joint rotations; ``skinning`` (B, J, 3, 4) affine
    transforms that map a rest-pose point of joint j's influence to its posed position.
    """

    joints: np.ndarray
    vertices: np.ndarray | None
    vertex_ids: np.ndarray | None
    rotations: np.ndarray
    skinning: np.ndarray


@dataclass
class BodyModel:
    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    joint_names: tuple[str, ...]
    J_template: np.ndarray
    jointdirs: np.ndarray
    posedirs: np.ndarray | None = None
    name: str = "body"
    notice: str = ""
    source_path: str = ""
    _vertex_faces: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, arrays: dict, source: str = "<arrays>") -> "BodyModel":
        """Build from a dict in the body-file layout (see the module docstring); checks shapes."""

        def need(key):
            if key not in arrays or arrays[key] is None:
                raise BodyFileError(f"{source}: missing field '{key}'")
            return np.asarray(arrays[key])

        v_template = need("v_template").astype(np.float64)
        if v_template.ndim != 2 or v_template.shape[1] != 3:
            raise BodyFileError(f"{source}: 'v_template' has shape {v_template.shape}, expected (V, 3)")
        num_verts = v_template.shape[0]
        faces = need("faces").astype(np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= num_verts:
            raise BodyFileError(f"{source}: 'faces' must be (F, 3) vertex ids in [0, {num_verts})")
        shapedirs = need("shapedirs").astype(np.float64)
        if shapedirs.ndim != 3 or shapedirs.shape[:2] != (num_verts, 3):
            raise BodyFileError(f"{source}: 'shapedirs' has shape {shapedirs.shape}, expected ({num_verts}, 3, S)")
        weights = need("weights").astype(np.float64)
        parents = need("parents").astype(np.int64).reshape(-1)
        num_joints = parents.shape[0]
        if weights.shape != (num_verts, num_joints):
            raise BodyFileError(f"{source}: 'weights' has shape {weights.shape}, expected ({num_verts}, {num_joints})")
        if np.abs(weights.sum(axis=1) - 1.0).max() > WEIGHT_SUM_TOLERANCE:
            raise BodyFileError(f"{source}: 'weights' rows must sum to 1")
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, num_joints)):
            raise BodyFileError(f"{source}: 'parents' must have -1 at the root and parents[j] < j")
        joint_names = tuple(str(n) for n in np.asarray(need("joint_names")).reshape(-1))
        if len(joint_names) != num_joints:
            raise BodyFileError(f"{source}: 'joint_names' has {len(joint_names)} names for {num_joints} joints")

        num_betas = shapedirs.shape[2]
        if arrays.get("J_template") is not None:
            J_template = np.asarray(arrays["J_template"], dtype=np.float64)
            jointdirs = need("jointdirs").astype(np.float64)
        elif arrays.get("J_regressor") is not None:
            regressor = np.asarray(arrays["J_regressor"], dtype=np.float64)
            if regressor.shape != (num_joints, num_verts):
                raise BodyFileError(f"{source}: 'J_regressor' has shape {regressor.shape}, expected ({num_joints}, {num_verts})")
            J_template = regressor @ v_template
            jointdirs = np.einsum("jv,vcs->jcs", regressor, shapedirs)
        else:
            raise BodyFileError(f"{source}: needs 'J_regressor' or 'J_template' + 'jointdirs'")
        if J_template.shape != (num_joints, 3) or jointdirs.shape != (num_joints, 3, num_betas):
            raise BodyFileError(f"{source}: 'J_template'/'jointdirs' shapes {J_template.shape}/{jointdirs.shape} "
                                f"do not match {num_joints} joints and {num_betas} shape components")

        posedirs = arrays.get("posedirs")
        if posedirs is not None:
            posedirs = np.asarray(posedirs, dtype=np.float64)
            if posedirs.shape != (num_verts, 3, 9 * (num_joints - 1)):
                raise BodyFileError(f"{source}: 'posedirs' has shape {posedirs.shape}, "
                                    f"expected ({num_verts}, 3, {9 * (num_joints - 1)})")

        def text(key, default):
            value = arrays.get(key)
            return default if value is None else str(np.asarray(value).reshape(-1)[0] if np.ndim(value) else value)

        return cls(
            v_template=v_template, faces=faces, shapedirs=shapedirs, weights=weights,
            parents=parents, joint_names=joint_names, J_template=J_template, jointdirs=jointdirs,
            posedirs=posedirs, name=text("model_name", Path(source).stem), notice=text("notice", ""),
            source_path=str(source),
        )

    # ------------------------------------------------------------------ sizes
    @property
    def num_joints(self) -> int:
        return self.parents.shape[0]

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"body '{self.name}' has no joint '{name}'") from None

    # ------------------------------------------------------------------ shape
    def _betas(self, betas, batch: int | None = None) -> np.ndarray:
        betas = np.zeros(self.num_betas) if betas is None else np.asarray(betas, dtype=np.float64)
        betas = np.atleast_2d(betas)
        if betas.shape[-1] > self.num_betas:
            raise ValueError(f"got {betas.shape[-1]} shape coefficients; body '{self.name}' has {self.num_betas}")
        if betas.shape[-1] < self.num_betas:  # fewer coefficients: the rest are zero
            betas = np.pad(betas, ((0, 0), (0, self.num_betas - betas.shape[-1])))
        if batch is not None and betas.shape[0] == 1 and batch != 1:
            betas = np.broadcast_to(betas, (batch, self.num_betas))
        return betas

    def rest_joints(self, betas=None) -> np.ndarray:
        """(B, J, 3) rest-pose joint positions for shape coefficients (B, S) or (S,)."""
        betas = self._betas(betas)
        return self.J_template[None] + np.einsum("jcs,bs->bjc", self.jointdirs, betas)

    def shaped_vertices(self, betas=None, vertex_ids=None) -> np.ndarray:
        """(B, K, 3) rest-pose vertices for the given shape (all vertices if ``vertex_ids`` is None)."""
        betas = self._betas(betas)
        ids = slice(None) if vertex_ids is None else np.asarray(vertex_ids)
        return self.v_template[ids][None] + np.einsum("vcs,bs->bvc", self.shapedirs[ids], betas)

    def height(self, betas=None) -> float:
        """Standing height (top of head to lowest sole vertex) at rest for one shape."""
        verts = self.shaped_vertices(betas)[0]
        return float(verts[:, 1].max() - verts[:, 1].min())

    # ------------------------------------------------------------------ forward
    def forward(self, betas=None, pose=None, trans=None, vertex_ids=None) -> BodyOutput:
        """Pose the body for B frames.

        betas: (B, S) or (S,) (shared by every frame); pose: (B, J, 3) axis-angle, (B, 3J) or
        (B, J, 3, 3) matrices, None for the rest pose; trans: (B, 3) or (3,) root translation.
        vertex_ids: None (joints only), "all", or an index array: only those vertices are skinned.
        """
        num_joints = self.num_joints
        if pose is None:
            batch = self._betas(betas).shape[0]
            rot_local = np.broadcast_to(np.eye(3), (batch, num_joints, 3, 3))
        else:
            rot_local = as_rotation_matrices(pose, num_joints)
            batch = rot_local.shape[0]
        betas = self._betas(betas, batch)
        if betas.shape[0] != batch:
            raise ValueError(f"betas batch {betas.shape[0]} does not match pose batch {batch}")
        rest = self.rest_joints(betas)  # (B, J, 3)

        # Kinematic chain: world rotation and position of each joint.
        rot_world = np.empty((batch, num_joints, 3, 3))
        pos_world = np.empty((batch, num_joints, 3))
        rot_world[:, 0] = rot_local[:, 0]
        pos_world[:, 0] = rest[:, 0]
        for j in range(1, num_joints):
            p = self.parents[j]
            rot_world[:, j] = rot_world[:, p] @ rot_local[:, j]
            pos_world[:, j] = pos_world[:, p] + np.einsum("bij,bj->bi", rot_world[:, p], rest[:, j] - rest[:, p])
        if trans is not None:
            pos_world = pos_world + np.broadcast_to(np.asarray(trans, dtype=np.float64).reshape(-1, 3), (batch, 3))[:, None]
        # Skinning transform of joint j: x -> R_j (x - rest_j) + pos_j.
        skin = np.concatenate(
            [rot_world, (pos_world - np.einsum("bjik,bjk->bji", rot_world, rest))[..., None]], axis=-1
        )

        vertices = ids = None
        if vertex_ids is not None:
            ids = np.arange(self.num_vertices) if isinstance(vertex_ids, str) and vertex_ids == "all" else np.asarray(vertex_ids)
            vertices = self.skin_points(skin, self.shaped_vertices(betas, ids), ids, rot_local)
        return BodyOutput(joints=pos_world, vertices=vertices, vertex_ids=ids, rotations=rot_world, skinning=skin)

    def skin_points(self, skin: np.ndarray, rest_points: np.ndarray, vertex_ids: np.ndarray,
                    rot_local: np.ndarray | None = None) -> np.ndarray:
        """Skin rest-pose points (B, K, 3) bound to ``vertex_ids`` with the vertices' weights."""
        if self.posedirs is not None and rot_local is not None:
            pose_feature = (rot_local[:, 1:] - np.eye(3)).reshape(rot_local.shape[0], -1)
            rest_points = rest_points + np.einsum("vcp,bp->bvc", self.posedirs[vertex_ids], pose_feature)
        batch, num_joints = skin.shape[:2]
        # Blend the 3x4 transforms with one BLAS product (K, J) @ (J, 12) per frame.
        blended = np.matmul(self.weights[vertex_ids], skin.reshape(batch, num_joints, 12)).reshape(batch, -1, 3, 4)
        return (blended[..., :3] @ rest_points[..., None])[..., 0] + blended[..., 3]

    # ------------------------------------------------------------------ surface
    def vertex_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR adjacency (indptr, face ids) from each vertex to its incident faces (cached)."""
        if self._vertex_faces is None:
            flat = self.faces.reshape(-1)
            order = np.argsort(flat, kind="stable")
            counts = np.bincount(flat, minlength=self.num_vertices)
            indptr = np.concatenate([[0], np.cumsum(counts)])
            self._vertex_faces = (indptr, order // 3)
        return self._vertex_faces

    def normal_support(self, vertex_ids) -> tuple[np.ndarray, np.ndarray]:
        """Faces incident to ``vertex_ids`` and the vertices those faces use.

        Returns ``(support_vertex_ids, local_faces)``: skinning just the support is enough to get
        the posed normals of ``vertex_ids`` (``local_faces`` index into the support)."""
        indptr, face_ids = self.vertex_faces()
        vertex_ids = np.asarray(vertex_ids)
        incident = np.unique(np.concatenate([face_ids[indptr[v]:indptr[v + 1]] for v in vertex_ids]))
        support = np.unique(np.concatenate([vertex_ids, self.faces[incident].reshape(-1)]))
        local_faces = np.searchsorted(support, self.faces[incident])
        return support, local_faces


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals for (B, V, 3) vertices and (F, 3) faces."""
    tri = vertices[:, faces]  # (B, F, 3, 3)
    face_normals = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])  # length = 2 * area
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, (slice(None), faces[:, corner]), face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
