"""core.batch on a real Dask LocalCluster (2 worker processes) with short slices of the shipped take.

One shoot, three runs on the same OUT (module fixtures, so the solves happen once):
1. alice (a folder per subject: her ROM take calibrates, her walk is solved with that calibration)
   and a damaged file;
2. a rerun with --blend: nothing solved again, the .blend of each take written by a Blender-module process;
3. "next day": a new take of alice is solved with the calibration saved in OUT, and its worker is
   killed mid-take: the take is retried and solved once.
"""

import json
import os
import signal
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from noisetail_addon.core.batch.manifest import PARTIAL_MARK, Manifest, atomic_path  # noqa: E402
from noisetail_addon.core.batch.runner import BatchConfig, run_batch  # noqa: E402
from noisetail_addon.core.batch.session import SessionError, discover  # noqa: E402
from noisetail_addon.core.io import read_take, write_take  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"
TAKE_FRAMES = 60  # short takes: the calibration needs 20 confidently labeled frames
TOO_SHORT_TO_CALIBRATE = 15  # frames: fewer than the calibration's 20, so carol's takes cannot calibrate her
# A lighter subject calibration than the default, so that the tests' solves stay short; the
# batch passes solve options through untouched (what is tested here is the batch, not the solve).
LIGHT_CALIBRATION = {"calibration_passes": 1, "calibration_rounds": 1, "calibration_frames": 30}


def _example_slice(index: int):
    take = read_take(EXAMPLE)
    return take.subset(slice(index * TAKE_FRAMES, (index + 1) * TAKE_FRAMES))


def _config(shoot: Path, out: Path, **extra) -> BatchConfig:
    return BatchConfig(takes=[str(shoot)], out=out, workers=2, retries=1, solve_options=dict(LIGHT_CALIBRATION),
                       quiet=True, **extra)


@pytest.fixture(scope="module")
def shoot(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("shoot")
    (root / "alice").mkdir()
    write_take(root / "alice" / "alice_ROM.npz", _example_slice(0))
    write_take(root / "alice" / "walk.npz", _example_slice(1))
    (root / "carol").mkdir()
    for index in range(3):
        write_take(root / "carol" / f"carol_{index}.npz", _example_slice(3 + index).subset(slice(0, TOO_SHORT_TO_CALIBRATE)))
    (root / "damaged.c3d").write_bytes(struct.pack("<BB", 2, 80) + b"\x00" * 300)  # a header cut short
    return root


@pytest.fixture(scope="module")
def first_run(shoot, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    return out, run_batch(_config(shoot, out))


@pytest.fixture(scope="module")
def second_run(first_run, shoot):
    out, _ = first_run
    lines_before = (out / "manifest.jsonl").read_text().count('"kind":"take"')
    return out, run_batch(_config(shoot, out, blend=True)), lines_before


@pytest.fixture(scope="module")
def third_run(second_run, shoot):
    out, _, _ = second_run
    write_take(shoot / "alice" / "jump.npz", _example_slice(2))
    killed = []

    def kill_first_attempt(event):  # a worker dies mid-take: the benchmark's fault, here once
        if event["take"] == "alice/jump" and event["event"] == "progress" and not killed:
            killed.append(event["pid"])
            os.kill(event["pid"], signal.SIGKILL)

    return out, run_batch(_config(shoot, out, on_event=kill_first_attempt)), killed


def _rows(summary) -> dict:
    return {row["take"]: row for row in summary["rows"]}


def test_subjects_calibrate_once_and_a_damaged_file_is_one_row(first_run):
    out, summary = first_run
    rows = _rows(summary)
    assert set(rows) == {"alice/alice_ROM", "alice/walk", "damaged/damaged", "carol/carol_0", "carol/carol_1",
                         "carol/carol_2"}
    assert summary["solved"] == 5 and summary["failed"] == 1
    rom, walk, damaged = rows["alice/alice_ROM"], rows["alice/walk"], rows["damaged/damaged"]
    assert rom["subject_source"] == "folder" and rom["role"] == "calibration" and rom["calibrated_here"]
    assert walk["role"] == "calibrated" and not walk["calibrated_here"]
    assert walk["calibration"]["source"] == "alice/alice_ROM"
    saved = json.loads((out / "calibrations" / "alice.json").read_text())
    assert saved["source"]["take"] == "alice/alice_ROM" and walk["calibration"]["id"] == saved["id"]
    assert len(saved["betas"]) > 0 and saved["layout"]["markers"]
    assert (out / "calibrations" / "alice_layout.json").is_file()
    # the walk was solved with the saved shape: its result's betas are the calibration's
    import numpy as np

    from noisetail_addon.core.pipeline import SolveResult

    solved = SolveResult.load(out / walk["outputs"]["solve"])
    np.testing.assert_allclose(solved.betas, saved["betas"], atol=1e-6)
    assert solved.report["mode"] == "tracked" and "rmse_after_mm" not in solved.report.get("calibration", {})
    for row in (rom, walk):
        assert row["status"] == "done" and row["summary"]["frames_solved"] == TAKE_FRAMES
        assert row["worker"]["bpy_loaded"] is False  # workers import core only
        for relative in row["outputs"].values():
            assert (out / relative).is_file()
    assert damaged["status"] == "failed" and damaged["error_type"] == "TakeReadError"
    assert "damaged.c3d" in damaged["error"] and "header" in damaged["error"]
    assert damaged["attempt"] == 1  # an input error is not retried
    assert summary["dashboard"] and summary["dashboard"].startswith("http")


def test_a_subject_that_cannot_be_calibrated_does_not_hold_its_takes_back(first_run):
    out, summary = first_run
    rows = _rows(summary)
    carol = [rows[f"carol/carol_{index}"] for index in range(3)]
    assert [r["role"] for r in carol] == ["calibration", "calibration", "own"]  # two tries, then each on itself
    assert all(r["status"] == "done" and not r["calibrated_here"] and r["calibration"]["failed"] for r in carol)
    why = carol[0]["summary"]["calibration_skipped"]  # the solve's own reason, passed on
    assert why and why in carol[0]["calibration"]["how"]
    assert not (out / "calibrations" / "carol.json").exists()


def test_the_report_puts_the_takes_needing_a_look_first(first_run):
    out, summary = first_run
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    look = md.split("## Needs a look", 1)[1].split("\n## ", 1)[0]
    assert look.strip().splitlines()[0].startswith("- **damaged/damaged**: failed: TakeReadError")
    for row in summary["rows"]:
        assert row["take"] in md and row["take"] in page
        for key in ("preview", "residuals_plot"):
            if key in row.get("outputs", {}):
                assert (out / row["outputs"][key]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
                assert f"src='{row['outputs'][key]}'" in page
    assert "calibrated on alice/alice_ROM" in md and "with the subject's calibration from alice/alice_ROM" in md


def test_a_rerun_redoes_nothing_and_writes_the_blends(second_run):
    pytest.importorskip("bpy")
    out, summary, lines_before = second_run
    assert summary["solved"] == 0 and summary["skipped"] == 5 and summary["failed_before"] == 1
    assert summary["dashboard"] is None  # nothing to solve: no cluster was started
    manifest = Manifest(out)
    for take in ("alice/alice_ROM", "alice/walk", "carol/carol_2"):
        row = manifest.rows[take]
        assert row["outputs"]["blend"].endswith(".blend") and (out / row["outputs"]["blend"]).stat().st_size > 0
        assert row["attempt"] == 1 and [r["status"] for r in manifest.history[take]] == ["done", "done"]
    # the only new take rows are the .blend updates
    assert (out / "manifest.jsonl").read_text().count('"kind":"take"') == lines_before + 5


def test_next_day_a_take_uses_the_saved_calibration_and_survives_a_killed_worker(third_run):
    out, summary, killed = third_run
    assert killed, "the take's worker was never seen running"
    assert summary["solved"] == 1 and summary["retried"] == 1 and summary["skipped"] == 5
    manifest = Manifest(out)
    history = manifest.history["alice/jump"]
    assert [r["status"] for r in history] == ["retry", "done"]
    assert history[0]["error_type"] == "KilledWorker" and history[1]["attempt"] == 2
    assert history[1]["worker"]["pid"] != killed[0]
    assert "saved by an earlier run" in history[1]["calibration"]["how"]
    assert history[1]["calibration"]["source"] == "alice/alice_ROM"
    assert not [p for p in out.rglob(f"*{PARTIAL_MARK}*")]  # no half-written file anywhere
    assert manifest.rows["alice/alice_ROM"]["status"] == "done"  # not redone


def test_a_take_queued_on_a_killed_worker_is_requeued_without_an_attempt(tmp_path):
    shoot = tmp_path / "shoot"
    shoot.mkdir()
    for index in range(2):
        write_take(shoot / f"take_{index}.npz", _example_slice(index))
    killed = []

    def kill_first(event):  # one worker holds both takes: the second waits behind the first
        if event["event"] == "progress" and not killed:
            killed.append(event["take"])
            os.kill(event["pid"], signal.SIGKILL)

    config = BatchConfig(takes=[str(shoot)], out=tmp_path / "out", workers=1, retries=1, calibrate=False,
                         subject="dave", quiet=True, on_event=kill_first)
    summary = run_batch(config)
    history = Manifest(tmp_path / "out").history
    (running,) = killed
    (queued,) = {"dave/take_0", "dave/take_1"} - {running}
    assert summary["solved"] == 2 and summary["retried"] == 1
    assert [r["status"] for r in history[running]] == ["retry", "done"]
    assert [(r["status"], r["attempt"]) for r in history[queued]] == [("done", 1)]


def test_atomic_outputs_leave_nothing_behind_on_error(tmp_path):
    target = tmp_path / "result.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as temporary:
            temporary.write_text("half")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]
    with atomic_path(target) as temporary:
        assert temporary.suffix == ".json" and temporary.parent == tmp_path
        temporary.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_torn_manifest_line_is_skipped_and_named(tmp_path):
    manifest = Manifest(tmp_path)
    manifest.append({"kind": "take", "take": "a/b", "status": "done"})
    with (tmp_path / "manifest.jsonl").open("a") as handle:
        handle.write('{"kind": "take", "take": "a/c", "sta')  # a power cut mid-line
    again = Manifest(tmp_path)
    assert set(again.rows) == {"a/b"} and "line 2" in again.notes[0]


def test_grouping_by_label_prefix_folder_and_session_file(tmp_path):
    take = _example_slice(0)
    write_take(tmp_path / "vicon.c3d", replace(take, labels=[f"Male:{label}" for label in take.labels],
                                              raw_labels=None))
    (tmp_path / "bob").mkdir()
    write_take(tmp_path / "bob" / "b1.npz", take)
    write_take(tmp_path / "bob" / "b2.npz", take)
    write_take(tmp_path / "loose.npz", take)
    subjects, notes = discover([str(tmp_path)])
    by_name = {s.name: s for s in subjects}
    assert by_name["Male"].takes[0].subject_source == "label prefix"
    assert [t.take_id for t in by_name["bob"].takes] == ["bob/b1", "bob/b2"]
    assert by_name["loose"].takes[0].subject_source == "take" and notes
    subjects, _ = discover([str(tmp_path)], subject="carol")
    assert {s.name for s in subjects} == {"Male", "bob", "carol"}

    session = tmp_path / "session.json"
    session.write_text(json.dumps({"subjects": {"robert": {"takes": ["bob/*.npz", {"path": "loose.npz",
                                                                                   "frames": "0:30"}],
                                                           "calibration": "bob/b2.npz"}}}))
    subjects, _ = discover([str(session)])
    (robert,) = subjects
    order = robert.calibration_order()
    assert order[0].take_id == "robert/b2" and order[0].calibration_candidate
    assert {t.take_id: t.frames for t in robert.takes}["robert/loose"] == "0:30"
    session.write_text(json.dumps({"subjects": {"robert": {"takes": []}}}))
    with pytest.raises(SessionError, match="subjects.robert.takes"):
        discover([str(session)])


def test_the_plain_solve_and_the_command_line_do_not_import_dask():
    code = ("import sys; import noisetail_addon.cli as cli; import noisetail_addon.core.pipeline; "
            "cli.build_parser(); print(sorted(m for m in ('dask', 'distributed', 'bpy') if m in sys.modules))")
    printed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert printed.strip() == "[]"


@pytest.mark.parametrize("kind, directive", [("slurm", "#SBATCH -A studio"), ("pbs", "#PBS -A studio")])
def test_the_jobqueue_example_config_builds_a_job_script(kind, directive):
    pytest.importorskip("dask_jobqueue")
    from noisetail_addon.core.batch.cluster import JOBQUEUE_EXAMPLE, jobqueue_cluster

    cluster = jobqueue_cluster(kind, JOBQUEUE_EXAMPLE, start=False)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert directive in script and "source /shared/noisetail/.venv/bin/activate" in script
    assert "/shared/noisetail/.venv/bin/python -m distributed.cli.dask_worker" in script
    assert "--nworkers 16" in script and "--nthreads 1" in script and "--lifetime 7h50m" in script
    assert cluster.scheduler_address.split(":")[-1] in script  # the workers find this scheduler


ACCAD_BVH = Path(__file__).resolve().parents[2] / "shared" / "data" / "bvh-extra" / "accad_female1" / "Female1_A01_Stand.bvh"


@pytest.mark.skipif(not ACCAD_BVH.exists(), reason=f"shared data not present: {ACCAD_BVH}")
def test_every_take_of_a_batch_is_baked_onto_the_users_rig(tmp_path):
    """--retarget RIG: each take's .blend holds the solve and the rig animated from it (one
    Blender-module process for the batch); a rerun with the same rig redoes nothing."""
    bpy = pytest.importorskip("bpy")
    shoot, out = tmp_path / "shoot", tmp_path / "out"
    (shoot / "alice").mkdir(parents=True)
    write_take(shoot / "alice" / "walk.npz", _example_slice(1))
    summary = run_batch(_config(shoot, out, calibrate=False, retarget=str(ACCAD_BVH)))
    row = _rows(summary)["alice/walk"]
    assert row["status"] == "done", row
    manifest = Manifest(out)
    done = manifest.rows["alice/walk"]
    assert done["retarget"]["rig"] and done["retarget_job"]["target"] == str(ACCAD_BVH.resolve()), done
    blend = out / done["outputs"]["blend"]
    assert not list(blend.parent.glob("*.blend1")) and not list(blend.parent.glob(f"*{PARTIAL_MARK}*"))
    with bpy.data.libraries.load(str(blend)) as (source, _):
        objects, actions = list(source.objects), list(source.actions)
    assert done["retarget"]["rig"] in objects and len(objects) >= 2, objects
    assert any(done["retarget"]["rig"] in name for name in actions), actions  # '<take> -> <rig>'
    again = run_batch(_config(shoot, out, calibrate=False, retarget=str(ACCAD_BVH)))
    assert again["solved"] == 0 and Manifest(out).rows["alice/walk"] == done
