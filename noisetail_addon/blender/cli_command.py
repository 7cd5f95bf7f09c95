"""``blender -c noisetail solve|batch ...`` where the extension is enabled (Blender 4.2+)."""

import bpy

_HANDLE = {"cli": None}


def _run(argv):
    from ..blender_cli import main

    return main(list(argv))


def register():
    if hasattr(bpy.utils, "register_cli_command") and _HANDLE["cli"] is None:
        _HANDLE["cli"] = bpy.utils.register_cli_command("noisetail", _run)


def unregister():
    if _HANDLE["cli"] is not None:
        bpy.utils.unregister_cli_command(_HANDLE["cli"])
        _HANDLE["cli"] = None
