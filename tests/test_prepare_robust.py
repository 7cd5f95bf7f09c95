"""``python -m training.data prepare`` goes on past one bad input (training/data/prepare.py, bvh.py):
a file that does not parse, or a skeleton that lacks a joint its mapping names, is reported with the
reason (report.json ``failures``, report.md) and every other clip is still prepared."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from test_retarget import flexing_motion, tpose_source
from training.data.bvh import BVHError, read_bvh, write_bvh
from training.data.prepare import ExtraClip, load_prepared, prepare

TRUNCATED = "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0"
STRAY_BRACE = "HIERARCHY\n}\n"
ONE_JOINT = "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xrotation Yrotation Zrotation\n}\nMOTION\n"


@pytest.fixture(scope="module")
def body():
    return load_body()


def _cli():
    """``python -m training.data``'s main: the module imports its benchset command, which needs torch."""
    pytest.importorskip("torch", reason="python -m training.data needs the training extra (torch, for its benchset "
                                        "command): pip install -e '.[training]'")
    from training.data.__main__ import main

    return main


def _library(root, body):
    """A BVH folder: one good clip, one whose skeleton lacks the mapped 'left_elbow', two broken
    files; and the mapping JSON that fits the good one."""
    root.mkdir()
    motion, mapping = tpose_source(body, flexing_motion(frames=40))
    write_bvh(root / "a_good.bvh", motion)
    renamed = tuple("lelbow" if name == "left_elbow" else name for name in motion.joint_names)
    (root / "sub").mkdir()
    write_bvh(root / "sub" / "b_no_left_elbow.bvh", replace(motion, joint_names=renamed))
    (root / "c_truncated.bvh").write_text(TRUNCATED)
    (root / "d_stray_brace.bvh").write_text(STRAY_BRACE)
    mapping_file = root.parent / "tpose.json"
    mapping_file.write_text(json.dumps({"tag": mapping.tag, "zero_pose": mapping.zero_pose,
                                        "joints": mapping.joints, "ends": mapping.ends}))
    return mapping_file


def test_bvh_library_goes_on_past_a_broken_file_and_an_unmapped_skeleton(tmp_path, body, capsys):
    mapping_file = _library(tmp_path / "bvh", body)
    out = tmp_path / "out"
    assert _cli()(["prepare", "--bvh", str(tmp_path / "bvh"), "--bvh-mapping", str(mapping_file), "--out", str(out),
                 "--no-sheets"]) == 0
    report = json.loads((out / "report.json").read_text())
    # The good clip went through the checks and was written; the three others are reported, with why.
    assert report["totals"]["files"] == 1 and report["totals"]["passed"] == 1
    assert report["totals"]["failed_to_read"] == 3
    (clip,) = report["clips"]
    assert clip["passed"] and clip["file"] == "a_good__tpose.npz"
    assert load_prepared(out / clip["file"])["poses"].shape[1:] == (24, 3)
    splits = json.loads((out / "splits.json").read_text())
    assert splits["train"] + splits["val"] + splits["test"] == [clip["file"]]
    reasons = {f["file"].rsplit("/", 1)[-1]: f["error"] for f in report["failures"]}
    assert set(reasons) == {"b_no_left_elbow.bvh", "c_truncated.bvh", "d_stray_brace.bvh"}
    assert all(f["tag"] == "tpose" for f in report["failures"])
    assert "names source joints the clip lacks" in reasons["b_no_left_elbow.bvh"]
    assert "left_elbow" in reasons["b_no_left_elbow.bvh"]
    assert "unexpected end of file" in reasons["c_truncated.bvh"]
    assert "malformed BVH" in reasons["d_stray_brace.bvh"]
    markdown = (out / "report.md").read_text()
    assert "## Not prepared" in markdown and all(name in markdown for name in reasons)
    # ...and said so while running, one line per excluded clip, and in the summary.
    captured = capsys.readouterr()
    assert all(f"excluded {f['file']}" in captured.err for f in report["failures"])
    assert "3 not prepared" in captured.out


def test_a_bad_mapping_or_scale_stops_before_any_clip(tmp_path, body, capsys):
    main = _cli()
    mapping_file = _library(tmp_path / "bvh", body)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    args = ["prepare", "--bvh", str(tmp_path / "bvh"), "--out", str(tmp_path / "out"), "--no-sheets"]
    assert main(args + ["--bvh-mapping", str(broken)]) == 2
    assert main(args + ["--bvh-mapping", str(mapping_file), "--bvh-scale", "cm"]) == 2
    assert "--bvh-scale" in capsys.readouterr().err
    assert not (tmp_path / "out" / "report.json").exists()


@pytest.mark.parametrize("text", [TRUNCATED, STRAY_BRACE, ONE_JOINT, ONE_JOINT + "Frames: two\nFrame Time: 0.1\n",
                                  ONE_JOINT + "Frames: 1\nFrame Time: 0\n0 0 0\n",
                                  ONE_JOINT + "Frames: 1\nFrame Time: 0.1\n0 x 0\n", "\x00\xff\xfe garbage"],
                         ids=["truncated", "stray_brace", "no_frames", "bad_count", "zero_frame_time", "bad_value",
                              "binary"])
def test_malformed_bvh_raises_bvh_error_naming_the_file(tmp_path, text):
    path = tmp_path / "bad.bvh"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(BVHError, match="bad.bvh"):
        read_bvh(path)


def test_prepare_reports_any_failing_extra_clip_and_goes_on(tmp_path, body):
    motion, mapping = tpose_source(body, flexing_motion(frames=40))
    path = tmp_path / "good.bvh"
    write_bvh(path, motion)

    def good(body_, fps):
        from training.data.corpus import CorpusEntry
        from training.data.retarget import retarget
        from training.data.skeleton import resample_motion

        clip = resample_motion(read_bvh(path), fps)
        entry = CorpusEntry(file="good__tpose.npz", clip="good", subject="?", tag="tpose", description="good",
                            seconds=clip.num_frames / clip.fps)
        return retarget(clip, mapping, body_), entry

    def crashes(body_, fps):
        raise RuntimeError("something no reader expected")

    report = prepare(tmp_path / "out", extra_clips=[ExtraClip("first.bvh", "tpose", crashes), good,
                                                    ExtraClip("last.bvh", "tpose", crashes)],
                     sheets=False, body=body)
    assert report["totals"]["passed"] == 1 and report["totals"]["failed_to_read"] == 2
    assert [f["file"] for f in report["failures"]] == ["first.bvh", "last.bvh"]
    assert report["failures"][0]["error"] == "RuntimeError: something no reader expected"
    assert np.isfinite(load_prepared(tmp_path / "out" / "good__tpose.npz")["poses"]).all()


def test_real_bvh_library_with_a_skeleton_the_mapping_does_not_fit(shared_dir, tmp_path, capsys):
    """Real files (../shared/data/bvh-extra): a cgspeed 'Daz-friendly' CMU clip fits the acrnn
    mapping; an ACCAD clip (Hips/LeftUpLeg/... names) does not, and is reported instead."""
    extra = shared_dir / "data" / "bvh-extra"
    daz, accad = extra / "cmu_nub_daz" / "80_52.bvh", extra / "accad_female1" / "Female1_A01_Stand.bvh"
    if not (daz.exists() and accad.exists()):
        pytest.skip(f"{daz} or {accad} not present")
    library = tmp_path / "bvh"
    library.mkdir()
    for source in (daz, accad):
        shutil.copy(source, library / source.name)
    (library / "broken.bvh").write_text(TRUNCATED)
    out = tmp_path / "out"
    assert _cli()(["prepare", "--bvh", str(library), "--bvh-mapping", "acrnn", "--out", str(out), "--no-sheets"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [c["description"] for c in report["clips"]] == ["BVH 80_52.bvh"]
    reasons = {f["file"].rsplit("/", 1)[-1]: f["error"] for f in report["failures"]}
    assert set(reasons) == {"Female1_A01_Stand.bvh", "broken.bvh"}
    assert "mapping 'acrnn' names source joints the clip lacks" in reasons["Female1_A01_Stand.bvh"]
