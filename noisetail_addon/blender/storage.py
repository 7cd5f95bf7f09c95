"""Large per-frame arrays kept in the .blend as mesh point attributes.

Why attributes and not ID properties: a typed attribute is stored as one packed array (float32,
bool, int32) that Blender saves and loads at memcpy speed, the Spreadsheet shows it lazily, and
Geometry Nodes can sample it. A 10-minute 120 Hz take with 50 markers is 3.6 M points: 43 MB of
float32 positions + 3.6 MB visibility. A big ID-property array, in contrast, is converted to a
Python list every time the Custom Properties panel redraws (rna_prop_ui calls ``to_list()``),
which would freeze the UI for such a take; shape keys or an attribute per frame would create
72,000 data-blocks' worth of overhead.
"""

from __future__ import annotations

import bpy
import numpy as np

# attribute type -> (foreach key, components, numpy dtype)
_TYPES = {
    "FLOAT": ("value", 1, np.float32),
    "INT": ("value", 1, np.int32),
    "BOOLEAN": ("value", 1, np.bool_),
    "FLOAT_VECTOR": ("vector", 3, np.float32),
    "FLOAT_COLOR": ("color", 4, np.float32),
}


def new_point_mesh(name: str, count: int) -> bpy.types.Mesh:
    """A mesh holding ``count`` loose points (all at the origin)."""
    mesh = bpy.data.meshes.new(name)
    if count:
        mesh.vertices.add(count)
    return mesh


def write_attribute(mesh: bpy.types.Mesh, name: str, attr_type: str, values: np.ndarray) -> None:
    """Create or overwrite point attribute ``name`` with ``values`` (count x components)."""
    key, components, dtype = _TYPES[attr_type]
    flat = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
    if flat.size != len(mesh.vertices) * components:
        raise ValueError(f"attribute {name}: {flat.size} values for {len(mesh.vertices)} points x {components}")
    if name == "position":
        mesh.attributes["position"].data.foreach_set("vector", flat)
        return
    attribute = mesh.attributes.get(name)
    if attribute is not None and (attribute.data_type != attr_type or attribute.domain != "POINT"):
        mesh.attributes.remove(attribute)
        attribute = None
    if attribute is None:
        attribute = mesh.attributes.new(name, attr_type, "POINT")
    attribute.data.foreach_set(key, flat)


def read_attribute(mesh: bpy.types.Mesh, name: str, attr_type: str | None = None) -> np.ndarray | None:
    """(count, components) array of point attribute ``name`` (components axis dropped for
    scalars), or None when the mesh has no such attribute."""
    attribute = mesh.attributes.get(name)
    if attribute is None:
        return None
    attr_type = attr_type or attribute.data_type
    key, components, dtype = _TYPES[attr_type]
    out = np.empty(len(attribute.data) * components, dtype=dtype)
    attribute.data.foreach_get(key, out)
    return out if components == 1 else out.reshape(-1, components)
