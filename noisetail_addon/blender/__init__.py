"""Blender layer: the only package in NoiseTail that imports bpy. Thin glue over ``core``."""

from . import preferences, panels

_MODULES = (preferences, panels)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
