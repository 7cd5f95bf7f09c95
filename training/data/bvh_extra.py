"""Inputs beyond the shared corpus: a folder of BVH sub-folders, each in its own skeleton
(``../shared/data/bvh-extra``), prepared with the corpus in one run (``prepare --bvh-extra DIR``).

The folder table (``bvh_extra.json``, data rather than code) says per folder which mapping
(``mappings/bvh_extra/*.json`` or a corpus one), the units (``scale``) and up axis, the native frame
rate every file must have, leading frames to drop (a T-pose), the tag its clips get (the prepared
clip's ``source``, the report's per-source minutes), and how its clip ids and takes are named
(``clip_id``/``clip_prefix``, ``take_pattern``, ``same_take_as``: see the table's description).
A folder marked ``skip`` is listed in the report with its reason; a folder with motion files that
the table does not name stops the run (no input is dropped silently).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from .corpus import CLIP_ID, CorpusEntry
from .retarget import Mapping

TABLE = Path(__file__).resolve().parent / "bvh_extra.json"
MOTION_SUFFIXES = (".bvh", ".fbx")
CMU_ID = re.compile(r"(?<!\d)(\d{1,3})_(\d{1,2})(?!\d)")
FPS_TOLERANCE = 0.01  # relative


@dataclass
class FolderSpec:
    folder: str
    tag: str
    skeleton: str = ""
    mapping: str | None = None
    scale: float = 1.0
    up_axis: str = "y"
    fps: float | None = None
    clip_id: str = "prefixed"
    clip_prefix: str = ""
    take_pattern: str | None = None
    same_take_as: dict[str, list[str]] = field(default_factory=dict)
    drop_first_frames: int = 0
    skip: str | None = None
    licence: str = ""

    @classmethod
    def from_dict(cls, folder: str, doc: dict) -> "FolderSpec":
        known = {f for f in cls.__dataclass_fields__ if f != "folder"}
        spec = cls(folder=folder, **{k: v for k, v in doc.items() if k in known})
        if spec.skip is None and spec.mapping is None:
            raise ValueError(f"bvh-extra table: folder '{folder}' needs a 'mapping' or a 'skip' reason")
        if spec.up_axis not in ("y", "z"):
            raise ValueError(f"bvh-extra table: folder '{folder}': up_axis must be 'y' or 'z'")
        return spec

    def load_mapping(self) -> Mapping:
        return Mapping.load(self.mapping)

    def clip_of(self, stem: str) -> str:
        """The clip id of one file: its CMU trial id (``94_01``) or ``<prefix>:<stem>``."""
        if self.clip_id == "cmu":
            match = CMU_ID.search(stem)
            if match:
                candidate = f"{int(match.group(1)):02d}_{int(match.group(2)):02d}"
                if CLIP_ID.match(candidate):
                    return candidate
        return f"{self.clip_prefix or self.tag}:{stem}"

    def same_take(self, stem: str) -> tuple[str, ...]:
        """Other clip ids of the same take: the file's take code (``take_pattern``) and any listed."""
        out = list(self.same_take_as.get(stem, ()))
        if self.take_pattern:
            match = re.match(self.take_pattern, stem)
            if match:
                out.append(f"{self.clip_prefix or self.tag}:{match.group(1)}")
        return tuple(out)


def load_table(path: str | Path = TABLE) -> dict[str, FolderSpec]:
    doc = json.loads(Path(path).read_text())
    return {folder: FolderSpec.from_dict(folder, spec) for folder, spec in doc["folders"].items()}


def motion_folders(root: str | Path) -> list[str]:
    """Folders under ``root`` (relative, '/'-separated) that hold motion files themselves."""
    root = Path(root)
    found = {p.parent.relative_to(root).as_posix() for p in root.rglob("*") if p.suffix.lower() in MOTION_SUFFIXES}
    return sorted(found)


def uncovered_folders(root: str | Path, table: dict[str, FolderSpec]) -> list[str]:
    return [f for f in motion_folders(root) if f not in table]


def read_clip_motion(path: Path, spec: FolderSpec, fps: float, max_frames: int | None = None):
    """The folder's BVH read, checked, trimmed and resampled to ``fps`` (a SourceMotion)."""
    from .bvh import read_bvh
    from .skeleton import resample_motion

    motion = read_bvh(path, scale=spec.scale, up_axis=spec.up_axis)
    if spec.fps is not None and abs(motion.fps - spec.fps) > FPS_TOLERANCE * spec.fps:
        raise ValueError(f"{path.name}: {motion.fps:.3f} fps, the table says {spec.fps:g} for {spec.folder}")
    if spec.drop_first_frames:
        motion = motion.frames(slice(spec.drop_first_frames, None))
    if max_frames is not None:
        motion = motion.frames(slice(0, max_frames))
    return resample_motion(motion, fps)


def make_entry(path: Path, root: Path, spec: FolderSpec, seconds: float) -> CorpusEntry:
    rel = path.relative_to(root).as_posix()
    return CorpusEntry(file=f"{path.stem}__{spec.tag}.npz", clip=spec.clip_of(path.stem), subject="?",
                       tag=spec.tag, description=f"bvh-extra/{rel} ({spec.skeleton}; mapping {spec.mapping})",
                       seconds=seconds, same_take_as=spec.same_take(path.stem))


def _bvh_extra_clip(path: Path, root: Path, spec: FolderSpec, mapping: Mapping, body, fps):
    from .retarget import retarget

    motion = read_clip_motion(path, spec, fps)
    entry = make_entry(path, root, spec, motion.num_frames / motion.fps)
    return retarget(motion, mapping, body), entry


def extra_clips(root: str | Path, table_path: str | Path = TABLE):
    """(ExtraClip list, skipped list of {file, tag, error}) for every motion file under ``root``.

    Raises ``ValueError`` when a folder with motion files is not in the table, or a mapping the
    table names cannot be loaded (the run would otherwise drop or misread a whole folder)."""
    from .prepare import ExtraClip

    root = Path(root)
    table = load_table(table_path)
    missing = uncovered_folders(root, table)
    if missing:
        raise ValueError(f"{root}: folders not in the bvh-extra table {table_path}: {missing}")
    clips, skipped = [], []
    for folder in motion_folders(root):
        spec = table[folder]
        files = sorted(p for p in (root / folder).iterdir() if p.suffix.lower() in MOTION_SUFFIXES)
        if spec.skip:
            skipped += [{"file": f"bvh-extra/{p.relative_to(root).as_posix()}", "tag": spec.tag,
                         "error": f"skipped: {spec.skip}"} for p in files]
            continue
        mapping = spec.load_mapping()
        for p in files:
            if p.suffix.lower() != ".bvh":
                skipped.append({"file": f"bvh-extra/{p.relative_to(root).as_posix()}", "tag": spec.tag,
                                "error": "skipped: not a BVH file"})
                continue
            clips.append(ExtraClip(f"bvh-extra/{p.relative_to(root).as_posix()}", spec.tag,
                                   partial(_bvh_extra_clip, p, root, spec, mapping),
                                   origin=f"bvh-extra/{folder}"))
    return clips, skipped
