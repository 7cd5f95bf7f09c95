"""Blender layer: the only package in NoiseTail that imports bpy. Thin glue over ``core``.

Submodules are imported when Blender registers the add-on, so that the bpy-free helpers here
(``convert``, ``motion``, ``solve_job``, ``amass``) import without bpy.
"""

_MODULE_NAMES = ("preferences", "props", "handlers", "operators", "panels", "retarget", "live_ui", "menus", "cli_command")


def _modules():
    import importlib

    return [importlib.import_module(f"{__name__}.{name}") for name in _MODULE_NAMES]


def register():
    for module in _modules():
        module.register()


def unregister():
    for module in reversed(_modules()):
        module.unregister()
