"""Cheap checks on the committed free default body (noisetail_addon/assets/bodies/anny24.npz).

Reads only the .npz: the ``anny`` package that generated it is not needed here
(regenerate with ``python -m training.bodies.anny_to_smpl --out ...``).
"""

from pathlib import Path

import numpy as np
import pytest

BODY_PATH = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "bodies" / "anny24.npz"

FORMAT_TAG = "noisetail-body-1"
SHAPE_COMPONENT_COUNT = 16
JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
REQUIRED_ARRAYS = {
    "v_template": np.float32,
    "faces": np.int32,
    "shapedirs": np.float32,
    "J_template": np.float32,
    "jointdirs": np.float32,
    "weights": np.float32,
    "parents": np.int32,
}

X, Y, Z = 0, 1, 2
HEIGHT_RANGE_M = (1.5, 2.0)
WEIGHT_SUM_TOLERANCE = 1e-5
# Arms horizontal in the T-pose: the wrist at shoulder height, to within this.
ARM_LEVEL_TOLERANCE_M = 0.08
# The feet stand on y = 0 at beta = 0, to within this.
FLOOR_TOLERANCE_M = 0.01
# beta ~ N(0, I) must stay human: heights of random bodies within this range.
RANDOM_BODY_HEIGHT_RANGE_M = (1.3, 2.2)
RANDOM_BODY_COUNT = 32


@pytest.fixture(scope="module")
def body():
    with np.load(BODY_PATH) as data:
        return {key: data[key] for key in data.files}


def joint(body, name):
    return body["J_template"][JOINT_NAMES.index(name)]


def test_format_and_names(body):
    assert str(body["format"]) == FORMAT_TAG
    assert str(body["model_name"]) == "anny24"
    assert str(body["notice"]).strip()


def test_keys_dtypes_and_shapes(body):
    for key, dtype in REQUIRED_ARRAYS.items():
        assert body[key].dtype == dtype, key
    vertex_count = body["v_template"].shape[0]
    joint_count = len(JOINT_NAMES)
    assert body["v_template"].shape == (vertex_count, 3)
    assert body["faces"].ndim == 2 and body["faces"].shape[1] == 3
    assert body["faces"].min() >= 0 and body["faces"].max() < vertex_count
    assert body["shapedirs"].shape == (vertex_count, 3, SHAPE_COMPONENT_COUNT)
    assert body["J_template"].shape == (joint_count, 3)
    assert body["jointdirs"].shape == (joint_count, 3, SHAPE_COMPONENT_COUNT)
    assert body["weights"].shape == (vertex_count, joint_count)
    assert "posedirs" not in body
    for key in REQUIRED_ARRAYS:
        assert np.isfinite(body[key]).all(), key


def test_joint_names_and_parents(body):
    assert tuple(str(name) for name in body["joint_names"]) == JOINT_NAMES
    assert tuple(int(parent) for parent in body["parents"]) == SMPL_PARENTS


def test_weights_are_convex(body):
    weights = body["weights"]
    assert weights.min() >= 0
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=WEIGHT_SUM_TOLERANCE)


def test_height_and_floor(body):
    up = body["v_template"][:, Y]
    low, high = HEIGHT_RANGE_M
    assert low <= up.max() - up.min() <= high
    assert abs(up.min()) < FLOOR_TOLERANCE_M


def test_random_shapes_stay_plausible(body):
    betas = np.random.default_rng(0).standard_normal((RANDOM_BODY_COUNT, SHAPE_COMPONENT_COUNT))
    up = body["v_template"][None, :, Y] + np.einsum("vs,ns->nv", body["shapedirs"][:, Y], betas)
    heights = up.max(axis=1) - up.min(axis=1)
    low, high = RANDOM_BODY_HEIGHT_RANGE_M
    assert ((heights > low) & (heights < high)).all()


def test_left_is_plus_x(body):
    for name in JOINT_NAMES:
        if name.startswith("left_"):
            assert joint(body, name)[X] > 0, name
            np.testing.assert_allclose(joint(body, name.replace("left_", "right_"))[X], -joint(body, name)[X], atol=1e-3)


def test_faces_plus_z(body):
    for side in ("left", "right"):
        assert joint(body, f"{side}_foot")[Z] > joint(body, f"{side}_ankle")[Z]
    # The nose (frontmost point above the neck) is in front of the head joint.
    vertices = body["v_template"]
    head_vertices = vertices[vertices[:, Y] > joint(body, "neck")[Y]]
    assert head_vertices[:, Z].max() > joint(body, "head")[Z]


def test_arms_horizontal(body):
    for side in ("left", "right"):
        assert abs(joint(body, f"{side}_wrist")[Y] - joint(body, f"{side}_shoulder")[Y]) < ARM_LEVEL_TOLERANCE_M
        assert abs(joint(body, f"{side}_hand")[X]) > abs(joint(body, f"{side}_elbow")[X]) > abs(joint(body, f"{side}_shoulder")[X])


def test_joints_inside_body_bounds(body):
    vertices = body["v_template"]
    assert (body["J_template"] > vertices.min(axis=0)).all()
    assert (body["J_template"] < vertices.max(axis=0)).all()
    # The leg chain runs downwards.
    for side in ("left", "right"):
        heights = [joint(body, f"{side}_{name}")[Y] for name in ("hip", "knee", "ankle")]
        assert heights[0] > heights[1] > heights[2]


def test_normals_point_outwards(body):
    vertices, faces = body["v_template"].astype(np.float64), body["faces"]
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    outward = corners.mean(axis=1) - vertices.mean(axis=0)
    assert np.einsum("fc,fc->f", normals, outward).mean() > 0
