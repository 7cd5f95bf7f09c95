"""File ▸ Import / Export entries."""

import bpy


def _import_menu(self, context):
    self.layout.operator("noisetail.import_take", text="NoiseTail Marker Take (.c3d/.trc/.csv/.npz)")


def _export_menu(self, context):
    self.layout.operator("noisetail.export_npz", text="NoiseTail Solve, AMASS-style (.npz)")


def register():
    bpy.types.TOPBAR_MT_file_import.append(_import_menu)
    bpy.types.TOPBAR_MT_file_export.append(_export_menu)


def unregister():
    bpy.types.TOPBAR_MT_file_export.remove(_export_menu)
    bpy.types.TOPBAR_MT_file_import.remove(_import_menu)
