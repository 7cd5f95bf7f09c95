"""The Blender layer in real Blender (the bpy module), from the repository's code.

Each test runs its Blender work in a child process (this file run as a script), so every test
gets a clean Blender. The checks compare what Blender evaluates -- baked F-curves, world-space
bones, skinned vertices, the marker cloud's per-frame points -- with NoiseTail's core numbers
(solver output and the core forward pass, converted to Blender axes), before and after a
save/reload. The solve here is a synthetic random-walk motion (``motion.synthetic_motion``);
the installed-extension test (test_blender_package.py) runs the real pipeline where it exists.
"""

import importlib
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
POSITION_TOLERANCE = 1e-4   # metres: world bone heads / skinned vertices vs the core forward pass
KEY_TOLERANCE = 1e-5        # baked keys are float32
START_FRAME = 1


# ============================================================================ shared checks
# (used by the children here and by test_blender_package.py; ``nt`` is the noisetail_addon
# package under test -- the repository's, or the one Blender installed from the zip)
def sub(nt, name):
    return importlib.import_module(f"{nt.__name__}.{name}")


def save_motion(path, motion):
    arrays = {k: getattr(motion, k) for k in ("poses", "trans", "betas", "frames", "landmarks", "sigma", "residuals")
              if getattr(motion, k) is not None}
    np.savez(path, fps=motion.fps, **arrays)


def load_motion(nt, path):
    data = np.load(path)
    get = (lambda k: data[k] if k in data.files else None)
    return sub(nt, "blender.motion").SolvedMotion(
        poses=data["poses"], trans=data["trans"], betas=data["betas"], fps=float(data["fps"]),
        frames=data["frames"], landmarks=get("landmarks"), sigma=get("sigma"), residuals=get("residuals"))


def synthetic_take(nt, body, path, num_frames=48, seed=0):
    """An unlabeled take: landmarks of a synthetic motion, shuffled per frame, ~12% dropped,
    written as C3D (mm, Z up) with core's writer. Returns the motion it came from."""
    motion = sub(nt, "blender.motion").synthetic_motion(body, num_frames=num_frames, fps=120.0, seed=seed,
                                                        num_landmarks=36)
    rng = np.random.default_rng(seed)
    points = motion.landmarks.copy()
    points[rng.random(points.shape[:2]) < 0.12] = np.nan
    points[5, :30] = np.nan                      # a frame with few markers
    for f in range(num_frames):
        points[f] = points[f][rng.permutation(points.shape[1])]
    take = sub(nt, "core.io").MarkerTake(points=points, fps=120.0)
    sub(nt, "core.io").write_take(path, take, units="mm", up_axis="z")
    return motion


def synthetic_labeled_take(nt, body, path, num_frames=16, seed=1):
    """A labeled take: the default layout's markers on a synthetic motion (C3D, mm, Z up), so the
    pipeline can solve it from its labels without a landmark model."""
    pipeline = sub(nt, "core.pipeline")
    layout = sub(nt, "core.layouts").load_layout(pipeline.default_layout_name(), body)
    motion = sub(nt, "blender.motion").synthetic_motion(body, num_frames=num_frames, fps=120.0, seed=seed,
                                                        layout=layout, relaxed=True, step=0.01)
    markers = motion.landmarks[:, :layout.num_markers].copy()
    markers[np.random.default_rng(seed).random(markers.shape[:2]) < 0.05] = np.nan
    take = sub(nt, "core.io").MarkerTake(points=markers, fps=120.0, labels=layout.landmark_labels[:layout.num_markers])
    sub(nt, "core.io").write_take(path, take, units="mm", up_axis="z")
    return take


def check_result(nt, scene, arm, body_obj, motion, body, start_frame, frames):
    """Bone names/hierarchy; baked keys vs the solver's numbers after the basis change; world
    bone positions/rotations and skinned vertices vs the core forward pass (<= 1e-4 m)."""
    import bpy

    convert, bake, armature = sub(nt, "blender.convert"), sub(nt, "blender.bake"), sub(nt, "blender.armature")
    names = list(body.joint_names)
    bones = arm.data.bones
    assert sorted(b.name for b in bones) == sorted(names), [b.name for b in bones]
    for j, name in enumerate(names):
        parent = bones[name].parent
        expected = names[body.parents[j]] if body.parents[j] >= 0 else None
        assert (parent.name if parent else None) == expected, (name, parent, expected)

    rest = armature.bone_rest_rotations(arm, names)
    frames = np.asarray(frames)
    q_keys, loc_keys = bake.sample_pose_channels(arm, names, frames + start_frame)
    solved_index = {int(f): i for i, f in enumerate(motion.frames[motion.solved])}
    rows = [solved_index[int(f)] for f in frames]
    poses, trans = motion.poses[motion.solved], motion.trans[motion.solved]
    q_expected = convert.bone_pose_quaternions(poses, rest)[rows]  # continuity is over all solved frames
    loc_expected = convert.root_bone_locations(trans[rows], rest[0])
    key_error = max(np.abs(q_keys - q_expected).max(), np.abs(loc_keys - loc_expected).max())
    assert key_error < KEY_TOLERANCE, key_error

    out = body.forward(motion.betas, pose=poses[rows], trans=trans[rows], vertex_ids="all")
    joint_error = rotation_error = vertex_error = 0.0
    for i, frame in enumerate(frames + start_frame):
        scene.frame_set(int(frame))
        world = np.array(arm.matrix_world)
        heads = np.array([(world @ np.append(np.array(arm.pose.bones[n].head), 1.0))[:3] for n in names])
        joint_error = max(joint_error, np.abs(heads - convert.to_blender(out.joints[i])).max())
        mats = np.array([np.array(arm.pose.bones[n].matrix.to_3x3()) for n in names])
        rotation_error = max(rotation_error,
                             np.abs(mats - convert.rotation_to_blender(out.rotations[i]) @ rest).max())
        if body_obj is not None:
            evaluated = body_obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
            mesh = evaluated.to_mesh()
            co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", co)
            evaluated.to_mesh_clear()
            vertex_error = max(vertex_error, np.abs(co.reshape(-1, 3) - convert.to_blender(out.vertices[i])).max())
    assert joint_error < POSITION_TOLERANCE, joint_error
    assert rotation_error < 1e-4, rotation_error
    assert vertex_error < POSITION_TOLERANCE, vertex_error
    return {"key_error": float(key_error), "joint_error_m": float(joint_error),
            "rotation_error": float(rotation_error), "vertex_error_m": float(vertex_error)}


def shown_points(obj, scene, frame):
    """Positions a cloud object shows at ``frame`` (its evaluated Geometry Nodes output)."""
    import bpy

    scene.frame_set(int(frame))
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    geometry = evaluated.evaluated_geometry()  # keep a reference: the point cloud lives in it
    cloud, mesh = geometry.pointcloud, geometry.mesh
    if mesh is not None and len(mesh.vertices):  # landmarks: one 12-vertex ico sphere per point
        out = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", out)
        return out.reshape(-1, 12, 3).mean(axis=1)
    if cloud is None or len(cloud.points) == 0:
        return np.zeros((0, 3))
    out = np.empty(len(cloud.points) * 3, dtype=np.float32)
    cloud.attributes["position"].data.foreach_get("vector", out)
    return out.reshape(-1, 3)


def check_cloud_playback(nt, obj, scene, points_core, start_frame, frames):
    """The cloud shows exactly each frame's visible points (so the count varies per frame)."""
    convert = sub(nt, "blender.convert")
    counts = []
    for f in frames:
        shown = shown_points(obj, scene, start_frame + f)
        expected = points_core[f][np.isfinite(points_core[f]).all(axis=1)]
        assert shown.shape == expected.shape, (f, shown.shape, expected.shape)
        assert np.abs(shown - convert.to_blender(expected)).max(initial=0) < 1e-5
        counts.append(len(shown))
    assert len(shown_points(obj, scene, start_frame - 5)) == 0  # before the take: nothing shown
    assert len(shown_points(obj, scene, start_frame + len(points_core) + 3)) == 0  # and after it
    return counts


def objects_by_role(nt, scene):
    roles = {}
    for obj in scene.objects:
        role = obj.noisetail.role if hasattr(obj, "noisetail") else obj.get("noisetail", {}).get("role")
        roles.setdefault(role, []).append(obj)
    return roles


# ============================================================================ children
def child_headless(tmp):
    """write_blend into a fresh scene, check, reopen the file, check again."""
    import bpy

    import noisetail_addon as nt
    from noisetail_addon.blender.headless import write_blend
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.io import read_take

    tmp = Path(tmp)
    body = load_body(None)
    motion = load_motion(nt, tmp / "motion.npz")
    take = read_take(tmp / "take.c3d")
    summary = write_blend(motion, tmp / "out.blend", take=take, body=body)
    frames = [0, 5, 17, 40, len(motion.frames) - 1]
    results = {"write": summary}
    for stage in ("built", "reloaded"):
        if stage == "reloaded":
            bpy.ops.wm.open_mainfile(filepath=str(tmp / "out.blend"))
        scene = bpy.context.scene
        arm, body_obj = bpy.data.objects[summary["armature"]], bpy.data.objects[summary["body"]]
        markers, landmarks = bpy.data.objects[summary["markers"]], bpy.data.objects[summary["landmarks"]]
        errors = check_result(nt, scene, arm, body_obj, motion, body, START_FRAME, frames)
        counts = check_cloud_playback(nt, markers, scene, take.points, START_FRAME, range(take.num_frames))
        assert len(set(counts)) > 1, counts  # frame-varying counts
        lm_counts = check_cloud_playback(nt, landmarks, scene, motion.landmarks, START_FRAME, [0, 7])
        colours = landmarks.data.attributes["nt_color"]
        assert colours.data_type == "FLOAT_COLOR" and len(colours.data) == motion.landmarks.shape[0] * motion.landmarks.shape[1]
        collection = bpy.data.collections[summary["collection"]]
        assert {o.name for o in (arm, body_obj, markers, landmarks)} <= {o.name for o in collection.objects}
        assert body_obj.data.shape_keys is not None and len(body_obj.data.shape_keys.key_blocks) >= 11
        assert {g.name for g in body_obj.vertex_groups} == set(body.joint_names)
        assert scene.render.fps == 120 and scene.frame_start == START_FRAME
        results[stage] = {**errors, "marker_counts": counts[:8], "landmark_counts": lm_counts}
    print("RESULT " + json.dumps(results))


def child_bare_reload(tmp):
    """Open the saved file with NOTHING of NoiseTail registered: the take, landmarks and the
    animation still play (Geometry Nodes + plain F-curves need no add-on)."""
    import bpy

    import noisetail_addon as nt
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.io import read_take

    tmp = Path(tmp)
    assert "noisetail" not in bpy.types.Object.bl_rna.properties
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "out.blend"))
    scene = bpy.context.scene
    take = read_take(tmp / "take.c3d")
    markers = next(o for o in scene.objects if o.name.endswith(" markers"))
    arm = next(o for o in scene.objects if o.type == "ARMATURE")
    body_obj = next(o for o in scene.objects if o.type == "MESH" and o.parent == arm)
    counts = check_cloud_playback(nt, markers, scene, take.points, START_FRAME, range(0, take.num_frames, 3))
    errors = check_result(nt, scene, arm, body_obj, load_motion(nt, tmp / "motion.npz"), load_body(None),
                          START_FRAME, [3, 30])
    print("RESULT " + json.dumps({"counts": counts, **errors}))


def child_operators(tmp):
    """The add-on's operators: import, a failing solve (scene untouched), a solve with a stand-in
    pipeline, re-bake, FBX/BVH/AMASS exports, replacing the previous result."""
    import bpy

    import noisetail_addon as nt
    from noisetail_addon.blender import operators
    from noisetail_addon.blender.motion import synthetic_motion
    from noisetail_addon.core.body import load_body

    tmp = Path(tmp)
    nt.register()
    scene = bpy.context.scene
    body = load_body(None)
    out = {}
    assert bpy.ops.noisetail.import_take(filepath=str(tmp / "take.c3d")) == {"FINISHED"}
    take_obj = scene.noisetail.take_object
    assert take_obj is not None and take_obj.noisetail.role == "MARKERS" and take_obj.noisetail.num_frames == 48
    before = sorted(o.name for o in bpy.data.objects)

    def broken(request, progress, cancel):
        progress(3, 10)
        raise RuntimeError("the landmark model is corrupt")

    operators.SOLVE_FUNCTION = broken
    try:
        bpy.ops.noisetail.solve()
        raise AssertionError("a failing solve must report an error")
    except RuntimeError as exc:
        assert "corrupt" in str(exc)
    assert sorted(o.name for o in bpy.data.objects) == before and not scene.noisetail.solve_running
    out["failed_status"] = scene.noisetail.solve_status

    def stand_in(request, progress, cancel):
        frames = np.arange(request.take.num_frames)[request.frames]
        motion = synthetic_motion(body, num_frames=len(frames), fps=request.take.fps, seed=3, num_landmarks=20)
        motion.frames = frames
        progress(len(frames), len(frames))
        return motion, body

    # a failure while building the result (here: in the bake) rolls the build back
    from noisetail_addon.blender import scene_build as build_module

    operators.SOLVE_FUNCTION = stand_in
    real_bake = build_module.bake.bake_motion

    def failing_bake(*args, **kwargs):
        raise MemoryError("out of memory while baking")

    build_module.bake.bake_motion = failing_bake
    try:
        bpy.ops.noisetail.solve()
        raise AssertionError("a failing build must report an error")
    except RuntimeError as exc:
        assert "out of memory" in str(exc)
    finally:
        build_module.bake.bake_motion = real_bake
    assert sorted(o.name for o in bpy.data.objects) == before
    assert not [m for m in bpy.data.meshes if "solve data" in m.name or m.name.endswith(" body")]
    assert not bpy.data.armatures and not bpy.data.actions

    scene.noisetail.use_frame_range = True
    scene.noisetail.frame_start, scene.noisetail.frame_end = 11, 40   # take frames 10..39
    assert bpy.ops.noisetail.solve() == {"FINISHED"}
    arm = operators.result_armature(bpy.context)
    assert arm is not None and arm.noisetail.take_object == take_obj
    report = json.loads(scene.noisetail.last_report)
    assert report["frames_solved"] == 30, report
    from noisetail_addon.blender import scene_build

    motion, _ = scene_build.load_solve_data(arm.noisetail.solve_data)
    assert list(motion.frames) == list(range(10, 40))
    out["first"] = check_result(nt, scene, arm, arm.noisetail.body_object, motion, body, 1, [10, 25, 39])
    fcurves = list(__import__("noisetail_addon.blender.bake", fromlist=["x"]).action_fcurves(arm.animation_data.action, arm))
    assert len(fcurves) == 24 * 4 + 3 and all(len(fc.keyframe_points) == 30 for fc in fcurves)
    assert fcurves[0].keyframe_points[0].interpolation == "LINEAR"

    # edit the shape on the body's shape keys, re-bake: bones move to the new rest joints
    body_obj = arm.noisetail.body_object
    body_obj.data.shape_keys.key_blocks["shape_00"].value += 1.5
    assert bpy.ops.noisetail.rebake(update_shape=True) == {"FINISHED"}
    new_betas = np.array([float(b) for b in arm.noisetail.solve_data["noisetail_betas"]])
    motion.betas = new_betas
    out["rebaked"] = check_result(nt, scene, arm, body_obj, motion, body, 1, [12, 33])
    assert len([a for a in bpy.data.actions if a.users]) == 1

    for op, name in ((bpy.ops.noisetail.export_fbx, "out.fbx"), (bpy.ops.noisetail.export_bvh, "out.bvh"),
                     (bpy.ops.noisetail.export_npz, "out.npz")):
        assert op(filepath=str(tmp / name)) == {"FINISHED"}, name
        assert (tmp / name).stat().st_size > 1000, name
    amass = np.load(tmp / "out.npz")
    assert amass["poses"].shape == (30, 72) and float(amass["mocap_framerate"]) == 120.0
    assert "HIERARCHY" in (tmp / "out.bvh").read_text()[:20]

    # a second solve replaces the first result (only once the new one exists)
    assert bpy.ops.noisetail.solve() == {"FINISHED"}
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert [o.name for o in armatures] == ["take armature"], [o.name for o in armatures]
    assert len([m for m in bpy.data.meshes if m.name.startswith("take solve data")]) == 1
    out["panel_calls"] = draw_panels(bpy.context)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "ops.blend"))
    nt.unregister()
    print("RESULT " + json.dumps(out))


class _FakeLayout:
    """Records a panel's draw calls and checks every ``prop`` names a real property and every
    ``operator`` a registered operator (panels cannot be drawn without a window)."""

    def __init__(self, calls):
        import bpy

        self.calls = calls
        self.icons = {e.identifier for e in bpy.types.UILayout.bl_rna.functions["prop"].parameters["icon"].enum_items}
        self.use_property_split = self.use_property_decorate = self.active = self.enabled = False
        self.scale_y = 1.0

    def _child(self, *args, **kwargs):
        return _FakeLayout(self.calls)

    row = column = box = split = _child

    def _icon(self, kwargs):
        assert kwargs.get("icon", "NONE") in self.icons, kwargs["icon"]

    def prop(self, data, name, **kwargs):
        self._icon(kwargs)
        assert name in data.bl_rna.properties, f"{data} has no property {name!r}"
        self.calls.append(("prop", name))

    def operator(self, idname, **kwargs):
        import bpy

        self._icon(kwargs)
        category, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, category), name) and getattr(getattr(bpy.ops, category), name).idname()
        self.calls.append(("operator", idname))

    def label(self, **kwargs):
        self._icon(kwargs)
        self.calls.append(("label", kwargs.get("text", "")))

    def separator(self, **kwargs):
        pass

    def progress(self, **kwargs):
        self.calls.append(("progress", kwargs.get("text", "")))


def draw_panels(context):
    """Draw every NoiseTail panel into a fake layout; returns how many calls each made."""
    import types

    import bpy

    counts = {}
    for name in ("NOISETAIL_PT_main", "NOISETAIL_PT_take", "NOISETAIL_PT_solve", "NOISETAIL_PT_result"):
        cls = getattr(bpy.types, name)
        calls = []
        cls.draw(types.SimpleNamespace(layout=_FakeLayout(calls)), context)
        counts[name] = len(calls)
    return counts


def child_real_take(tmp):
    """CMU 01_01 (trimmed) through the import operator: the cloud shows each frame's markers."""
    import bpy

    import noisetail_addon as nt
    from noisetail_addon.core.io import read_take

    nt.register()
    path = Path(tmp) / "01_01_trimmed.c3d"
    assert bpy.ops.noisetail.import_take(filepath=str(path)) == {"FINISHED"}
    take = read_take(path)
    obj = bpy.context.scene.noisetail.take_object
    counts = check_cloud_playback(nt, obj, bpy.context.scene, take.points, obj.noisetail.start_frame,
                                  range(0, take.num_frames, 37))
    assert obj.noisetail.labels.split("\n")[:2] == take.labels[:2]
    print("RESULT " + json.dumps({"frames": take.num_frames, "slots": take.num_points, "counts": counts}))


def child_pipeline(tmp):
    """The panel's Solve with the real pipeline (labeled take, no model): result vs solve data,
    landmarks with sigma, frames outside the range unkeyed; save, reload, check again."""
    import bpy

    import noisetail_addon as nt
    from noisetail_addon.blender import operators, scene_build
    from noisetail_addon.blender.bake import action_fcurves
    from noisetail_addon.core.body import load_body

    tmp = Path(tmp)
    nt.register()
    body = load_body(None)
    synthetic_labeled_take(nt, body, tmp / "labeled.c3d")
    assert bpy.ops.noisetail.import_take(filepath=str(tmp / "labeled.c3d")) == {"FINISHED"}
    scene = bpy.context.scene
    settings = scene.noisetail
    take_obj = settings.take_object
    settings.use_frame_range = True
    settings.frame_start, settings.frame_end = 3, 12       # take frames 2..11
    assert operators.SOLVE_FUNCTION is None
    assert bpy.ops.noisetail.solve() == {"FINISHED"}, settings.solve_status
    arm = operators.result_armature(bpy.context)
    motion, _ = scene_build.load_solve_data(arm.noisetail.solve_data)
    assert list(motion.frames) == list(range(2, 12)), motion.frames
    solved = motion.frames[motion.solved]
    out = {"status": settings.solve_status, "report": json.loads(settings.last_report)}
    out["built"] = check_result(nt, scene, arm, arm.noisetail.body_object, motion, body, take_obj.noisetail.start_frame,
                                [solved[0], solved[-1]])
    keyed = {int(round(k.co[0])) for fc in action_fcurves(arm.animation_data.action, arm) for k in fc.keyframe_points}
    assert keyed == {int(f) + take_obj.noisetail.start_frame for f in solved}, keyed
    landmarks = arm.noisetail.landmarks_object
    assert landmarks is not None and "nt_sigma" in landmarks.data.attributes
    names = (arm.name, arm.noisetail.body_object.name)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "pipeline.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "pipeline.blend"))
    scene = bpy.context.scene
    arm, body_obj = bpy.data.objects[names[0]], bpy.data.objects[names[1]]
    out["reloaded"] = check_result(nt, scene, arm, body_obj, motion, body, arm.noisetail.start_frame,
                                   [solved[0], solved[-1]])
    nt.unregister()
    print("RESULT " + json.dumps(out))


CHILDREN = {"headless": child_headless, "bare_reload": child_bare_reload, "operators": child_operators,
            "real_take": child_real_take, "pipeline": child_pipeline}


# ============================================================================ tests
def _need_bpy():
    if importlib.util.find_spec("bpy") is None:
        pytest.skip("bpy (Blender as a module) is not installed: pip install bpy==5.0.1")


def run_child(name, *args, env=None, timeout=300) -> dict:
    _need_bpy()
    full_env = {**os.environ, **(env or {})}
    full_env["PYTHONPATH"] = os.pathsep.join([str(REPO), full_env.get("PYTHONPATH", "")])
    result = subprocess.run([sys.executable, __file__, name, *map(str, args)], cwd=REPO, capture_output=True,
                            text=True, timeout=timeout, env=full_env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, f"child {name} failed:\n{result.stdout[-4000:]}\n{result.stderr[-6000:]}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    import noisetail_addon as nt
    from noisetail_addon.core.body import load_body

    tmp = tmp_path_factory.mktemp("blender_scene")
    body = load_body(None)
    motion = synthetic_take(nt, body, tmp / "take.c3d")
    save_motion(tmp / "motion.npz", motion)
    return tmp


def test_headless_scene_matches_core_and_survives_reload(scene_files):
    result = run_child("headless", scene_files)
    print(json.dumps(result))
    for stage in ("built", "reloaded"):
        assert result[stage]["joint_error_m"] < POSITION_TOLERANCE
        assert result[stage]["vertex_error_m"] < POSITION_TOLERANCE
    assert (scene_files / "out.blend").exists()


def test_saved_file_plays_without_the_add_on(scene_files):
    if not (scene_files / "out.blend").exists():
        run_child("headless", scene_files)
    result = run_child("bare_reload", scene_files)
    assert len(set(result["counts"])) > 1


def test_operators_import_solve_rebake_export(scene_files):
    result = run_child("operators", scene_files)
    assert "corrupt" in result["failed_status"]
    assert all(count > 1 for name, count in result["panel_calls"].items() if name != "NOISETAIL_PT_main")
    assert result["rebaked"]["joint_error_m"] < POSITION_TOLERANCE


def _need_pipeline():
    if importlib.util.find_spec("noisetail_addon.core.pipeline") is None:
        pytest.skip("core.pipeline is not there yet")


def test_operator_solves_with_the_pipeline(tmp_path):
    _need_pipeline()
    result = run_child("pipeline", tmp_path)
    print(json.dumps(result))
    assert result["report"]["frames_solved"] >= 8 and result["status"].startswith("Done")
    assert result["reloaded"]["joint_error_m"] < POSITION_TOLERANCE


def test_real_cmu_take_plays_back_its_markers(c3d_01_01, tmp_path):
    from noisetail_addon.core.io import read_take, write_take

    take = read_take(c3d_01_01)
    write_take(tmp_path / "01_01_trimmed.c3d", take.subset(slice(0, 600)))  # 5 s at 120 Hz
    result = run_child("real_take", tmp_path)
    assert result["frames"] == 600 and result["slots"] == take.num_points
    assert min(result["counts"]) > 30


def _script(*args, timeout=300):
    _need_bpy()
    return subprocess.run([sys.executable, str(REPO / "scripts" / "blender_solve.py"), "--", *map(str, args)],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_blender_solve_script_exit_codes_and_batch(scene_files, tmp_path):
    ok = _script("solve", scene_files / "take.c3d", "--blend", tmp_path / "one.blend", "--synthetic-motion",
                 "--npz", tmp_path / "one.npz", "--report", tmp_path / "one.json", "--quiet")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert (tmp_path / "one.blend").exists() and (tmp_path / "one.npz").exists()
    assert json.loads((tmp_path / "one.json").read_text())["status"] == "ok"
    missing = _script("solve", tmp_path / "nope.c3d", "--blend", tmp_path / "nope.blend", "--synthetic-motion")
    assert missing.returncode == 1 and "FAILED" in missing.stderr
    folder = tmp_path / "takes"
    folder.mkdir()
    for name in ("a.c3d", "b.c3d"):
        (folder / name).write_bytes((scene_files / "take.c3d").read_bytes())
    (folder / "broken.trc").write_text("not a trc file\n")
    batch = _script("batch", folder, "--out", tmp_path / "out", "--synthetic-motion", "--quiet")
    assert batch.returncode == 1, batch.stdout + batch.stderr   # one take failed -> non-zero
    report = json.loads((tmp_path / "out" / "noisetail_batch.json").read_text())
    assert report["takes"] == 3 and report["succeeded"] == 2 and report["failed"] == 1
    assert sorted(p.name for p in (tmp_path / "out").glob("*.blend")) == ["a.blend", "b.blend"]


def test_blender_solve_script_with_the_pipeline(tmp_path):
    _need_pipeline()
    import noisetail_addon as nt
    from noisetail_addon.core.body import load_body

    synthetic_labeled_take(nt, load_body(None), tmp_path / "labeled.c3d", num_frames=12)
    ok = _script("solve", tmp_path / "labeled.c3d", "--labeled", "--blend", tmp_path / "solved.blend",
                 "--report", tmp_path / "solved.json", "--quiet")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    report = json.loads((tmp_path / "solved.json").read_text())
    assert report["status"] == "ok" and report["frames_solved"] == 12 and report["mode"] == "labeled"
    unlabeled = _script("solve", tmp_path / "labeled.c3d", "--model", tmp_path / "missing.onnx",
                        "--blend", tmp_path / "no.blend", "--quiet")
    assert unlabeled.returncode == 1 and not (tmp_path / "no.blend").exists()


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    CHILDREN[sys.argv[1]](*sys.argv[2:])
