"""Labeled trajectories of a tracking solve (core.io.labeled): the MarkerTake, C3D / TRC / CSV
round trips with the gap-filled samples flagged (C3D residual 0, TRC / CSV sidecar), the errors,
the per-label colours, and write_c3d's per-sample residuals."""

import struct

import numpy as np
import pytest

from noisetail_addon.core.io import MarkerTake, read_take, write_c3d
from noisetail_addon.core.io.labeled import (C3D_GROUP, UNASSIGNED_COLOUR, _append_c3d_group, label_colours,
                                             labeled_take, marker_palette, read_filled_sidecar, sidecar_path,
                                             write_labeled_take)
from noisetail_addon.core.pipeline import SolveResult

MARKERS = ["LFHD", "RFHD", "LBHD", "RBHD"]
JOINTS = ["pelvis", "head"]
FPS = 120.0
FIRST = 37


def labeled_result(num_frames=6, num_points=7, seed=0, labeled=True):
    """A small synthetic tracking-solve result: 4 markers (+2 joints), 7 raw points per frame
    (markers shuffled, the rest ghosts), some markers gap-filled, frame 3 not solved."""
    rng = np.random.default_rng(seed)
    num_markers, num_landmarks = len(MARKERS), len(MARKERS) + len(JOINTS)
    body = rng.normal(scale=0.3, size=(num_frames, num_landmarks, 3)) + [0.0, 1.2, 0.0]  # solved body landmarks
    marker_points = body[:, :num_markers] + rng.normal(scale=0.004, size=(num_frames, num_markers, 3))
    filled = np.zeros((num_frames, num_markers), dtype=bool)
    filled[1, 2] = filled[2, [0, 3]] = filled[4, 1] = True
    marker_points[filled] = body[:, :num_markers][filled]
    status = np.array(["ok"] * num_frames, dtype=object)
    status[3] = "too_few_landmarks"
    marker_points[3] = np.nan
    filled[3] = False
    point_labels = np.full((num_frames, num_points), -1)
    for f in range(num_frames):
        if status[f] != "ok":
            continue
        observed = np.flatnonzero(~filled[f])
        slots = rng.permutation(num_points)[:len(observed)]
        point_labels[f, slots] = observed
    result = SolveResult(
        poses=np.zeros((num_frames, 24, 3)), trans=np.zeros((num_frames, 3)), betas=np.zeros(10),
        mocap_framerate=FPS, frames=FIRST + np.arange(num_frames), landmarks=body.copy(),
        fitted_landmarks=body, landmark_labels=MARKERS + JOINTS, sigma=np.full((num_frames, num_landmarks), 0.01),
        residuals=np.full((num_frames, num_landmarks), 0.004), status=status.astype(str), layout_name="test4",
        source_path="/takes/raw_take.c3d")
    if labeled:
        result.point_labels = point_labels
        result.marker_points = marker_points
        result.marker_filled = filled
        result.label_confidence = np.where(point_labels >= 0, 0.9, np.nan)[:, :num_markers]
        result.frame_track = np.array(["tracked"] * num_frames)
    return result


def c3d_residual_words(path):
    """Word 4 of every point (Intel float file), decoded as the C3D guide says: the float is a
    signed integer whose low byte is the residual (x |POINT:SCALE|) and high byte the camera mask.
    Read straight from the bytes: ezc3d 1.7.2 takes the high byte as the residual."""
    data = path.read_bytes()
    (num_points,), (first, last) = struct.unpack_from("<H", data, 2), struct.unpack_from("<HH", data, 6)
    scale = struct.unpack_from("<f", data, 12)[0]
    data_start = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    values = np.frombuffer(data, "<f4", count=(last - first + 1) * num_points * 4, offset=data_start)
    words = values.reshape(last - first + 1, num_points, 4)[..., 3].astype(np.int64)
    return words, abs(scale)


def test_labeled_take_fields():
    result = labeled_result()
    take, filled = labeled_take(result)
    assert take.labels == MARKERS and take.fps == FPS and take.first_frame == FIRST
    assert take.source_path == "/takes/raw_take.c3d" and take.points.shape == (6, 4, 3)
    np.testing.assert_array_equal(filled, result.marker_filled)
    np.testing.assert_array_equal(take.valid, result.status == "ok")
    np.testing.assert_allclose(take.points[take.valid], result.marker_points[take.valid])


def test_c3d_round_trip_flags_filled_samples_with_residual_zero(tmp_path):
    result = labeled_result()
    path = tmp_path / "labeled.c3d"
    assert write_labeled_take(path, result) == [path]
    take = read_take(path)
    assert take.labels == MARKERS and take.fps == FPS and take.first_frame == FIRST
    assert take.source_units == "mm" and take.source_up_axis == "z"
    solved = result.status == "ok"
    np.testing.assert_array_equal(take.valid, solved)
    np.testing.assert_allclose(take.points[solved], result.marker_points[solved], atol=1e-6)  # float32 mm

    words, step = c3d_residual_words(path)
    assert step == 1.0  # 1 mm residual steps
    np.testing.assert_array_equal(words[~solved], -1)
    np.testing.assert_array_equal(words[solved] == 0, result.marker_filled[solved])  # residual 0: gap-filled
    observed = solved[:, None] & ~result.marker_filled
    distance_mm = np.linalg.norm(result.marker_points - result.fitted_landmarks[:, :4], axis=2) * 1e3
    assert (words[observed] >= 1).all() and (words[observed] >> 8 == 0).all()  # camera mask 0
    np.testing.assert_array_equal(words[observed], np.clip(np.rint(distance_mm[observed]), 1, 255))

    ezc3d = pytest.importorskip("ezc3d")
    c3d = ezc3d.c3d(str(path))
    assert c3d["parameters"]["POINT"]["LABELS"]["value"] == MARKERS
    points = c3d["data"]["points"][:3].transpose(2, 1, 0)  # (F, M, 3) mm, Z up
    assert np.isnan(points[3]).all() and np.isfinite(points[solved]).all()
    group = c3d["parameters"][C3D_GROUP]
    assert any("residual 0: gap-filled" in line for line in group["RESIDUALS"]["value"])
    assert group["LAYOUT"]["value"] == ["test4"] and group["SOURCE"]["value"] == ["/takes/raw_take.c3d"]


def test_c3d_group_that_needs_a_new_parameter_block(tmp_path):
    take = MarkerTake(points=np.random.default_rng(1).normal(size=(5, 3, 3)), fps=60.0, labels=["a", "b", "c"])
    path = tmp_path / "grown.c3d"
    write_c3d(path, take, units="mm")
    before = path.read_bytes()
    _append_c3d_group(path, "EXTRA", "a long group", [("TEXT", "filler", [f"line {i} " + "x" * 200 for i in range(6)])])
    after = path.read_bytes()
    assert struct.unpack_from("<H", after, 16)[0] > struct.unpack_from("<H", before, 16)[0]  # data moved
    back = read_take(path)
    np.testing.assert_allclose(back.points, take.points, atol=1e-6)
    ezc3d = pytest.importorskip("ezc3d")
    c3d = ezc3d.c3d(str(path))
    assert len(c3d["parameters"]["EXTRA"]["TEXT"]["value"]) == 6
    assert c3d["parameters"]["POINT"]["DATA_START"]["value"][0] == struct.unpack_from("<H", after, 16)[0]


@pytest.mark.parametrize("suffix", [".trc", ".csv"])
def test_text_round_trips_with_filled_sidecar(tmp_path, suffix):
    result = labeled_result()
    path = tmp_path / f"labeled{suffix}"
    written = write_labeled_take(path, result)
    assert written == [path, tmp_path / "labeled_filled.csv"] and sidecar_path(path) == written[1]
    take = read_take(path, **({"fps": FPS} if suffix == ".csv" else {}))
    assert take.labels == MARKERS and take.first_frame == FIRST
    solved = result.status == "ok"
    np.testing.assert_array_equal(take.valid, solved)
    np.testing.assert_allclose(take.points[solved], result.marker_points[solved], atol=1e-9)
    frames, labels, filled = read_filled_sidecar(path)
    assert labels == MARKERS
    np.testing.assert_array_equal(frames, result.frames)
    np.testing.assert_array_equal(filled, result.marker_filled)
    assert read_filled_sidecar(written[1])[2].sum() == result.marker_filled.sum()


def test_units_and_up_axis_overrides(tmp_path):
    result = labeled_result()
    write_labeled_take(tmp_path / "m.trc", result, units="m", up_axis="z")
    take = read_take(tmp_path / "m.trc", up_axis="z")
    assert take.source_units == "m"
    solved = result.status == "ok"
    np.testing.assert_allclose(take.points[solved], result.marker_points[solved], atol=1e-9)


def test_unknown_suffix_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"out\.fbx.*'\.fbx'.*\.c3d, \.csv, \.trc"):
        write_labeled_take(tmp_path / "out.fbx", labeled_result())
    with pytest.raises(ValueError, match="no extension"):
        write_labeled_take(tmp_path / "out", labeled_result())
    assert not list(tmp_path.iterdir())


def test_result_without_labeling_is_a_clear_error(tmp_path):
    result = labeled_result(labeled=False)
    with pytest.raises(ValueError, match="did not label"):
        labeled_take(result)
    with pytest.raises(ValueError, match="did not label"):
        write_labeled_take(tmp_path / "out.c3d", result)
    nothing = labeled_result()
    nothing.marker_points[:] = np.nan
    with pytest.raises(ValueError, match="nothing to export"):
        labeled_take(nothing)


def test_saved_and_loaded_result_exports_the_same(tmp_path):
    result = labeled_result()
    result.save(tmp_path / "result.npz")
    loaded = SolveResult.load(tmp_path / "result.npz")
    take, filled = labeled_take(loaded)
    np.testing.assert_array_equal(filled, result.marker_filled)
    np.testing.assert_allclose(take.points[take.valid], result.marker_points[take.valid], atol=1e-6)


def test_label_colours():
    labels = np.array([[0, 1, -1, 3], [3, -1, 0, 2]])
    colours = label_colours(labels, 4)
    assert colours.shape == (2, 4, 4) and colours.dtype == np.float32
    np.testing.assert_allclose(colours[0, 2], UNASSIGNED_COLOUR, rtol=1e-6)
    np.testing.assert_array_equal(colours[0, 0], colours[1, 2])  # same marker, same colour in every frame
    np.testing.assert_array_equal(colours[0, 3], colours[1, 0])
    palette = marker_palette(41)
    assert palette.shape == (41, 4) and (palette >= 0).all() and (palette <= 1).all()
    np.testing.assert_array_equal(palette[:4], marker_palette(4))  # stable whatever the layout size
    distances = np.linalg.norm(palette[:, None, :3] - palette[None, :, :3], axis=2)
    assert distances[~np.eye(41, dtype=bool)].min() > 0.02
    assert np.linalg.norm(palette[:, :3] - np.asarray(UNASSIGNED_COLOUR[:3]), axis=1).min() > 0.1
    with pytest.raises(ValueError, match="point labels"):
        label_colours(np.array([[0, 4]]), 4)


def test_write_c3d_residuals(tmp_path):
    take = MarkerTake(points=np.random.default_rng(2).normal(size=(3, 4, 3)), fps=100.0, labels=list("abcd"))
    take.points[0, 1] = np.nan
    residuals = np.array([[2.4, 5.0, 0.0, 0.3], [300.0, -1.0, np.nan, 7.6], [0.0, 0.0, 1.0, 2.0]])
    path = tmp_path / "res.c3d"
    write_c3d(path, take, units="mm", residuals=residuals)
    words, step = c3d_residual_words(path)
    np.testing.assert_array_equal(words, [[2, -1, 0, 1], [255, -1, -1, 8], [0, 0, 1, 2]])
    back = read_take(path)
    np.testing.assert_array_equal(back.visible, words >= 0)
    np.testing.assert_allclose(back.points[words >= 0], take.points[words >= 0], atol=1e-6)
    write_c3d(path, take, units="mm", integer_scale=0.5, residuals=residuals)  # int16: steps of 0.5 mm
    data = path.read_bytes()
    start = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    int_words = np.frombuffer(data, "<i2", count=3 * 4 * 4, offset=start).reshape(3, 4, 4)[..., 3]
    np.testing.assert_array_equal(int_words, [[5, -1, 0, 1], [255, -1, -1, 15], [0, 0, 2, 4]])
    with pytest.raises(ValueError, match="residuals"):
        write_c3d(path, take, residuals=np.zeros((3, 3)))
