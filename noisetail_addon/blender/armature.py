"""The SMPL-topology armature and the skinned body mesh, built from a ``BodyModel`` and a shape.

Bones: one per body joint, named as the joint (SMPL names), parented as the body's tree, head at
the rest joint of the solved shape (T-pose), tail towards the joint's main child (leaves continue
their parent's direction). Roll puts each bone's Z axis forward (-Y), or up for bones that point
forward (feet), so limbs bend mostly about their X axis. The exact rest orientation Blender ends
up with is read back from ``bone.matrix_local`` and used for every pose conversion.

Body: Basis = the zero-shape template, one shape key per shape component with unit offsets
(key value = beta), vertex groups from the skinning weights, an Armature modifier (linear blend
skinning, which is SMPL's skinning; pose correctives are not reproduced).
"""

from __future__ import annotations

import bpy
import numpy as np

from .convert import to_blender

# Which child a bone points at when a joint has several (SMPL names); otherwise the only child.
PREFERRED_CHILD = {"pelvis": "spine1", "spine3": "neck"}
MIN_BONE_LENGTH = 0.02
LEAF_LENGTH_FRACTION = 0.5
MAX_SHAPE_KEYS = 64
MIN_SHAPE_KEYS = 10
SHAPE_KEY_RANGE = 5.0


def bone_tails(heads: np.ndarray, parents: np.ndarray, names) -> np.ndarray:
    """(J, 3) tails for bones with ``heads`` (J, 3) in Blender axes."""
    num = len(parents)
    children = [[c for c in range(num) if parents[c] == j] for j in range(num)]
    tails = np.empty_like(heads)
    for j in range(num):
        kids = children[j]
        target = None
        if kids:
            preferred = PREFERRED_CHILD.get(names[j])
            target = next((c for c in kids if names[c] == preferred), kids[0]) if preferred else kids[0]
        if target is not None and np.linalg.norm(heads[target] - heads[j]) >= MIN_BONE_LENGTH:
            tails[j] = heads[target]
            continue
        if parents[j] >= 0:
            direction = heads[j] - heads[parents[j]]
            length = max(np.linalg.norm(direction) * LEAF_LENGTH_FRACTION, MIN_BONE_LENGTH * 2)
        else:
            direction, length = np.array([0.0, 0.0, 1.0]), 0.1
        norm = np.linalg.norm(direction)
        direction = direction / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
        tails[j] = heads[j] + direction * length
    return tails


def _ensure_object_mode(obj) -> None:
    view_layer = bpy.context.view_layer
    view_layer.objects.active = obj
    if bpy.context.mode != "OBJECT" and bpy.ops.object.mode_set.poll():
        bpy.ops.object.mode_set(mode="OBJECT")


def set_bone_rest(arm_obj, body, betas) -> None:
    """(Re)place the bones of ``arm_obj`` at the rest joints of ``betas`` (edit mode round trip)."""
    heads = to_blender(body.rest_joints(betas)[0])
    tails = bone_tails(heads, body.parents, body.joint_names)
    view_layer = bpy.context.view_layer
    previous_active = view_layer.objects.active
    hidden = arm_obj.hide_get()
    arm_obj.hide_set(False)
    _ensure_object_mode(arm_obj)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit_bones = arm_obj.data.edit_bones
        for j, name in enumerate(body.joint_names):
            bone = edit_bones.get(name) or edit_bones.new(name)
            bone.head = heads[j]
            bone.tail = tails[j]
            direction = (tails[j] - heads[j]) / np.linalg.norm(tails[j] - heads[j])
            forward = np.array([0.0, -1.0, 0.0])
            bone.align_roll(forward if abs(direction @ forward) < 0.7 else np.array([0.0, 0.0, 1.0]))
            bone.use_deform = True
        for j, name in enumerate(body.joint_names):
            parent = body.parents[j]
            edit_bones[name].parent = edit_bones[body.joint_names[parent]] if parent >= 0 else None
            edit_bones[name].use_connect = False
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        arm_obj.hide_set(hidden)
        view_layer.objects.active = previous_active


def build_armature(body, betas, name: str, collection) -> bpy.types.Object:
    data = bpy.data.armatures.new(name)
    data.display_type = "OCTAHEDRAL"
    arm_obj = bpy.data.objects.new(name, data)
    collection.objects.link(arm_obj)
    arm_obj.show_in_front = True
    set_bone_rest(arm_obj, body, betas)
    for pose_bone in arm_obj.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    arm_obj.noisetail.role = "ARMATURE"
    return arm_obj


def bone_rest_rotations(arm_obj, joint_names) -> np.ndarray:
    """(J, 3, 3) rest orientation of each bone in armature space (Blender axes)."""
    bones = arm_obj.data.bones
    return np.array([np.array(bones[name].matrix_local.to_3x3()) for name in joint_names], dtype=np.float64)


def build_body_mesh(body, betas, name: str, collection, arm_obj) -> bpy.types.Object:
    """The skinned body: template + shape keys (value = beta), vertex groups, Armature modifier."""
    betas = np.asarray(betas, dtype=np.float64).reshape(-1)[: body.num_betas]
    num_keys = int(min(body.num_betas, max(MIN_SHAPE_KEYS, len(betas)), MAX_SHAPE_KEYS))
    full = np.zeros(body.num_betas)
    full[: len(betas)] = betas
    # Components beyond the keyed ones (huge SMPL-X shape spaces) are folded into the basis.
    basis = body.v_template + np.einsum("vcs,s->vc", body.shapedirs[:, :, num_keys:], full[num_keys:])

    mesh = bpy.data.meshes.new(name)
    faces = np.asarray(body.faces, dtype=np.int32)
    num_faces = faces.shape[0]
    mesh.vertices.add(body.num_vertices)
    mesh.vertices.foreach_set("co", to_blender(basis).astype(np.float32).reshape(-1))
    mesh.loops.add(num_faces * 3)
    mesh.loops.foreach_set("vertex_index", faces.reshape(-1))
    mesh.polygons.add(num_faces)
    mesh.polygons.foreach_set("loop_start", np.arange(0, num_faces * 3, 3, dtype=np.int32))
    mesh.polygons.foreach_set("loop_total", np.full(num_faces, 3, dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(num_faces, dtype=bool))
    mesh.update(calc_edges=True)
    mesh.validate(verbose=False)

    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    obj.parent = arm_obj
    obj.noisetail.role = "BODY"

    # Skinning weights -> one vertex group per joint.
    weights = np.asarray(body.weights)
    for j, joint in enumerate(body.joint_names):
        group = obj.vertex_groups.new(name=joint)
        ids = np.flatnonzero(weights[:, j] > 0.0)
        values = weights[ids, j].astype(np.float32)  # Blender stores float32 weights
        order = np.argsort(values, kind="stable")
        values, ids = values[order], ids[order]
        bounds = np.flatnonzero(np.diff(values)) + 1  # one `add` call per distinct weight
        for chunk_ids, chunk_values in zip(np.split(ids, bounds), np.split(values, bounds)):
            if len(chunk_ids):
                group.add(chunk_ids.tolist(), float(chunk_values[0]), "REPLACE")

    # Shape keys: unit offsets, value = beta.
    obj.shape_key_add(name="Basis", from_mix=False)
    basis_blender = to_blender(basis)
    for k in range(num_keys):
        key = obj.shape_key_add(name=f"shape_{k:02d}", from_mix=False)
        limit = max(SHAPE_KEY_RANGE, abs(float(full[k])) + 1.0)
        key.slider_min, key.slider_max = -limit, limit
        key.data.foreach_set("co", (basis_blender + to_blender(body.shapedirs[:, :, k])).astype(np.float32).reshape(-1))
        key.value = float(full[k])
    mesh.shape_keys.use_relative = True

    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm_obj
    modifier.use_vertex_groups = True
    modifier.use_deform_preserve_volume = False
    material = bpy.data.materials.get("NoiseTail Body") or bpy.data.materials.new("NoiseTail Body")
    material.diffuse_color = (0.62, 0.66, 0.72, 1.0)
    mesh.materials.append(material)
    return obj


def shape_from_keys(body_obj) -> np.ndarray | None:
    """Betas as the user left them on the body's shape keys (None without keys)."""
    keys = body_obj.data.shape_keys if body_obj is not None and body_obj.type == "MESH" else None
    if keys is None:
        return None
    values = [(int(block.name.split("_")[1]), block.value) for block in keys.key_blocks
              if block.name.startswith("shape_") and block.name.split("_")[1].isdigit()]
    if not values:
        return None
    betas = np.zeros(max(k for k, _ in values) + 1)
    for k, value in values:
        betas[k] = value
    return betas
