"""Point objects that play back per-frame point sets: the raw marker cloud and solved landmarks.

Design: the whole take is stored *in the object's own mesh* as F x N loose points (slot-major
per frame: point ``f * N + n`` is slot n of take frame f) with a ``nt_visible`` boolean attribute
(and, for landmarks, ``nt_sigma`` and an ``nt_color`` colour attribute; for raw markers that a
tracking solve labeled, ``nt_label`` and ``nt_color``, the colour of each point's solved label). A
Geometry Nodes modifier ("NoiseTail Cloud") turns that into the current frame's points: it makes N
points and samples position / visibility / colour at index ``(frame - start_frame) * N + slot``
with Sample Index, then deletes the invisible ones, so the count varies per frame.

Why this scales: per frame the node tree touches N points, not F x N (Sample Index reads the
stored attribute in place); a 72,000-frame, 50-marker take plays at about 0.1 ms per frame in the
bpy module, is saved natively (≈ 47 MB before .blend compression) and needs no Python at playback:
the take shows in a reopened file, in renders and on render farms even with the add-on disabled.
Frames outside the take sample out of range and show nothing.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import storage
from .convert import from_blender, to_blender

NODE_GROUP_NAME = "NoiseTail Cloud"
NODE_GROUP_VERSION = 3
MODIFIER_NAME = "NoiseTail Cloud"
VISIBLE_ATTRIBUTE = "nt_visible"
COLOR_ATTRIBUTE = "nt_color"
SIGMA_ATTRIBUTE = "nt_sigma"
LABEL_ATTRIBUTE = "nt_label"  # raw markers of a tracking solve: layout marker index per stored point, -1 none
MARKER_RADIUS = 0.012
LANDMARK_RADIUS = 0.016

# input socket name -> (socket type, default)
_INPUTS = (
    ("Geometry", "NodeSocketGeometry", None),
    ("Slots", "NodeSocketInt", 1),
    ("Start Frame", "NodeSocketInt", 1),
    ("Radius", "NodeSocketFloat", MARKER_RADIUS),
    ("Material", "NodeSocketMaterial", None),
    ("Colour by Sigma", "NodeSocketBool", False),
)
# Solid-mode colours by sigma: landmark spheres with sigma >= each threshold (metres) get that bin's
# material (its viewport colour); Material Preview / renders read the continuous ``nt_color``.
SIGMA_BINS = (0.0, 0.005, 0.01, 0.02, 0.04)


def _int_math(nodes, operation: str):
    """Integer arithmetic (exact for any take size); float Math before Blender 4.3, exact up to
    2^24 stored points (about 39 minutes of 50 markers at 120 Hz)."""
    if hasattr(bpy.types, "FunctionNodeIntegerMath"):
        node = nodes.new("FunctionNodeIntegerMath")
    else:  # pragma: no cover - Blender 4.2
        node = nodes.new("ShaderNodeMath")
    node.operation = operation
    return node


def ensure_node_group() -> bpy.types.NodeTree:
    """The shared playback node group, (re)built when missing or from an older add-on version."""
    group = bpy.data.node_groups.get(NODE_GROUP_NAME)
    if group is not None and group.bl_idname == "GeometryNodeTree" \
            and group.get("noisetail_version") == NODE_GROUP_VERSION:
        return group
    if group is None or group.bl_idname != "GeometryNodeTree":
        group = bpy.data.node_groups.new(NODE_GROUP_NAME, "GeometryNodeTree")
    group.nodes.clear()
    group.interface.clear()
    for name, socket_type, default in _INPUTS:
        socket = group.interface.new_socket(name, in_out="INPUT", socket_type=socket_type)
        if default is not None:
            socket.default_value = default
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")

    nodes, link = group.nodes, group.links.new
    group_in = nodes.new("NodeGroupInput")
    group_out = nodes.new("NodeGroupOutput")
    scene_time = nodes.new("GeometryNodeInputSceneTime")
    frame_int = nodes.new("FunctionNodeFloatToInt")
    frame_int.rounding_mode = "ROUND"
    link(scene_time.outputs["Frame"], frame_int.inputs[0])
    take_frame = _int_math(nodes, "SUBTRACT")
    link(frame_int.outputs[0], take_frame.inputs[0])
    link(group_in.outputs["Start Frame"], take_frame.inputs[1])
    index = nodes.new("GeometryNodeInputIndex")
    stored_index = _int_math(nodes, "MULTIPLY_ADD")
    link(take_frame.outputs[0], stored_index.inputs[0])
    link(group_in.outputs["Slots"], stored_index.inputs[1])
    link(index.outputs[0], stored_index.inputs[2])

    def sample(data_type: str, field_socket):
        node = nodes.new("GeometryNodeSampleIndex")
        node.data_type = data_type
        node.domain = "POINT"
        link(group_in.outputs["Geometry"], node.inputs["Geometry"])
        link(field_socket, node.inputs["Value"])
        link(stored_index.outputs[0], node.inputs["Index"])
        return node.outputs[0]

    def named(data_type: str, name: str):
        node = nodes.new("GeometryNodeInputNamedAttribute")
        node.data_type = data_type
        node.inputs["Name"].default_value = name
        return node.outputs["Attribute"]

    position = sample("FLOAT_VECTOR", nodes.new("GeometryNodeInputPosition").outputs[0])
    visible = sample("BOOLEAN", named("BOOLEAN", VISIBLE_ATTRIBUTE))
    colour = sample("FLOAT_COLOR", named("FLOAT_COLOR", COLOR_ATTRIBUTE))

    points = nodes.new("GeometryNodePoints")
    link(group_in.outputs["Slots"], points.inputs["Count"])
    link(position, points.inputs["Position"])
    link(group_in.outputs["Radius"], points.inputs["Radius"])
    hidden = nodes.new("FunctionNodeBooleanMath")
    hidden.operation = "NOT"
    link(visible, hidden.inputs[0])
    delete = nodes.new("GeometryNodeDeleteGeometry")
    delete.domain = "POINT"
    link(points.outputs[0], delete.inputs["Geometry"])
    link(hidden.outputs[0], delete.inputs["Selection"])
    store = nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type = "FLOAT_COLOR"
    store.domain = "POINT"
    store.inputs["Name"].default_value = COLOR_ATTRIBUTE
    link(delete.outputs[0], store.inputs["Geometry"])
    link(colour, store.inputs["Value"])
    # Raw markers: the point cloud itself (renders as spheres everywhere, cheapest to draw).
    set_material = nodes.new("GeometryNodeSetMaterial")
    link(store.outputs[0], set_material.inputs["Geometry"])
    link(group_in.outputs["Material"], set_material.inputs["Material"])
    # Landmarks ("Colour by Sigma"): a small ico sphere per point, so that faces can take a sigma
    # bin's material (point clouds only take one material) and Solid mode shows the uncertainty.
    store_sigma = nodes.new("GeometryNodeStoreNamedAttribute")
    store_sigma.data_type = "FLOAT"
    store_sigma.domain = "POINT"
    store_sigma.inputs["Name"].default_value = SIGMA_ATTRIBUTE
    link(store.outputs[0], store_sigma.inputs["Geometry"])
    link(sample("FLOAT", named("FLOAT", SIGMA_ATTRIBUTE)), store_sigma.inputs["Value"])
    sphere = nodes.new("GeometryNodeMeshIcoSphere")
    sphere.inputs["Subdivisions"].default_value = 1
    link(group_in.outputs["Radius"], sphere.inputs["Radius"])
    instance = nodes.new("GeometryNodeInstanceOnPoints")
    link(store_sigma.outputs[0], instance.inputs["Points"])
    link(sphere.outputs["Mesh"], instance.inputs["Instance"])
    realize = nodes.new("GeometryNodeRealizeInstances")
    link(instance.outputs[0], realize.inputs[0])
    base = nodes.new("GeometryNodeSetMaterial")
    link(realize.outputs[0], base.inputs["Geometry"])
    link(group_in.outputs["Material"], base.inputs["Material"])
    geometry = base.outputs[0]
    for k, threshold in enumerate(SIGMA_BINS):
        compare = nodes.new("FunctionNodeCompare")
        compare.data_type = "FLOAT"
        compare.operation = "GREATER_EQUAL"
        link(named("FLOAT", SIGMA_ATTRIBUTE), compare.inputs[0])
        compare.inputs[1].default_value = threshold
        binned = nodes.new("GeometryNodeSetMaterial")
        binned.inputs["Material"].default_value = sigma_material(k)
        link(geometry, binned.inputs["Geometry"])
        link(compare.outputs[0], binned.inputs["Selection"])
        binned.location = (220 * (12 + k), -300)
        geometry = binned.outputs[0]
    switch = nodes.new("GeometryNodeSwitch")
    switch.input_type = "GEOMETRY"
    link(group_in.outputs["Colour by Sigma"], switch.inputs["Switch"])
    link(set_material.outputs[0], switch.inputs["False"])
    link(geometry, switch.inputs["True"])
    link(switch.outputs[0], group_out.inputs[0])
    for x, node in enumerate((group_in, scene_time, frame_int, take_frame, stored_index, points, delete,
                              store, set_material)):
        node.location = (220 * x, 0)
    for x, node in enumerate((store_sigma, sphere, instance, realize, base)):
        node.location = (220 * (8 + x), -300)
    switch.location = (220 * (13 + len(SIGMA_BINS)), 0)
    group_out.location = (220 * (14 + len(SIGMA_BINS)), 0)
    group["noisetail_version"] = NODE_GROUP_VERSION
    return group


# Materials of a tracking solve's clouds: name, viewport colour, shader reads ``nt_color``, alpha.
_LABELING_MATERIALS = {
    "LABELED": ("NoiseTail Labeled Markers", (0.85, 0.85, 0.9, 1.0), True, 1.0),
    "FILLED": ("NoiseTail Gap-filled Markers", (1.0, 1.0, 1.0, 0.35), False, 0.35),
}
FILLED_RADIUS = 0.018  # a see-through white halo where the body put a missing marker


def cloud_material(kind: str) -> bpy.types.Material:
    """Shared materials: light grey raw markers; landmarks coloured by the ``nt_color`` attribute
    (shader) with an orange viewport colour for Workbench's Material mode; "LABELED" raw markers
    coloured by their solved label (``nt_color``); "FILLED" gap-filled markers, white, see-through."""
    if kind in _LABELING_MATERIALS:
        return _labeling_material(*_LABELING_MATERIALS[kind])
    name = "NoiseTail Markers" if kind == "MARKERS" else "NoiseTail Landmarks"
    material = bpy.data.materials.get(name)
    if material is not None:
        return material
    material = bpy.data.materials.new(name)
    material.diffuse_color = (0.85, 0.85, 0.9, 1.0) if kind == "MARKERS" else (1.0, 0.55, 0.1, 1.0)
    if kind == "MARKERS":
        if hasattr(material, "use_nodes") and not material.use_nodes:  # always on in 5.0
            material.use_nodes = True
        bsdf = next((n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = material.diffuse_color
    else:
        _attribute_colour_shader(material)
    return material


def _labeling_material(name: str, colour, by_attribute: bool, alpha: float) -> bpy.types.Material:
    material = bpy.data.materials.get(name)
    if material is not None:
        return material
    material = bpy.data.materials.new(name)
    material.diffuse_color = colour
    if by_attribute:
        _attribute_colour_shader(material)
        return material
    if hasattr(material, "use_nodes") and not material.use_nodes:  # always on in 5.0
        material.use_nodes = True
    bsdf = next((n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = colour
        bsdf.inputs["Alpha"].default_value = alpha
    return material


def sigma_material(k: int) -> bpy.types.Material:
    """Material of sigma bin ``k`` (viewport colour for Solid mode, ``nt_color`` for renders)."""
    from .convert import sigma_colours

    low = SIGMA_BINS[k]
    high = SIGMA_BINS[k + 1] if k + 1 < len(SIGMA_BINS) else low * 2
    name = f"NoiseTail sigma {low * 1000:g}+ mm"
    material = bpy.data.materials.get(name)
    if material is not None:
        return material
    material = bpy.data.materials.new(name)
    material.diffuse_color = tuple(float(c) for c in sigma_colours(np.array((low + high) / 2)))
    _attribute_colour_shader(material)
    return material


def _attribute_colour_shader(material) -> None:
    if hasattr(material, "use_nodes") and not material.use_nodes:  # always on in 5.0
        material.use_nodes = True
    tree = material.node_tree
    bsdf = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None) if tree else None
    if bsdf is None:
        return
    attribute = tree.nodes.new("ShaderNodeAttribute")
    attribute.attribute_name = COLOR_ATTRIBUTE
    attribute.location = (bsdf.location.x - 300, bsdf.location.y)
    tree.links.new(attribute.outputs["Color"], bsdf.inputs["Base Color"])


def _set_modifier_inputs(modifier, **values) -> None:
    group = modifier.node_group
    for name, value in values.items():
        item = group.interface.items_tree.get(name)
        if item is not None:
            modifier[item.identifier] = value


def create_cloud_object(name: str, points: np.ndarray, *, kind: str, collection, start_frame: int = 1,
                        radius: float | None = None, sigma: np.ndarray | None = None,
                        material=None) -> bpy.types.Object:
    """A point object playing back ``points`` (F, N, 3) in core axes, NaN = absent.

    kind: "MARKERS" (raw cloud) or "LANDMARKS" (solved, coloured by ``sigma`` (F, N) metres).
    material: instead of the kind's shared material (e.g. ``cloud_material("FILLED")``)."""
    from .convert import sigma_colours

    points = np.asarray(points, dtype=np.float64)
    num_frames, num_slots = points.shape[:2]
    visible = np.isfinite(points).all(axis=2)
    blender = np.where(visible[..., None], to_blender(np.nan_to_num(points)), 0.0)
    mesh = storage.new_point_mesh(name, num_frames * num_slots)
    storage.write_attribute(mesh, "position", "FLOAT_VECTOR", blender.reshape(-1, 3))
    storage.write_attribute(mesh, VISIBLE_ATTRIBUTE, "BOOLEAN", visible.reshape(-1))
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=np.float64).reshape(num_frames, num_slots)
        storage.write_attribute(mesh, SIGMA_ATTRIBUTE, "FLOAT", sigma.reshape(-1))
        storage.write_attribute(mesh, COLOR_ATTRIBUTE, "FLOAT_COLOR", sigma_colours(sigma).reshape(-1, 4))
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    modifier = obj.modifiers.new(MODIFIER_NAME, "NODES")
    modifier.node_group = ensure_node_group()
    modifier.show_in_editmode = False
    _set_modifier_inputs(modifier, **{
        "Slots": int(num_slots), "Start Frame": int(start_frame),
        "Radius": float(radius if radius is not None else (MARKER_RADIUS if kind == "MARKERS" else LANDMARK_RADIUS)),
        "Material": material if material is not None else cloud_material(kind),
        "Colour by Sigma": sigma is not None,
    })
    settings = obj.noisetail
    settings.role = kind
    settings.num_frames = num_frames
    settings.num_slots = num_slots
    settings.start_frame = int(start_frame)
    return obj


def set_point_labels(obj, labels: np.ndarray, colours: np.ndarray) -> None:
    """Colour a raw marker cloud by a tracking solve's labels: ``labels`` (F, N) layout marker index
    of each stored point (-1 none) as ``nt_label``, ``colours`` (F, N, 4) as ``nt_color`` (which the
    cloud node group carries to the shown points), and the label-coloured material."""
    settings = obj.noisetail
    count = settings.num_frames * settings.num_slots
    storage.write_attribute(obj.data, LABEL_ATTRIBUTE, "INT", np.asarray(labels).reshape(count))
    storage.write_attribute(obj.data, COLOR_ATTRIBUTE, "FLOAT_COLOR", np.asarray(colours).reshape(count, 4))
    modifier = obj.modifiers.get(MODIFIER_NAME)
    if modifier is not None and modifier.node_group is not None:
        _set_modifier_inputs(modifier, Material=cloud_material("LABELED"))
    obj.update_tag()


def set_start_frame(obj, start_frame: int) -> None:
    """Move the playback of a cloud so that take frame 0 shows at scene frame ``start_frame``."""
    modifier = obj.modifiers.get(MODIFIER_NAME)
    if modifier is not None and modifier.node_group is not None:
        _set_modifier_inputs(modifier, **{"Start Frame": int(start_frame)})
        obj.update_tag()


def cloud_points(obj) -> np.ndarray:
    """The stored take of a cloud object as (F, N, 3) core-axis points, NaN where absent."""
    settings = obj.noisetail
    num_frames, num_slots = settings.num_frames, settings.num_slots
    mesh = obj.data
    if num_frames * num_slots != len(mesh.vertices):
        raise ValueError(f"{obj.name}: stored {len(mesh.vertices)} points, expected {num_frames} x {num_slots}")
    position = storage.read_attribute(mesh, "position", "FLOAT_VECTOR").astype(np.float64)
    visible = storage.read_attribute(mesh, VISIBLE_ATTRIBUTE, "BOOLEAN")
    points = from_blender(position).reshape(num_frames, num_slots, 3)
    if visible is not None:
        points[~visible.reshape(num_frames, num_slots)] = np.nan
    return points


def visible_count(obj, scene_frame: int) -> int:
    """How many points the cloud shows at ``scene_frame`` (reads one frame's slice)."""
    settings = obj.noisetail
    take_frame = scene_frame - settings.start_frame
    if not 0 <= take_frame < settings.num_frames:
        return 0
    attribute = obj.data.attributes.get(VISIBLE_ATTRIBUTE)
    if attribute is None:
        return settings.num_slots
    n = settings.num_slots
    return sum(1 for i in range(take_frame * n, take_frame * n + n) if attribute.data[i].value)
