"""Place marker layouts on any body by anatomical rule (``assets/layouts/anatomical_sites.json``).

Vertex ids are topology-specific, so a user with their own SMPL file (or any other body) gets the
shipped marker sets on *their* mesh from these rules, then refines them on a take with
``layout calibrate``. A rule starts at a point between two joints, casts a ray along a body-frame
direction and takes the outermost skin vertex near the ray among the vertices skinned mostly to
the listed joints.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..body.model import BodyModel
from .layout import ASSET_LAYOUTS, DEFAULT_DISTANCE_FROM_SKIN, Layout, LayoutError, LayoutMarker

SITES_FILE = ASSET_LAYOUTS / "anatomical_sites.json"
# A vertex counts as "on the ray" within this distance of it; widened step by step if none is.
RAY_RADIUS = 0.012
RAY_RADIUS_GROWTH = 1.5
MAX_RAY_RADIUS = 0.08
# Superset = every rule; named sets select the rules that list them.
SUPERSET = "superset"
MIRROR = np.array([-1.0, 1.0, 1.0])


def _mirror_label(label: str) -> str:
    return "R" + label[1:] if label.startswith("L") else label


def _mirror_joint(name: str) -> str:
    return name.replace("left_", "right_") if name.startswith("left_") else name


def load_site_rules(path: str | Path = SITES_FILE) -> tuple[list[dict], dict[str, list[str]]]:
    """Rules (L-side entries mirrored to R unless an explicit R entry exists) and set orders."""
    data = json.loads(Path(path).read_text())
    rules = data["sites"]
    explicit = {r["label"] for r in rules}
    out = []
    for rule in rules:
        out.append(rule)
        if rule.get("side") == "L":
            mirrored_label = _mirror_label(rule["label"])
            if mirrored_label in explicit:
                continue
            out.append({**rule, "label": mirrored_label, "side": "R",
                        "from": _mirror_joint(rule["from"]), "to": _mirror_joint(rule["to"]),
                        "shift": list(np.asarray(rule["shift"]) * MIRROR),
                        "direction": list(np.asarray(rule["direction"]) * MIRROR),
                        "joints": [_mirror_joint(j) for j in rule["joints"]]})
    return out, data.get("set_order", {})


def place_site(body: BodyModel, rest_vertices: np.ndarray, rest_joints: np.ndarray, dominant: np.ndarray,
               rule: dict) -> int:
    """Vertex id for one rule on a body at rest."""
    start = ((1 - rule["t"]) * rest_joints[body.joint_index(rule["from"])]
             + rule["t"] * rest_joints[body.joint_index(rule["to"])] + np.asarray(rule["shift"], float))
    direction = np.asarray(rule["direction"], float)
    direction /= np.linalg.norm(direction)
    allowed = np.isin(dominant, [body.joint_index(j) for j in rule["joints"]])
    rel = rest_vertices - start
    along = rel @ direction
    perpendicular = np.linalg.norm(rel - along[:, None] * direction, axis=1)
    radius = RAY_RADIUS
    while radius <= MAX_RAY_RADIUS:
        candidates = np.flatnonzero(allowed & (along > 0) & (perpendicular < radius))
        if len(candidates):
            return int(candidates[np.argmax(along[candidates])])
        radius *= RAY_RADIUS_GROWTH
    raise LayoutError(f"site '{rule['label']}': no vertex of body '{body.name}' skinned to {rule['joints']} "
                      f"lies along its ray")


def place_layout(body: BodyModel, marker_set: str, joints: list[str] | None = None,
                 rules_path: str | Path = SITES_FILE) -> Layout:
    """A layout for ``body`` from the rules: ``marker_set`` is e.g. "cmu41" or "superset"."""
    all_rules, set_order = load_site_rules(rules_path)
    rules = [r for r in all_rules if marker_set == SUPERSET or marker_set in r.get("sets", [])]
    if not rules:
        raise LayoutError(f"no anatomical sites belong to marker set '{marker_set}'")
    if marker_set in set_order:
        rank = {label: i for i, label in enumerate(set_order[marker_set])}
        rules.sort(key=lambda r: rank.get(r["label"], len(rank)))
    rest_vertices = body.shaped_vertices()[0]
    rest_joints = body.rest_joints()[0]
    dominant = np.argmax(body.weights, axis=1)
    markers = [LayoutMarker(r["label"], place_site(body, rest_vertices, rest_joints, dominant, r),
                            DEFAULT_DISTANCE_FROM_SKIN) for r in rules]
    description = (f"'{marker_set}' markers placed by anatomical rule ({Path(rules_path).name}) "
                   f"on body '{body.name}'.")
    return Layout(marker_set, body.name, markers, list(body.joint_names if joints is None else joints), description)
