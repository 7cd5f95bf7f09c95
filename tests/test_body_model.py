import numpy as np
import pytest

from noisetail_addon.core import rotations
from noisetail_addon.core.body import BodyFileError, BodyModel, vertex_normals
from noisetail_addon.core.layouts import Layout, LayoutError, LayoutLandmarks, LayoutMarker

from synthetic_body import NUM_BETAS, random_pose, synthetic_body, synthetic_body_arrays


def test_zero_pose_reproduces_template():
    body = synthetic_body()
    out = body.forward(np.zeros(NUM_BETAS), np.zeros((1, 24, 3)), vertex_ids="all")
    np.testing.assert_allclose(out.vertices[0], body.v_template, atol=1e-12)
    np.testing.assert_allclose(out.joints[0], body.J_template, atol=1e-12)
    trans = np.array([0.1, -0.2, 0.3])
    moved = body.forward(None, None, trans, vertex_ids="all")
    np.testing.assert_allclose(moved.vertices[0], body.v_template + trans, atol=1e-12)


def test_subset_path_equals_full_path():
    body = synthetic_body()
    rng = np.random.default_rng(1)
    betas, pose, trans = rng.normal(size=NUM_BETAS), random_pose(rng, 3), rng.normal(size=(3, 3))
    full = body.forward(betas, pose, trans, vertex_ids="all")
    ids = np.array([5, 17, 40, 99, 120])
    subset = body.forward(betas, pose, trans, vertex_ids=ids)
    joints_only = body.forward(betas, pose, trans)
    np.testing.assert_allclose(subset.vertices, full.vertices[:, ids], atol=1e-12)
    np.testing.assert_allclose(joints_only.joints, full.joints, atol=1e-12)
    assert joints_only.vertices is None


def test_batched_equals_per_frame():
    body = synthetic_body()
    rng = np.random.default_rng(2)
    betas, pose, trans = rng.normal(size=(4, NUM_BETAS)), random_pose(rng, 4), rng.normal(size=(4, 3))
    batched = body.forward(betas, pose, trans, vertex_ids="all")
    for i in range(4):
        single = body.forward(betas[i], pose[i:i + 1], trans[i], vertex_ids="all")
        np.testing.assert_allclose(single.vertices[0], batched.vertices[i], atol=1e-12)
        np.testing.assert_allclose(single.joints[0], batched.joints[i], atol=1e-12)


def test_matrix_and_axis_angle_pose_agree():
    body = synthetic_body()
    rng = np.random.default_rng(3)
    pose = random_pose(rng, 2)
    a = body.forward(None, pose, vertex_ids="all").vertices
    b = body.forward(None, rotations.axis_angle_to_matrix(pose), vertex_ids="all").vertices
    c = body.forward(None, pose.reshape(2, -1), vertex_ids="all").vertices
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a, c, atol=1e-12)


def test_rigid_child_chain_keeps_bone_lengths():
    body = synthetic_body(with_posedirs=False)
    rng = np.random.default_rng(4)
    rest = body.rest_joints()[0]
    posed = body.forward(None, random_pose(rng, 1, 1.0)).joints[0]
    for j in range(1, 24):
        p = body.parents[j]
        assert np.isclose(np.linalg.norm(posed[j] - posed[p]), np.linalg.norm(rest[j] - rest[p]))


def test_regressor_form_matches_shaped_mesh():
    arrays = synthetic_body_arrays(regressor=True)
    body = BodyModel.from_arrays(arrays)
    betas = np.random.default_rng(5).normal(size=NUM_BETAS)
    expected = arrays["J_regressor"].astype(float) @ body.shaped_vertices(betas)[0]
    np.testing.assert_allclose(body.rest_joints(betas)[0], expected, atol=1e-9)


def test_rotation_round_trips():
    rng = np.random.default_rng(6)
    aa = rng.normal(0, 1.0, (100, 3))
    aa = aa[np.linalg.norm(aa, axis=1) < np.pi - 1e-3]
    mats = rotations.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(rotations.matrix_to_axis_angle(mats), aa, atol=1e-9)
    q = rotations.matrix_to_quaternion(mats)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(q), mats, atol=1e-9)
    tiny = np.array([[1e-9, 0, 0]])
    np.testing.assert_allclose(rotations.axis_angle_to_matrix(tiny)[0], np.eye(3), atol=1e-8)


def test_bad_body_arrays_are_named():
    arrays = synthetic_body_arrays()
    del arrays["weights"]
    with pytest.raises(BodyFileError, match="weights"):
        BodyModel.from_arrays(arrays, "broken.npz")
    arrays = synthetic_body_arrays()
    arrays["faces"] = arrays["faces"] + 10_000
    with pytest.raises(BodyFileError, match="faces"):
        BodyModel.from_arrays(arrays, "broken.npz")


def _layout(vertices, joints=("pelvis", "left_wrist")):
    return Layout("test", "synthetic", [LayoutMarker(f"M{i}", int(v), 0.01) for i, v in enumerate(vertices)],
                  list(joints))


def test_landmarks_subset_matches_full_mesh_normals():
    body = synthetic_body()
    rng = np.random.default_rng(7)
    layout = _layout([3, 30, 77, 101])
    marks = LayoutLandmarks(body, layout)
    betas, pose, trans = rng.normal(size=NUM_BETAS), random_pose(rng, 2), rng.normal(size=(2, 3))
    result = marks.compute(betas, pose, trans)
    full = body.forward(betas, pose, trans, vertex_ids="all")
    normals = vertex_normals(full.vertices, body.faces)[:, layout.vertex_ids]
    expected = full.vertices[:, layout.vertex_ids] + 0.01 * normals
    np.testing.assert_allclose(result.markers, expected, atol=1e-12)
    np.testing.assert_allclose(result.joints, full.joints[:, [0, 20]], atol=1e-12)
    assert result.landmarks.shape == (2, 6, 3) and marks.labels[-1] == "left_wrist"
    # Only the markers' one-ring is skinned, not the mesh.
    assert len(marks.support_vertices) < body.num_vertices / 4


def test_layout_vertex_out_of_range_is_refused_by_name():
    body = synthetic_body()
    with pytest.raises(LayoutError, match=r"'M1'.*vertex 5000"):
        LayoutLandmarks(body, _layout([3, 5000]))
    with pytest.raises(LayoutError, match="joint 'nose'"):
        LayoutLandmarks(body, _layout([3], joints=["nose"]))


def test_layout_schema_names_bad_entry(tmp_path):
    good = {"name": "x", "body": "synthetic", "markers": [{"label": "A", "vertex": 1}], "joints": []}
    layout = Layout.from_dict(good)
    layout.save(tmp_path / "x.json")
    from noisetail_addon.core.layouts import load_layout
    assert load_layout(tmp_path / "x.json").marker_labels == ["A"]
    bad = dict(good, markers=[{"label": "A", "vertex": 1}, {"label": "B", "vertex": "7"}])
    with pytest.raises(LayoutError, match="marker 1 'B'.*vertex"):
        Layout.from_dict(bad, "bad.json")
    bad = dict(good, markers=[{"label": "A", "vertex": 1, "distance_from_skin": 9.5}])
    with pytest.raises(LayoutError, match="distance_from_skin"):
        Layout.from_dict(bad, "bad.json")
    with pytest.raises(LayoutError, match="missing field 'markers'"):
        Layout.from_dict({"name": "x", "body": "y"}, "bad.json")
