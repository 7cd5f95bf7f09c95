"""Operators: import a take, solve it (modal, worker thread), re-bake, export (FBX/BVH/AMASS).

Rules kept here: bpy is touched only on the main thread (the worker gets a plain ``MarkerTake``);
every operator catches its own errors and reports them instead of raising into Blender; a solve
builds its result only after the worker finished, and removes the previous result only once the
new one exists, so a failed or cancelled solve leaves the scene and earlier results as they were.
"""

from __future__ import annotations

import json
import time
import traceback
from pathlib import Path

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import scene_build
from .preferences import get_preferences
from .solve_job import SolveJob, SolveRequest, summarize, summary_line

TAKE_EXTENSIONS = (".c3d", ".trc", ".csv", ".npz")
TIMER_INTERVAL = 0.1

# The one running solve (Blender runs one NoiseTail solve at a time) and a test hook: when set,
# SOLVE_FUNCTION replaces core.pipeline (same signature as solve_job.pipeline_solve).
_ACTIVE = {"job": None}
SOLVE_FUNCTION = None


def active_job() -> SolveJob | None:
    job = _ACTIVE["job"]
    return job if job is not None and not getattr(job, "_closed", False) else None


def cancel_active_job(reason: str = "") -> None:
    job = active_job()
    if job is not None:
        job.cancel()
        job.cancel_reason = reason


def _redraw(context) -> None:
    screen = getattr(context, "screen", None)
    for area in screen.areas if screen else ():
        if area.type in {"VIEW_3D", "PROPERTIES"}:
            area.tag_redraw()


def _report_exception(operator, what: str, exc: BaseException) -> None:
    print(f"NoiseTail: {what} failed:\n{traceback.format_exc()}")
    operator.report({"ERROR"}, f"NoiseTail: {what} failed: {exc}")


def result_armature(context):
    """The result the Result panel acts on: the active object's armature, else the newest result
    of the scene's take."""
    obj = context.active_object
    if obj is not None:
        if obj.noisetail.role == "ARMATURE":
            return obj
        if obj.noisetail.role in {"BODY", "LANDMARKS"} and obj.noisetail.armature_object is not None:
            return obj.noisetail.armature_object
    take = context.scene.noisetail.take_object
    results = scene_build.results_of_take(take) if take is not None else []
    if not results:
        results = [o for o in context.scene.objects if o.type == "ARMATURE" and o.noisetail.role == "ARMATURE"]
    return results[-1] if results else None


# ====================================================================================== import
class NOISETAIL_OT_import_take(bpy.types.Operator, ImportHelper):
    """Import a raw marker recording (C3D, TRC, CSV, NPZ) as a marker cloud stored in the .blend"""

    bl_idname = "noisetail.import_take"
    bl_label = "Import Marker Take"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".c3d"
    filter_glob: bpy.props.StringProperty(default="*.c3d;*.trc;*.csv;*.npz", options={"HIDDEN"})
    units: bpy.props.EnumProperty(
        name="Units", default="AUTO",
        items=(("AUTO", "From file", ""), ("mm", "Millimetres", ""), ("cm", "Centimetres", ""), ("m", "Metres", "")))
    up_axis: bpy.props.EnumProperty(
        name="Up axis", default="AUTO", items=(("AUTO", "From file", ""), ("z", "Z up", ""), ("y", "Y up", "")))
    fps: bpy.props.FloatProperty(name="Frame rate (CSV)", default=0.0, min=0.0,
                                 description="CSV only: frames per second (0 = 120)")
    match_scene: bpy.props.BoolProperty(name="Match scene frame rate and range", default=True)
    start_frame: bpy.props.IntProperty(name="Start frame", default=1,
                                       description="Scene frame of the take's first frame")

    def invoke(self, context, event):
        settings = context.scene.noisetail
        self.units, self.up_axis = settings.import_units, settings.import_up_axis
        self.fps, self.match_scene = settings.import_fps, settings.import_set_scene
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        from ..core.io import read_take

        path = Path(self.filepath)
        if path.suffix.lower() not in TAKE_EXTENSIONS:
            self.report({"ERROR"}, f"NoiseTail: unsupported file type '{path.suffix}' (use {', '.join(TAKE_EXTENSIONS)})")
            return {"CANCELLED"}
        overrides = {}
        if self.units != "AUTO":
            overrides["units"] = self.units
        if self.up_axis != "AUTO":
            overrides["up_axis"] = self.up_axis
        if path.suffix.lower() == ".csv":
            overrides["fps"] = self.fps or 120.0
        started = time.perf_counter()
        try:
            take = read_take(path, **overrides)
        except (ValueError, OSError) as exc:  # TakeReadError is a ValueError naming file and field
            self.report({"ERROR"}, f"NoiseTail: {exc}")
            return {"CANCELLED"}
        try:
            obj = scene_build.add_take_object(context.scene, take, start_frame=self.start_frame,
                                              match_scene=self.match_scene)
        except Exception as exc:  # noqa: BLE001
            _report_exception(self, "import", exc)
            return {"CANCELLED"}
        context.scene.noisetail.take_object = obj
        for other in context.selected_objects:
            other.select_set(False)
        if obj.name in context.view_layer.objects:
            obj.select_set(True)
            context.view_layer.objects.active = obj
        skipped = sum(take.skipped.values())
        self.report({"INFO"}, f"NoiseTail: {take.num_frames} frames x {take.num_points} marker slots at "
                              f"{take.fps:g} Hz ({skipped} frames skipped) in {time.perf_counter() - started:.1f} s")
        return {"FINISHED"}


class NOISETAIL_OT_take_range_from_scene(bpy.types.Operator):
    """Solve range = the scene's preview/frame range"""

    bl_idname = "noisetail.take_range_from_scene"
    bl_label = "Use Scene Range"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        scene, settings = context.scene, context.scene.noisetail
        settings.use_frame_range = True
        if scene.use_preview_range:
            settings.frame_start, settings.frame_end = scene.frame_preview_start, scene.frame_preview_end
        else:
            settings.frame_start, settings.frame_end = scene.frame_start, scene.frame_end
        return {"FINISHED"}


# ====================================================================================== solve
def build_request(context) -> SolveRequest:
    """A worker-safe request from the panel's settings (raises ValueError with a user message)."""
    settings = context.scene.noisetail
    take_obj = settings.take_object
    if take_obj is None or take_obj.noisetail.role != "MARKERS":
        raise ValueError("choose a take (import one first)")
    take = scene_build.take_from_object(take_obj)
    body_path = None
    if settings.body_source == "PREFERENCES":
        prefs = get_preferences(context)
        body_path = bpy.path.abspath(prefs.body_path) if prefs and prefs.body_path else ""
        if not body_path or not Path(body_path).exists():
            raise ValueError("set your SMPL/SMPL-X file in the add-on preferences, or pick the free body")
    layout = None if settings.layout == "AUTO" else settings.layout
    if layout == "CUSTOM":
        layout = bpy.path.abspath(settings.layout_path)
        if not layout or not Path(layout).exists():
            raise ValueError("choose a layout JSON file")
    frames = None
    if settings.use_frame_range:
        start = max(0, settings.frame_start - take_obj.noisetail.start_frame)
        stop = min(take.num_frames, settings.frame_end - take_obj.noisetail.start_frame + 1)
        if stop <= start:
            raise ValueError(f"the frame range {settings.frame_start}-{settings.frame_end} does not overlap the take")
        frames = slice(start, stop)
    model = bpy.path.abspath(settings.model_path) if settings.model_path else None
    if settings.landmark_source == "LABELS" and take.labels is None:
        raise ValueError("this take has no marker labels: solve it with a landmark model")
    return SolveRequest(take=take, body_path=body_path, layout=layout, model_path=model, frames=frames,
                        options=solve_options(settings), landmarks=settings.landmark_source)


def solve_options(settings) -> dict:
    """``core.pipeline.SolveOptions`` fields from the panel's fit options."""
    options = {"method": "noise_aware" if settings.noise_aware else "plain",
               "smooth_weight": float(settings.smoothing), "track": bool(settings.track_labels),
               "calibrate": bool(settings.calibrate_subject)}
    if not settings.fit_shape:
        options["betas"] = [0.0]  # the mean shape (missing coefficients are zero)
    return options


class NOISETAIL_OT_solve(bpy.types.Operator):
    """Solve the take onto an SMPL armature (runs in the background; Esc or Cancel stops it, keeping what was solved)"""

    bl_idname = "noisetail.solve"
    bl_label = "Solve Take"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _job: SolveJob | None = None
    _take_obj_name = ""

    @classmethod
    def poll(cls, context):
        return active_job() is None and context.scene.noisetail.take_object is not None

    # ----------------------------------------------------------------- start
    def _start(self, context) -> bool:
        settings = context.scene.noisetail
        try:
            request = build_request(context)
        except Exception as exc:  # noqa: BLE001
            self.report({"ERROR"}, f"NoiseTail: {exc}")
            return False
        self._take_obj_name = settings.take_object.name
        self._job = SolveJob(request, solve=SOLVE_FUNCTION)
        self._job.cancel_reason = ""
        _ACTIVE["job"] = self._job
        settings.solve_running = True
        settings.solve_progress = 0.0
        settings.solve_status = "Starting…"
        return True

    def invoke(self, context, event):
        if context.window is None:  # no event loop (background): solve synchronously
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        self._job.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self._start(context):
            return {"CANCELLED"}
        self._job.run()
        return self._finish(context)

    # ----------------------------------------------------------------- running
    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"} if event.type != "ESC" else {"RUNNING_MODAL"}
        if job.done:
            return self._finish(context)
        done, total = job.progress
        settings = context.scene.noisetail
        settings.solve_progress = 100.0 * done / total if total else 0.0
        verb = "Cancelling" if job.cancelled else "Solving"
        settings.solve_status = f"{verb}: {done}/{total} frames, {job.elapsed:.0f} s" if total else f"{verb}…"
        context.window_manager.progress_update(settings.solve_progress)
        if context.workspace is not None:
            context.workspace.status_text_set(f"NoiseTail: {settings.solve_status}  (Esc to cancel)")
        _redraw(context)
        return {"PASS_THROUGH"}

    def cancel(self, context):
        """Blender ends the modal (file load, quit): stop the worker, keep the scene untouched."""
        if self._job is not None:
            self._job.cancel()
        self._cleanup(context)
        settings = context.scene.noisetail if context.scene else None
        if settings is not None:
            settings.solve_status = "Stopped"

    def _cleanup(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
            wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        if self._job is not None:
            self._job._closed = True
        _ACTIVE["job"] = None
        if context.scene is not None:
            context.scene.noisetail.solve_running = False
        _redraw(context)

    # ----------------------------------------------------------------- end
    def _finish(self, context):
        job = self._job
        self._cleanup(context)
        settings = context.scene.noisetail
        if job.error is not None:
            print(f"NoiseTail: solve failed:\n{job.error_traceback}")
            settings.solve_status = f"Failed: {job.error}"
            self.report({"ERROR"}, f"NoiseTail: solve failed: {job.error}")
            return {"CANCELLED"}
        try:
            from .motion import as_solved_motion

            motion = as_solved_motion(job.result, first_frame=job.request.take.first_frame)
            if not motion.solved.any():
                settings.solve_status = "Nothing solved" + (" (cancelled)" if job.cancelled else "")
                self.report({"WARNING"}, f"NoiseTail: {settings.solve_status}; the scene is unchanged")
                return {"CANCELLED"}
            take_obj = bpy.data.objects.get(self._take_obj_name)
            body = job.body
            if body is None:
                from ..core.body import load_body

                body = load_body(job.request.body_path or None)
            summary = summarize(motion, job.request.take, job.elapsed, job.cancelled)
            previous = scene_build.results_of_take(take_obj) if take_obj is not None else []
            layout = getattr(job.result, "layout_name", "") or \
                (Path(job.request.layout).stem if job.request.layout else "")
            built = scene_build.build_result(
                context.scene, motion, body, take_obj=take_obj, body_path=job.request.body_path or "",
                layout_name=layout, report={**motion.report, "summary": summary})
            if settings.replace_result and previous:
                for old in previous:
                    scene_build.remove_result(old)
                scene_build.rename_result(built, take_obj.noisetail.take_name)
        except Exception as exc:  # noqa: BLE001 - never raise into Blender
            settings.solve_status = f"Failed while building the result: {exc}"
            _report_exception(self, "building the result", exc)
            return {"CANCELLED"}
        line = summary_line(summary)
        settings.solve_status = f"Done: {line}"
        settings.last_report = json.dumps(summary)
        settings.solve_progress = 100.0
        for other in context.selected_objects:
            other.select_set(False)
        arm = built["armature"]
        if arm.name in context.view_layer.objects:
            arm.select_set(True)
            context.view_layer.objects.active = arm
        self.report({"WARNING"} if job.cancelled else {"INFO"}, f"NoiseTail: solved {line}")
        return {"FINISHED"}


class NOISETAIL_OT_solve_cancel(bpy.types.Operator):
    """Stop the running solve; the frames solved so far are kept"""

    bl_idname = "noisetail.solve_cancel"
    bl_label = "Cancel Solve"

    @classmethod
    def poll(cls, context):
        return active_job() is not None

    def execute(self, context):
        cancel_active_job("cancelled from the panel")
        context.scene.noisetail.solve_status = "Cancelling…"
        return {"FINISHED"}


# ====================================================================================== result
class NOISETAIL_OT_rebake(bpy.types.Operator):
    """Re-key the armature from the stored solve (optionally after moving its bones to the shape set on the body's shape keys)"""

    bl_idname = "noisetail.rebake"
    bl_label = "Re-bake"
    bl_options = {"REGISTER", "UNDO"}

    update_shape: bpy.props.BoolProperty(
        name="Apply shape keys to rig", default=True,
        description="Move the bones to the rest joints of the shape currently set on the body's shape keys")

    @classmethod
    def poll(cls, context):
        arm = result_armature(context)
        return arm is not None and arm.noisetail.solve_data is not None

    def execute(self, context):
        arm = result_armature(context)
        body = None
        if self.update_shape:
            from ..core.body import load_body

            try:
                body = load_body(arm.noisetail.body_path or None)
            except (ValueError, OSError) as exc:
                self.report({"WARNING"}, f"NoiseTail: body file unavailable ({exc}); re-baking without the shape")
        started = time.perf_counter()
        try:
            action = scene_build.rebake(arm, body=body, update_shape=body is not None)
        except Exception as exc:  # noqa: BLE001
            _report_exception(self, "re-bake", exc)
            return {"CANCELLED"}
        self.report({"INFO"}, f"NoiseTail: re-baked '{action.name}' in {time.perf_counter() - started:.2f} s")
        return {"FINISHED"}


def _ensure_addon(module: str) -> bool:
    import addon_utils

    loaded_default, loaded_state = addon_utils.check(module)
    if not loaded_state:
        try:
            addon_utils.enable(module, default_set=False, handle_error=None)
        except Exception:  # noqa: BLE001
            return False
    return True


class _ResultExport:
    @classmethod
    def poll(cls, context):
        return result_armature(context) is not None


def _selected_for_export(context, objects):
    """Select exactly ``objects`` (returns the previous selection/active to restore)."""
    view_layer = context.view_layer
    previous = ([o for o in context.selected_objects], view_layer.objects.active)
    for obj in previous[0]:
        obj.select_set(False)
    for obj in objects:
        if obj.name in view_layer.objects:
            obj.hide_set(False)
            obj.select_set(True)
    view_layer.objects.active = objects[0]
    return previous


def _restore_selection(context, previous) -> None:
    for obj in context.selected_objects:
        obj.select_set(False)
    for obj in previous[0]:
        if obj.name in context.view_layer.objects:
            obj.select_set(True)
    context.view_layer.objects.active = previous[1]


class NOISETAIL_OT_export_fbx(_ResultExport, bpy.types.Operator, ExportHelper):
    """Export the solved armature and body as FBX (Blender's FBX exporter)"""

    bl_idname = "noisetail.export_fbx"
    bl_label = "Export FBX"
    filename_ext = ".fbx"
    filter_glob: bpy.props.StringProperty(default="*.fbx", options={"HIDDEN"})
    include_body: bpy.props.BoolProperty(name="Include body mesh", default=True)

    def execute(self, context):
        arm = result_armature(context)
        if not _ensure_addon("io_scene_fbx"):
            self.report({"ERROR"}, "NoiseTail: Blender's FBX exporter (io_scene_fbx) is not available")
            return {"CANCELLED"}
        objects = [arm] + ([arm.noisetail.body_object] if self.include_body and arm.noisetail.body_object else [])
        previous = _selected_for_export(context, objects)
        try:
            result = bpy.ops.export_scene.fbx(
                filepath=self.filepath, check_existing=False, use_selection=True,
                object_types={"ARMATURE", "MESH"}, add_leaf_bones=False, bake_anim=True,
                bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False, bake_anim_simplify_factor=0.0,
                use_armature_deform_only=True, axis_forward="-Z", axis_up="Y")
        except Exception as exc:  # noqa: BLE001
            _report_exception(self, "FBX export", exc)
            return {"CANCELLED"}
        finally:
            _restore_selection(context, previous)
        if "FINISHED" not in result:
            self.report({"ERROR"}, "NoiseTail: the FBX exporter did not finish")
            return {"CANCELLED"}
        self.report({"INFO"}, f"NoiseTail: wrote {self.filepath}")
        return {"FINISHED"}


class NOISETAIL_OT_export_bvh(_ResultExport, bpy.types.Operator, ExportHelper):
    """Export the solved armature's motion as BVH (Blender's BVH exporter; Blender axes, Z up)"""

    bl_idname = "noisetail.export_bvh"
    bl_label = "Export BVH"
    filename_ext = ".bvh"
    filter_glob: bpy.props.StringProperty(default="*.bvh", options={"HIDDEN"})

    def execute(self, context):
        arm = result_armature(context)
        if not _ensure_addon("io_anim_bvh"):
            self.report({"ERROR"}, "NoiseTail: Blender's BVH exporter (io_anim_bvh) is not available")
            return {"CANCELLED"}
        action = arm.animation_data.action if arm.animation_data else None
        start, end = (int(action.frame_range[0]), int(action.frame_range[1])) if action else \
            (context.scene.frame_start, context.scene.frame_end)
        previous = _selected_for_export(context, [arm])
        try:
            with context.temp_override(object=arm, active_object=arm, selected_objects=[arm]):
                result = bpy.ops.export_anim.bvh(filepath=self.filepath, check_existing=False,
                                                 frame_start=start, frame_end=end, rotate_mode="NATIVE",
                                                 root_transform_only=True)
        except Exception as exc:  # noqa: BLE001
            _report_exception(self, "BVH export", exc)
            return {"CANCELLED"}
        finally:
            _restore_selection(context, previous)
        if "FINISHED" not in result:
            self.report({"ERROR"}, "NoiseTail: the BVH exporter did not finish")
            return {"CANCELLED"}
        self.report({"INFO"}, f"NoiseTail: wrote {self.filepath} (frames {start}-{end})")
        return {"FINISHED"}


class NOISETAIL_OT_export_npz(_ResultExport, bpy.types.Operator, ExportHelper):
    """Export the solve as an AMASS-style .npz (SMPL poses, trans, betas, frame rate)"""

    bl_idname = "noisetail.export_npz"
    bl_label = "Export AMASS .npz"
    filename_ext = ".npz"
    filter_glob: bpy.props.StringProperty(default="*.npz", options={"HIDDEN"})
    up_axis: bpy.props.EnumProperty(
        name="World up", default="z",
        items=(("z", "Z up (AMASS)", "AMASS convention"), ("y", "Y up (NoiseTail core)", "Core convention")))
    use_edited_shape: bpy.props.BoolProperty(
        name="Shape from shape keys", default=True,
        description="Write the betas currently set on the body's shape keys")

    def execute(self, context):
        from ..core.export_amass import write_amass_npz
        from .armature import shape_from_keys
        from .convert import from_blender

        arm = result_armature(context)
        settings = arm.noisetail
        if settings.solve_data is None:
            self.report({"ERROR"}, f"NoiseTail: {arm.name} has no stored solve")
            return {"CANCELLED"}
        try:
            motion, joints = scene_build.load_solve_data(settings.solve_data)
            if self.use_edited_shape:
                betas = shape_from_keys(settings.body_object)
                if betas is not None:
                    motion.betas = betas
            pelvis = from_blender(arm.data.bones[joints[0]].head_local)  # the rig's rest pelvis
            write_amass_npz(self.filepath, motion, up=self.up_axis, pelvis_rest=pelvis, joint_names=joints,
                            body_name=settings.body_name)
        except Exception as exc:  # noqa: BLE001
            _report_exception(self, "AMASS export", exc)
            return {"CANCELLED"}
        self.report({"INFO"}, f"NoiseTail: wrote {self.filepath} ({int(motion.solved.sum())} frames)")
        return {"FINISHED"}


CLASSES = (
    NOISETAIL_OT_import_take, NOISETAIL_OT_take_range_from_scene, NOISETAIL_OT_solve, NOISETAIL_OT_solve_cancel,
    NOISETAIL_OT_rebake, NOISETAIL_OT_export_fbx, NOISETAIL_OT_export_bvh, NOISETAIL_OT_export_npz,
)


def _stop_worker_at_exit() -> None:
    """Blender is quitting: stop a running solve and give its thread a moment to leave numpy."""
    job = active_job()
    if job is not None:
        job.cancel()
        job.wait(2.0)


def register():
    import atexit

    for cls in CLASSES:
        bpy.utils.register_class(cls)
    atexit.register(_stop_worker_at_exit)


def unregister():
    import atexit

    atexit.unregister(_stop_worker_at_exit)
    cancel_active_job("the add-on is being disabled")
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
