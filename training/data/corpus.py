"""The shared CMU corpus: its manifest, CMU's true capture rates, and which files are one take.

``manifest.csv`` has one row per file (``<clip>__<tag>.npz``); the same CMU take can appear under
several tags, and some files name their take only in a note (AMP's ``cmu_clip_guess``) - both must
land in the same split. CMU's trial index (``../licences/cmu_index_from_IClone-CMU-Mocap.csv``)
gives each trial's true capture rate, used to retime takes a pipeline resampled at the wrong rate.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

from .retarget import Mapping

CMU_INDEX = Path("licences") / "cmu_index_from_IClone-CMU-Mocap.csv"
CLIP_ID = re.compile(r"^(\d+)_(\d+)$")
# CMU subjects captured together in one session (salsa couples: 60 leads, 61 follows, the same
# trial numbers are the same dance): their trials are one performance and must share a split.
CAPTURED_TOGETHER = {"61": "60"}


@dataclass
class CorpusEntry:
    file: str
    clip: str
    subject: str
    tag: str
    description: str
    seconds: float
    also_in: tuple[str, ...] = ()
    same_take_as: tuple[str, ...] = ()  # CMU clip ids a note says this file was made from

    @property
    def stem(self) -> str:
        return Path(self.file).stem


def read_manifest(corpus_dir: str | Path) -> list[CorpusEntry]:
    corpus_dir = Path(corpus_dir)
    path = corpus_dir / "manifest.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a corpus folder (no manifest.csv)")
    entries = []
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            entries.append(CorpusEntry(
                file=row["file"], clip=row["clip"], subject=row["subject"], tag=row["tag"],
                description=row["description"], seconds=float(row["seconds"]),
                also_in=tuple(t for t in row.get("also_in", "").split("|") if t),
            ))
    return entries


def note_clip_ids(note: str) -> tuple[str, ...]:
    """CMU clip ids in a note such as AMP's ``cmu_clip_guess`` (``07_01|08_02``)."""
    return tuple(part for part in re.split(r"[|,; ]+", note) if CLIP_ID.match(part))


def true_capture_rates(corpus_dir: str | Path) -> dict[str, float]:
    """CMU clip id (``88_09``) -> capture rate from CMU's trial index; empty if it is absent."""
    path = Path(corpus_dir).parent / CMU_INDEX
    rates: dict[str, float] = {}
    if not path.exists():
        return rates
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            try:
                rates[f"{int(row['Subject']):02d}_{int(row['Trial #']):02d}"] = float(row["framerate"])
            except (KeyError, ValueError):
                continue
    return rates


def playback_fps(entry: CorpusEntry, fps: float, mapping: Mapping, rates: dict[str, float]) -> float:
    """The rate the clip's frames really advance at: ``fps`` unless the pipeline assumed a capture
    rate the take did not have (then frames are ``true / assumed`` as far apart in time)."""
    true_rate = rates.get(entry.clip)
    if mapping.assumed_capture_fps is None or true_rate is None:
        return fps
    return fps * true_rate / float(mapping.assumed_capture_fps)


@dataclass
class _UnionFind:
    parent: dict[str, str] = field(default_factory=dict)

    def find(self, key: str) -> str:
        self.parent.setdefault(key, key)
        while self.parent[key] != key:
            self.parent[key] = self.parent[self.parent[key]]
            key = self.parent[key]
        return key

    def union(self, a: str, b: str) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def take_groups(entries: list[CorpusEntry]) -> dict[str, str]:
    """file -> group key: files of one CMU take (or of takes captured together) share a key."""
    groups = _UnionFind()
    for entry in entries:
        groups.find(entry.clip)
        for other in entry.same_take_as:
            groups.union(entry.clip, other)
        match = CLIP_ID.match(entry.clip)
        if match and match.group(1) in CAPTURED_TOGETHER:
            partner = f"{CAPTURED_TOGETHER[match.group(1)]}_{match.group(2)}"
            groups.union(entry.clip, partner)
    return {entry.file: groups.find(entry.clip) for entry in entries}
