"""Marker extraction from ToF frames: sub-pixel centres, contour depth, MAD rejection, input checks."""

import numpy as np
import pytest

from noisetail_addon.core.sensors import ExtractOptions, Intrinsics, MarkerExtractor, SensorDataError, extract_markers
from noisetail_addon.core.sensors.camera import rigid_fit, RigidTransform

INTR = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
SATURATION = 65535.0


def blob_frame(centres, depth_m=2.0, background=300.0, peak=4 * SATURATION, radius_px=1.5, halo=0.7,
               intr=INTR, noise=0.0, seed=0):
    """IR with saturated discs and an exponential bloom at sub-pixel ``centres``; depth = the
    markers' depth around them, 0 where saturated (as the device does)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    ir = np.full(u.shape, background, dtype=np.float64)
    for cu, cv in centres:
        d = np.hypot(u - cu, v - cv)
        ir += peak * np.exp(-np.maximum(d - radius_px, 0.0) / halo)
    if noise:
        ir += rng.normal(0, noise, ir.shape)
    depth = np.full(u.shape, depth_m * 1000.0)
    depth[ir >= SATURATION] = 0
    return np.clip(ir, 0, SATURATION).astype(np.uint16), depth.astype(np.uint16)


def test_subpixel_centres_and_depth():
    rng = np.random.default_rng(1)
    centres = np.stack([rng.uniform(10, 150, 12), rng.uniform(10, 110, 12)], axis=1)
    # Keep them apart so the blobs do not merge.
    centres = centres[np.all((np.linalg.norm(centres[:, None] - centres[None], axis=-1) > 12) | np.eye(12, dtype=bool), axis=1)]
    ir, depth = blob_frame(centres, noise=20.0)
    obs = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0))
    assert len(obs) == len(centres)
    dist = np.linalg.norm(obs.pixels[:, None] - centres[None], axis=-1)
    assert dist.min(axis=0).max() < 0.05, dist.min(axis=0)   # sub-pixel: better than 1/20 px
    assert np.allclose(obs.positions[:, 2], 2.0, atol=1e-6)
    # The position is the ray through the sub-pixel centre at that depth.
    expected = INTR.backproject(obs.pixels[:, 0], obs.pixels[:, 1], np.full(len(obs), 2.0))
    assert np.allclose(obs.positions, expected)
    assert (obs.samples >= 8).all() and (obs.inliers == obs.samples).all()


def test_marker_radius_moves_centre_along_ray():
    ir, depth = blob_frame([(80.3, 60.7)])
    near = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0)).positions[0]
    far = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.007)).positions[0]
    assert np.isclose(np.linalg.norm(far) - np.linalg.norm(near), 0.007)
    assert np.allclose(np.cross(near, far), 0.0, atol=1e-9)


def test_mad_rejects_flying_pixels():
    ir, depth = blob_frame([(70.4, 50.2)])
    rng = np.random.default_rng(3)
    # Flying pixels: a third of the contour samples read somewhere between the marker (2 m) and the wall (4 m).
    bright = ir >= 16000
    ring = np.zeros_like(bright)
    ring[1:-1, 1:-1] = (bright[2:, 1:-1] | bright[:-2, 1:-1] | bright[1:-1, 2:] | bright[1:-1, :-2])[:, :] & ~bright[1:-1, 1:-1]
    ring |= bright & ~(np.roll(bright, 1, 0) & np.roll(bright, -1, 0) & np.roll(bright, 1, 1) & np.roll(bright, -1, 1))
    rows, cols = np.nonzero(ring & (depth > 0))
    pick = rng.random(len(rows)) < 0.33
    depth[rows[pick], cols[pick]] = rng.uniform(2300, 4000, pick.sum()).astype(np.uint16)
    robust = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0))
    naive = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0, mad_k=1e9))
    assert len(robust) == len(naive) == 1
    assert abs(robust.positions[0, 2] - 2.0) < 0.002
    assert abs(naive.positions[0, 2] - 2.0) > 0.1
    assert robust.inliers[0] < robust.samples[0]
    assert robust.inliers[0] >= robust.samples[0] - pick.sum()


def test_ring_and_position_modes_agree_on_clean_frames():
    ir, depth = blob_frame([(40.2, 30.9), (120.6, 90.1)])
    ref = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0)).positions
    for ring in ("inner", "outer", "both"):
        for position in ("ray", "mean"):
            got = extract_markers(ir, depth, INTR, ExtractOptions(ring=ring, position=position, marker_radius=0.0))
            assert len(got) == 2
            assert np.abs(got.positions - ref).max() < 0.003, (ring, position)


def test_float_depth_in_metres_with_nan():
    ir, depth = blob_frame([(80.0, 60.0)])
    metres = depth.astype(np.float64) / 1000.0
    metres[depth == 0] = np.nan
    obs = extract_markers(ir, metres, INTR, ExtractOptions(marker_radius=0.0))
    assert len(obs) == 1 and np.isclose(obs.positions[0, 2], 2.0)


def test_blob_without_depth_is_rejected_and_counted():
    ir, depth = blob_frame([(80.0, 60.0), (30.0, 30.0)])
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    depth[np.hypot(u - 30, v - 30) < 9] = 0  # no depth anywhere near the second marker
    obs = extract_markers(ir, depth, INTR)
    assert len(obs) == 1
    assert obs.rejected == {"no_depth": 1}


def test_marker_at_image_border():
    ir, depth = blob_frame([(0.4, 59.0)])
    obs = extract_markers(ir, depth, INTR, ExtractOptions(marker_radius=0.0))
    assert len(obs) == 1 and np.isclose(obs.positions[0, 2], 2.0)


def test_empty_and_flooded_frames():
    ir = np.full(INTR.shape, 100, np.uint16)
    depth = np.full(INTR.shape, 2000, np.uint16)
    assert len(extract_markers(ir, depth, INTR)) == 0
    flooded = extract_markers(np.full(INTR.shape, 65535, np.uint16), depth, INTR,
                              ExtractOptions(max_bright_pixels=1000))
    assert len(flooded) == 0 and flooded.rejected == {"flooded_frame": 1}
    big = extract_markers(np.full(INTR.shape, 65535, np.uint16), depth, INTR)
    assert len(big) == 0 and big.rejected == {"area": 1}  # one blob far larger than a marker


def test_extractor_reuses_scratch_between_frames():
    ex = MarkerExtractor(INTR)
    a = blob_frame([(40.2, 30.9)])
    b = blob_frame([(100.5, 80.5), (20.5, 90.5)])
    first = ex(*a)
    second = ex(*b)
    again = ex(*a)
    assert len(first) == 1 and len(second) == 2
    assert np.allclose(first.positions, again.positions)


@pytest.mark.parametrize("make, field", [
    (lambda: (np.zeros((2, 120, 160)), np.zeros((120, 160))), "ir"),
    (lambda: (np.zeros((120, 160)), np.zeros((120, 161))), "depth"),
    (lambda: (np.zeros((100, 160)), np.zeros((100, 160))), "ir"),          # not the intrinsics' size
    (lambda: (np.zeros((0, 160)), np.zeros((0, 160))), "ir"),              # empty image
    (lambda: (np.zeros((120, 160), dtype=object), np.zeros((120, 160))), "ir"),
])
def test_malformed_frames_name_the_field(make, field):
    ir, depth = make()
    with pytest.raises(SensorDataError) as err:
        extract_markers(ir, depth, INTR)
    assert err.value.field.startswith(field), err.value


@pytest.mark.parametrize("kwargs, field", [
    (dict(fx=float("nan")), "intrinsics.fx"),
    (dict(cy=float("inf")), "intrinsics.cy"),
    (dict(fy=-1.0), "intrinsics.fy"),
    (dict(width=0), "intrinsics.width"),
    (dict(height=12.5), "intrinsics.height"),
])
def test_bad_intrinsics_name_the_field(kwargs, field):
    values = dict(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5)
    values.update(kwargs)
    with pytest.raises(SensorDataError) as err:
        Intrinsics(**values)
    assert err.value.field == field
    assert field in str(err.value)


def test_bad_options_name_the_field():
    for kwargs, field in ((dict(ring="middle"), "ring"), (dict(position="centroid"), "position"),
                          (dict(mad_k=0.0), "mad_k"), (dict(threshold=float("nan")), "threshold"),
                          (dict(min_samples=0), "min_samples"), (dict(max_depth=20.0), "max_depth")):
        with pytest.raises(SensorDataError) as err:
            ExtractOptions(**kwargs)
        assert err.value.field == field


def test_rigid_fit_and_transforms():
    rng = np.random.default_rng(0)
    truth = RigidTransform.from_rotvec(rng.normal(size=3), rng.normal(size=3))
    pts = rng.normal(size=(20, 3))
    fit = rigid_fit(pts, truth.apply(pts))
    assert np.allclose(fit.rotation, truth.rotation) and np.allclose(fit.translation, truth.translation)
    assert np.allclose((truth @ truth.inverse()).matrix, np.eye(4))
    cam = RigidTransform.look_at([0, 2, 3], [0, 1, 0])
    # Looking at the target: it projects onto the principal point, in front of the camera.
    target_cam = cam.inverse().apply(np.array([[0.0, 1.0, 0.0]]))[0]
    assert target_cam[2] > 0 and np.allclose(target_cam[:2], 0, atol=1e-12)
    # Image y points down: a point above the target has negative camera y.
    assert cam.inverse().apply(np.array([[0.0, 1.5, 0.0]]))[0, 1] < 0
