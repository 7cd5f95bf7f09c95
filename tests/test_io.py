"""Recording readers/writers: the CMU reference file, round trips, and broken files."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.io import (MAX_POINTS_PER_FRAME, MarkerTake, TakeReadError, read_c3d,
                                     read_csv_take, read_npz_take, read_take, read_trc, write_c3d,
                                     write_csv_take, write_npz_take, write_take, write_trc)
from noisetail_addon.core.io import axes
from noisetail_addon.core.io.c3d import BLOCK_BYTES, HEADER_ANALOG_WORDS, HEADER_DATA_START
from noisetail_addon.core.io.take import (SKIP_FRAME_GAP, SKIP_MARKED_INVALID, SKIP_NO_VISIBLE_POINTS,
                                          SKIP_NON_FINITE, SKIP_TOO_MANY_POINTS, SKIP_TRUNCATED,
                                          SKIP_UNPARSEABLE, strip_subject_prefixes)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CMU_01_01 = SHARED / "data" / "c3d" / "01_01.c3d"
CMU_MISSING_FRACTION = 0.024  # residual -1 samples in 01_01, as counted by ezc3d
FLOAT32_TOLERANCE_M = 1e-6    # C3D stores float32 millimetres: ~1e-4 mm at 3 m


def require_cmu_file() -> Path:
    if not CMU_01_01.exists():
        pytest.skip(f"CMU reference file not found at {CMU_01_01}")
    return CMU_01_01


def ezc3d_core_points(path: Path, metres_per_unit: float) -> tuple[np.ndarray, list[str]]:
    """ezc3d's points converted by hand (Z up -> Y up, to metres), and its labels."""
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d not installed: cross-check skipped")
    recording = ezc3d.c3d(str(path))
    xyz = recording["data"]["points"][:3].transpose(2, 1, 0) * metres_per_unit  # (F, N, 3)
    core = np.stack([xyz[..., 0], xyz[..., 2], -xyz[..., 1]], axis=-1)
    return core, list(recording["parameters"]["POINT"]["LABELS"]["value"])


def synthetic_take(num_frames: int = 12, num_points: int = 5, *, labels: bool = True) -> MarkerTake:
    """Points in metres around a standing subject, some missing, one invalid (blank) frame."""
    rng = np.random.default_rng(7)
    points = rng.uniform([-1.0, 0.0, -1.0], [1.0, 2.0, 1.0], size=(num_frames, num_points, 3))
    points[2, 1] = np.nan
    points[5, :3] = np.nan
    points[7] = np.nan
    valid = np.ones(num_frames, dtype=bool)
    valid[7] = False
    names = [f"M{i}" for i in range(num_points)] if labels else None
    return MarkerTake(points=points, fps=100.0, valid=valid, labels=names, first_frame=5,
                      skipped={SKIP_NO_VISIBLE_POINTS: 1})


def assert_same_take(read: MarkerTake, original: MarkerTake, *, atol: float) -> None:
    assert read.points.shape == original.points.shape
    np.testing.assert_array_equal(np.isnan(read.points), np.isnan(original.points))
    np.testing.assert_allclose(read.points, original.points, atol=atol, equal_nan=True)
    np.testing.assert_array_equal(read.valid, original.valid)
    assert read.fps == pytest.approx(original.fps)
    assert read.first_frame == original.first_frame


# ------------------------------------------------------------------ conversion and the take


def test_z_up_to_core_is_x_z_minus_y_and_inverts():
    mm_z_up = np.array([[1000.0, 2000.0, 3000.0], [np.nan, np.nan, np.nan]])
    core = axes.to_core(mm_z_up, "MM", "Z")
    np.testing.assert_allclose(core[0], [1.0, 3.0, -2.0])
    assert np.isnan(core[1]).all()
    np.testing.assert_allclose(axes.from_core(core, "mm", "z"), mm_z_up)
    np.testing.assert_allclose(axes.to_core([[10.0, 20.0, 30.0]], "cm", "y"), [[0.1, 0.2, 0.3]])


@pytest.mark.parametrize("bad", ["furlong", "", "mmm"])
def test_unknown_units_rejected(bad):
    with pytest.raises(ValueError, match="units"):
        axes.canonical_units(bad)


def test_marker_take_validation_and_helpers():
    take = synthetic_take()
    assert (take.num_frames, take.num_points) == (12, 5)
    assert take.frame_points(2).shape == (4, 3) and not np.isnan(take.frame_points(2)).any()
    part = take.subset(frames=slice(2, 10, 2))
    assert part.num_frames == 4 and part.first_frame == 7 and part.fps == 50.0
    np.testing.assert_array_equal(part.points, take.points[2:10:2])
    with pytest.raises(ValueError, match="shape"):
        MarkerTake(points=np.zeros((3, 4)), fps=30.0)
    with pytest.raises(ValueError, match="inf"):
        MarkerTake(points=np.full((1, 1, 3), np.inf), fps=30.0)
    with pytest.raises(ValueError, match="fully NaN"):
        MarkerTake(points=np.array([[[0.0, np.nan, 1.0]]]), fps=30.0)
    with pytest.raises(ValueError, match="labels"):
        MarkerTake(points=np.zeros((1, 2, 3)), fps=30.0, labels=["a"])
    with pytest.raises(ValueError, match="fps"):
        MarkerTake(points=np.zeros((1, 2, 3)), fps=0.0)


def test_subject_prefixes_stripped_unless_ambiguous():
    assert strip_subject_prefixes(["Male:LFHD", "Male:RFHD", "C7"]) == ["LFHD", "RFHD", "C7"]
    two_subjects = ["A:LFHD", "B:LFHD"]
    assert strip_subject_prefixes(two_subjects) == two_subjects


# ----------------------------------------------------------------------- the CMU reference


def test_cmu_01_01_reads_as_documented():
    path = require_cmu_file()
    start = time.perf_counter()
    take = read_take(path)
    elapsed = time.perf_counter() - start
    print(f"\nread_c3d({path.name}): {elapsed * 1000:.1f} ms for {take.num_frames} frames x {take.num_points} points")

    assert take.fps == 120.0
    assert take.source_units == "mm" and take.source_up_axis == "z"
    assert take.num_points == 42 and len(take.labels) == 42
    assert take.labels[-1] == "RBAC-1" and "LFHD" in take.labels
    assert not any(":" in label for label in take.labels)
    missing = np.isnan(take.points[..., 0]).mean()
    assert missing == pytest.approx(CMU_MISSING_FRACTION, abs=1e-3)
    assert np.isnan(take.points[:, take.labels.index("RBAC-1"), 0]).mean() > 0.5  # mostly empty
    assert take.valid.all() and take.skipped == {}
    assert take.first_frame == 40
    # Metres with Y up: a standing subject's head markers are ~1.5-2 m above the floor.
    assert 1.3 < np.nanmedian(take.points[:, take.labels.index("LFHD"), 1]) < 2.1


def test_cmu_01_01_matches_ezc3d():
    path = require_cmu_file()
    take = read_c3d(path)
    reference, reference_labels = ezc3d_core_points(path, 1e-3)
    assert reference_labels == take.labels
    np.testing.assert_array_equal(np.isnan(reference), np.isnan(take.points))
    np.testing.assert_allclose(take.points, reference, atol=1e-6, equal_nan=True)


# ---------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("processor,integer_scale", [("intel", None), ("dec", None), ("mips", None),
                                                     ("intel", 0.1), ("dec", 0.1)])
def test_c3d_round_trip(tmp_path, processor, integer_scale):
    take = synthetic_take()
    path = tmp_path / "take.c3d"
    write_c3d(path, take, units="mm", up_axis="z", processor=processor, integer_scale=integer_scale)
    read = read_c3d(path)
    # int16 steps of 0.1 mm round to within half a step.
    assert_same_take(read, take, atol=FLOAT32_TOLERANCE_M if integer_scale is None else 0.051e-3)
    assert read.labels == take.labels and read.source_units == "mm" and read.source_up_axis == "z"
    assert read.skipped == {SKIP_NO_VISIBLE_POINTS: 1}
    if processor != "mips":  # ezc3d reads Intel and DEC only
        reference, labels = ezc3d_core_points(path, 1e-3)
        assert labels == take.labels
        np.testing.assert_array_equal(np.isnan(reference), np.isnan(read.points))
        np.testing.assert_allclose(reference, read.points, atol=1e-9, equal_nan=True)


def test_c3d_round_trip_of_cmu_file_and_prefixed_labels(tmp_path):
    original = read_c3d(require_cmu_file())
    original.labels = [f"Justin:{label}" for label in original.labels]
    path = tmp_path / "copy.c3d"
    write_take(path, original)
    read = read_take(path)
    assert read.raw_labels == original.labels
    assert read.labels == [label.split(":")[1] for label in original.labels]
    assert_same_take(read, original, atol=1e-9)


def test_c3d_unlabeled_round_trip(tmp_path):
    take = synthetic_take(labels=False)
    write_c3d(tmp_path / "u.c3d", take)
    read = read_c3d(tmp_path / "u.c3d")
    assert read.labels is None
    assert (read.source_units, read.source_up_axis) == ("m", "y")
    assert_same_take(read, take, atol=FLOAT32_TOLERANCE_M)


def test_trc_round_trip(tmp_path):
    take = synthetic_take()
    path = tmp_path / "take.trc"
    write_trc(path, take, units="mm")
    read = read_trc(path)
    assert read.labels == take.labels and read.source_units == "mm" and read.source_up_axis == "y"
    assert_same_take(read, take, atol=1e-9)
    z_up = read_trc(path, up_axis="z")  # override: same numbers, rotated
    np.testing.assert_allclose(z_up.points, axes.to_core(axes.from_core(read.points, "m", "y"), "m", "z"))


@pytest.mark.parametrize("form", ["wide", "long"])
def test_csv_round_trip(tmp_path, form):
    take = synthetic_take(labels=form == "wide")
    path = tmp_path / f"take_{form}.csv"
    write_csv_take(path, take, form=form)
    read = read_csv_take(path, fps=take.fps)
    assert read.labels == take.labels
    if form == "wide":
        assert_same_take(read, take, atol=1e-9)
    else:  # unlabeled: each frame's visible points in order, padded to the widest frame
        assert read.num_frames == take.num_frames and read.first_frame == take.first_frame
        np.testing.assert_array_equal(read.valid, take.valid)
        for index in range(take.num_frames):
            np.testing.assert_allclose(read.frame_points(index), take.frame_points(index), atol=1e-9)


def test_csv_units_and_axes_arguments(tmp_path):
    path = tmp_path / "mm.csv"
    path.write_text("frame,A_x,A_y,A_z\n1,100,200,300\n2,,,\n3,110,210,310\n")
    take = read_take(path, fps=60, units="mm", up_axis="z")
    np.testing.assert_allclose(take.points[0, 0], [0.1, 0.3, -0.2])
    assert take.valid.tolist() == [True, False, True]


def test_npz_round_trip_and_markers_alias(tmp_path):
    take = synthetic_take()
    write_npz_take(tmp_path / "take.npz", take)
    read = read_npz_take(tmp_path / "take.npz")
    assert_same_take(read, take, atol=0.0)
    assert read.labels == take.labels
    np.savez(tmp_path / "alias.npz", markers=take.points[:3], fps=30.0)
    alias = read_take(tmp_path / "alias.npz")
    np.testing.assert_array_equal(alias.points, take.points[:3])
    assert alias.labels is None and alias.first_frame == 0


def test_npz_valid_flag_is_respected(tmp_path):
    points = np.zeros((4, 2, 3))
    np.savez(tmp_path / "v.npz", points=points, fps=30.0, valid=np.array([True, False, True, True]))
    take = read_npz_take(tmp_path / "v.npz")
    assert take.valid.tolist() == [True, False, True, True]
    assert take.skipped == {SKIP_MARKED_INVALID: 1}


# -------------------------------------------------------------------------- broken inputs


def written_c3d(tmp_path, take: MarkerTake | None = None, name: str = "take.c3d") -> tuple[Path, bytearray]:
    path = tmp_path / name
    write_c3d(path, take or synthetic_take(), units="mm", up_axis="z")
    return path, bytearray(path.read_bytes())


def data_start(data: bytes) -> int:
    return (struct.unpack_from("<H", data, HEADER_DATA_START)[0] - 1) * BLOCK_BYTES


def parameter_value_offset(data: bytes, name: bytes) -> int:
    """Byte offset of a POINT parameter's value (records we write: name, offset, type, dims)."""
    name_at = data.index(b"\x01" + name) + 1  # group id 1 (POINT) precedes the name
    num_dims = data[name_at + len(name) + 3]
    return name_at + len(name) + 4 + num_dims


def test_c3d_cut_in_parameter_section(tmp_path):
    path, data = written_c3d(tmp_path)
    path.write_bytes(bytes(data[:BLOCK_BYTES + 100]))
    with pytest.raises(TakeReadError, match="parameter section") as error:
        read_c3d(path)
    assert str(path) in str(error.value)


def test_c3d_cut_in_data_keeps_complete_frames(tmp_path):
    take = synthetic_take()
    path, data = written_c3d(tmp_path, take)
    frame_bytes = take.num_points * 16
    path.write_bytes(bytes(data[:data_start(data) + 9 * frame_bytes + frame_bytes // 2]))
    read = read_c3d(path)
    assert read.num_frames == 9
    assert read.skipped == {SKIP_TRUNCATED: 3, SKIP_NO_VISIBLE_POINTS: 1}
    np.testing.assert_allclose(read.points, take.points[:9], atol=FLOAT32_TOLERANCE_M)


def test_c3d_cut_before_first_frame(tmp_path):
    path, data = written_c3d(tmp_path)
    path.write_bytes(bytes(data[:data_start(data) + 10]))
    with pytest.raises(TakeReadError, match="no complete frame"):
        read_c3d(path)


def test_c3d_declared_analog_that_is_absent_is_ignored(tmp_path):
    take = synthetic_take()
    path, data = written_c3d(tmp_path, take)
    struct.pack_into("<H", data, HEADER_ANALOG_WORDS, 20)  # the CMU quirk: analog declared, not stored
    path.write_bytes(bytes(data))
    read = read_c3d(path)
    assert read.skipped == {SKIP_NO_VISIBLE_POINTS: 1}
    assert_same_take(read, take, atol=FLOAT32_TOLERANCE_M)


def test_c3d_analog_samples_are_skipped(tmp_path):
    take = synthetic_take()
    path, data = written_c3d(tmp_path, take)
    analog_words, frame_bytes, start = 6, take.num_points * 16, data_start(data)
    frames = [bytes(data[start + i * frame_bytes:start + (i + 1) * frame_bytes]) + struct.pack("<6f", *range(6))
              for i in range(take.num_frames)]
    struct.pack_into("<H", data, HEADER_ANALOG_WORDS, analog_words)
    path.write_bytes(bytes(data[:start]) + b"".join(frames))
    assert_same_take(read_c3d(path), take, atol=FLOAT32_TOLERANCE_M)


def test_c3d_wrong_magic_byte(tmp_path):
    path, data = written_c3d(tmp_path)
    data[1] = 0x51
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="not a C3D file") as error:
        read_take(path)
    assert str(path) in str(error.value) and "header" in str(error.value)


def test_c3d_wrong_parameter_block_byte(tmp_path):
    path, data = written_c3d(tmp_path)
    data[0] = 3  # points into the data section
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="processor byte"):
        read_c3d(path)


def test_c3d_zero_frames(tmp_path):
    path, data = written_c3d(tmp_path)
    first = struct.unpack_from("<H", data, 6)[0]
    struct.pack_into("<H", data, 8, first - 1)  # last frame before first
    struct.pack_into("<h", data, parameter_value_offset(data, b"FRAMES"), 0)
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="zero frames"):
        read_c3d(path)


def test_c3d_non_finite_points_skip_their_frames(tmp_path):
    take = synthetic_take()
    path, data = written_c3d(tmp_path, take)
    start, frame_bytes = data_start(data), take.num_points * 16
    struct.pack_into("<f", data, start + 3 * frame_bytes + 4, float("inf"))
    struct.pack_into("<f", data, start + 4 * frame_bytes + 16 + 8, float("nan"))
    path.write_bytes(bytes(data))
    read = read_c3d(path)
    assert read.skipped == {SKIP_NON_FINITE: 2, SKIP_NO_VISIBLE_POINTS: 1}
    assert not read.valid[3] and not read.valid[4] and np.isnan(read.points[3:5]).all()
    assert read.valid[[0, 1, 2, 5, 6]].all()


def test_c3d_all_frames_non_finite_is_an_error(tmp_path):
    take = MarkerTake(points=np.zeros((3, 2, 3)), fps=50.0)
    path, data = written_c3d(tmp_path, take)
    start = data_start(data)
    for index in range(6):
        struct.pack_into("<f", data, start + index * 16, float("inf"))
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="no usable frame.*non_finite"):
        read_c3d(path)


def test_c3d_absurd_units(tmp_path):
    path, data = written_c3d(tmp_path)
    units_at = parameter_value_offset(data, b"UNITS")
    data[units_at:units_at + 2] = b"qq"
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="POINT:UNITS.*'qq'") as error:
        read_c3d(path)
    assert str(path) in str(error.value)
    assert read_c3d(path, units="mm").source_units == "mm"  # the override rescues it


@pytest.mark.parametrize("scale", [1e30, 0.0, float("nan")])
def test_c3d_absurd_scale(tmp_path, scale):
    path, data = written_c3d(tmp_path)
    struct.pack_into("<f", data, parameter_value_offset(data, b"SCALE"), scale)
    path.write_bytes(bytes(data))
    with pytest.raises(TakeReadError, match="POINT:SCALE"):
        read_c3d(path)


def test_csv_long_form_oversized_frame_is_skipped(tmp_path):
    path = tmp_path / "long.csv"
    rows = ["frame,x,y,z", "0,0.1,1.0,0.2", "0,0.3,1.1,0.2"]
    rows += [f"1,{i * 1e-4},1.0,0.0" for i in range(2 * MAX_POINTS_PER_FRAME)]
    rows += ["2,0.1,1.0,0.2", "4,0.2,1.0,0.2"]  # frame 3 is a gap
    path.write_text("\n".join(rows) + "\n")
    take = read_csv_take(path, fps=30)
    assert take.num_frames == 5 and take.num_points == 2  # the oversized frame is not stored
    assert take.valid.tolist() == [True, False, True, False, True]
    assert take.skipped == {SKIP_TOO_MANY_POINTS: 1, SKIP_FRAME_GAP: 1}


def test_text_rows_with_garbage_are_skipped(tmp_path):
    path = tmp_path / "bad.trc"
    write_trc(path, synthetic_take())
    lines = path.read_text().splitlines()
    lines[8] = lines[8].replace("\t", "\tjunk", 3)  # third data row (after 5 header lines + blank)
    path.write_text("\n".join(lines) + "\n")
    take = read_trc(path)
    assert not take.valid[2]
    assert take.skipped == {SKIP_UNPARSEABLE: 1, SKIP_NO_VISIBLE_POINTS: 1}


def test_csv_needs_fps_and_text_formats_need_frames(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,x,y,z\n")
    with pytest.raises(TakeReadError, match="fps"):
        read_take(path)
    with pytest.raises(TakeReadError, match="zero frames"):
        read_take(path, fps=30)


def test_unknown_extension(tmp_path):
    path = tmp_path / "take.fbx"
    path.write_bytes(b"")
    with pytest.raises(TakeReadError, match=r"unsupported file type '\.fbx'") as error:
        read_take(path)
    assert str(path) in str(error.value)
    with pytest.raises(ValueError, match="unsupported"):
        write_take(tmp_path / "take.bvh", synthetic_take())
