"""Headless use from the bpy module or ``blender -b``: build a solve into a fresh scene and save.

``write_blend`` is what ``python -m noisetail_addon solve ... --blend out.blend`` calls; it runs
the same builders as the panel's operators (``scene_build``), in a plain loop, with no timers,
modal operators or windows.
"""

from __future__ import annotations

import time
from pathlib import Path

import bpy

from . import props, scene_build
from .motion import as_solved_motion


def _load_body(body, result):
    if body is not None and not isinstance(body, (str, Path)):
        return body
    from ..core.body import load_body

    return load_body(body if body is not None else getattr(result, "body_path", None))


def _load_take(take):
    if take is None or not isinstance(take, (str, Path)):
        return take
    from ..core.io import read_take

    return read_take(take)


def build_scene(result, take=None, body=None, *, scene=None, name: str | None = None, start_frame: int = 1,
                layout_name: str = "", report: dict | None = None, match_scene: bool = True) -> dict:
    """Marker cloud (if ``take``) + result objects in ``scene`` (default: the context scene)."""
    props.ensure_registered()
    scene = scene or bpy.context.scene
    body = _load_body(body, result)
    take = _load_take(take)
    motion = as_solved_motion(result, first_frame=take.first_frame if take is not None else None)
    name = name or (scene_build.take_display_name(take) if take is not None else "take")
    take_obj = None
    if take is not None:
        take_obj = scene_build.add_take_object(scene, take, name=name, start_frame=start_frame,
                                               match_scene=match_scene)
    elif match_scene:
        first = int(motion.frames.min(initial=0))
        scene_build.set_scene_timing(scene, motion.fps, start_frame + first, int(motion.frames.max(initial=0)) - first + 1)
    built = scene_build.build_result(scene, motion, body, take_obj=take_obj, name=name, start_frame=start_frame,
                                     layout_name=layout_name, report=report)
    built["take"] = take_obj
    return built


def write_blend(result, path, take=None, body=None, *, compress: bool = False,
                layout_name: str = "", report: dict | None = None) -> dict:
    """Build ``result`` (a ``SolveResult`` or anything ``as_solved_motion`` reads) into a fresh
    scene and save it to ``path``.

    take: a ``MarkerTake`` or a recording path (adds the marker cloud); body: a ``BodyModel``, a
    body file path, or None for ``result.body_path`` / the free default body. The current
    Blender session is replaced by an empty file first (this is for command-line use).
    Returns a summary dict (object names, seconds)."""
    started = time.perf_counter()
    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    props.ensure_registered()
    scene.name = "NoiseTail"
    built = build_scene(result, take, body, scene=scene, layout_name=layout_name, report=report)
    _add_camera_and_light(scene, built)
    built_s = time.perf_counter() - started
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=compress, check_existing=False)
    return {
        "path": str(path),
        "armature": built["armature"].name,
        "body": built["body"].name,
        "landmarks": built["landmarks"].name if built["landmarks"] else None,
        "filled": built["filled"].name if built.get("filled") else None,
        "markers": built["take"].name if built.get("take") else None,
        "collection": built["collection"].name,
        "build_seconds": round(built_s, 3),
        "seconds": round(time.perf_counter() - started, 3),
    }


def _add_camera_and_light(scene, built) -> None:
    """A front camera looking at the character's start position and a sun, for quick renders."""
    if scene.camera is None:
        camera = bpy.data.objects.new("NoiseTail camera", bpy.data.cameras.new("NoiseTail camera"))
        built["collection"].objects.link(camera)
        camera.location = (0.0, -5.5, 1.0)
        camera.rotation_euler = (1.5708, 0.0, 0.0)
        camera.data.lens = 40
        scene.camera = camera
    if not any(o.type == "LIGHT" for o in scene.objects):
        sun = bpy.data.objects.new("NoiseTail sun", bpy.data.lights.new("NoiseTail sun", "SUN"))
        built["collection"].objects.link(sun)
        sun.rotation_euler = (0.8, 0.2, -0.4)


def render_preview(path, frame: int | None = None, resolution=(960, 720), scene=None, xray: bool = False) -> str:
    """Render ``frame`` of ``scene`` with Workbench (works headless in the bpy module) to ``path``:
    body (X-ray), raw markers (white), solved landmarks coloured by sigma (green -> red)."""
    scene = scene or bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "MATERIAL"
    shading.show_xray = bool(xray)
    shading.xray_alpha = 0.55
    shading.show_cavity = False
    shading.show_object_outline = False
    world = scene.world or bpy.data.worlds.new("NoiseTail")
    scene.world = world
    world.color = (0.05, 0.055, 0.065)
    scene.render.image_settings.file_format = "PNG"
    if frame is not None:
        scene.frame_set(int(frame))
    _frame_camera(scene)
    scene.render.filepath = str(Path(path).resolve())
    bpy.ops.render.render(write_still=True, scene=scene.name)
    return scene.render.filepath


def _frame_camera(scene) -> None:
    """Point the scene camera (made if missing) at the body, from its front-left, at this frame."""
    import numpy as np
    from mathutils import Matrix, Vector

    props.ensure_registered()
    body = next((o for o in scene.objects if o.type == "MESH" and o.noisetail.role == "BODY"), None)
    if body is None:
        return
    evaluated = body.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    evaluated.to_mesh_clear()
    co = co.reshape(-1, 3) @ np.array(body.matrix_world.to_3x3()).T + np.array(body.matrix_world.translation)
    centre = Vector(((co.min(0) + co.max(0)) / 2).tolist())
    height = float(co[:, 2].max() - co[:, 2].min())
    forward = Vector((0.0, -1.0, 0.0))  # the rest character faces -Y
    arm = body.parent
    if arm is not None and arm.type == "ARMATURE" and len(arm.pose.bones):
        root = arm.pose.bones[0]
        # world rotation of the root = posed matrix x rest matrix^-1 (both in armature space)
        turn = (arm.matrix_world.to_3x3() @ root.matrix.to_3x3() @ root.bone.matrix_local.to_3x3().inverted())
        forward = turn @ forward
        forward.z = 0.0
        if forward.length < 1e-6:
            forward = Vector((0.0, -1.0, 0.0))
        forward.normalize()
    side = Matrix.Rotation(-0.5, 3, "Z") @ forward  # about 30 degrees to the character's right
    camera = scene.camera
    if camera is None:
        camera = bpy.data.objects.new("NoiseTail camera", bpy.data.cameras.new("NoiseTail camera"))
        scene.collection.objects.link(camera)
        scene.camera = camera
    camera.data.lens = 50
    offset = (side + Vector((0.0, 0.0, 0.12))).normalized() * max(height, 1.0) * 2.6
    camera.location = centre + offset
    camera.rotation_euler = (centre - camera.location).to_track_quat("-Z", "Y").to_euler()


def preview(output, blend=None, frame: int | None = None, resolution=(960, 720)) -> str:
    """Render a frame of ``blend``, or of a synthetic solve of the free body on the shipped CMU-41
    layout (markers jittered and dropped, a few stray reflections; frame 40) to ``output``."""
    if blend:
        bpy.ops.wm.open_mainfile(filepath=str(Path(blend).resolve()))
        return render_preview(output, frame=frame, resolution=resolution)
    import numpy as np

    from ..core.body import load_body
    from ..core.io import MarkerTake
    from ..core.layouts import load_layout
    from .motion import synthetic_motion
    from .solve_job import default_layout

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    body = load_body(None)
    layout = load_layout(default_layout(), body)
    frames = 90
    motion = synthetic_motion(body, num_frames=frames, fps=120.0, seed=7, step=0.012, layout=layout, relaxed=True)
    rng = np.random.default_rng(7)
    markers = motion.landmarks[:, :layout.num_markers] + rng.normal(scale=0.004, size=(frames, layout.num_markers, 3))
    markers[rng.random(markers.shape[:2]) < 0.12] = np.nan
    ghosts = rng.normal(scale=0.5, size=(frames, 4, 3)) + motion.trans[:, None] + [0, 0.9, 0]  # stray reflections
    take = MarkerTake(points=np.concatenate([markers, ghosts], axis=1), fps=120.0, source_path="synthetic")
    build_scene(motion, take, body, name="preview")
    return render_preview(output, frame=40 if frame is None else frame, resolution=resolution)
