"""BVH export of a solved skeleton: Euler conversions and a write/read forward-kinematics round trip."""

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.export_bvh import euler_to_matrix, matrix_to_euler, read_bvh, write_bvh
from noisetail_addon.core.rotations import axis_angle_to_matrix


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "ZYX", "YXZ"])
def test_euler_round_trip(order):
    rot = axis_angle_to_matrix(np.random.default_rng(0).normal(0, 1.2, (200, 3)))
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(rot, order), order), rot, atol=1e-12)


def test_bvh_round_trip_reproduces_the_body(tmp_path):
    body = load_body()
    rng = np.random.default_rng(1)
    poses, trans, betas = rng.normal(0, 0.5, (7, 24, 3)), rng.normal(0, 1, (7, 3)), rng.normal(size=16)
    path = tmp_path / "take.bvh"
    write_bvh(path, body=body, poses=poses, trans=trans, betas=betas, fps=120.0)
    motion = read_bvh(path)
    assert motion.names[0] == "pelvis" and set(motion.names) == set(body.joint_names)
    assert abs(motion.frame_time - 1 / 120) < 1e-7 and motion.motion.shape[0] == 7
    order = [motion.names.index(n) for n in body.joint_names]
    truth = body.forward(betas, poses, trans)
    np.testing.assert_allclose(motion.world_positions()[:, order] / 100.0, truth.joints, atol=1e-6)  # written in cm
    np.testing.assert_allclose(motion.local_rotations()[:, order], axis_angle_to_matrix(poses), atol=1e-5)
    try:  # an independent reader (training's corpus tools), when importable
        from training.data.bvh import read_bvh as training_read_bvh
    except ImportError:
        return
    other = training_read_bvh(path, scale=0.01)
    _, positions = other.forward()
    names = list(other.joint_names)
    np.testing.assert_allclose(positions[:, [names.index(n) for n in body.joint_names]], truth.joints, atol=1e-5)
