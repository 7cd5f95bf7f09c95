"""Persistent application handlers.

Marker playback needs no frame-change handler (Geometry Nodes samples the stored take, see
``clouds``). What does need a handler is the solve: a file load ends the modal operator's
window context, so ``load_pre`` cancels a running solve (the worker stops at its next frame) and
``load_post`` clears the "solving" flag a file may have been saved with, and refreshes the
shared playback node group if the file's copy is from an older add-on version. Both are
``@persistent`` so they survive loading files.
"""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent


@persistent
def _on_load_pre(*_args):
    from . import operators

    operators.cancel_active_job("a file is being loaded")


@persistent
def _on_load_post(*_args):
    from . import clouds

    for scene in bpy.data.scenes:
        settings = getattr(scene, "noisetail", None)
        if settings is not None and settings.solve_running:
            settings.solve_running = False
            settings.solve_status = "Interrupted (the file was saved while solving)"
    group = bpy.data.node_groups.get(clouds.NODE_GROUP_NAME)
    if group is not None and group.get("noisetail_version") != clouds.NODE_GROUP_VERSION and not group.library:
        clouds.ensure_node_group()


_HANDLERS = ((bpy.app.handlers.load_pre, _on_load_pre), (bpy.app.handlers.load_post, _on_load_post))


def _same(a, b) -> bool:
    """Same handler even across add-on reloads (a reload makes new function objects)."""
    return getattr(a, "__module__", None) == b.__module__ and getattr(a, "__name__", None) == b.__name__


def register():
    unregister()
    for handler_list, function in _HANDLERS:
        handler_list.append(function)


def unregister():
    for handler_list, function in _HANDLERS:
        for existing in [h for h in handler_list if _same(h, function)]:
            handler_list.remove(existing)
