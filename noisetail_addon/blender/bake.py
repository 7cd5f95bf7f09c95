"""Fast keyframe baking for Blender 4.2 - 5.x.

Every channel is written with ``keyframe_points.add(n)`` + ``foreach_set`` (never per-key
``keyframe_insert``): one call per F-curve moves all of a channel's keys as one float array.
Keys are LINEAR (mocap is dense; Bezier handles would overshoot between 120 Hz samples).

Action API by version:
- 4.4 and later: layered actions. ``action.layers.new`` -> ``layer.strips.new(type='KEYFRAME')``
  -> ``strip.channelbag(slot, ensure=True)`` -> ``channelbag.fcurves.new(data_path, index=i)``,
  the object's ``animation_data.action_slot`` set to the action's slot. (5.0 has only this.)
- 4.2 / 4.3: legacy ``action.fcurves.new(data_path, index=i, action_group=...)``.
"""

from __future__ import annotations

import bpy
import numpy as np

from .convert import bone_pose_quaternions, root_bone_locations

LAYERED_ACTIONS = bpy.app.version >= (4, 4, 0)
_INTERPOLATION_LINEAR = None  # enum value, looked up once


def _linear_value() -> int:
    global _INTERPOLATION_LINEAR
    if _INTERPOLATION_LINEAR is None:
        items = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items
        _INTERPOLATION_LINEAR = items["LINEAR"].value
    return _INTERPOLATION_LINEAR


class ActionChannels:
    """Creates F-curves in a new action assigned to ``obj``, on either action API."""

    def __init__(self, obj, name: str):
        self.action = bpy.data.actions.new(name)
        anim = obj.animation_data or obj.animation_data_create()
        self._groups = {}
        if LAYERED_ACTIONS:
            self.slot = self.action.slots.new(id_type=obj.id_type if hasattr(obj, "id_type") else "OBJECT",
                                              name=obj.name)
            layer = self.action.layers.new("NoiseTail")
            strip = layer.strips.new(type="KEYFRAME")
            self.channelbag = strip.channelbag(self.slot, ensure=True)
            anim.action = self.action
            anim.action_slot = self.slot
        else:  # pragma: no cover - Blender 4.2 / 4.3
            self.slot = None
            self.channelbag = None
            anim.action = self.action

    def new_fcurve(self, data_path: str, index: int, group: str):
        if self.channelbag is None:  # pragma: no cover - legacy
            return self.action.fcurves.new(data_path, index=index, action_group=group)
        fcurve = self.channelbag.fcurves.new(data_path, index=index)
        try:  # groups (one per bone, as Blender's own keying makes) are cosmetic: never fail on them
            bag_group = self._groups.get(group)
            if bag_group is None:
                bag_group = self._groups[group] = self.channelbag.groups.new(group)
            fcurve.group = bag_group
        except (AttributeError, TypeError, RuntimeError):
            pass
        return fcurve

    def fcurves(self):
        return self.channelbag.fcurves if self.channelbag is not None else self.action.fcurves


def action_fcurves(action, obj=None):
    """The F-curves of ``action`` (for ``obj``'s slot on layered actions)."""
    if not LAYERED_ACTIONS or getattr(action, "is_action_legacy", False):
        return action.fcurves
    slot = None
    if obj is not None and obj.animation_data is not None:
        slot = obj.animation_data.action_slot
    slot = slot or (action.slots[0] if len(action.slots) else None)
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot) if slot is not None else None
            if bag is not None:
                return bag.fcurves
    return []


def write_keys(fcurve, frames: np.ndarray, values: np.ndarray) -> None:
    """All keys of one channel in three ``foreach_set`` calls."""
    count = len(frames)
    co = np.empty((count, 2), dtype=np.float32)
    co[:, 0] = frames
    co[:, 1] = values
    points = fcurve.keyframe_points
    points.add(count)
    flat = co.reshape(-1)
    points.foreach_set("co", flat)
    points.foreach_set("interpolation", np.full(count, _linear_value(), dtype=np.int32))
    fcurve.update()  # handles (used only if the user switches a key to Bezier)


def bake_motion(arm_obj, motion, joint_names, rest_rotations: np.ndarray, start_frame: int = 1,
                name: str | None = None):
    """Key the armature with ``motion`` (a ``SolvedMotion``): a quaternion per bone and the root
    bone's location, at scene frame ``start_frame + take frame``. Unsolved frames get no keys.
    The previous action stays in the file (with a fake user dropped) so nothing is lost.
    Returns the new action."""
    solved = motion.solved
    frames = (motion.frames[solved] + start_frame).astype(np.float64)
    quats = bone_pose_quaternions(motion.poses[solved], rest_rotations)        # (F, J, 4)
    locations = root_bone_locations(motion.trans[solved], rest_rotations[0])     # (F, 3)
    return bake_bone_channels(arm_obj, frames, joint_names, quats, {joint_names[0]: locations},
                              name or f"{arm_obj.name} motion")


def bake_bone_channels(arm_obj, frames: np.ndarray, bone_names, quaternions: np.ndarray,
                       locations: dict, name: str):
    """Key any armature: ``quaternions`` (F, B, 4) wxyz on ``bone_names``' rotation_quaternion and
    ``locations`` {bone: (F, 3)} on those bones' location, at scene ``frames`` (F,), into a new
    action ``name`` assigned to ``arm_obj`` (its frame range set to the keys). Returns the action."""
    frames = np.asarray(frames, dtype=np.float64)
    channels = ActionChannels(arm_obj, name)
    for j, bone in enumerate(bone_names):
        path = f'pose.bones["{bone}"].rotation_quaternion'
        for c in range(4):
            write_keys(channels.new_fcurve(path, c, bone), frames, quaternions[:, j, c])
    for bone, values in locations.items():
        for c in range(3):
            write_keys(channels.new_fcurve(f'pose.bones["{bone}"].location', c, bone), frames, values[:, c])
    if len(frames):
        channels.action.use_frame_range = True
        channels.action.frame_start = float(frames[0])
        channels.action.frame_end = float(max(frames[-1], frames[0] + 1))
    return channels.action


def sample_pose_channels(arm_obj, joint_names, scene_frames) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate the baked F-curves at ``scene_frames``: quaternions (F, J, 4), root location (F, 3)."""
    action = arm_obj.animation_data.action
    curves = {(fc.data_path, fc.array_index): fc for fc in action_fcurves(action, arm_obj)}
    quats = np.empty((len(scene_frames), len(joint_names), 4))
    location = np.empty((len(scene_frames), 3))
    for i, frame in enumerate(scene_frames):
        for j, bone in enumerate(joint_names):
            for c in range(4):
                quats[i, j, c] = curves[(f'pose.bones["{bone}"].rotation_quaternion', c)].evaluate(frame)
        for c in range(3):
            location[i, c] = curves[(f'pose.bones["{joint_names[0]}"].location', c)].evaluate(frame)
    return quats, location
