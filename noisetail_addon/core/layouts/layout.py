"""Marker layouts (MoSh-style): JSON files mapping each marker label to a body vertex.

Schema::

    {
      "name": "cmu41",                      # unique layout name
      "body": "anny24",                     # the body model whose vertex ids are used
      "description": "...",                 # optional
      "markers": [                          # in landmark order
        {"label": "LFHD", "vertex": 1234,
         "distance_from_skin": 0.0095,      # metres along the vertex normal (optional)
         "offset": [0.0, 0.0, 0.0]}         # optional rest-frame offset (metres), skinned
      ],                                    #   with the vertex's weights
      "joints": ["pelvis", ...]             # body joints that are landmarks too (may be [])
    }

A marker's position is ``skin(vertex + offset) + distance_from_skin * posed_normal(vertex)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ASSET_LAYOUTS = Path(__file__).resolve().parents[2] / "assets" / "layouts"
# Typical optical marker: a 14 mm sphere on a 2.5 mm base (MoSh's default stand-off).
DEFAULT_DISTANCE_FROM_SKIN = 0.0095
# Anything farther than this from the skin is not a skin marker; catches unit mix-ups (mm vs m).
MAX_DISTANCE_FROM_SKIN = 0.25


class LayoutError(ValueError):
    """A layout file is malformed or does not fit the body it is used with."""


@dataclass(frozen=True)
class LayoutMarker:
    label: str
    vertex: int
    distance_from_skin: float = DEFAULT_DISTANCE_FROM_SKIN
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Layout:
    name: str
    body: str
    markers: list[LayoutMarker]
    joints: list[str] = field(default_factory=list)
    description: str = ""
    source_path: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def marker_labels(self) -> list[str]:
        return [m.label for m in self.markers]

    @property
    def landmark_labels(self) -> list[str]:
        """Landmark order everywhere in NoiseTail: markers, then joints, as listed."""
        return self.marker_labels + list(self.joints)

    @property
    def num_markers(self) -> int:
        return len(self.markers)

    @property
    def num_landmarks(self) -> int:
        return len(self.markers) + len(self.joints)

    @property
    def vertex_ids(self) -> np.ndarray:
        return np.array([m.vertex for m in self.markers], dtype=np.int64)

    @property
    def distances(self) -> np.ndarray:
        return np.array([m.distance_from_skin for m in self.markers], dtype=np.float64)

    @property
    def offsets(self) -> np.ndarray:
        return np.array([m.offset for m in self.markers], dtype=np.float64).reshape(-1, 3)

    def with_joints(self, joints: list[str]) -> "Layout":
        return Layout(self.name, self.body, list(self.markers), list(joints), self.description,
                      self.source_path, dict(self.extra))

    def check_against(self, body) -> "Layout":
        """Refuse vertex ids and joint names the body does not have, naming the entry."""
        where = self.source_path or self.name
        for i, marker in enumerate(self.markers):
            if not 0 <= marker.vertex < body.num_vertices:
                raise LayoutError(
                    f"{where}: marker {i} '{marker.label}': vertex {marker.vertex} is out of range for "
                    f"body '{body.name}' with {body.num_vertices} vertices")
        for joint in self.joints:
            if joint not in body.joint_names:
                raise LayoutError(f"{where}: joint '{joint}' is not a joint of body '{body.name}'")
        return self

    # ------------------------------------------------------------------ (de)serialisation
    @classmethod
    def from_dict(cls, data: dict, source: str = "<layout>") -> "Layout":
        if not isinstance(data, dict):
            raise LayoutError(f"{source}: a layout is a JSON object")
        for key in ("name", "body", "markers"):
            if key not in data:
                raise LayoutError(f"{source}: missing field '{key}'")
        if not isinstance(data["markers"], list) or not data["markers"]:
            raise LayoutError(f"{source}: 'markers' must be a non-empty list")
        markers, seen = [], set()
        for i, entry in enumerate(data["markers"]):
            markers.append(_parse_marker(entry, f"{source}: marker {i}"))
            if markers[-1].label in seen:
                raise LayoutError(f"{source}: marker {i}: duplicate label '{markers[-1].label}'")
            seen.add(markers[-1].label)
        joints = data.get("joints", [])
        if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints):
            raise LayoutError(f"{source}: 'joints' must be a list of joint names")
        known = {"name", "body", "markers", "joints", "description"}
        return cls(name=str(data["name"]), body=str(data["body"]), markers=markers, joints=list(joints),
                   description=str(data.get("description", "")), source_path=source,
                   extra={k: v for k, v in data.items() if k not in known})

    def to_dict(self) -> dict:
        markers = []
        for m in self.markers:
            entry = {"label": m.label, "vertex": int(m.vertex), "distance_from_skin": round(float(m.distance_from_skin), 6)}
            if any(abs(c) > 0 for c in m.offset):
                entry["offset"] = [round(float(c), 6) for c in m.offset]
            markers.append(entry)
        out = {"name": self.name, "body": self.body, "description": self.description,
               "markers": markers, "joints": list(self.joints)}
        out.update(self.extra)
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")


def _parse_marker(entry, where: str) -> LayoutMarker:
    if not isinstance(entry, dict):
        raise LayoutError(f"{where}: each marker is an object with 'label' and 'vertex'")
    label = entry.get("label")
    if not isinstance(label, str) or not label:
        raise LayoutError(f"{where}: 'label' must be a non-empty string")
    where = f"{where} '{label}'"
    vertex = entry.get("vertex")
    if isinstance(vertex, bool) or not isinstance(vertex, int):
        raise LayoutError(f"{where}: 'vertex' must be an integer vertex id, got {vertex!r}")
    distance = entry.get("distance_from_skin", DEFAULT_DISTANCE_FROM_SKIN)
    if not isinstance(distance, (int, float)) or not np.isfinite(distance) or not abs(distance) <= MAX_DISTANCE_FROM_SKIN:
        raise LayoutError(f"{where}: 'distance_from_skin' must be metres within ±{MAX_DISTANCE_FROM_SKIN}, got {distance!r}")
    offset = entry.get("offset", [0.0, 0.0, 0.0])
    if (not isinstance(offset, list) or len(offset) != 3
            or not all(isinstance(c, (int, float)) and np.isfinite(c) for c in offset)
            or np.linalg.norm(offset) > MAX_DISTANCE_FROM_SKIN):
        raise LayoutError(f"{where}: 'offset' must be 3 finite metres within {MAX_DISTANCE_FROM_SKIN} m, got {offset!r}")
    return LayoutMarker(label, vertex, float(distance), tuple(float(c) for c in offset))


def resolve_layout_path(path_or_name: str | Path) -> Path:
    path = Path(path_or_name).expanduser()
    if path.suffix.lower() == ".json" and path.exists():
        return path
    shipped = ASSET_LAYOUTS / f"{path_or_name}.json"
    if shipped.exists():
        return shipped
    available = ", ".join(sorted(p.stem for p in ASSET_LAYOUTS.glob("*.json")))
    raise LayoutError(f"layout not found: '{path_or_name}' (shipped layouts: {available or 'none'})")


def load_layout(path_or_name: str | Path, body=None) -> Layout:
    """Load a layout by file path or shipped name; with ``body``, check it fits that body."""
    path = resolve_layout_path(path_or_name)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LayoutError(f"{path}: not valid JSON ({exc})") from exc
    layout = Layout.from_dict(data, str(path))
    return layout.check_against(body) if body is not None else layout
