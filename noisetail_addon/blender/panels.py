"""The "NoiseTail" tab in the 3D view's sidebar: Take, Solve, Result (a "Live" section for
streamed input will slot in after Result, ``bl_order`` 40)."""

import json

import bpy

from .. import __version__
from .preferences import get_preferences


class _NoiseTailPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NoiseTail"


class NOISETAIL_PT_main(_NoiseTailPanel, bpy.types.Panel):
    bl_label = "NoiseTail"
    bl_idname = "NOISETAIL_PT_main"
    bl_order = 0

    def draw(self, context):
        layout = self.layout
        layout.label(text=f"NoiseTail {__version__}")
        prefs = get_preferences(context)
        body = prefs.body_path if prefs and prefs.body_path else "free default body (anny24)"
        layout.label(text=f"Body: {body}")


class NOISETAIL_PT_take(_NoiseTailPanel, bpy.types.Panel):
    bl_label = "Take"
    bl_idname = "NOISETAIL_PT_take"
    bl_parent_id = "NOISETAIL_PT_main"
    bl_order = 10

    def draw(self, context):
        layout = self.layout
        settings = context.scene.noisetail
        layout.operator("noisetail.import_take", text="Import Take…", icon="IMPORT")
        col = layout.column(align=True)
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(settings, "import_units")
        col.prop(settings, "import_up_axis")
        col.prop(settings, "import_fps", text="CSV rate")
        col.prop(settings, "import_set_scene")
        layout.separator()
        layout.prop(settings, "take_object", text="Take", icon="OUTLINER_OB_POINTCLOUD")
        take = settings.take_object
        if take is None:
            return
        info = take.noisetail
        box = layout.box()
        box.label(text=f"{info.num_frames} frames · {info.num_slots} slots · {info.fps:g} Hz", icon="INFO")
        if info.source_path:
            box.label(text=f"{bpy.path.basename(info.source_path)} ({info.source_units}, {info.source_up_axis} up)")
        from .clouds import visible_count

        box.label(text=f"Markers at frame {context.scene.frame_current}: "
                       f"{visible_count(take, context.scene.frame_current)}")
        box.prop(info, "start_frame")
        row = layout.row(align=True)
        row.prop(settings, "use_frame_range")
        row.operator("noisetail.take_range_from_scene", text="", icon="PREVIEW_RANGE")
        sub = layout.row(align=True)
        sub.active = settings.use_frame_range
        sub.prop(settings, "frame_start")
        sub.prop(settings, "frame_end")


class NOISETAIL_PT_solve(_NoiseTailPanel, bpy.types.Panel):
    bl_label = "Solve"
    bl_idname = "NOISETAIL_PT_solve"
    bl_parent_id = "NOISETAIL_PT_main"
    bl_order = 20

    def draw(self, context):
        layout = self.layout
        settings = context.scene.noisetail
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(settings, "landmark_source")
        if settings.landmark_source != "LABELS":
            col.prop(settings, "model_path")
        col.prop(settings, "body_source")
        if settings.body_source == "PREFERENCES":
            prefs = get_preferences(context)
            if prefs is None or not prefs.body_path:
                col.label(text="Set your body file in the add-on preferences", icon="ERROR")
            else:
                col.label(text=bpy.path.basename(prefs.body_path), icon="FILE")
        col.prop(settings, "layout")
        if settings.layout == "CUSTOM":
            col.prop(settings, "layout_path")
        col.prop(settings, "fit_shape")
        if settings.landmark_source != "LABELS":
            col.prop(settings, "track_labels")
            sub = col.column()
            sub.enabled = settings.track_labels
            sub.prop(settings, "calibrate_subject")
        col.prop(settings, "noise_aware")
        col.prop(settings, "smoothing")
        col.prop(settings, "replace_result")

        if settings.solve_running:
            if hasattr(layout, "progress"):
                layout.progress(factor=settings.solve_progress / 100.0, type="BAR", text=settings.solve_status)
            else:  # pragma: no cover - before 4.0
                layout.label(text=settings.solve_status)
            layout.operator("noisetail.solve_cancel", text="Cancel", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.4
            row.operator("noisetail.solve", text="Solve", icon="PLAY")
            if settings.solve_status:
                layout.label(text=settings.solve_status)
        if settings.last_report:
            try:
                report = json.loads(settings.last_report)
            except ValueError:
                report = {}
            box = layout.box()
            for key in ("frames_solved", "frames_skipped", "residual_mm_mean", "residual_mm_p95", "seconds",
                        "calibration"):
                if key in report:
                    box.label(text=f"{key.replace('_', ' ')}: {report[key]}")


class NOISETAIL_PT_result(_NoiseTailPanel, bpy.types.Panel):
    bl_label = "Result"
    bl_idname = "NOISETAIL_PT_result"
    bl_parent_id = "NOISETAIL_PT_main"
    bl_order = 30

    def draw(self, context):
        from .operators import result_armature

        layout = self.layout
        arm = result_armature(context)
        if arm is None:
            layout.label(text="No result yet: solve a take")
            return
        info = arm.noisetail
        box = layout.box()
        box.label(text=arm.name, icon="ARMATURE_DATA")
        box.label(text=f"{info.num_frames} frames · body {info.body_name} · layout {info.layout_name or '-'}")
        if info.body_object is not None:
            box.label(text=f"Body: {info.body_object.name} (shape keys edit the body)", icon="MESH_DATA")
        if info.landmarks_object is not None:
            box.label(text=f"Landmarks: {info.landmarks_object.name} (colour = σ)", icon="POINTCLOUD_DATA")
        row = layout.row(align=True)
        row.prop(info, "start_frame", text="Start")
        row.operator("noisetail.rebake", text="Re-bake", icon="FILE_REFRESH")
        layout.label(text="Export")
        row = layout.row(align=True)
        row.operator("noisetail.export_fbx", text="FBX")
        row.operator("noisetail.export_bvh", text="BVH")
        row.operator("noisetail.export_npz", text="AMASS .npz")


CLASSES = (NOISETAIL_PT_main, NOISETAIL_PT_take, NOISETAIL_PT_solve, NOISETAIL_PT_result)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
