"""The "NoiseTail" tab in the 3D view's sidebar."""

import bpy

from .. import __version__
from .preferences import get_preferences


class NOISETAIL_PT_main(bpy.types.Panel):
    bl_label = "NoiseTail"
    bl_idname = "NOISETAIL_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NoiseTail"

    def draw(self, context):
        layout = self.layout
        layout.label(text=f"NoiseTail {__version__}")
        prefs = get_preferences(context)
        body = prefs.body_path if prefs and prefs.body_path else "free default body (anny24)"
        layout.label(text=f"Body: {body}")


CLASSES = (NOISETAIL_PT_main,)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
