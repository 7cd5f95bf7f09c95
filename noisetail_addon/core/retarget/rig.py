"""The user's rig at rest, as core sees it (numpy; the Blender layer fills it from the armature).

Blender gives each bone's rest matrix in armature space (``bone.matrix_local``: head, and the
bone's axes, Y along the bone) and the armature object's ``matrix_world``. Core works in world
space, metres, core axes (Y up): ``heads`` and ``orientations`` (rotation only; a uniform object
scale, such as an FBX import's 0.01, goes into the positions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.axes import CORE_TO_Z_UP

# Blender (Z up) -> core (Y up): the inverse of core -> Z up.
Z_UP_TO_CORE = CORE_TO_Z_UP.T
# An object scale whose axes differ by more than this share is a shear on the bones: refused.
MAX_SCALE_ANISOTROPY = 1e-3


class RigError(ValueError):
    """A rig the retarget cannot drive as it stands (the message says why and what to do)."""


@dataclass
class RigRest:
    """Bones of an armature at rest.

    bone_names (B,); parents (B,) index of each bone's parent, -1 for roots;
    matrix_local (B, 4, 4) rest matrices in armature space (Blender axes, armature units);
    matrix_world (4, 4) the armature object's; connected (B,) bones whose head is glued to the
    parent's tail (they cannot translate)."""

    bone_names: tuple[str, ...]
    parents: np.ndarray
    matrix_local: np.ndarray
    matrix_world: np.ndarray
    connected: np.ndarray
    name: str = "rig"

    def __post_init__(self):
        self.bone_names = tuple(self.bone_names)
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.matrix_local = np.asarray(self.matrix_local, dtype=np.float64).reshape(-1, 4, 4)
        self.matrix_world = np.asarray(self.matrix_world, dtype=np.float64).reshape(4, 4)
        self.connected = np.asarray(self.connected, dtype=bool)
        count = len(self.bone_names)
        if self.parents.shape != (count,) or self.matrix_local.shape[0] != count or self.connected.shape != (count,):
            raise RigError(f"{self.name}: {count} bone names but {self.parents.shape[0]} parents, "
                           f"{self.matrix_local.shape[0]} rest matrices, {self.connected.shape[0]} connect flags")
        linear = self.matrix_world[:3, :3]
        u, singular, vt = np.linalg.svd(linear)
        if singular.max() - singular.min() > MAX_SCALE_ANISOTROPY * singular.max():
            raise RigError(f"{self.name}: the armature object has a non-uniform scale {np.round(singular, 4).tolist()}; "
                           "apply its scale (Object > Apply > Scale) and retarget again")
        if np.linalg.det(linear) <= 0:
            raise RigError(f"{self.name}: the armature object is mirrored (negative scale); apply its scale first")
        self.object_rotation = u @ vt          # Blender world axes
        self.object_scale = float(singular.mean())
        self.index = {name: b for b, name in enumerate(self.bone_names)}

    @property
    def num_bones(self) -> int:
        return len(self.bone_names)

    @property
    def heads(self) -> np.ndarray:
        """(B, 3) rest heads in world space, core axes, metres."""
        world = np.einsum("ij,bj->bi", self.matrix_world[:3, :3], self.matrix_local[:, :3, 3]) + self.matrix_world[:3, 3]
        return world @ Z_UP_TO_CORE.T

    @property
    def orientations(self) -> np.ndarray:
        """(B, 3, 3) rest bone axes in world space, core axes (columns: the bone's X, Y, Z)."""
        local = self.matrix_local[:, :3, :3]
        local = local / np.linalg.norm(local, axis=1, keepdims=True)  # bone matrices carry no scale, but be exact
        return Z_UP_TO_CORE @ self.object_rotation @ local

    @property
    def origin(self) -> np.ndarray:
        """The armature object's world location, core axes: the take plays about it."""
        return Z_UP_TO_CORE @ self.matrix_world[:3, 3]

    def ancestors(self, bone: int):
        parent = self.parents[bone]
        while parent >= 0:
            yield int(parent)
            parent = self.parents[parent]

    def root_locations(self, bone: int, world_heads: np.ndarray) -> np.ndarray:
        """Pose-bone ``location`` (F, 3) that puts ``bone``'s head at ``world_heads`` (F, 3, core
        axes, metres), for a bone whose ancestors stay at rest: the head in armature space, less the
        rest head, in the bone's rest axes (armature units)."""
        blender = world_heads @ Z_UP_TO_CORE  # core -> Blender: rows times (Z_UP_TO_CORE^T)^T
        inverse = np.linalg.inv(self.matrix_world)
        armature = blender @ inverse[:3, :3].T + inverse[:3, 3]
        rest = self.matrix_local[bone]
        return (armature - rest[:3, 3]) @ rest[:3, :3]
