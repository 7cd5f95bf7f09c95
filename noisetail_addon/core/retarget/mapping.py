"""Which bone of the user's rig plays each of the 24 SMPL joints (a ``BoneMapping``).

Presets are JSON data in ``assets/retarget/`` (one file per rig family: ``bones`` maps SMPL joint
-> bone name; optional ``settings`` are custom properties the bake sets on the rig, e.g. Rigify's
IK/FK switches; ``deform`` names the bones that deform the mesh, when they are not the keyed
ones). ``auto_mapping`` picks the preset that fits a rig's bone names best, and otherwise finds the
bones from their names (``assets/retarget/names.json``: words per joint) and the hierarchy (the
spine joints are spread over the bones between the pelvis and the neck).

A mapping may leave joints out (a rig without collars or toes); the joints in
``REQUIRED_JOINTS`` (and one of each ``REQUIRED_ANY`` group) it must have, otherwise the motion
would not mean the same on the rig. ``MappingError`` names what is missing.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..body import SMPL_JOINT_NAMES, SMPL_PARENTS

PRESETS_DIR = Path(__file__).resolve().parents[2] / "assets" / "retarget"
NAMES_FILE = PRESETS_DIR / "names.json"
PRESET_FORMAT = "noisetail-retarget-preset-1"
# Without these the rig cannot stand, walk or reach as the solve does.
REQUIRED_JOINTS = (
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
# ... and at least one joint of each group (rigs have one to five spine bones, a neck or not).
REQUIRED_ANY = (("spine1", "spine2", "spine3"), ("neck", "head"))
SPINE_JOINTS = ("spine1", "spine2", "spine3")
# A preset is chosen automatically when at least this share of its bones exist in the rig.
PRESET_MIN_SHARE = 0.9


class MappingError(ValueError):
    """A rig cannot be mapped (joints missing) or a preset file is malformed."""


@dataclass
class BoneMapping:
    """SMPL joint name -> bone name (joints left out are unmapped)."""

    bones: dict[str, str]
    name: str = "custom"
    description: str = ""
    settings: list[dict] = field(default_factory=list)   # [{"bone", "property", "value"}]
    deform: dict[str, str] = field(default_factory=dict)  # SMPL joint -> bone that deforms there

    # ------------------------------------------------------------------ checks
    def missing(self) -> list[str]:
        """Required joints (or groups, as 'spine1|spine2|spine3') this mapping lacks."""
        out = [j for j in REQUIRED_JOINTS if not self.bones.get(j)]
        out += ["|".join(group) for group in REQUIRED_ANY if not any(self.bones.get(j) for j in group)]
        return out

    def absent_bones(self, bone_names) -> list[str]:
        """'joint -> bone' for mapped bones the rig does not have."""
        present = set(bone_names)
        return [f"{j} -> {b}" for j, b in self.bones.items() if b and b not in present]

    def validate(self, bone_names, rig_name: str = "the rig") -> None:
        """Raise ``MappingError`` naming every missing joint and absent bone; no change anywhere."""
        problems = []
        missing = self.missing()
        if missing:
            problems.append(f"no bone for SMPL joint(s) {', '.join(missing)}")
        absent = self.absent_bones(bone_names)
        if absent:
            problems.append(f"bones not in {rig_name}: {', '.join(absent)}")
        used = [b for b in self.bones.values() if b]
        twice = sorted({b for b in used if used.count(b) > 1})
        if twice:
            problems.append(f"bone(s) mapped to two joints: {', '.join(twice)}")
        if problems:
            raise MappingError(f"mapping '{self.name}' cannot drive {rig_name}: " + "; ".join(problems))

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        doc = {"format": PRESET_FORMAT, "name": self.name, "description": self.description,
               "bones": {j: self.bones[j] for j in SMPL_JOINT_NAMES if self.bones.get(j)}}
        if self.settings:
            doc["settings"] = self.settings
        if self.deform:
            doc["deform"] = self.deform
        return doc

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<preset>") -> "BoneMapping":
        if not isinstance(doc, dict) or not isinstance(doc.get("bones"), dict):
            raise MappingError(f"{source}: a retarget preset needs a 'bones' object (SMPL joint -> bone)")
        if doc.get("format", PRESET_FORMAT) != PRESET_FORMAT:
            raise MappingError(f"{source}: field 'format' is {doc['format']!r}, expected {PRESET_FORMAT!r}")
        unknown = [j for j in list(doc["bones"]) + list(doc.get("deform", {})) if j not in SMPL_JOINT_NAMES]
        if unknown:
            raise MappingError(f"{source}: field 'bones' has unknown SMPL joint name(s) {unknown}")
        for k, item in enumerate(doc.get("settings", [])):
            if not {"bone", "property", "value"} <= set(item):
                raise MappingError(f"{source}: settings[{k}] needs 'bone', 'property' and 'value'")
        return cls(bones={j: str(b) for j, b in doc["bones"].items() if b},
                   name=str(doc.get("name", Path(source).stem)), description=str(doc.get("description", "")),
                   settings=list(doc.get("settings", [])), deform=dict(doc.get("deform", {})))

    @classmethod
    def load(cls, name_or_path: str | Path) -> "BoneMapping":
        """A shipped preset by name (``rigify``) or a JSON file."""
        path = Path(name_or_path)
        if not path.suffix:
            path = PRESETS_DIR / f"{name_or_path}.json"
            if not path.exists():
                raise MappingError(f"no retarget preset '{name_or_path}' (shipped: {', '.join(list_presets())})")
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise MappingError(f"{path}: cannot read the preset ({exc})") from exc
        return cls.from_dict(doc, str(path))


def list_presets() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.json") if p != NAMES_FILE)


# ---------------------------------------------------------------------------- automatic
def _namespace_free(name: str) -> str:
    """'mixamorig1:Hips' -> 'Hips' (FBX exporters prefix a namespace that varies per character)."""
    return name.rsplit(":", 1)[-1]


def _fit_preset(preset: BoneMapping, bone_names) -> BoneMapping | None:
    """The preset with its bone names matched to the rig's (namespace-insensitive), or None."""
    by_plain = {}
    for bone in bone_names:
        by_plain.setdefault(_namespace_free(bone), bone)
    exact = set(bone_names)
    bones = {}
    for joint, bone in preset.bones.items():
        found = bone if bone in exact else by_plain.get(_namespace_free(bone))
        if found is not None:
            bones[joint] = found
    if len(bones) < PRESET_MIN_SHARE * len(preset.bones):
        return None
    fitted = BoneMapping(bones=bones, name=preset.name, description=preset.description,
                         settings=[s for s in preset.settings if s["bone"] in exact],
                         deform={j: b for j, b in preset.deform.items() if b in exact})
    return fitted if not fitted.missing() else None


_SIDE_PATTERNS = {
    "left": re.compile(r"(^|[^a-z])(left|l)([^a-z]|$)|^left|left$"),
    "right": re.compile(r"(^|[^a-z])(right|r)([^a-z]|$)|^right|right$"),
}


def _side_and_words(name: str) -> tuple[str | None, str]:
    """('left' | 'right' | None, the name without side marks, prefixes and separators)."""
    plain = _namespace_free(name).lower()
    plain = re.sub(r"^(def|org|mch|drv|bip\d*|b)[-_. ]", "", plain)
    side = None
    for candidate, pattern in _SIDE_PATTERNS.items():
        if pattern.search(plain):
            side = candidate
            plain = pattern.sub(" ", plain, count=1)
            break
    return side, re.sub(r"[^a-z0-9]", "", plain)


def _by_names(bone_names, parents: dict[str, str | None], names_doc: dict) -> dict[str, str]:
    """Joint -> bone from the word lists of ``names.json``, sides from L/R marks, the spine spread
    over the chain from the pelvis to the neck."""
    parsed = {bone: _side_and_words(bone) for bone in bone_names}
    bones: dict[str, str] = {}
    for joint, words in names_doc["joints"].items():
        side = "left" if joint.startswith("left_") else "right" if joint.startswith("right_") else None
        for word in words:  # in order of preference
            hits = [b for b, (s, w) in parsed.items() if w == word and s == side and b not in bones.values()]
            if hits:
                bones[joint] = min(hits, key=lambda b: _depth(b, parents))  # the outermost of equals
                break
    pelvis, top = bones.get("pelvis"), bones.get("neck") or bones.get("head")
    if pelvis and top:
        chain = []
        bone = parents.get(top)
        while bone is not None and bone != pelvis:
            chain.append(bone)
            bone = parents.get(bone)
        if bone == pelvis and chain:
            chain.reverse()  # pelvis side first
            for joint in SPINE_JOINTS:
                bones.pop(joint, None)
            # Spread spine1..3 over the chain: its first, middle and last bone when it has three or more.
            picks = [chain[0], chain[len(chain) // 2], chain[-1]] if len(chain) >= 3 else chain
            for joint, bone in zip(SPINE_JOINTS if len(picks) == 3 else SPINE_JOINTS[::2][: len(picks)], picks):
                bones[joint] = bone
    return bones


def _depth(bone: str, parents: dict[str, str | None]) -> int:
    depth = 0
    while parents.get(bone) is not None:
        bone = parents[bone]
        depth += 1
    return depth


def auto_mapping(bone_names, parents: dict[str, str | None], rig_name: str = "the rig",
                 presets=None) -> BoneMapping:
    """The best shipped preset for a rig, else a mapping found from names and hierarchy.

    bone_names: the rig's bones; parents: bone -> parent bone (None for roots).
    Raises ``MappingError`` naming the joints no bone could be found for."""
    bone_names = list(bone_names)
    candidates = []
    for preset_name in (presets if presets is not None else list_presets()):
        fitted = _fit_preset(BoneMapping.load(preset_name), bone_names)
        if fitted is not None:
            candidates.append(fitted)
    if candidates:
        return max(candidates, key=lambda m: len(m.bones))
    names_doc = json.loads(NAMES_FILE.read_text())
    mapping = BoneMapping(bones=_by_names(bone_names, parents, names_doc), name="auto",
                          description=f"found from the bone names of {rig_name}")
    missing = mapping.missing()
    if missing:
        raise MappingError(f"{rig_name}: no preset fits and no bone could be found by name for SMPL "
                           f"joint(s) {', '.join(missing)}; map them by hand in the NoiseTail panel")
    return mapping


def smpl_ancestor(joint: str, mapped) -> str | None:
    """The nearest SMPL ancestor of ``joint`` that is in ``mapped`` (None at the root)."""
    parent = SMPL_PARENTS[SMPL_JOINT_NAMES.index(joint)]
    while parent >= 0 and SMPL_JOINT_NAMES[parent] not in mapped:
        parent = SMPL_PARENTS[parent]
    return SMPL_JOINT_NAMES[parent] if parent >= 0 else None
