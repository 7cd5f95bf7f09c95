"""A session of takes: find them (folders, globs, ``session.json``), group them by subject and
choose each subject's calibration take.

A take's subject is, in this order:
1. its entry in a ``session.json`` (``subject_source`` "session");
2. the C3D subject prefix of its marker labels (``Male:LFHD`` -> ``Male``; "label prefix");
3. the sub-folder it sits in below a folder given on the command line (a folder per subject:
   ``shoot/alice/walk.c3d`` -> ``alice``; "folder");
4. ``--subject NAME`` when given ("command line");
5. else the take itself: nothing says who wore the markers, so it is calibrated on itself ("take").

A subject is calibrated on its session file's ``calibration`` take, else its range-of-motion take
(a name such as ``alice_ROM.c3d`` or ``rom_01``), else its first take (by name).
"""

from __future__ import annotations

import glob
import hashlib
import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ..io import READERS

SESSION_FORMAT = "noisetail-session-1"
TAKE_SUFFIXES = tuple(sorted(READERS))  # the readers core has: .c3d .csv .npz .trc
# A range-of-motion / calibration take by its name: a word rom, range(-of-motion), cal, calib(ration).
ROM_NAME = re.compile(r"(^|[^a-z])(rom|range[\W_]*of[\W_]*motion|range|cal|calib|calibration)([^a-z]|$)", re.I)
# A C3D label prefix names the take's subject when at least this share of its labels carry it.
PREFIX_MAJORITY = 0.5
CHECKSUM_BLOCK = 1 << 20  # bytes read at a time while hashing a take


class SessionError(ValueError):
    """A bad session file or take argument; the message names the file and field."""


@dataclass
class SessionTake:
    """One take of the batch: where it is, whose it is, which frames to solve."""

    path: Path
    subject: str
    subject_source: str  # session | label prefix | folder | command line | take
    frames: str | None = None  # 'a:b' or None for the whole take
    take_id: str = ""  # unique in the batch: SUBJECT/STEM, its outputs' folder and name
    checksum: str = ""  # sha256 of the file
    calibration_candidate: bool = False  # the session file or its name marks it as the subject's calibration take


@dataclass
class Subject:
    name: str
    takes: list[SessionTake] = field(default_factory=list)
    layout: str | None = None  # a starting layout from the session file (default: the batch's)

    def calibration_order(self) -> list[SessionTake]:
        """The takes to try calibrating on, best first (marked, then by name); the rest follow."""
        return sorted(self.takes, key=lambda t: (not t.calibration_candidate, t.take_id))


def file_checksum(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        while block := handle.read(CHECKSUM_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def safe_name(text: str) -> str:
    """A file-system-safe name (subjects and takes become folders and file names in OUT)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", text.strip()).strip("._")
    return cleaned or "unnamed"


def label_prefix(path: Path) -> str | None:
    """The C3D subject prefix of most of ``path``'s labels ('Male' for 'Male:LFHD'), else None.
    Other formats carry no subject. A file that cannot be read has none (its solve reports why)."""
    if path.suffix.lower() != ".c3d":
        return None
    import warnings

    from ..io import read_take

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the solve reports the reader's warnings
            take = read_take(path)
    except (ValueError, OSError):
        return None
    prefixes = Counter(label.split(":", 1)[0].strip() for label in take.raw_labels or [] if ":" in label)
    if not prefixes:
        return None
    prefix, count = prefixes.most_common(1)[0]
    return prefix if prefix and count >= PREFIX_MAJORITY * len(take.raw_labels) else None


def _takes_in_folder(folder: Path, exclude: Path | None) -> list[Path]:
    found = []
    for path in sorted(folder.rglob("*")):
        if not path.is_file() or path.suffix.lower() not in TAKE_SUFFIXES or path.name.startswith("."):
            continue
        if exclude is not None and exclude in path.resolve().parents:
            continue  # OUT inside the shoot folder: its .npz results are not takes
        found.append(path)
    return found


def _session_entries(session_path: Path) -> tuple[list[SessionTake], dict[str, str]]:
    """Takes of a session file (format in docs/batch.md) and the subjects' starting layouts."""
    where = str(session_path)
    try:
        data = json.loads(session_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SessionError(f"{where}: not a readable session file ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("subjects"), dict) or not data["subjects"]:
        raise SessionError(f"{where}: field 'subjects' must be an object of subject name -> {{takes: [...]}}")
    if data.get("format", SESSION_FORMAT) != SESSION_FORMAT:
        raise SessionError(f"{where}: field 'format' is {data['format']!r}, expected {SESSION_FORMAT!r}")
    root = (session_path.parent / data.get("root", ".")).resolve()
    default_frames = data.get("frames")
    takes, layouts = [], {}
    for subject, entry in data["subjects"].items():
        field_name = f"subjects.{subject}"
        if not isinstance(entry, dict) or not isinstance(entry.get("takes"), list) or not entry["takes"]:
            raise SessionError(f"{where}: field '{field_name}.takes' must be a non-empty list of paths or globs")
        if entry.get("layout"):  # a file beside the session, else a shipped layout's name
            candidate = root / str(entry["layout"])
            layouts[subject] = str(candidate) if candidate.is_file() else str(entry["layout"])
        calibration = entry.get("calibration")
        calibration_paths = set()
        if calibration:
            matches = sorted(glob.glob(str(root / calibration)))
            if not matches:
                raise SessionError(f"{where}: field '{field_name}.calibration': no take at {root / calibration}")
            calibration_paths = {Path(m).resolve() for m in matches}
        for index, item in enumerate(entry["takes"]):
            spec = {"path": item} if isinstance(item, str) else item
            if not isinstance(spec, dict) or not isinstance(spec.get("path"), str):
                raise SessionError(f"{where}: field '{field_name}.takes[{index}]' must be a path or "
                                   "{\"path\": ..., \"frames\": \"a:b\"}")
            matches = sorted(glob.glob(str(root / spec["path"]), recursive=True))
            if not matches:
                raise SessionError(f"{where}: field '{field_name}.takes[{index}]': no take at {root / spec['path']}")
            for match in matches:
                path = Path(match)
                takes.append(SessionTake(path, str(subject), "session", spec.get("frames", default_frames),
                                         calibration_candidate=path.resolve() in calibration_paths))
    return takes, layouts


def discover(arguments: list[str], *, out: Path | None = None, subject: str | None = None,
             frames: str | None = None) -> tuple[list[Subject], list[str]]:
    """The batch's subjects and their takes from the command line's TAKES (folders, globs, files,
    session files). Returns (subjects, notes). A take named twice is kept once (first wins)."""
    exclude = out.resolve() if out is not None else None
    takes: list[SessionTake] = []
    layouts: dict[str, str] = {}
    notes: list[str] = []
    for argument in arguments:
        path = Path(argument)
        if path.suffix.lower() == ".json" and path.is_file():
            found, session_layouts = _session_entries(path)
            takes += found
            layouts.update(session_layouts)
        elif path.is_dir():
            for take_path in _takes_in_folder(path, exclude):
                relative = take_path.relative_to(path)
                folder = relative.parts[0] if len(relative.parts) > 1 else None
                takes.append(SessionTake(take_path, folder or "", "folder" if folder else ""))
        else:
            matches = sorted(glob.glob(argument, recursive=True)) if glob.has_magic(argument) else (
                [argument] if path.is_file() else [])
            if not matches:
                raise SessionError(f"{argument}: no such take, folder, glob match or session file")
            takes += [SessionTake(Path(m), "", "") for m in matches if Path(m).is_file()]
    if not takes:
        raise SessionError(f"no takes ({', '.join(TAKE_SUFFIXES)}) in {' '.join(arguments)}")
    unique, seen = [], set()
    for take in takes:
        key = take.path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(take)
    for take in unique:
        if take.subject_source != "session":
            prefix = label_prefix(take.path)
            if prefix:
                take.subject, take.subject_source = prefix, "label prefix"
            elif not take.subject and subject:
                take.subject, take.subject_source = subject, "command line"
            elif not take.subject:
                take.subject, take.subject_source = take.path.stem, "take"
        take.frames = take.frames if take.frames is not None else frames
        take.calibration_candidate = take.calibration_candidate or bool(ROM_NAME.search(take.path.stem))
        take.checksum = file_checksum(take.path)
    _assign_ids(unique)
    subjects: dict[str, Subject] = {}
    for take in unique:
        subjects.setdefault(take.subject, Subject(take.subject, layout=layouts.get(take.subject))).takes.append(take)
    lone = [s.name for s in subjects.values() if s.takes[0].subject_source == "take"]
    if lone:
        notes.append(f"{len(lone)} take(s) with no subject known (no session entry, label prefix or subject "
                     "folder; see --subject): each is calibrated on itself")
    return sorted(subjects.values(), key=lambda s: s.name), notes


def _assign_ids(takes: list[SessionTake]) -> None:
    """SUBJECT/STEM, made unique with the file type and then a counter (walk.c3d and walk.trc)."""
    used = set()
    for take in sorted(takes, key=lambda t: str(t.path)):
        base = f"{safe_name(take.subject)}/{safe_name(take.path.stem)}"
        candidate = base
        if candidate in used:
            candidate = f"{base}_{take.path.suffix.lstrip('.').lower()}"
        counter = 2
        while candidate in used:
            candidate = f"{base}_{counter}"
            counter += 1
        used.add(candidate)
        take.take_id = candidate
