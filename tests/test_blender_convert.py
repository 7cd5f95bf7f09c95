"""The Blender layer's bpy-free parts: axis/bone conversions, AMASS export, solve job threading,
and the batch CLI's argument handling. No Blender needed."""

import threading
import time

import numpy as np
import pytest

from noisetail_addon.blender import convert
from noisetail_addon.core.export_amass import amass_arrays
from noisetail_addon.blender.motion import SolvedMotion, as_solved_motion, synthetic_motion
from noisetail_addon.blender.solve_job import SolveJob, SolveRequest, summarize, summary_line
from noisetail_addon.core.body import load_body
from noisetail_addon.core.rotations import axis_angle_to_matrix, quaternion_to_matrix


@pytest.fixture(scope="module")
def body():
    return load_body(None)


def _random_rotations(rng, n):
    return axis_angle_to_matrix(rng.normal(size=(n, 3)))


def test_core_to_blender_is_a_proper_rotation_with_y_up_to_z_up():
    c = convert.CORE_TO_BLENDER
    assert np.allclose(c @ c.T, np.eye(3)) and np.isclose(np.linalg.det(c), 1.0)
    # core up (+Y) -> Blender up (+Z); the body's forward (+Z) -> Blender -Y (faces the front view)
    assert np.allclose(c @ [0, 1, 0], [0, 0, 1]) and np.allclose(c @ [0, 0, 1], [0, -1, 0])
    points = np.random.default_rng(0).normal(size=(5, 4, 3))
    points[1, 2] = np.nan
    out = convert.to_blender(points)
    assert np.allclose(out[~np.isnan(out)], (points @ c.T)[~np.isnan(out)])
    assert np.allclose(convert.from_blender(out), points, equal_nan=True)


def test_bone_quaternions_match_the_matrix_formula(body):
    rng = np.random.default_rng(1)
    poses = rng.normal(scale=0.8, size=(40, 24, 3))
    poses[3, 2] = 0.0
    poses[4, 5] = 1e-9
    rest = _random_rotations(rng, 24)
    q = convert.bone_pose_quaternions(poses, rest)
    c = convert.CORE_TO_BLENDER
    expected = np.swapaxes(rest, -1, -2) @ c @ axis_angle_to_matrix(poses) @ c.T @ rest  # B^-1 C R C^-1 B
    assert np.abs(quaternion_to_matrix(q) - expected).max() < 1e-12
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    # matrix input gives the same, and the inverse recovers the SMPL rotations
    assert np.abs(convert.bone_pose_quaternions(axis_angle_to_matrix(poses), rest) - q).max() < 1e-12
    assert np.abs(convert.pose_rotations_from_bones(q, rest) - axis_angle_to_matrix(poses)).max() < 1e-12


def test_quaternions_are_continuous_over_frames():
    rng = np.random.default_rng(2)
    angle = np.linspace(0, 6 * np.pi, 300)  # three full turns: w changes sign
    poses = np.zeros((300, 2, 3))
    poses[:, 0, 1] = angle
    poses[:, 1] = rng.normal(scale=0.05, size=(300, 3)).cumsum(axis=0)
    q = convert.bone_pose_quaternions(poses, np.stack([np.eye(3)] * 2))
    dots = np.einsum("fjc,fjc->fj", q[1:], q[:-1])
    assert (dots > 0).all()


def test_root_location_is_translation_in_the_root_bone_frame():
    rng = np.random.default_rng(3)
    rest = _random_rotations(rng, 1)[0]
    trans = rng.normal(size=(10, 3))
    loc = convert.root_bone_locations(trans, rest)
    assert np.allclose(rest @ loc.T, convert.to_blender(trans).T)


def test_sigma_colours_go_green_to_red():
    rgba = convert.sigma_colours(np.array([0.0, 0.02, 0.2, np.nan]))
    assert rgba.shape == (4, 4) and rgba.dtype == np.float32
    assert rgba[0, 1] > rgba[0, 0] and rgba[2, 0] > rgba[2, 1] and np.allclose(rgba[3, :3], 0.5)


def test_amass_z_up_export_poses_the_same_body(body):
    motion = synthetic_motion(body, num_frames=20, seed=4)
    arrays = amass_arrays(motion, body, up="z")
    assert arrays["poses"].shape == (20, 72) and arrays["trans"].shape == (20, 3)
    core = body.forward(motion.betas, pose=motion.poses, trans=motion.trans)
    zup = body.forward(arrays["betas"], pose=arrays["poses"].reshape(20, 24, 3), trans=arrays["trans"])
    assert np.abs(zup.joints - core.joints @ convert.CORE_TO_BLENDER.T).max() < 1e-9
    same = amass_arrays(motion, body, up="y")
    assert np.allclose(same["poses"].reshape(20, 24, 3), motion.poses) and np.allclose(same["trans"], motion.trans)


def test_as_solved_motion_reads_result_like_objects(body):
    class Result:
        poses = np.zeros((5, 24, 3))
        trans = np.zeros((5, 3))
        betas = np.zeros((1, 10))
        mocap_framerate = 120.0
        landmarks = np.zeros((5, 7, 3))
        sigma = np.ones((5, 7))
        report = {"frames": 5}

    result = Result()
    result.poses[2] = np.nan
    motion = as_solved_motion(result)
    assert motion.fps == 120.0 and motion.betas.shape == (10,) and list(motion.frames) == [0, 1, 2, 3, 4]
    assert motion.solved.tolist() == [True, True, False, True, True]
    flat = as_solved_motion({"poses": np.zeros((3, 72)), "trans": np.zeros((3, 3)), "betas": [0.1], "frames": 10})
    assert flat.poses.shape == (3, 24, 3) and list(flat.frames) == [10, 11, 12]
    with pytest.raises(ValueError):
        as_solved_motion({"poses": np.zeros((3, 24, 2)), "trans": np.zeros((3, 3))})


def _slow_solve(request, progress, cancel):
    """A stand-in pipeline: solves frame by frame, stops at cancel keeping what it has."""
    total = request.take.num_frames
    poses = np.full((total, 24, 3), np.nan)
    for f in range(total):
        if cancel.is_set():
            break
        time.sleep(0.01)
        poses[f] = 0.0
        progress(f + 1, total)
    return SolvedMotion(poses=poses, trans=np.zeros((total, 3)), betas=np.zeros(10), fps=120.0,
                        frames=np.arange(total))


def _request(frames=200):
    from noisetail_addon.core.io import MarkerTake

    return SolveRequest(take=MarkerTake(points=np.zeros((frames, 3, 3)), fps=120.0))


def test_solve_job_runs_on_a_thread_and_cancels_keeping_partial_result():
    job = SolveJob(_request(), solve=_slow_solve).start()
    assert job.thread is not threading.current_thread()
    deadline = time.time() + 10
    while job.progress[0] < 5 and time.time() < deadline:
        time.sleep(0.01)
    job.cancel()
    assert job.wait(10) and job.done and job.error is None
    motion = as_solved_motion(job.result)
    solved = int(motion.solved.sum())
    assert 5 <= solved < 200
    summary = summarize(motion, job.request.take, job.elapsed, cancelled=job.cancelled)
    assert summary["frames_solved"] == solved and summary["cancelled"]
    assert "cancelled" in summary_line(summary)


def test_solve_job_reports_errors_instead_of_raising():
    def broken(request, progress, cancel):
        raise RuntimeError("model file is corrupt")

    job = SolveJob(_request(3), solve=broken)
    job.run()
    assert job.done and isinstance(job.error, RuntimeError) and "corrupt" in job.error_traceback


def test_blender_cli_parses_without_importing_bpy():
    import subprocess
    import sys

    code = ("import sys; from noisetail_addon import blender_cli; "
            "a = blender_cli.build_parser().parse_args(['solve', 't.c3d', '--blend', 'o.blend', '--frames', '10:20']); "
            "assert a.frames == slice(10, 20); assert blender_cli.main([]) == 2; "
            "assert 'bpy' not in sys.modules; print('ok')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_as_solved_motion_reads_take_fit_style_fields():
    rng = np.random.default_rng(9)
    aa = rng.normal(scale=0.5, size=(4, 24, 3))
    result = {"rot_local": axis_angle_to_matrix(aa), "trans": np.zeros((4, 3)), "betas": np.zeros(16),
              "fps": 60.0, "residuals": np.array([[0.01, np.nan], [0.02, 0.02], [np.nan, np.nan], [0.0, 0.0]]),
              "status": np.array(["ok", "poor_fit", "too_few_landmarks", "cancelled"])}
    motion = as_solved_motion(result)
    assert np.abs(axis_angle_to_matrix(motion.poses[:2]) - axis_angle_to_matrix(aa[:2])).max() < 1e-12
    assert motion.solved.tolist() == [True, True, False, False]
    assert np.allclose(motion.residuals[:2], [0.01, 0.02]) and np.isnan(motion.residuals[2])


def test_solve_job_with_the_pipeline_cancels_keeping_the_solved_frames(body):
    """The real pipeline on a labeled synthetic take; cancelling at the first progress report
    returns a partial result (the frames solved so far), not an error."""
    import importlib.util

    if importlib.util.find_spec("noisetail_addon.core.pipeline") is None:
        pytest.skip("core.pipeline is not there yet")
    from noisetail_addon.core import pipeline
    from noisetail_addon.core.io import MarkerTake
    from noisetail_addon.core.layouts import load_layout

    layout = load_layout(pipeline.default_layout_name(), body)
    motion = synthetic_motion(body, num_frames=12, layout=layout, relaxed=True, step=0.01)
    labels = layout.landmark_labels[:layout.num_markers]
    take = MarkerTake(points=motion.landmarks[:, :layout.num_markers], fps=120.0, labels=labels, first_frame=1)
    request = SolveRequest(take=take, landmarks="LABELS", options={"shape_frames": 6, "lanes": 4})
    job = SolveJob(request, listener=lambda done, total: job.cancel())
    job.run()
    assert job.error is None, job.error_traceback
    solved = as_solved_motion(job.result, first_frame=take.first_frame)
    assert list(solved.frames) == list(range(12))   # take frame numbers 1.. -> indices 0..
    assert 1 <= solved.solved.sum() < 12 and job.result.report["cancelled"]
    assert summarize(solved, take, job.elapsed, job.cancelled)["cancelled"]
