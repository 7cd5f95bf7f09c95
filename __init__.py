"""Blender extension entry point.

Blender loads the extension from the folder that holds ``blender_manifest.toml`` and imports
this file as the package root. The add-on itself lives in ``noisetail_addon``; this shim only
forwards ``register``/``unregister`` so that importing it (for example by test collectors or
by the extension validator) never imports ``bpy``.
"""


def register():
    from .noisetail_addon import register as register_addon

    register_addon()


def unregister():
    from .noisetail_addon import unregister as unregister_addon

    unregister_addon()
