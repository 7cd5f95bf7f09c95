"""Settings: one Scene group (``scene.noisetail``) and one Object group (``object.noisetail``).

The scene group holds what the panel edits (take import options, solve options, solve status);
the object group marks NoiseTail objects (marker cloud, landmarks, armature, body) and what they
were made from, so that a saved .blend can be re-baked and exported without the source files.
"""

from __future__ import annotations

import bpy

ROLES = (
    ("NONE", "None", "Not a NoiseTail object"),
    ("MARKERS", "Marker cloud", "A raw, unlabeled marker take"),
    ("LANDMARKS", "Landmarks", "Solved landmarks, coloured by their uncertainty"),
    ("ARMATURE", "Armature", "The solved SMPL-topology armature"),
    ("BODY", "Body", "The skinned body mesh"),
)


def _start_frame_changed(self, context):
    if self.role in {"MARKERS", "LANDMARKS"}:
        from .clouds import set_start_frame

        set_start_frame(self.id_data, self.start_frame)


class NoiseTailObjectSettings(bpy.types.PropertyGroup):
    role: bpy.props.EnumProperty(name="Role", items=ROLES, default="NONE")
    take_name: bpy.props.StringProperty(name="Take")
    source_path: bpy.props.StringProperty(name="Source file", subtype="FILE_PATH")
    source_units: bpy.props.StringProperty(name="Source units")
    source_up_axis: bpy.props.StringProperty(name="Source up axis")
    labels: bpy.props.StringProperty(name="Labels", description="Marker labels, one per line (labeled takes)")
    fps: bpy.props.FloatProperty(name="Frame rate", min=0.0, default=0.0)
    num_frames: bpy.props.IntProperty(name="Frames", min=0)
    num_slots: bpy.props.IntProperty(name="Marker slots", min=0)
    first_frame: bpy.props.IntProperty(name="File's first frame", description="The recording's own number of its first frame")
    start_frame: bpy.props.IntProperty(
        name="Start frame", default=1, update=_start_frame_changed,
        description="Scene frame at which take frame 0 plays")
    # result objects
    take_object: bpy.props.PointerProperty(name="Take object", type=bpy.types.Object)
    armature_object: bpy.props.PointerProperty(name="Armature", type=bpy.types.Object)
    body_object: bpy.props.PointerProperty(name="Body mesh", type=bpy.types.Object)
    landmarks_object: bpy.props.PointerProperty(name="Landmarks", type=bpy.types.Object)
    solve_data: bpy.props.PointerProperty(
        name="Solve data", type=bpy.types.Mesh,
        description="Per-frame solved parameters (poses, translation) stored as point attributes")
    body_path: bpy.props.StringProperty(name="Body file", subtype="FILE_PATH")
    body_name: bpy.props.StringProperty(name="Body")
    layout_name: bpy.props.StringProperty(name="Layout")
    report: bpy.props.StringProperty(name="Report", description="Solve report (JSON)")


_LAYOUT_ITEMS = []  # EnumProperty callbacks must keep their strings alive


def _layout_items(self, context):
    if not _LAYOUT_ITEMS:
        from .solve_job import shipped_layouts

        _LAYOUT_ITEMS.append(("AUTO", "Model's layout", "The layout the landmark model was trained for "
                                                       "(CMU-41 for labeled takes)"))
        _LAYOUT_ITEMS.extend((name, name, f"Shipped layout {name}") for name in shipped_layouts())
        _LAYOUT_ITEMS.append(("CUSTOM", "Custom file…", "A layout JSON file of your own"))
    return _LAYOUT_ITEMS


class NoiseTailBonePair(bpy.types.PropertyGroup):
    """One row of the retarget mapping: an SMPL joint and the target rig's bone that plays it."""

    joint: bpy.props.StringProperty(name="Joint", description="SMPL joint of the solve")
    bone: bpy.props.StringProperty(name="Bone", description="Bone of the target rig (empty: unmapped)")


def _retarget_presets():
    from ..core.retarget import list_presets

    return [("AUTO", "Automatic", "The shipped preset that fits the rig's bone names, else bones found by "
                                  "name and hierarchy")] + [(n, n, f"Shipped preset {n}") for n in list_presets()]


class NoiseTailSceneSettings(bpy.types.PropertyGroup):
    # ---------------------------------------------------------------- take
    take_object: bpy.props.PointerProperty(
        name="Take", type=bpy.types.Object, description="The marker cloud to solve",
        poll=lambda self, obj: obj.noisetail.role == "MARKERS")
    import_units: bpy.props.EnumProperty(
        name="Units", default="AUTO", description="Length units of the recording",
        items=(("AUTO", "From file", "Use what the file declares (or the format's default)"),
               ("mm", "Millimetres", ""), ("cm", "Centimetres", ""), ("m", "Metres", "")))
    import_up_axis: bpy.props.EnumProperty(
        name="Up axis", default="AUTO", description="Vertical axis of the recording",
        items=(("AUTO", "From file", "Use what the file declares (or the format's default)"),
               ("z", "Z up", "Vicon, Qualisys, CMU, most C3D"), ("y", "Y up", "OpenSim TRC, many CSV exports")))
    import_fps: bpy.props.FloatProperty(
        name="Frame rate", default=0.0, min=0.0, description="CSV only: frames per second (0 = 120)")
    import_set_scene: bpy.props.BoolProperty(
        name="Match scene", default=True, description="Set the scene's frame rate and range to the take's")
    use_frame_range: bpy.props.BoolProperty(name="Limit frames", default=False,
                                            description="Solve only a range of the take")
    frame_start: bpy.props.IntProperty(name="Start", default=1, description="First scene frame to solve")
    frame_end: bpy.props.IntProperty(name="End", default=250, description="Last scene frame to solve")
    # ---------------------------------------------------------------- solve
    model_path: bpy.props.StringProperty(
        name="Model", subtype="FILE_PATH", default="",
        description="Landmark model (.onnx); empty uses the shipped model")
    body_source: bpy.props.EnumProperty(
        name="Body", default="DEFAULT",
        items=(("DEFAULT", "Free body (anny24)", "The free default body shipped with NoiseTail"),
               ("PREFERENCES", "My SMPL file", "The SMPL/SMPL+H/SMPL-X file set in the add-on preferences")))
    layout: bpy.props.EnumProperty(name="Layout", items=_layout_items, description="Marker layout (which landmarks)")
    layout_path: bpy.props.StringProperty(name="Layout file", subtype="FILE_PATH")
    landmark_source: bpy.props.EnumProperty(
        name="Landmarks", default="AUTO",
        items=(("AUTO", "Automatic", "The landmark model; a labeled take without a model uses its own labels"),
               ("MODEL", "Landmark model", "Raw, unlabeled clouds through the landmark model"),
               ("LABELS", "Take's labels", "A labeled take's own markers, matched to the layout by label")))
    fit_shape: bpy.props.BoolProperty(name="Fit shape", default=True, description="Estimate the body shape from the take")
    track_labels: bpy.props.BoolProperty(
        name="Track labels", default=True,
        description="Label the raw points by tracking the body through the take and fit the recorded points "
                    "(off: fit the landmark network's output frame by frame)")
    calibrate_subject: bpy.props.BoolProperty(
        name="Calibrate subject", default=True,
        description="After a first labeling, fit this subject's marker placement and shape, then label again")
    noise_aware: bpy.props.BoolProperty(name="Noise-aware", default=True,
                                        description="Weight landmarks by their predicted uncertainty")
    smoothing: bpy.props.FloatProperty(name="Smoothing", default=0.0, min=0.0, max=10.0,
                                       description="Temporal smoothness weight (0: off)")
    replace_result: bpy.props.BoolProperty(
        name="Replace previous result", default=True,
        description="After a successful solve, remove this take's previous armature, body and landmarks")
    # ---------------------------------------------------------------- retarget
    retarget_target: bpy.props.PointerProperty(
        name="Target rig", type=bpy.types.Object, description="The armature to bake the solve onto",
        poll=lambda self, obj: obj.type == "ARMATURE" and obj.noisetail.role != "ARMATURE")
    retarget_preset: bpy.props.EnumProperty(name="Preset", items=_retarget_presets(),
                                            description="Which bones play the SMPL joints")
    retarget_pairs: bpy.props.CollectionProperty(type=NoiseTailBonePair, name="Bone mapping")
    retarget_pairs_index: bpy.props.IntProperty(name="Active pair", default=0)
    retarget_contacts: bpy.props.BoolProperty(
        name="Keep contacts", default=True,
        description="Feet planted in the solve stay planted on the rig (a root correction and leg IK over each contact)")
    retarget_match_hands_feet: bpy.props.BoolProperty(
        name="Match hands and feet", default=True,
        description="Wrists and ankles go where the solve's are, scaled by the leg-length ratio (arm and leg IK, "
                    "bending as the solve's elbows and knees); off: every bone only turns as the solve's does")
    retarget_all_takes: bpy.props.BoolProperty(
        name="Every take", default=False,
        description="Bake every solved take in the file onto the rig (one action each), not just the active one")
    # ---------------------------------------------------------------- status (written by the solve operator)
    solve_running: bpy.props.BoolProperty(name="Solving", default=False)
    solve_progress: bpy.props.FloatProperty(name="Progress", subtype="PERCENTAGE", min=0.0, max=100.0)
    solve_status: bpy.props.StringProperty(name="Status")
    last_report: bpy.props.StringProperty(name="Last report", description="Summary of the last solve")


CLASSES = (NoiseTailObjectSettings, NoiseTailBonePair, NoiseTailSceneSettings)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.noisetail = bpy.props.PointerProperty(type=NoiseTailObjectSettings)
    bpy.types.Scene.noisetail = bpy.props.PointerProperty(type=NoiseTailSceneSettings)


def unregister():
    del bpy.types.Scene.noisetail
    del bpy.types.Object.noisetail
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


def ensure_registered() -> bool:
    """Register the property groups when the add-on is not (headless use from the bpy module).
    Returns True when this call registered them."""
    if "noisetail" in bpy.types.Object.bl_rna.properties and "noisetail" in bpy.types.Scene.bl_rna.properties:
        return False  # the add-on (or an earlier call) registered them
    try:
        register()
    except ValueError:  # already registered under the add-on
        return False
    return True
