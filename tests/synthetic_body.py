"""A tiny SMPL-format body for tests: an octahedron around each of the 24 SMPL joints.

It has every field a real body has (shape and pose blend shapes, blended skinning weights) so the
forward pass is exercised fully without a licence-restricted SMPL file or the shipped body.
"""

import numpy as np

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel

OCTAHEDRON = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
OCTAHEDRON_FACES = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                             [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
NUM_BETAS = 4


def synthetic_body_arrays(seed: int = 0, with_posedirs: bool = True, regressor: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    parents = np.array(SMPL_PARENTS)
    joints = np.zeros((24, 3))
    for j in range(1, 24):
        joints[j] = joints[parents[j]] + rng.normal(0, 0.1, 3) + [0, 0.05, 0]
    verts = np.concatenate([joints[j] + 0.03 * OCTAHEDRON for j in range(24)])
    faces = np.concatenate([OCTAHEDRON_FACES + 6 * j for j in range(24)])
    num_verts = verts.shape[0]
    weights = np.zeros((num_verts, 24))
    for j in range(24):
        weights[6 * j:6 * j + 6, j] = 0.7
        weights[6 * j:6 * j + 6, max(parents[j], 0)] += 0.3
    shapedirs = rng.normal(0, 0.01, (num_verts, 3, NUM_BETAS))
    arrays = dict(v_template=verts.astype(np.float32), faces=faces.astype(np.int32),
                  shapedirs=shapedirs.astype(np.float32), weights=weights.astype(np.float32),
                  parents=parents.astype(np.int32), joint_names=np.array(SMPL_JOINT_NAMES),
                  model_name=np.array("synthetic"), format=np.array("noisetail-body-1"))
    if regressor:
        reg = np.zeros((24, num_verts))
        for j in range(24):
            reg[j, 6 * j:6 * j + 6] = 1 / 6
        arrays["J_regressor"] = reg.astype(np.float32)
    else:
        arrays["J_template"] = joints.astype(np.float32)
        arrays["jointdirs"] = rng.normal(0, 0.01, (24, 3, NUM_BETAS)).astype(np.float32)
    if with_posedirs:
        arrays["posedirs"] = rng.normal(0, 0.002, (num_verts, 3, 9 * 23)).astype(np.float32)
    return arrays


def synthetic_body(**kwargs) -> BodyModel:
    return BodyModel.from_arrays(synthetic_body_arrays(**kwargs), "synthetic")


def random_pose(rng, batch: int, scale: float = 0.4) -> np.ndarray:
    return rng.normal(0, scale, (batch, 24, 3))
