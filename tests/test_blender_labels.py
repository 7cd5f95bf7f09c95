"""A tracking solve's labeling in real Blender (the bpy module, in a child process like
test_blender_scene.py): the take's raw points coloured by their solved label (``nt_label`` /
``nt_color``, carried to the shown points by the cloud node group), a "gap-filled markers" cloud
of the markers the solved body filled in, both surviving a save / reload; a result without
labeling builds exactly as before; removing the result removes its gap-filled markers."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from test_blender_scene import REPO, _need_bpy, shown_points

TAKE_FRAMES, SLOTS, MARKERS = 14, 6, 4
SOLVED = slice(2, 12)          # take frames the solve covered
UNSOLVED = 5                   # index in the solve (take frame 7)
NAME = "lab"


def labeled_case(body):
    """(SolveResult with labeling, MarkerTake): 4 markers + 2 joints, 6 raw points per frame,
    solve over take frames 2..11, frame index 5 of the solve not solved."""
    from noisetail_addon.blender.motion import synthetic_motion
    from noisetail_addon.core.io import MarkerTake
    from noisetail_addon.core.pipeline import SolveResult

    rng = np.random.default_rng(4)
    num = SOLVED.stop - SOLVED.start
    motion = synthetic_motion(body, num_frames=num, fps=120.0, seed=2)
    marker_points = rng.normal(scale=0.3, size=(num, MARKERS, 3)) + [0.0, 1.0, 0.0]
    filled = rng.random((num, MARKERS)) < 0.3
    filled[0, 1] = True
    status = np.array(["ok"] * num)
    status[UNSOLVED] = "too_few_landmarks"
    marker_points[UNSOLVED] = np.nan
    filled[UNSOLVED] = False
    points = rng.normal(scale=0.5, size=(TAKE_FRAMES, SLOTS, 3)) + [0.0, 1.0, 0.0]  # ghosts everywhere
    points[rng.random((TAKE_FRAMES, SLOTS)) < 0.1] = np.nan
    labels = np.full((num, SLOTS), -1)
    for f in range(num):
        if f == UNSOLVED:
            continue
        observed = np.flatnonzero(~filled[f])
        slots = rng.permutation(SLOTS)[:len(observed)]
        labels[f, slots] = observed
        points[SOLVED.start + f, slots] = marker_points[f, observed]
    take = MarkerTake(points=points, fps=120.0, first_frame=1, source_path="/takes/lab.c3d")
    landmarks = np.full((num, MARKERS + 2, 3), np.nan)
    result = SolveResult(
        poses=motion.poses, trans=motion.trans, betas=motion.betas, mocap_framerate=120.0,
        frames=take.first_frame + np.arange(SOLVED.start, SOLVED.stop), landmarks=landmarks,
        fitted_landmarks=landmarks, landmark_labels=[f"M{i}" for i in range(MARKERS)] + ["pelvis", "head"],
        sigma=np.full((num, MARKERS + 2), np.nan), residuals=np.full((num, MARKERS + 2), np.nan), status=status,
        body_name=body.name, layout_name="test4", joint_names=list(body.joint_names), source_path=take.source_path,
        point_labels=labels, marker_points=marker_points, marker_filled=filled,
        label_confidence=np.where(filled, np.nan, 0.9), frame_track=np.array(["tracked"] * num))
    return result, take


def expected_take_labels(result):
    full = np.full((TAKE_FRAMES, SLOTS), -1)
    full[SOLVED] = result.point_labels
    return full


def shown_colours(obj, scene, frame):
    import bpy

    scene.frame_set(int(frame))
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    geometry = evaluated.evaluated_geometry()
    cloud = geometry.pointcloud
    if cloud is None or len(cloud.points) == 0:
        return np.zeros((0, 4))
    out = np.empty(len(cloud.points) * 4, dtype=np.float32)
    cloud.attributes["nt_color"].data.foreach_get("color", out)
    return out.reshape(-1, 4)


def modifier_material(obj):
    modifier = obj.modifiers["NoiseTail Cloud"]
    return modifier[modifier.node_group.interface.items_tree["Material"].identifier]


# ============================================================================ child
def child_labels(tmp):
    import bpy

    from noisetail_addon.blender import scene_build, storage
    from noisetail_addon.blender.convert import to_blender
    from noisetail_addon.blender.headless import build_scene, write_blend
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.io.labeled import label_colours

    tmp = Path(tmp)
    body = load_body(None)
    result, take = labeled_case(body)
    expected = expected_take_labels(result)
    colours = label_colours(expected, MARKERS)
    summary = write_blend(result, tmp / "labels.blend", take=take, body=body)
    assert summary["filled"] == f"{take.source_path.rsplit('/', 1)[1][:-4]} gap-filled markers", summary
    out = {"summary": summary}
    for stage in ("built", "reloaded"):
        if stage == "reloaded":
            bpy.ops.wm.open_mainfile(filepath=str(tmp / "labels.blend"))
        scene = bpy.context.scene
        take_obj, filled_obj = bpy.data.objects[summary["markers"]], bpy.data.objects[summary["filled"]]
        arm = bpy.data.objects[summary["armature"]]
        start = take_obj.noisetail.start_frame
        stored = storage.read_attribute(take_obj.data, "nt_label", "INT")
        assert stored.shape == (TAKE_FRAMES * SLOTS,)
        np.testing.assert_array_equal(stored.reshape(TAKE_FRAMES, SLOTS), expected)
        stored_colours = storage.read_attribute(take_obj.data, "nt_color", "FLOAT_COLOR")
        np.testing.assert_allclose(stored_colours.reshape(TAKE_FRAMES, SLOTS, 4), colours, atol=1e-6)
        assert modifier_material(take_obj).name == "NoiseTail Labeled Markers"
        shown = 0
        for f in (0, SOLVED.start, SOLVED.start + 3, SOLVED.start + UNSOLVED, TAKE_FRAMES - 1):
            visible = np.isfinite(take.points[f]).all(axis=1)
            colour = shown_colours(take_obj, scene, start + f)
            np.testing.assert_allclose(colour, colours[f][visible], atol=1e-6)
            shown += len(colour)
        # the gap-filled markers: one slot per layout marker on the solve's frames
        settings = filled_obj.noisetail
        # laid out from take frame 0, like the landmarks
        assert settings.num_slots == MARKERS and settings.num_frames == SOLVED.stop
        assert settings.role == "LANDMARKS" and settings.armature_object == arm and settings.take_object == take_obj
        assert settings.labels.split("\n") == [f"M{i}" for i in range(MARKERS)]
        assert modifier_material(filled_obj).name == "NoiseTail Gap-filled Markers"
        assert filled_obj.name in bpy.data.collections[summary["collection"]].objects
        counts = []
        for f in range(SOLVED.stop - SOLVED.start):
            points = shown_points(filled_obj, scene, start + SOLVED.start + f)
            expected_points = result.marker_points[f][result.marker_filled[f]]
            assert points.shape == expected_points.shape, (f, points.shape, expected_points.shape)
            assert np.abs(points - to_blender(expected_points)).max(initial=0) < 1e-5
            counts.append(len(points))
        assert counts[UNSOLVED] == 0 and sum(counts) == int(result.marker_filled.sum()) > 0
        out[stage] = {"filled_counts": counts, "shown_points": shown}

    # removing the result removes its gap-filled markers too (the take keeps its colours)
    scene_build.remove_result(bpy.data.objects[summary["armature"]])
    assert summary["filled"] not in bpy.data.objects and summary["markers"] in bpy.data.objects

    # a result without labeling builds as before: plain markers material, no label attribute, no filled cloud
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    for name in ("point_labels", "marker_points", "marker_filled", "label_confidence", "frame_track"):
        setattr(result, name, None)
    built = build_scene(result, take, body, name="plain")
    assert built["filled"] is None and "nt_label" not in built["take"].data.attributes
    assert "nt_color" not in built["take"].data.attributes
    assert modifier_material(built["take"]).name == "NoiseTail Markers"
    assert not [o.name for o in bpy.data.objects if "gap-filled" in o.name]
    assert sorted(built) == ["action", "armature", "body", "collection", "filled", "landmarks", "take"]
    print("RESULT " + json.dumps(out))


CHILDREN = {"labels": child_labels}


def run_child(name, *args, timeout=300) -> dict:
    _need_bpy()
    env = {**os.environ}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")])
    result = subprocess.run([sys.executable, __file__, name, *map(str, args)], cwd=REPO, capture_output=True,
                            text=True, timeout=timeout, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, f"child {name} failed:\n{result.stdout[-4000:]}\n{result.stderr[-6000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def test_labeled_result_colours_the_take_and_shows_gap_filled_markers(tmp_path):
    result = run_child("labels", tmp_path)
    for stage in ("built", "reloaded"):
        assert result[stage]["filled_counts"][UNSOLVED] == 0 and sum(result[stage]["filled_counts"]) > 0
    assert (tmp_path / "labels.blend").exists()


if __name__ == "__main__":
    sys.path[:0] = [str(REPO), str(REPO / "tests")]
    CHILDREN[sys.argv[1]](*sys.argv[2:])
