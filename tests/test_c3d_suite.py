"""The C3D reader against "C3D as the world writes it": the c3d.org sample suite
(../shared/data/c3d-suite: sample00-sample37, 94 files from Vicon, Motion Analysis, Qualisys,
Codamotion, ART, Phasespace, BKIN, Optotrak, MotionMonitor ...; Intel/DEC/MIPS; integer and
float), cross-checked with ezc3d where ezc3d reads a file, and damaged files made from real
takes (the CMU 01_01 reference, suite files) and from our writer.

Where our reader and ezc3d 1.7.2 disagree the C3D User Guide (c3d.org) decides; each case is
written down below (``EZC3D_MISREADS`` and the residual-word rule in ``compare_with_ezc3d``).
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.io import (MarkerTake, TakeReadError, read_c3d, read_csv_take, read_take, write_c3d,
                                     write_csv_take)
from noisetail_addon.core.io.c3d import BLOCK_BYTES, c3d_file_coordinates
from noisetail_addon.core.io.take import (SKIP_BAD_FRAME_NUMBER, SKIP_FRAME_GAP, SKIP_TRUNCATED,
                                          TakeReadWarning)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SUITE = SHARED / "data" / "c3d-suite"
CMU_01_01 = SHARED / "data" / "c3d" / "01_01.c3d"
PLUG_IN_GAIT = "sample_00/Vicon Motion Systems/pyCGM2 lower limb CGM24 Walking01.c3d"
TYPE_1_FILES = ("sample_28/dynamic.C3D", "sample_28/standing.C3D", "sample_28/type1.C3D")
SUITE_FILES = sorted(str(path.relative_to(SUITE)) for path in SUITE.rglob("*")
                     if path.suffix.lower() == ".c3d") if SUITE.is_dir() else []

# Files the reader must refuse, with the named field / reason (a substring of the message).
REFUSED = {
    # The format's deliberately broken sample: an empty group record whose next-offset is -1.
    "sample_18/bad_parameter_section.c3d": "parameter section",
    # Analog data only (POINT:USED 0): one clear line saying so.
    "sample_00/Cometa Systems/EMG Data Cometa.c3d": "no 3D points, only analog data",
    "sample_30/emgwl.c3d": "no 3D points, only analog data",
    "sample_35/Mega Electronics Isokinetic EMG Angle Torque Sample File.c3d": "no 3D points, only analog data",
    # Readable, but it holds no 3D measurement: its readme says it "does not contain any valid
    # 3D data points", every coordinate of its 27 points in its 237 frames is 0.0 and every
    # residual word is 65535.0. The guide: word 4 of a float file is "a floating-point value
    # that must be converted to a signed integer and then interpreted as two bytes", and the
    # high byte's top bit is the sign ("setting the 8th bit produces a negative signed
    # integer", i.e. an invalid point; the camera mask has seven bits). 0xFFFF is -1: every
    # point is invalid. ezc3d 1.7.2 reads the word as +65535 and reports 27 points present
    # at (0, 0, 0), residual 25.5, all cameras: 27 markers at the origin that were never
    # measured, which a solve would take for a subject. So it is refused by name (as the
    # analog-only files are) rather than read; see test_16bitanalog_holds_no_measured_point.
    "sample_07/16bitanalog.c3d": "none of the 27 points is measured in any of the 237 frames",
    # SIMI: every residual is -1 (its readme: "most C3D applications will report that these
    # files do not contain any valid data points"); ignore_residuals=True reads them.
    "sample_16/basketball.c3d": "ignore_residuals=True",
    "sample_16/giant.c3d": "ignore_residuals=True",
    "sample_16/golf.c3d": "ignore_residuals=True",
}

# The vertical each file is read with, where it is not +Z: the metadata and the data agree
# (Y_SCREEN '+Y', ...), or the data show it where the metadata is silent or wrong.
VERTICAL = {
    "sample_00/NexGen Ergonomics/test1.c3d": "+Y",        # no axis metadata; head above feet along +Y
    "sample_24/MotionMonitorC3D.c3d": "+Y",               # no axis metadata; the subject stands along +Y
    "sample_28/dynamic.C3D": "+Y",                        # BTS, no axis metadata
    "sample_28/standing.C3D": "+Y",
    "sample_28/type1.C3D": "+Y",
    # Phoenix: "does not use the +Z orientation as the vertical axis" (readme); X_SCREEN '+Y',
    # Y_SCREEN '+Z' and the subject along X = X_SCREEN x Y_SCREEN.
    "sample_13/Dance.c3d": "+X",
    "sample_13/Dance1.c3d": "+X",
    "sample_13/golfswing.c3d": "+X",
    "sample_13/golfswing1.c3d": "+X",
    # ART writes X_SCREEN '+X', Y_SCREEN '+Y' (a top view) for Z-up data: read +Z, not +Y.
}

# Files whose POINT:UNITS needs interpreting: 'mete' is 'meters' cut to a 4-character field.
UNITS = {"sample_15/FP1.C3D": "m", "sample_15/FP2.C3D": "m"}

# Where ezc3d 1.7.2 misreads a file and we follow the guide (the data section's size confirms).
EZC3D_MISREADS = {
    # Header word 3 says 476 analog words per frame (28 channels x 17); ANALOG:RATE / POINT:RATE
    # is 1000 / 60, not an integer. ezc3d takes 28 x 16 = 448, leaving 13,936 bytes of the data
    # section unread and reading analog samples as points from the second frame on. 243 frames
    # of 22 int16 points + 476 analog words fill the section to within its block padding.
    "sample_11/evart.c3d": "analog words",
    # POINT:USED 12, header word 2 and POINT:LABELS 11. The guide makes POINT:USED the count
    # and the header its copy, but 152 frames of 12 points need 21,888 bytes and the section
    # holds 20,992: 152 frames of 11 points fill it. ezc3d reads 145 frames of 12 points,
    # shifted by one point more every frame (its second frame starts with the true second
    # frame's second point) and with analog samples as its twelfth point.
    "sample_27/kyowadengyo.c3d": "points",
    # BTS: no ANALOG:RATE; ANALOG:USED 6 and header word 3 say 6 analog words per frame (one
    # sample), which fill the data section exactly. ezc3d assumes no analog data and drifts
    # (test_type1_points_are_ours_and_ezc3d_reads_analog_samples_as_points pins who is right).
    "sample_28/dynamic.C3D": "analog words",
    "sample_28/standing.C3D": "analog words",
    "sample_28/type1.C3D": "analog words",
}


# ezc3d 1.7.2 refuses these ("the format is not standard") after tens of seconds of work:
# skipped without asking it. (It also refuses the MIPS files and Phoenix's first two, quickly.)
EZC3D_SLOW_REFUSALS = {"sample_18/bad_parameter_section.c3d", "sample_22/BKINtechnologies.c3d",
                       "sample_29/Facial-Sing.c3d"}


def require_suite() -> Path:
    if not SUITE.is_dir():
        pytest.skip(f"C3D sample suite not found at {SUITE} (only on development machines)")
    return SUITE


def require_cmu_file() -> Path:
    if not CMU_01_01.exists():
        pytest.skip(f"CMU reference file not found at {CMU_01_01}")
    return CMU_01_01


def quiet_read(path, **options) -> MarkerTake:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TakeReadWarning)
        return read_c3d(path, **options)


def read_with_warnings(path, **options) -> tuple[MarkerTake, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        take = read_c3d(path, **options)
    emitted = [str(item.message) for item in caught if issubclass(item.category, TakeReadWarning)]
    assert emitted == [f"{path}: {text}" for text in take.warnings]  # one mechanism, two views
    return take, take.warnings


def suite_params():
    if not SUITE_FILES:
        return [pytest.param(None, id="suite-absent")]
    return [pytest.param(name, id=name) for name in SUITE_FILES]


# ----------------------------------------------------------------------------- the suite


@pytest.mark.parametrize("name", suite_params())
def test_suite_file_reads_or_is_refused_by_name(name):
    suite = require_suite()
    path = suite / name
    if name in REFUSED:
        with pytest.raises(TakeReadError, match=REFUSED[name]) as error:
            quiet_read(path)
        assert str(path) in str(error.value)
        return
    take = quiet_read(path)
    assert take.num_frames > 0 and take.valid.any()
    assert take.source_vertical == VERTICAL.get(name, "+Z")
    assert take.source_units == UNITS.get(name, take.source_units)
    assert np.isfinite(take.points[take.visible]).all()
    if take.labels is not None:
        assert len(set(take.labels)) == len(take.labels) and all(take.labels)


@pytest.mark.parametrize("name", suite_params())
def test_suite_file_agrees_with_ezc3d(name):
    suite = require_suite()
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d not installed: cross-check skipped")
    path = suite / name
    if name in EZC3D_SLOW_REFUSALS:
        pytest.skip("ezc3d refuses this file (non-standard parameter section)")
    try:
        reference = ezc3d.c3d(str(path))["data"]["points"][:3].transpose(2, 1, 0)  # (F, N, 3), file units
    except (RuntimeError, OSError, ValueError) as error:  # MIPS files, non-standard parameter sections
        pytest.skip(f"ezc3d cannot read it: {str(error)[:60]}")
    if name in REFUSED:
        # Where we refuse for lack of valid points, ezc3d has none either (NaN, or the
        # (0, 0, 0) of a residual word the guide calls negative).
        if "only analog" not in REFUSED[name]:
            assert np.isnan(reference).all() or (np.isnan(reference) | (reference == 0)).all()
        return
    take = quiet_read(path, keep_non_markers=True)
    ours = c3d_file_coordinates(take)
    if reference.shape[1] == 0:  # Phasespace: no parameters, ezc3d finds no points; the header has 40
        assert name == "sample_20/phasespace_sample.c3d" and ours.shape == (701, 40, 3)
        return
    if name in EZC3D_MISREADS:
        check_ezc3d_misread(name, take, ours, reference)
        return
    compare_with_ezc3d(take, ours, reference)


def compare_with_ezc3d(take: MarkerTake, ours: np.ndarray, reference: np.ndarray) -> None:
    """Same frames, same points, same values to machine precision, same missing samples but
    one rule: float files store the residual word as a float of the signed 16-bit integer, so
    65535.0 is -1 (missing) per the guide; ezc3d 1.7.2 takes it as a present point at (0, 0, 0)
    (Vicon and Qualisys write their gaps so)."""
    assert ours.shape == reference.shape
    valid = take.valid
    ours, reference = ours[valid], reference[valid]
    ours_missing, reference_missing = np.isnan(ours[..., 0]), np.isnan(reference[..., 0])
    np.testing.assert_array_equal(ours_missing & ~reference_missing,
                                  ours_missing & (reference == 0).all(axis=-1))
    assert not (reference_missing & ~ours_missing).any()
    both = ~ours_missing & ~reference_missing
    np.testing.assert_allclose(ours[both], reference[both], rtol=1e-12, atol=1e-9)


def check_ezc3d_misread(name: str, take: MarkerTake, ours: np.ndarray, reference: np.ndarray) -> None:
    """Both readers agree on the first frame; from it to the second ezc3d's points jump (a
    wrong frame stride) while ours move like markers do."""
    width = min(ours.shape[1], reference.shape[1])
    first_ours, first_reference = ours[0, :width], reference[0, :width]
    both = ~np.isnan(first_ours[:, 0]) & ~np.isnan(first_reference[:, 0])
    assert both.any()
    np.testing.assert_allclose(first_ours[both], first_reference[both], rtol=1e-12, atol=1e-9)

    def first_step(points):
        return np.nanmedian(np.abs(points[1, :width] - points[0, :width]).max(axis=-1))

    assert first_step(ours) * 10 < first_step(reference), name
    if EZC3D_MISREADS[name] == "points":
        assert take.num_points == 11 and take.num_frames == 152 and reference.shape[:2] == (145, 12)
        assert any("POINT:USED" in text for text in take.warnings)


def test_suite_specific_files():
    suite = require_suite()
    # Vicon Nexus + Plug-in Gait (pyCGM2): 171 POINT entries, 28 of them markers (see
    # test_plug_in_gait_model_outputs_are_not_markers); Vicon writes the segment-axis outputs
    # it could not compute as NaN, which are missing points (they used to make every frame
    # 'non_finite').
    take, texts = read_with_warnings(suite / PLUG_IN_GAIT)
    assert take.num_points == 28 and take.valid.all()
    assert "LHipAngles" in take.non_markers["ANGLES"] and "LASI" in take.labels
    assert any("model outputs" in text for text in texts)

    # 'mete': a truncated 'meters'.
    take, texts = read_with_warnings(suite / "sample_15/FP1.C3D")
    assert take.source_units == "m" and any("'mete'" in text for text in texts)

    # MotionMonitor: header word 3 (16 analog words) is wrong, ANALOG:USED x RATE / POINT:RATE
    # (16 x 980 / 140 = 112) fills the file; an empty label; Y up without metadata.
    take, texts = read_with_warnings(suite / "sample_24/MotionMonitorC3D.c3d")
    assert take.labels[0] == "*0" and take.source_vertical == "+Y"
    assert any("header word 3" in text and "112" in text for text in texts)
    head_height = np.nanmedian(take.points[..., 1])
    assert 0.5 < head_height < 2.0  # standing, not lying on the floor

    # ART: a top-view X_SCREEN / Y_SCREEN; head above feet once read Z up.
    take = quiet_read(suite / "sample_37/ART-Human_real.c3d")
    head, feet = take.labels.index("HEAD"), [take.labels.index(name) for name in ("LFOO", "RFOO")]
    assert np.nanmedian(take.points[:, head, 1]) - np.nanmedian(take.points[:, feet, 1]) > 1.2

    # Qualisys: no axis metadata (said in a warning); gaps written as (0, 0, 0) with residual
    # word 65535.0 are missing.
    take, texts = read_with_warnings(suite / "sample_26/Walking_Hybrid_1_5.c3d")
    assert any(text.startswith("POINT:Y_SCREEN: absent") for text in texts)
    assert not (take.points[take.visible] == 0).all(axis=-1).any()

    # Duplicate labels (Motion Analysis) made unique, with a warning; raw labels as stored.
    take, texts = read_with_warnings(suite / "sample_06/newwalk.c3d")
    assert "RKNE#2" in take.labels and take.raw_labels.count("RKNE") == 2
    assert any("duplicate label" in text for text in texts)

    # SIMI, read anyway: the values are metres although POINT:UNITS is absent (default mm).
    take, texts = read_with_warnings(suite / "sample_16/golf.c3d", ignore_residuals=True)
    assert take.source_units == "m" and any("would be" in text for text in texts)
    assert 1.0 < np.nanmax(take.points[..., 1]) < 3.0

    # Phoenix: POINT:FRAMES (500) is one more than the header range and the data section.
    take, texts = read_with_warnings(suite / "sample_13/Dance.c3d")
    assert take.num_frames == 499 and take.skipped == {}
    assert any("POINT:FRAMES says 500" in text for text in texts)


# ------------------------------------------------- what was measured, and who reads it right


def test_plug_in_gait_model_outputs_are_not_markers():
    """The take holds the 28 measured markers of the Plug-in Gait (pyCGM2) file: the 71 entries
    its POINT groups list (angles, forces, moments, powers, modeled markers) and the 72 segment
    frames no group lists (18 segments x origin / anterior / lateral / proximal) are left out,
    named in ``non_markers``; ``keep_non_markers=True`` still reads all 171."""
    suite = require_suite()
    take = quiet_read(suite / PLUG_IN_GAIT)
    every = quiet_read(suite / PLUG_IN_GAIT, keep_non_markers=True)
    assert every.num_points == 171 and take.num_points == 28
    assert {group: len(labels) for group, labels in take.non_markers.items()} == {
        "ANGLES": 24, "FORCES": 14, "MOMENTS": 13, "POWERS": 12, "MODELED_MARKERS": 8, "SEGMENT_FRAMES": 72}
    segments = ["PEL", "LFE", "LTI", "LFO", "LTO", "RFE", "RTI", "RFO", "RTO"]
    segments += [f"{name}_CGM_2.4" for name in ("PELVIS", "LFEMUR", "LTIBIA", "LFOOT", "LTOES",
                                                "RFEMUR", "RTIBIA", "RFOOT", "RTOES")]
    assert sorted(take.non_markers["SEGMENT_FRAMES"]) == sorted(f"{s}{r}" for s in segments for r in "OALP")
    outputs = {label for labels in take.non_markers.values() for label in labels}
    assert not set(take.labels) & outputs and set(take.labels) | outputs == set(every.labels)
    assert {"LASI", "RASI", "LPSI", "RPSI", "LKNE", "RKNE", "LHEE", "RTOE", "LTHAP", "RTIAD"} <= set(take.labels)
    kept = [every.labels.index(label) for label in take.labels]
    np.testing.assert_array_equal(take.points, every.points[:, kept])  # the markers themselves unchanged
    # Why these are no markers: every frame's anterior, lateral and proximal points sit on three
    # mutually orthogonal axes of one length from the origin: a drawn frame, not a measurement.
    # The file stores float32 millimetres (coordinates up to ~2 m: steps of ~1e-4 mm) and the
    # axes are 54-413 mm long, so length ratios and cosines hold to ~1e-6; 1e-4 leaves room.
    drawn = 0
    for segment in segments:
        origin = every.points[:, every.labels.index(segment + "O")]
        axes = np.stack([every.points[:, every.labels.index(segment + role)] - origin for role in "ALP"], axis=1)
        present = np.isfinite(axes).all(axis=(1, 2))
        if not present.any():  # pyCGM2 could not compute the toes' CGM 2.4 frames: NaN throughout
            continue
        lengths = np.linalg.norm(axes[present], axis=-1)
        units = axes[present] / lengths[..., None]
        assert np.abs(lengths / lengths[:, :1] - 1).max() < 1e-4, segment
        cosines = np.einsum("fik,fjk->fij", units, units) - np.eye(3)
        assert np.abs(cosines).max() < 1e-4, segment
        drawn += 1
    assert drawn >= 16
    # Real markers are not: LASI and LKNE, 0.49 m apart, move against each other by centimetres.
    apart = np.linalg.norm(take.points[:, take.labels.index("LASI")] - take.points[:, take.labels.index("LKNE")],
                           axis=-1)
    assert np.nanstd(apart) > 0.005


def test_segment_frames_need_all_four_names(tmp_path, cmu_take):
    """Only a complete set (origin and three axes of one segment name, one subject) is a
    segment frame; a marker that merely ends in O/A/L/P, or an incomplete set, stays a marker."""
    points = cmu_take.points[:60, :12]
    labels = ["Sub:HEDO", "Sub:HEDA", "Sub:HEDL", "Sub:HEDP",   # a complete Plug-in Gait segment
              "o_Trunk", "x_Trunk", "y_Trunk", "z_Trunk",       # BodyBuilder axis points
              "Sub:LFEO", "Sub:LFEA", "Sub:LFEL",               # no LFEP: not a frame
              "Other:HEDP"]                                     # another subject's: not part of Sub's set
    path = tmp_path / "frames.c3d"
    write_c3d(path, MarkerTake(points=points, fps=120.0, labels=labels), units="mm", up_axis="z")
    take = quiet_read(path)
    assert take.non_markers == {"SEGMENT_FRAMES": labels[:8]}
    assert take.raw_labels == labels[8:]
    np.testing.assert_allclose(take.points, points[:, 8:], atol=1e-6)
    assert quiet_read(path, keep_non_markers=True).raw_labels == labels


def test_16bitanalog_holds_no_measured_point():
    """The file is well formed (237 frames of 27 float points + 40 analog channels x 10 samples
    fill its data section exactly) but its points are placeholders: (0, 0, 0) with the residual
    word 65535.0 (0xFFFF, negative as the guide reads it) everywhere. ezc3d reports them as 27
    present points at the origin; we refuse the file naming the field (see REFUSED)."""
    suite = require_suite()
    path = suite / "sample_07/16bitanalog.c3d"
    data = path.read_bytes()
    frames, points, analog_words = 237, 27, 400
    stride = 4 * (4 * points + analog_words)
    assert len(data) - data_start(data) == frames * stride
    values = np.frombuffer(data, dtype="<f4", offset=data_start(data), count=frames * stride // 4)
    stored = values.reshape(frames, -1)[:, :4 * points].reshape(frames, points, 4)
    assert (stored[..., :3] == 0).all() and (stored[..., 3] == 0xFFFF).all()
    with pytest.raises(TakeReadError, match="none of the 27 points is measured") as error:
        quiet_read(path)
    assert error.value.field == "point residuals" and "40 channels" in str(error.value)
    with pytest.raises(TakeReadError, match="no usable frame"):  # (0, 0, 0) stays a placeholder
        quiet_read(path, ignore_residuals=True)
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d not installed: cross-check skipped")
    assert (ezc3d.c3d(str(path))["data"]["points"][:3] == 0).all()


# The heights (m, above the floor) of a standing adult's markers by anatomical name: pelvis
# (ASIS, sacrum) at about 0.53 of stature, knee 0.28, malleoli under 0.1, metatarsal heads on
# the floor; the ranges allow statures of 1.5-2.0 m and marker offsets.
STANDING_HEIGHTS_M = {("asi", "sacr"): (0.75, 1.1), ("kne",): (0.3, 0.6), ("mall", "ank"): (0.03, 0.15),
                      ("met",): (0.0, 0.07)}


@pytest.mark.parametrize("name", TYPE_1_FILES)
def test_type1_points_are_ours_and_ezc3d_reads_analog_samples_as_points(name):
    """On BTS's TYPE-1 files our points differ from ezc3d's by more than the unit (a median
    ratio of 0.0012-0.0014 between our metres and its millimetres) from the second frame on.
    Not a scale: POINT:SCALE is -1 (float data, whose coordinates the guide says are stored
    already scaled; the magnitude only scales residuals). It is the frame stride. Each frame
    holds 4 x POINT:USED floats of points and then header word 3's 6 analog words (ANALOG:USED
    6, one sample per frame: the file has no ANALOG:RATE), and those 6-word frames fill the data
    section exactly. ezc3d 1.7.2 takes the missing ANALOG:RATE as no analog data and reads
    frames of points only, so its frame k starts 24 k bytes early and holds analog samples and
    the previous frame's tail as points. Ours, in metres with Y up, stand where a standing
    person's markers stand; ezc3d's put half of the ASIS samples at 0."""
    suite = require_suite()
    path = suite / name
    data = path.read_bytes()
    points, analog_words = struct.unpack_from("<2H", data, 2)
    first, last = struct.unpack_from("<2H", data, 6)
    frames = last - first + 1
    assert analog_words == 6 and struct.unpack_from("<f", data, 12)[0] < 0  # float data
    available = len(data) - data_start(data)
    assert 0 <= available - frames * 4 * (4 * points + analog_words) < BLOCK_BYTES
    take = quiet_read(path)
    assert take.num_frames == frames and take.source_vertical == "+Y" and take.source_units == "mm"
    names = [label.lower().replace(" ", "") for label in take.labels]
    for parts, (low, high) in STANDING_HEIGHTS_M.items():
        columns = [i for i, label in enumerate(names) if any(part in label for part in parts)]
        heights = np.nanmedian(take.points[:, columns, 1], axis=0)
        assert columns and np.all((low < heights[np.isfinite(heights)]) & (heights[np.isfinite(heights)] < high)), \
            (parts, heights)
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d not installed: cross-check skipped")
    reference = ezc3d.c3d(str(path))["data"]["points"][:3].transpose(2, 1, 0)
    raw = np.frombuffer(data, dtype="<f4", offset=data_start(data), count=frames * points * 4)
    points_only = raw.reshape(frames, points, 4)[..., :3].astype(np.float64)
    shown = np.isfinite(reference[..., 0])
    np.testing.assert_array_equal(reference[shown], points_only[shown])  # ezc3d's stride: points only
    ours = c3d_file_coordinates(take)
    both = np.isfinite(ours[0, :, 0]) & shown[0]
    np.testing.assert_array_equal(ours[0, both], reference[0, both])  # the first frame agrees
    asis = [i for i, label in enumerate(names) if "asi" in label]
    asis_heights = reference[1:, asis, 1][np.isfinite(reference[1:, asis, 1])]
    assert np.mean(np.abs(asis_heights) <= 1.0) > 0.5  # ezc3d: most ASIS samples within 1 mm of the floor
    ratio = np.nanmedian(np.linalg.norm(take.points, axis=-1)) / np.nanmedian(np.linalg.norm(reference, axis=-1))
    assert 0.0011 < ratio < 0.0015  # the "factor beyond the unit" the reader was reported for


# -------------------------------------------------------------- damaged files from real takes


def parameter_offsets(data: bytes) -> dict[str, tuple[int, int, tuple[int, ...]]]:
    """'GROUP:NAME' -> (byte offset of its value, type code, dimensions), Intel files."""
    position, groups, found = (data[0] - 1) * BLOCK_BYTES + 4, {}, {}
    while True:
        length, group = abs(struct.unpack_from("b", data, position)[0]), struct.unpack_from("b", data, position + 1)[0]
        if length == 0:
            break
        name = data[position + 2:position + 2 + length].decode("latin-1").upper()
        offset = struct.unpack_from("<h", data, position + 2 + length)[0]
        body = position + 4 + length
        if group < 0:
            groups[-group] = name
        else:
            dims = tuple(data[body + 2:body + 2 + data[body + 1]])
            found[(group, name)] = (body + 2 + len(dims), struct.unpack_from("b", data, body)[0], dims)
        if offset == 0:
            break
        position += 2 + length + offset
    return {f"{groups[group]}:{name}": value for (group, name), value in found.items()}


def data_start(data: bytes) -> int:
    return (struct.unpack_from("<H", data, 16)[0] - 1) * BLOCK_BYTES


@pytest.fixture(scope="module")
def cmu_bytes() -> bytes:
    return require_cmu_file().read_bytes()


@pytest.fixture(scope="module")
def cmu_take() -> MarkerTake:
    return quiet_read(require_cmu_file())


def damaged(tmp_path, data: bytes | bytearray, name: str = "damaged.c3d") -> Path:
    path = tmp_path / name
    path.write_bytes(bytes(data))
    return path


FRAME_BYTES_01_01 = 42 * 16  # 42 float points, no analog data


@pytest.mark.parametrize("frames,extra", [(1000, 0), (1000, 100), (1370, 5)])
def test_cut_mid_data_reads_the_complete_frames_and_says_so(tmp_path, cmu_bytes, cmu_take, frames, extra):
    path = damaged(tmp_path, cmu_bytes[:data_start(cmu_bytes) + frames * FRAME_BYTES_01_01 + extra])
    take, texts = read_with_warnings(path)
    assert take.num_frames == frames and take.skipped == {SKIP_TRUNCATED: 2751 - frames}
    np.testing.assert_array_equal(take.points, cmu_take.points[:frames])
    assert any("truncated" in text and f"after {frames} of the 2751" in text for text in texts)


def test_cut_inside_first_frame_is_an_error(tmp_path, cmu_bytes):
    with pytest.raises(TakeReadError, match="no complete frame") as error:
        read_c3d(damaged(tmp_path, cmu_bytes[:data_start(cmu_bytes) + 100]))
    assert error.value.field == "data section" and error.value.frame == 0


@pytest.mark.parametrize("patch", ["header", "POINT:FRAMES", "both", "all"])
def test_frame_counts_promising_more_than_the_file_holds(tmp_path, cmu_bytes, cmu_take, patch):
    data, offsets = bytearray(cmu_bytes), parameter_offsets(cmu_bytes)
    if patch in ("header", "both", "all"):
        struct.pack_into("<H", data, 8, struct.unpack_from("<H", data, 8)[0] + 100)  # last frame
    if patch in ("POINT:FRAMES", "both", "all"):
        struct.pack_into("<h", data, offsets["POINT:FRAMES"][0], 2851)
    if patch == "all":
        struct.pack_into("<h", data, offsets["TRIAL:ACTUAL_END_FIELD"][0], 2890)
    take, texts = read_with_warnings(damaged(tmp_path, data))
    np.testing.assert_array_equal(take.points, cmu_take.points)
    if patch == "all":  # nothing declares the true count: the promised frames are missing
        assert take.skipped == {SKIP_TRUNCATED: 100}
        assert any("100 truncated" in text for text in texts)
    else:  # some count fills the data section exactly: that one is right
        assert take.skipped == {}
        assert any("says 2851" in text and "holds 2751" in text for text in texts)


@pytest.mark.parametrize("header,used,cut", [(43, 42, False), (42, 43, False), (43, 43, False), (41, 41, False),
                                             (43, 42, True), (42, 43, True)])
def test_point_counts_that_disagree_with_the_data(tmp_path, cmu_bytes, cmu_take, header, used, cut):
    data = bytearray(cmu_bytes)
    struct.pack_into("<H", data, 2, header)
    struct.pack_into("<h", data, parameter_offsets(cmu_bytes)["POINT:USED"][0], used)
    if cut:
        data = data[:data_start(cmu_bytes) + 1370 * FRAME_BYTES_01_01 + 77]
    take, texts = read_with_warnings(damaged(tmp_path, data))
    frames = 1370 if cut else 2751
    assert take.num_points == 42 and take.labels == cmu_take.labels
    np.testing.assert_array_equal(take.points, cmu_take.points[:frames])
    assert any(text.startswith("POINT:USED") and "reading 42" in text for text in texts)


def test_declared_analog_absent_and_cut(tmp_path, cmu_bytes, cmu_take):
    """The CMU quirk (analog words declared, none stored) in a cut file: no layout fills the
    file, the data show the frames hold points only."""
    data = bytearray(cmu_bytes)
    struct.pack_into("<H", data, 4, 20)
    take, texts = read_with_warnings(damaged(tmp_path, data[:data_start(data) + 1370 * FRAME_BYTES_01_01 + 5]))
    np.testing.assert_array_equal(take.points, cmu_take.points[:1370])
    assert any("header word 3" in text for text in texts) and take.skipped == {SKIP_TRUNCATED: 1381}


def test_cut_file_that_fits_a_wrong_layout_by_chance(tmp_path):
    """Eb015pr (26 float points + 64 analog words per frame) cut to exactly 450 frames of
    points only: the points-only layout fills the file, the declared one lines the data up."""
    suite = require_suite()
    data = (suite / "sample_01/Eb015pr.c3d").read_bytes()
    whole = quiet_read(suite / "sample_01/Eb015pr.c3d")
    take = quiet_read(damaged(tmp_path, data[:data_start(data) + 450 * 26 * 16]))
    assert take.skipped == {SKIP_TRUNCATED: 450 - take.num_frames}
    np.testing.assert_array_equal(take.points, whole.points[:take.num_frames])


def test_kyowa_cut_keeps_the_header_point_count(tmp_path):
    suite = require_suite()
    data = (suite / "sample_27/kyowadengyo.c3d").read_bytes()
    whole = quiet_read(suite / "sample_27/kyowadengyo.c3d")
    take = quiet_read(damaged(tmp_path, data[:data_start(data) + 100 * 136 + 50]))  # 136 bytes a frame
    assert take.num_points == 11 and take.num_frames == 100
    np.testing.assert_array_equal(take.points, whole.points[:100])


def walking_take(frames: int | None = None) -> MarkerTake:
    take = quiet_read(require_cmu_file())
    return take if frames is None else take.subset(slice(0, frames))


def test_metres_labelled_millimetres(tmp_path, cmu_take):
    tiny = MarkerTake(points=cmu_take.points / 1000, fps=cmu_take.fps, labels=cmu_take.labels)
    path = tmp_path / "m_as_mm.c3d"
    write_c3d(path, tiny, units="mm", up_axis="z")  # values of metres, POINT:UNITS 'mm'
    take, texts = read_with_warnings(path)
    assert take.source_units == "m"
    np.testing.assert_allclose(take.points, cmu_take.points, atol=1e-6)
    assert any(text.startswith("POINT:UNITS") and "mm tall" in text for text in texts)
    assert quiet_read(path, units="mm").source_units == "mm"  # the override keeps the file's word
    huge = MarkerTake(points=cmu_take.points * 1000, fps=cmu_take.fps, labels=cmu_take.labels)
    write_c3d(path, huge, units="m", up_axis="z")  # millimetres labelled metres
    assert quiet_read(path).source_units == "mm"


def test_duplicate_and_empty_labels(tmp_path, cmu_take):
    labels = list(cmu_take.labels)
    labels[1], labels[5], labels[7] = labels[0], "", labels[0]
    path = tmp_path / "labels.c3d"
    write_c3d(path, MarkerTake(points=cmu_take.points, fps=120.0, labels=labels), units="mm", up_axis="z")
    take, texts = read_with_warnings(path)
    assert take.labels[:8] == [labels[0], f"{labels[0]}#2"] + labels[2:5] + ["*5", labels[6], f"{labels[0]}#3"]
    assert take.raw_labels == labels
    assert any("empty label" in text for text in texts) and any("duplicate" in text for text in texts)


def test_one_bad_channel_never_discards_frames(tmp_path, cmu_take):
    points = cmu_take.points[:200].copy()
    path = tmp_path / "bad_channel.c3d"
    write_c3d(path, MarkerTake(points=points, fps=120.0, labels=cmu_take.labels), units="mm", up_axis="z")
    data = bytearray(path.read_bytes())
    start = data_start(data)
    for frame in range(200):  # marker 3's x is +inf in every frame, its residual says present
        struct.pack_into("<f", data, start + frame * FRAME_BYTES_01_01 + 3 * 16, float("inf"))
    path.write_bytes(bytes(data))
    take, texts = read_with_warnings(path)
    assert take.valid.sum() == (~np.isnan(points).all(axis=(1, 2))).sum()
    assert np.isnan(take.points[:, 3]).all()
    assert any(cmu_take.labels[3] in text and "bad channel" in text for text in texts)


def test_long_take_frame_count_past_16_bits(tmp_path):
    rng = np.random.default_rng(0)
    frames = 70_000
    points = np.cumsum(rng.normal(scale=1e-3, size=(frames, 6, 3)), axis=0) + [0.0, 1.0, 0.0]
    path = tmp_path / "long.c3d"
    write_c3d(path, MarkerTake(points=points, fps=240.0, labels=[f"M{i}" for i in range(6)], first_frame=1),
              units="mm", up_axis="z")
    assert quiet_read(path).num_frames == frames  # POINT:FRAMES stored as float
    data = bytearray(path.read_bytes())
    at = data.index(b"FRAMES")
    data[at:at + 6] = b"FRAMEZ"  # no POINT:FRAMES: only the header's 16-bit range is left
    assert quiet_read(damaged(tmp_path, data)).num_frames == frames  # clamped at 65535
    struct.pack_into("<H", data, 8, frames & 0xFFFF)  # wrapped: 70000 - 65536
    take, texts = read_with_warnings(damaged(tmp_path, data))
    assert take.num_frames == frames and any("wrapped" in text for text in texts)
    take = quiet_read(damaged(tmp_path, data[:len(data) - 1000 * 6 * 16 - 7]))
    assert take.num_frames == frames - 1001 and take.skipped == {SKIP_TRUNCATED: 1001}
    np.testing.assert_allclose(take.points, points[:frames - 1001], atol=1e-6)


def patch_screen(data: bytearray, x_screen: str | None, y_screen: str | None) -> bytearray:
    """Set POINT:X_SCREEN / Y_SCREEN (2 characters each, as our writer stores them), or hide
    them (renamed) with None."""
    offsets = parameter_offsets(bytes(data))
    for key, value in (("POINT:X_SCREEN", x_screen), ("POINT:Y_SCREEN", y_screen)):
        at = offsets[key][0]
        if value is None:
            name_at = data.rindex(key.split(":")[1].encode(), 0, at)
            data[name_at] = ord("Q")
        else:
            data[at:at + 2] = value.encode()
    return data


@pytest.mark.parametrize("written_up,x_screen,y_screen,expected", [
    ("y", None, None, "+Y"),      # Y-up take without axis metadata: found from the data
    ("z", None, None, "+Z"),
    ("z", "+X", "+Y", "+Z"),      # a top view (ART): Z-up data
    ("z", "-X", "-Z", "+Z"),      # a wrong sign: the subject stands above the floor along +Z
    ("y", "+X", "+Z", "+Y"),      # Y-up data labelled Z-up
])
def test_vertical_from_screen_axes_and_data(tmp_path, written_up, x_screen, y_screen, expected):
    take = walking_take(600)
    path = tmp_path / "axes.c3d"
    write_c3d(path, take, units="mm", up_axis=written_up)
    path.write_bytes(bytes(patch_screen(bytearray(path.read_bytes()), x_screen, y_screen)))
    read, texts = read_with_warnings(path)
    assert read.source_vertical == expected
    np.testing.assert_allclose(read.points, take.points, atol=1e-6)
    assert texts  # every case above is one the reader had to decide


def test_signed_vertical_is_a_proper_rotation(tmp_path):
    """A subject stored upside down (vertical -Z) with Y_SCREEN '-Z' reads back standing."""
    take = walking_take(600)
    flipped = MarkerTake(points=take.points * [1.0, -1.0, -1.0], fps=take.fps, labels=take.labels)
    path = tmp_path / "down.c3d"
    write_c3d(path, flipped, units="mm", up_axis="z")
    path.write_bytes(bytes(patch_screen(bytearray(path.read_bytes()), "+X", "-Z")))
    read = quiet_read(path)
    assert read.source_vertical == "-Z"
    np.testing.assert_allclose(read.points, take.points, atol=1e-6)
    # Back in the file's own axes whichever vertical it was read with.
    np.testing.assert_allclose(c3d_file_coordinates(read), c3d_file_coordinates(quiet_read(path, up_axis="z")),
                               atol=1e-9)
    assert quiet_read(path, up_axis="-z").source_vertical == "-Z"


def test_round_trip_of_our_writer_is_silent(tmp_path):
    take = walking_take(300)
    path = tmp_path / "clean.c3d"
    write_c3d(path, take, units="mm", up_axis="z")
    read, texts = read_with_warnings(path)
    assert texts == [] and read.source_vertical == "+Z"
    np.testing.assert_allclose(read.points, take.points, atol=1e-6)


# ------------------------------------------------------------------------------------ CSV


def test_csv_row_with_non_integer_frame_number_is_skipped(tmp_path):
    path = tmp_path / "wide.csv"
    path.write_text("frame,A_x,A_y,A_z\n1,0.1,1.0,0.2\n2.5,0.1,1.0,0.2\nabc,0.1,1.0,0.2\n3,0.1,1.0,0.2\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        take = read_take(path, fps=30)
    assert take.num_frames == 3 and take.valid.tolist() == [True, False, True]
    assert take.skipped == {SKIP_BAD_FRAME_NUMBER: 2, SKIP_FRAME_GAP: 1}
    assert "row 3 ('2.5')" in take.warnings[0] and "row 4 ('abc')" in take.warnings[0]
    assert any(issubclass(item.category, TakeReadWarning) for item in caught)

    long_form = tmp_path / "long.csv"
    long_form.write_text("frame,x,y,z\n1,0.1,1.0,0.2\n1.5,0.3,1.1,0.2\n2,0.1,1.0,0.2\n")
    take = quiet_csv(long_form)
    assert take.num_frames == 2 and take.skipped == {SKIP_BAD_FRAME_NUMBER: 1}

    hopeless = tmp_path / "hopeless.csv"
    hopeless.write_text("frame,x,y,z\nx,0.1,1.0,0.2\n")
    with pytest.raises(TakeReadError, match="no row has an integer frame number"):
        quiet_csv(hopeless)


def test_csv_in_millimetres_without_units_is_read_as_millimetres(tmp_path, cmu_take):
    take = cmu_take.subset(slice(0, 50))
    path = tmp_path / "mm.csv"
    write_csv_take(path, take, units="mm")
    read = quiet_csv(path)
    assert read.source_units == "mm" and any("m tall in m" in text for text in read.warnings)
    np.testing.assert_allclose(read.points, take.points, atol=1e-9)
    assert quiet_csv(path, units="m").source_units == "m"


def quiet_csv(path, **options) -> MarkerTake:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TakeReadWarning)
        return read_csv_take(path, fps=30, **options)
