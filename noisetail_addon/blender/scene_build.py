"""Build NoiseTail's objects in a scene: the take's marker cloud, and a solve's result (armature,
skinned body, landmarks, baked action), all in one collection per take. Shared by the operators
(main thread) and the headless ``write_blend``; touches bpy, does no solving.

A tracking solve (``SolvedMotion.point_labels`` etc.) also colours the take's raw points by their
solved label (``nt_label`` / ``nt_color`` on the take's cloud, unassigned grey) and adds a
"<take> gap-filled markers" cloud of the markers the solved body filled in.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np

from . import armature, bake, clouds, storage
from .motion import SolvedMotion

COLLECTION_PREFIX = "NoiseTail "
SOLVE_DATA_VERSION = 1
FILLED_NAME = "gap-filled markers"  # "<take> gap-filled markers": the markers the solved body filled in


# ---------------------------------------------------------------------------------- scene & take
def take_collection(scene, take_name: str, create: bool = True):
    name = f"{COLLECTION_PREFIX}{take_name}"
    collection = bpy.data.collections.get(name)
    if collection is None and create:
        collection = bpy.data.collections.new(name)
    if collection is not None and collection.name not in scene.collection.children:
        scene.collection.children.link(collection)
    return collection


def set_scene_timing(scene, fps: float, start: int, num_frames: int) -> None:
    """Scene frame rate = the take's (as fps / fps_base), range = the take's frames."""
    whole = max(1, int(round(fps)))
    scene.render.fps = whole
    scene.render.fps_base = whole / float(fps)
    scene.frame_start = int(start)
    scene.frame_end = int(start + max(num_frames, 1) - 1)


def take_display_name(take, fallback: str = "take") -> str:
    return Path(take.source_path).stem if getattr(take, "source_path", "") else fallback


def add_take_object(scene, take, *, name: str | None = None, start_frame: int = 1,
                    match_scene: bool = True) -> bpy.types.Object:
    """The take's marker cloud in its own collection (stored in the .blend)."""
    name = name or take_display_name(take)
    collection = take_collection(scene, name)
    points = take.exported_points()  # invalid frames blanked
    obj = clouds.create_cloud_object(f"{name} markers", points, kind="MARKERS", collection=collection,
                                     start_frame=start_frame)
    settings = obj.noisetail
    settings.take_name = name
    settings.source_path = str(take.source_path or "")
    settings.source_units = take.source_units
    settings.source_up_axis = take.source_up_axis
    settings.fps = float(take.fps)
    settings.first_frame = int(take.first_frame)
    if take.labels is not None:
        settings.labels = "\n".join(take.labels)
    obj["noisetail_skipped"] = json.dumps(take.skipped)
    if match_scene:
        set_scene_timing(scene, take.fps, start_frame, take.num_frames)
    settings_scene = getattr(scene, "noisetail", None)
    if settings_scene is not None:
        settings_scene.take_object = obj
        settings_scene.frame_start, settings_scene.frame_end = start_frame, start_frame + take.num_frames - 1
    return obj


def take_from_object(obj):
    """Rebuild a ``MarkerTake`` from a marker cloud object (works without the source file)."""
    from ..core.io import MarkerTake

    settings = obj.noisetail
    points = clouds.cloud_points(obj)
    valid = np.isfinite(points).any(axis=(1, 2))
    labels = settings.labels.split("\n") if settings.labels else None
    if labels is not None and len(labels) != points.shape[1]:
        labels = None
    try:
        skipped = json.loads(obj.get("noisetail_skipped", "{}"))
    except (TypeError, ValueError):
        skipped = {}
    return MarkerTake(points=points, fps=settings.fps or 120.0, valid=valid, labels=labels,
                      source_path=settings.source_path, source_units=settings.source_units or "m",
                      source_up_axis=settings.source_up_axis or "y", first_frame=settings.first_frame,
                      skipped=skipped)


# ---------------------------------------------------------------------------------- solve data
def store_solve_data(motion: SolvedMotion, joint_names, name: str) -> bpy.types.Mesh:
    """Per-frame solved parameters as point attributes of a data-only mesh (one point per solved
    frame), so a saved file can be re-baked and exported as AMASS .npz without the solver."""
    mesh = storage.new_point_mesh(name, motion.num_frames)
    storage.write_attribute(mesh, "nt_frame", "INT", motion.frames)
    storage.write_attribute(mesh, "nt_trans", "FLOAT_VECTOR", motion.trans)
    for j, joint in enumerate(joint_names):
        storage.write_attribute(mesh, f"nt_pose_{joint}", "FLOAT_VECTOR", motion.poses[:, j])
    if motion.residuals is not None:
        storage.write_attribute(mesh, "nt_residual", "FLOAT", motion.residuals)
    mesh["noisetail_version"] = SOLVE_DATA_VERSION
    mesh["noisetail_betas"] = [float(b) for b in motion.betas]
    mesh["noisetail_fps"] = float(motion.fps)
    mesh["noisetail_joints"] = "\n".join(joint_names)
    return mesh


def load_solve_data(mesh) -> tuple[SolvedMotion, list[str]]:
    joint_names = str(mesh["noisetail_joints"]).split("\n")
    poses = np.stack([storage.read_attribute(mesh, f"nt_pose_{j}", "FLOAT_VECTOR") for j in joint_names], axis=1)
    motion = SolvedMotion(
        poses=poses.astype(np.float64),
        trans=storage.read_attribute(mesh, "nt_trans", "FLOAT_VECTOR").astype(np.float64),
        # a real copy: np.asarray would view the ID property's memory, freed when a file loads
        betas=np.array([float(b) for b in mesh.get("noisetail_betas", [])], dtype=np.float64),
        fps=float(mesh.get("noisetail_fps", 30.0)),
        frames=storage.read_attribute(mesh, "nt_frame", "INT").astype(np.int64),
        residuals=None if mesh.attributes.get("nt_residual") is None
        else storage.read_attribute(mesh, "nt_residual", "FLOAT").astype(np.float64),
    )
    return motion, joint_names


# ---------------------------------------------------------------------------------- result
def remove_result(arm_obj) -> None:
    """Delete a result's objects (armature, body, landmarks, gap-filled markers) and their private data."""
    settings = arm_obj.noisetail
    doomed = [o for o in (settings.body_object, settings.landmarks_object, arm_obj) if o is not None]
    doomed += [o for o in bpy.data.objects if o.noisetail.armature_object == arm_obj and o not in doomed]
    data = [settings.solve_data] + [o.data for o in doomed]
    actions = [arm_obj.animation_data.action] if arm_obj.animation_data and arm_obj.animation_data.action else []
    for obj in doomed:
        bpy.data.objects.remove(obj, do_unlink=True)
    for block in data:
        if block is None or block.users:
            continue
        if isinstance(block, bpy.types.Mesh):
            bpy.data.meshes.remove(block)
        elif isinstance(block, bpy.types.Armature):
            bpy.data.armatures.remove(block)
    for action in actions:
        if action.users == 0:
            bpy.data.actions.remove(action)


def rename_result(built: dict, take_name: str) -> None:
    """Give a result's objects their plain names ("<take> armature", ...) once they are free."""
    for key in ("armature", "body", "landmarks", "filled"):
        obj = built.get(key)
        if obj is not None:
            obj.name = f"{take_name} {FILLED_NAME if key == 'filled' else key}"
            if obj.data is not None and obj.data.users == 1:
                obj.data.name = obj.name
    data = built["armature"].noisetail.solve_data
    if data is not None:
        data.name = f"{take_name} solve data"
    if built.get("action") is not None:
        built["action"].name = f"{take_name} motion"


def results_of_take(take_obj):
    return [o for o in bpy.data.objects if o.type == "ARMATURE" and o.noisetail.role == "ARMATURE"
            and o.noisetail.take_object == take_obj]


def build_result(scene, motion: SolvedMotion, body, *, take_obj=None, name: str | None = None,
                 start_frame: int | None = None, body_path: str = "", layout_name: str = "",
                 report: dict | None = None) -> dict:
    """Armature + skinned body + landmarks + baked action in the take's collection.

    A tracking solve's labeling also colours ``take_obj``'s points by label and adds the gap-filled
    markers (``"filled"``, None without labeling or when nothing was filled).

    Returns {"collection", "armature", "body", "landmarks", "filled", "action"}."""
    before = {kind: set(getattr(bpy.data, kind)) for kind in _RESULT_DATA}
    try:
        return _build_result(scene, motion, body, take_obj=take_obj, name=name, start_frame=start_frame,
                             body_path=body_path, layout_name=layout_name, report=report)
    except BaseException:
        _remove_new_data(before)  # a failed build leaves the file as it was
        raise


_RESULT_DATA = ("objects", "meshes", "armatures", "actions", "materials", "node_groups", "collections")


def _remove_new_data(before: dict) -> None:
    for kind in _RESULT_DATA:
        collection = getattr(bpy.data, kind)
        for block in [b for b in collection if b not in before[kind]]:
            try:
                collection.remove(block)
            except (ReferenceError, RuntimeError):
                pass


def _build_result(scene, motion, body, *, take_obj, name, start_frame, body_path, layout_name, report) -> dict:
    take_name = name or (take_obj.noisetail.take_name if take_obj is not None else "take")
    if start_frame is None:
        start_frame = take_obj.noisetail.start_frame if take_obj is not None else scene.frame_start
    collection = take_collection(scene, take_name)
    joint_names = list(body.joint_names)
    if motion.poses.shape[1] != len(joint_names):
        raise ValueError(f"the solve has {motion.poses.shape[1]} joints, body '{body.name}' has {len(joint_names)}")
    point_labels = take_point_labels(motion, take_obj) if take_obj is not None else None
    arm_obj = armature.build_armature(body, motion.betas, f"{take_name} armature", collection)
    body_obj = armature.build_body_mesh(body, motion.betas, f"{take_name} body", collection, arm_obj)
    rest = armature.bone_rest_rotations(arm_obj, joint_names)
    action = bake.bake_motion(arm_obj, motion, joint_names, rest, start_frame=start_frame,
                              name=f"{take_name} motion")
    landmarks_obj = None
    if motion.landmarks is not None:
        landmarks_obj = clouds.create_cloud_object(
            f"{take_name} landmarks", motion_landmarks_on_take_frames(motion), kind="LANDMARKS",
            collection=collection, start_frame=start_frame + int(motion.frames.min(initial=0)),
            sigma=motion_sigma_on_take_frames(motion))
        landmarks_obj.noisetail.take_name = take_name
        landmarks_obj.noisetail.fps = motion.fps
        if motion.landmark_names:
            landmarks_obj.noisetail.labels = "\n".join(motion.landmark_names)

    settings = arm_obj.noisetail
    settings.take_name = take_name
    settings.take_object = take_obj
    settings.body_object = body_obj
    settings.landmarks_object = landmarks_obj
    settings.solve_data = store_solve_data(motion, joint_names, f"{take_name} solve data")
    settings.body_path = str(body_path or getattr(body, "source_path", ""))
    settings.body_name = body.name
    settings.layout_name = layout_name
    settings.fps = motion.fps
    settings.num_frames = motion.num_frames
    settings.start_frame = int(start_frame)
    settings.report = json.dumps(_jsonable(report if report is not None else motion.report))
    filled_obj = None
    if motion.marker_points is not None and motion.marker_filled[motion.solved].any():
        filled_obj = clouds.create_cloud_object(
            f"{take_name} {FILLED_NAME}", motion_filled_on_take_frames(motion), kind="LANDMARKS",
            collection=collection, start_frame=start_frame + int(motion.frames.min(initial=0)),
            radius=clouds.FILLED_RADIUS, material=clouds.cloud_material("FILLED"))
        filled_obj.noisetail.take_name = take_name
        filled_obj.noisetail.fps = motion.fps
        if motion.landmark_names:
            filled_obj.noisetail.labels = "\n".join(motion.landmark_names[:motion.num_markers])
    for obj in (body_obj, landmarks_obj, filled_obj):
        if obj is not None:
            obj.noisetail.armature_object = arm_obj
            obj.noisetail.take_object = take_obj
    if point_labels is not None:  # last: the take object is not part of a failed build's rollback
        from ..core.io.labeled import label_colours

        clouds.set_point_labels(take_obj, point_labels, label_colours(point_labels, motion.num_markers))
    return {"collection": collection, "armature": arm_obj, "body": body_obj, "landmarks": landmarks_obj,
            "filled": filled_obj, "action": action}


def take_point_labels(motion: SolvedMotion, take_obj) -> np.ndarray | None:
    """(take frames, slots) layout marker of each stored point of ``take_obj`` (-1: unassigned or
    a frame the solve did not label), or None when the solve did not label the points."""
    if motion.point_labels is None:
        return None
    settings = take_obj.noisetail
    if motion.point_labels.shape[1] != settings.num_slots:
        raise ValueError(f"the solve labeled {motion.point_labels.shape[1]} points per frame, take "
                         f"'{take_obj.name}' stores {settings.num_slots}")
    out = np.full((settings.num_frames, settings.num_slots), -1, dtype=np.int64)
    inside = (motion.frames >= 0) & (motion.frames < settings.num_frames)
    out[motion.frames[inside]] = motion.point_labels[inside]
    return out


def motion_filled_on_take_frames(motion: SolvedMotion) -> np.ndarray:
    """The gap-filled markers laid out like ``motion_landmarks_on_take_frames`` (NaN elsewhere)."""
    first = int(motion.frames.min(initial=0))
    span = int(motion.frames.max(initial=0)) - first + 1
    out = np.full((span,) + motion.marker_points.shape[1:], np.nan)
    out[motion.frames - first] = np.where(motion.marker_filled[..., None], motion.marker_points, np.nan)
    out[motion.frames[~motion.solved] - first] = np.nan
    return out


def motion_landmarks_on_take_frames(motion: SolvedMotion) -> np.ndarray:
    """Landmarks laid out on consecutive take frames from the first solved one (gaps NaN)."""
    first = int(motion.frames.min(initial=0))
    span = int(motion.frames.max(initial=0)) - first + 1
    out = np.full((span,) + motion.landmarks.shape[1:], np.nan)
    out[motion.frames - first] = motion.landmarks
    out[motion.frames[~motion.solved] - first] = np.nan
    return out


def motion_sigma_on_take_frames(motion: SolvedMotion) -> np.ndarray | None:
    if motion.sigma is None:
        return None
    first = int(motion.frames.min(initial=0))
    span = int(motion.frames.max(initial=0)) - first + 1
    out = np.full((span, motion.sigma.shape[1]), np.nan)
    out[motion.frames - first] = motion.sigma
    return out


def rebake(arm_obj, body=None, update_shape: bool = True):
    """Re-key ``arm_obj`` from its stored solve data. With ``update_shape`` and a loadable body,
    the bones first move to the rest joints of the shape the user set on the body's shape keys.
    Returns the new action; the previous one is kept in the file only if something else uses it."""
    settings = arm_obj.noisetail
    if settings.solve_data is None:
        raise ValueError(f"{arm_obj.name} has no stored solve data to bake from")
    motion, joint_names = load_solve_data(settings.solve_data)
    if update_shape:
        betas = armature.shape_from_keys(settings.body_object)
        if betas is not None and body is not None:
            armature.set_bone_rest(arm_obj, body, betas)
            motion.betas = betas
            settings.solve_data["noisetail_betas"] = [float(b) for b in betas]
    old = arm_obj.animation_data.action if arm_obj.animation_data else None
    name = old.name if old is not None else f"{settings.take_name or arm_obj.name} motion"
    rest = armature.bone_rest_rotations(arm_obj, joint_names)
    action = bake.bake_motion(arm_obj, motion, joint_names, rest, start_frame=settings.start_frame, name=name)
    if old is not None and old.users == 0:  # nothing else (NLA, fake user) keeps the old keys
        bpy.data.actions.remove(old)
        action.name = name
    return action


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= 256 else f"<array {value.shape}>"
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
