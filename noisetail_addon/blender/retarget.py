"""Retarget a solve onto the user's own armature: read the rig, bake its action (the math is in
``core.retarget``).

``retarget_to_rig`` checks everything first (mapping, rig, solve) and only then touches the
scene: a rig that cannot be mapped raises ``MappingError`` / ``RigError`` naming what is
missing, with nothing changed. Baking keys the mapped bones' ``rotation_quaternion`` (those bones
are switched to quaternion rotation) and the pelvis bone's ``location`` with ``foreach_set``
(``bake.bake_bone_channels``) into one action per take, named "<take> -> <rig>", kept with a
fake user so every take of a batch stays in the file for the NLA; a re-bake replaces it. The rig's
unmapped bones between mapped ones are set to rest (the math assumes them there), and a preset's
``settings`` are applied (Rigify: the IK/FK switches to FK, so the deform bones follow the keyed
FK controls).

The operator (*Retarget to…* in the NoiseTail panel) edits the scene's joint -> bone list
(``NoiseTailBonePair``), fills it automatically or from a preset, and saves it as a preset.
"""

from __future__ import annotations

import numpy as np

import bpy

from ..core.retarget import (BoneMapping, MappingError, RigError, RigRest, SourcePose, auto_mapping,
                             plan_retarget, retarget_motion)
from ..core.body import SMPL_JOINT_NAMES
from ..core.retarget.rig import Z_UP_TO_CORE
from . import bake
from .panels import _NoiseTailPanel

ACTION_NAME = "{take} -> {rig}"


# ---------------------------------------------------------------------------------- reading
def rig_rest(arm_obj) -> RigRest:
    """The armature at rest (bone rest matrices, object transform) for core."""
    if arm_obj is None or arm_obj.type != "ARMATURE":
        raise RigError(f"'{getattr(arm_obj, 'name', arm_obj)}' is not an armature object")
    bones = arm_obj.data.bones
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    return RigRest(
        bone_names=names,
        parents=np.array([index[b.parent.name] if b.parent else -1 for b in bones]),
        matrix_local=np.array([np.array(b.matrix_local) for b in bones]).reshape(-1, 4, 4),
        matrix_world=np.array(arm_obj.matrix_world),
        connected=np.array([b.use_connect for b in bones], dtype=bool),
        name=arm_obj.name)


def bone_parents(arm_obj) -> dict:
    return {b.name: (b.parent.name if b.parent else None) for b in arm_obj.data.bones}


def find_mapping(arm_obj, preset: str | None = None) -> BoneMapping:
    """``preset`` (a shipped name or a JSON path), or the best automatic mapping for the rig."""
    if preset:
        return BoneMapping.load(preset)
    return auto_mapping([b.name for b in arm_obj.data.bones], bone_parents(arm_obj), rig_name=arm_obj.name)


def solve_of(source):
    """(SolvedMotion, BodyModel, take name, start frame) of a NoiseTail armature or a result file
    (``SolveResult`` .npz)."""
    from ..core.body import load_body
    from .motion import as_solved_motion

    if isinstance(source, bpy.types.Object):
        from .scene_build import load_solve_data

        settings = source.noisetail
        if settings.role != "ARMATURE" or settings.solve_data is None:
            raise RigError(f"'{source.name}' is not a NoiseTail solve (no stored solve data to retarget)")
        motion, joint_names = load_solve_data(settings.solve_data)
        if tuple(joint_names) != SMPL_JOINT_NAMES:
            raise RigError(f"'{source.name}' holds {len(joint_names)} joints, not the 24 SMPL joints")
        return motion, load_body(settings.body_path or None), settings.take_name or source.name, settings.start_frame
    from pathlib import Path

    from ..core.pipeline import SolveResult

    result = SolveResult.load(source)
    return (as_solved_motion(result, first_frame=None), load_body(result.body_path or None),
            Path(source).stem, 1)


# ---------------------------------------------------------------------------------- baking
def _in_between_bones(rig: RigRest, plan) -> list[str]:
    """Unmapped bones on the way from a mapped bone up to its driving parent (kept at rest)."""
    mapped = set(int(b) for b in plan.bones)
    out = []
    for s, bone in enumerate(plan.bones):
        if plan.parents[s] < 0:
            continue
        target = int(plan.bones[plan.parents[s]])
        path = []
        for ancestor in rig.ancestors(int(bone)):
            if ancestor == target:
                out += path
                break
            if ancestor in mapped:
                break
            path.append(rig.bone_names[ancestor])
    return out


def retarget_to_rig(source, target_obj, mapping: BoneMapping | None = None, *, contacts: bool = True,
                    match_hands_feet: bool = True, action_name: str | None = None):
    """Bake ``source`` (a NoiseTail armature or a result .npz) onto ``target_obj``; ``contacts``
    holds planted feet, ``match_hands_feet`` brings wrists and ankles onto the solve's, scaled
    (``core.retarget.proportions``).

    Returns {"action", "motion" (core ``RigMotion``), "frames" (scene frames), "mapping"}.
    Raises MappingError / RigError before anything in the scene changes."""
    motion, body, take_name, start_frame = solve_of(source)
    rig = rig_rest(target_obj)
    if target_obj.library is not None:
        raise RigError(f"'{target_obj.name}' is linked from {target_obj.library.filepath} and cannot be keyed here; "
                       "make a library override of it (Object > Library Override) and retarget onto that")
    if target_obj.mode == "EDIT":
        raise RigError(f"'{target_obj.name}' is in edit mode; leave it so its bones' rest pose is up to date")
    mapping = mapping or find_mapping(target_obj)
    solved = motion.solved
    if not solved.any():
        raise RigError(f"take '{take_name}' has no solved frame to retarget")
    pose = SourcePose.from_body(body, motion.betas, motion.poses[solved], motion.trans[solved], motion.fps)
    plan = plan_retarget(rig, mapping, pose.rest)
    pose_bones = target_obj.pose.bones
    missing_settings = [f"{s['bone']}[\"{s['property']}\"]" for s in mapping.settings
                        if s["bone"] not in pose_bones or s["property"] not in pose_bones[s["bone"]]]
    if missing_settings:
        raise MappingError(f"mapping '{mapping.name}' sets properties {target_obj.name} lacks: "
                           f"{', '.join(missing_settings)}")
    rig_motion = retarget_motion(plan, pose, contacts=contacts, match_hands_feet=match_hands_feet)
    frames = (motion.frames[solved] + start_frame).astype(np.float64)

    # -- everything is checked: now the scene changes
    for setting in mapping.settings:
        pose_bones[setting["bone"]][setting["property"]] = setting["value"]
    for name in _in_between_bones(rig, plan):
        pose_bone = pose_bones[name]
        pose_bone.location = (0.0, 0.0, 0.0)
        pose_bone.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
        pose_bone.rotation_euler = (0.0, 0.0, 0.0)
        pose_bone.scale = (1.0, 1.0, 1.0)
    bone_names = rig_motion.bone_names
    for name in bone_names:
        pose_bones[name].rotation_mode = "QUATERNION"
    name = action_name or ACTION_NAME.format(take=take_name, rig=target_obj.name)
    old = bpy.data.actions.get(name)
    pelvis = mapping.bones["pelvis"]
    action = bake.bake_bone_channels(target_obj, frames, bone_names, rig_motion.quaternions,
                                     {pelvis: rig_motion.root_location}, name)
    if old is not None:  # a re-bake replaces the take's action
        bpy.data.actions.remove(old)
        action.name = name
    action.use_fake_user = True  # every take's action stays in the file (NLA, batches)
    return {"action": action, "motion": rig_motion, "frames": frames, "mapping": mapping}


# ---------------------------------------------------------------------------------- UI list
def mapping_from_pairs(pairs, name: str = "custom") -> BoneMapping:
    return BoneMapping(bones={p.joint: p.bone for p in pairs if p.bone}, name=name)


def fill_pairs(pairs, mapping: BoneMapping) -> None:
    pairs.clear()
    for joint in SMPL_JOINT_NAMES:
        item = pairs.add()
        item.joint = joint
        item.bone = mapping.bones.get(joint, "")


def solve_armatures(scene=None) -> list:
    """NoiseTail result armatures with stored solve data (the takes of a file or a batch)."""
    objects = scene.objects if scene is not None else bpy.data.objects
    return [o for o in objects if o.type == "ARMATURE" and o.noisetail.role == "ARMATURE"
            and o.noisetail.solve_data is not None]


def scene_mapping(settings, target_obj) -> BoneMapping:
    """The panel's mapping: its pairs where any bone is set, else the chosen preset or the
    automatic one."""
    if any(p.bone for p in settings.retarget_pairs):
        return mapping_from_pairs(settings.retarget_pairs, name="panel")
    return find_mapping(target_obj, None if settings.retarget_preset == "AUTO" else settings.retarget_preset)


# ---------------------------------------------------------------------------------- files (CLI)
def _load_target(path, rig_name: str | None, scale: float):
    """The target armature from a .blend (appended), .fbx or .bvh (Blender's importers)."""
    from pathlib import Path

    path = Path(path)
    if not path.exists():
        raise RigError(f"target rig file not found: {path}")
    before = set(bpy.data.objects)
    suffix = path.suffix.lower()
    if suffix == ".blend":
        with bpy.data.libraries.load(str(path), link=False) as (source, loaded):
            loaded.objects = list(source.objects)
        for obj in loaded.objects:
            if obj is not None and obj.type == "ARMATURE":
                bpy.context.scene.collection.objects.link(obj)
    elif suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    elif suffix == ".bvh":
        bpy.ops.import_anim.bvh(filepath=str(path))
    else:
        raise RigError(f"{path}: the target rig must be a .blend, .fbx or .bvh file")
    armatures = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
    if rig_name:
        armatures = [o for o in armatures if o.name == rig_name]
        if not armatures:
            raise RigError(f"{path}: no armature named '{rig_name}'")
    if not armatures:
        raise RigError(f"{path}: holds no armature")
    for obj in armatures:
        if scale != 1.0:
            obj.scale = tuple(scale * c for c in obj.scale)
    bpy.context.view_layer.update()
    return armatures


def _pick_target(armatures, preset):
    """The one armature the preset (or the automatic mapping) can drive; the error of the first
    otherwise. Several that fit: the one with the most bones (Rigify's generated rig, not its metarig)."""
    fitting, first_error = [], None
    for obj in armatures:
        try:
            mapping = find_mapping(obj, preset)
            mapping.validate([b.name for b in obj.data.bones], obj.name)
            fitting.append((obj, mapping))
        except (MappingError, RigError) as exc:
            first_error = first_error or exc
    if not fitting:
        raise first_error
    return max(fitting, key=lambda pair: len(pair[0].data.bones))


def retarget_files(result_path, target_path, out_path, *, preset: str | None = None, rig_name: str | None = None,
                   target_scale: float = 1.0, contacts: bool = True, match_hands_feet: bool = True,
                   preview: str | None = None) -> dict:
    """Headless: a solve (.blend from the solve, or a result .npz) and a rig file -> OUT.blend with
    the solve and the animated rig (every take of a .blend gets its own action); ``preview``: also
    a PNG of the first take on the rig (``preview_image``)."""
    import time
    from pathlib import Path

    from . import props

    started = time.perf_counter()
    result_path, out_path = Path(result_path), Path(out_path).resolve()
    if not result_path.exists():
        raise RigError(f"result file not found: {result_path}")
    if result_path.suffix.lower() == ".blend":
        bpy.ops.wm.open_mainfile(filepath=str(result_path), load_ui=False)
        props.ensure_registered()
        sources = solve_armatures()
        if not sources:
            raise RigError(f"{result_path}: holds no NoiseTail solve (an armature with stored solve data)")
    elif result_path.suffix.lower() == ".npz":
        from .headless import build_scene
        from ..core.pipeline import SolveResult

        bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
        props.ensure_registered()
        sources = [build_scene(SolveResult.load(result_path), name=result_path.stem)["armature"]]
    else:
        raise RigError(f"{result_path}: the result must be a solve's .blend or its .npz")
    target, mapping = _pick_target(_load_target(target_path, rig_name, target_scale), preset)
    rows = []
    for k, source in enumerate(sources):
        baked = retarget_to_rig(source, target, mapping, contacts=contacts, match_hands_feet=match_hands_feet)
        if preview and k == 0:
            preview_image(preview, source, target, baked)
        rows.append({"take": source.noisetail.take_name or source.name, "action": baked["action"].name,
                     "frames": int(len(baked["frames"])),
                     "contact_frames": int(sum(int(m.sum()) for m in baked["motion"].contacts.values()))})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out_path), check_existing=False)
    return {"out": str(out_path), "rig": target.name, "preset": mapping.name, "takes": rows,
            "seconds": round(time.perf_counter() - started, 3)}


# ---------------------------------------------------------------------------------- picture
PREVIEW_PANEL_PIXELS = 320
PREVIEW_TAKE_POINTS = (0.0, 0.5, 1.0)  # where in the take the preview's frames are (share of its length)


def preview_image(path, source_obj, target_obj, baked: dict) -> str:
    """A PNG (core's rasteriser): the solve's body and the rig's deform bones side by side, at the
    start, middle and end of the take, in the front view, one scale for all."""
    from ..core.preview import Panel, render_panels, write_png
    from ..core.rotations import axis_angle_to_matrix

    motion, body, _, _ = solve_of(source_obj)
    solved = np.flatnonzero(motion.solved)
    picks = [int(round(share * (len(solved) - 1))) for share in PREVIEW_TAKE_POINTS]
    deform = [b.name for b in target_obj.data.bones if b.use_deform] or [b.name for b in target_obj.data.bones]
    origin = rig_rest(target_obj).origin
    # Turn the picture about the vertical so the subject faces the viewer at the first frame.
    facing = axis_angle_to_matrix(motion.poses[solved[picks[0]], 0]) @ np.array([0.0, 0.0, 1.0])
    view = axis_angle_to_matrix(np.array([0.0, -np.arctan2(facing[0], facing[2]), 0.0]))
    panels = []
    scene = bpy.context.scene
    for pick in picks:
        frame = solved[pick]
        out = body.forward(motion.betas, motion.poses[frame][None], motion.trans[frame][None], vertex_ids="all")
        panels.append(Panel(vertices=out.vertices[0] @ view.T, faces=body.faces, title="solve"))
        scene.frame_set(int(baked["frames"][pick]))
        world = np.array(target_obj.matrix_world)
        ends = [(np.array([world[:3, :3] @ np.array(getattr(target_obj.pose.bones[n], end)) + world[:3, 3]
                           for n in deform]) @ Z_UP_TO_CORE.T - origin) @ view.T for end in ("head", "tail")]
        panels.append(Panel(segments=[(ends[0], ends[1])], title=target_obj.name))
    write_png(path, render_panels(panels, panel_size=PREVIEW_PANEL_PIXELS))
    return str(path)


# ---------------------------------------------------------------------------------- UI
class NOISETAIL_UL_bone_pairs(bpy.types.UIList):
    """SMPL joint -> bone of the target rig (pick from its bones; empty leaves the joint unmapped)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        target = context.scene.noisetail.retarget_target
        row = layout.row(align=True)
        row.label(text=item.joint)
        if target is not None and target.type == "ARMATURE":
            row.prop_search(item, "bone", target.data, "bones", text="")
        else:
            row.prop(item, "bone", text="")


def _result_source(context):
    from .operators import result_armature

    return result_armature(context)


class NOISETAIL_OT_retarget_find_mapping(bpy.types.Operator):
    """Fill the bone list from the chosen preset, or find the bones automatically"""

    bl_idname = "noisetail.retarget_find_mapping"
    bl_label = "Find bones"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene.noisetail.retarget_target is not None

    def execute(self, context):
        settings = context.scene.noisetail
        target = settings.retarget_target
        try:
            mapping = find_mapping(target, None if settings.retarget_preset == "AUTO" else settings.retarget_preset)
        except (MappingError, RigError) as exc:
            self.report({"ERROR"}, f"NoiseTail: {exc}")
            return {"CANCELLED"}
        fill_pairs(settings.retarget_pairs, mapping)
        absent = mapping.absent_bones([b.name for b in target.data.bones])
        level = {"WARNING"} if absent or mapping.missing() else {"INFO"}
        self.report(level, f"NoiseTail: mapping '{mapping.name}', {len(mapping.bones)} of 24 joints mapped"
                    + (f"; not in the rig: {', '.join(absent)}" if absent else ""))
        return {"FINISHED"}


class _PresetFile:
    """A preset file picked in the file browser."""

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        self.filepath = self.filepath or "retarget_preset.json"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class NOISETAIL_OT_retarget_save_preset(_PresetFile, bpy.types.Operator):
    """Save the bone list as a retarget preset (JSON)"""

    bl_idname = "noisetail.retarget_save_preset"
    bl_label = "Save preset"

    @classmethod
    def poll(cls, context):
        return any(p.bone for p in context.scene.noisetail.retarget_pairs)

    def execute(self, context):
        from pathlib import Path

        path = Path(bpy.path.abspath(self.filepath)).with_suffix(".json")
        mapping = mapping_from_pairs(context.scene.noisetail.retarget_pairs, name=path.stem)
        mapping.save(path)
        self.report({"INFO"}, f"NoiseTail: saved preset {path}")
        return {"FINISHED"}


class NOISETAIL_OT_retarget_load_preset(_PresetFile, bpy.types.Operator):
    """Load a retarget preset (JSON) into the bone list"""

    bl_idname = "noisetail.retarget_load_preset"
    bl_label = "Load preset"

    def execute(self, context):
        try:
            mapping = BoneMapping.load(bpy.path.abspath(self.filepath))
        except MappingError as exc:
            self.report({"ERROR"}, f"NoiseTail: {exc}")
            return {"CANCELLED"}
        fill_pairs(context.scene.noisetail.retarget_pairs, mapping)
        return {"FINISHED"}


class NOISETAIL_OT_retarget(bpy.types.Operator):
    """Bake the solve onto the target rig (one action per take, named after it; a re-bake replaces it)"""

    bl_idname = "noisetail.retarget"
    bl_label = "Retarget to…"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene.noisetail.retarget_target is not None and _result_source(context) is not None

    def execute(self, context):
        import time

        settings = context.scene.noisetail
        target = settings.retarget_target
        sources = solve_armatures(context.scene) if settings.retarget_all_takes else [_result_source(context)]
        started = time.perf_counter()
        try:
            mapping = scene_mapping(settings, target)
            names = [retarget_to_rig(s, target, mapping, contacts=settings.retarget_contacts,
                                     match_hands_feet=settings.retarget_match_hands_feet)["action"].name
                     for s in sources]
        except (MappingError, RigError) as exc:
            self.report({"ERROR"}, f"NoiseTail: {exc}")
            return {"CANCELLED"}
        if not any(p.bone for p in settings.retarget_pairs):
            fill_pairs(settings.retarget_pairs, mapping)  # show what was used
        self.report({"INFO"}, f"NoiseTail: baked {', '.join(names)} onto {target.name} "
                              f"in {time.perf_counter() - started:.2f} s")
        return {"FINISHED"}


class NOISETAIL_PT_retarget(_NoiseTailPanel, bpy.types.Panel):
    bl_label = "Retarget"
    bl_idname = "NOISETAIL_PT_retarget"
    bl_parent_id = "NOISETAIL_PT_main"
    bl_order = 35
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        settings = context.scene.noisetail
        layout.prop(settings, "retarget_target")
        row = layout.row(align=True)
        row.prop(settings, "retarget_preset", text="")
        row.operator(NOISETAIL_OT_retarget_find_mapping.bl_idname, text="", icon="VIEWZOOM")
        layout.template_list("NOISETAIL_UL_bone_pairs", "", settings, "retarget_pairs", settings,
                             "retarget_pairs_index", rows=6)
        row = layout.row(align=True)
        row.operator(NOISETAIL_OT_retarget_load_preset.bl_idname, icon="FILEBROWSER")
        row.operator(NOISETAIL_OT_retarget_save_preset.bl_idname, icon="FILE_TICK")
        row = layout.row(align=True)
        row.prop(settings, "retarget_contacts")
        row.prop(settings, "retarget_match_hands_feet")
        layout.prop(settings, "retarget_all_takes")
        layout.operator(NOISETAIL_OT_retarget.bl_idname, icon="ARMATURE_DATA")


CLASSES = (NOISETAIL_UL_bone_pairs, NOISETAIL_OT_retarget_find_mapping, NOISETAIL_OT_retarget_save_preset,
           NOISETAIL_OT_retarget_load_preset, NOISETAIL_OT_retarget, NOISETAIL_PT_retarget)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
