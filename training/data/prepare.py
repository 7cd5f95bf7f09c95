"""Prepare a training corpus: retarget every clip, check it, write it, split it, report it.

Output folder::

    <clip>__<tag>.npz     one passed clip (layout below); a clip that fails a check is not written
                          (so that a reader globbing the folder never sees it) - the report says why
    splits.json           train / val / test lists of files, by take (``splits.py``)
    report.json / .md     per-clip measures, pass or the reasons for exclusion, totals per tag; the
                          inputs that could not be prepared at all (unreadable, or a skeleton that
                          lacks joints its mapping names) under ``failures`` with the reason: each
                          such clip is reported and the run goes on
    contact_sheet*.png    previews (``contact_sheet.py``)

Prepared clip (``np.load`` without pickles): ``poses`` (F, 24, 3) float32 axis-angle local
rotations in SMPL order, ``trans`` (F, 3) float32 (pelvis = rest pelvis + trans), ``betas`` (16,)
zeros (retargeted onto the mean body), ``fps``, ``source`` (tag), ``clip_id``, ``description``,
``missing_joints`` (joints left at rest), ``source_file``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from noisetail_addon.core.body import BodyModel, load_body
from noisetail_addon.core.preview import write_png

from .checks import check_clip
from .contact_sheet import ClipView, render_sheet
from .corpus import CorpusEntry, note_clip_ids, playback_fps, read_manifest, take_groups, true_capture_rates
from .retarget import ROLL_REFERENCE, Mapping, Retargeted, retarget
from .skeleton import load_corpus_clip, resample_motion
from .splits import DEFAULT_SEED, make_splits

DEFAULT_FPS = 30.0
OVERVIEW_CLIPS_PER_TAG = 2
SHEET_COLUMNS = 3
OVERVIEW_PANEL = 160
TAG_SHEET_PANEL = 80


@dataclass
class ClipRecord:
    """One input clip after preparation (what the report and the splits are made from)."""

    entry: CorpusEntry
    out_file: str
    passed: bool
    reasons: list[str]
    measures: dict
    retarget_info: dict = field(default_factory=dict)
    view: ClipView | None = None
    origin: str = "cmu"  # where the input came from: the corpus, or an extra input's folder


@dataclass
class ExtraClip:
    """An input other than the corpus (an AMASS file, a BVH of a user's library): ``make(body, fps)
    -> (Retargeted, CorpusEntry)``; ``source`` and ``tag`` name it in the report when it fails;
    ``origin`` groups it in the report's minutes per source (``bvh-extra/accad_female1``)."""

    source: str
    tag: str
    make: Callable
    origin: str = "extra"

    def __call__(self, body: BodyModel, fps: float):
        return self.make(body, fps)


def failure_reason(exc: Exception) -> str:
    """One line for the report: the message (a KeyError's without its quotes); the exception type
    too when it is not one of the expected kinds (a bad file, a mapping that does not fit)."""
    message = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    if isinstance(exc, (KeyError, ValueError, OSError)):
        return message
    return f"{type(exc).__name__}: {message}"


def _note_failure(failures: list[dict], source: str, tag: str, exc: Exception) -> None:
    """Record one clip that could not be prepared (and say so now: the run goes on)."""
    reason = failure_reason(exc)
    failures.append({"file": source, "tag": tag, "error": reason})
    print(f"prepare: excluded {source}: {reason}", file=sys.stderr, flush=True)


def _progress(iterable=None, total=None, desc=""):
    """tqdm when available (the training extra installs it), else the plain iterable."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a training dependency
        return iterable if iterable is not None else None
    return tqdm(iterable, total=total, desc=desc, unit="clip")


def write_prepared(path: Path, result: Retargeted, entry: CorpusEntry, num_betas: int) -> None:
    np.savez_compressed(
        path, poses=result.poses.astype(np.float32), trans=result.trans.astype(np.float32),
        betas=np.zeros(num_betas, dtype=np.float32), fps=np.float32(result.fps), source=np.array(entry.tag),
        clip_id=np.array(entry.clip), description=np.array(entry.description),
        missing_joints=np.array(result.missing_joints, dtype=str), source_file=np.array(entry.file),
    )


def load_prepared(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def finish_clip(result: Retargeted, entry: CorpusEntry, body: BodyModel, out_dir: Path,
                exclude_inverted: bool, extra: dict | None = None, origin: str = "cmu") -> ClipRecord:
    """Check one retargeted clip, write it if it passed, and describe it."""
    source_hips = None
    if result.source_joints is not None and "left_hip" in result.source_names:
        names = list(result.source_names)
        source_hips = 0.5 * (result.source_joints[:, names.index("left_hip")] + result.source_joints[:, names.index("right_hip")])
    check = check_clip(body, result.poses, result.trans, result.fps, source_hips=source_hips,
                       source_floor_gap=result.source_floor_gap, exclude_inverted=exclude_inverted)
    out_file = f"{entry.stem}.npz"
    if check.passed:
        write_prepared(out_dir / out_file, result, entry, body.num_betas)
    info = {"floor_offset_m": round(result.floor_offset, 4), "toe_lifted_frames": result.toe_lifted_frames,
            "missing_joints": result.missing_joints}
    if result.calibration is not None:
        info["leg_scale"] = round(result.calibration.leg_scale, 4)
        # Bones whose roll did not come from their own anatomical reference (a limb held still, a
        # leaf without direction): worth a look in the contact sheet when a clip seems twisted.
        info["roll_fallbacks"] = {joint: how for joint, how in result.calibration.roll_source.items()
                                  if how != ROLL_REFERENCE.get(joint, how)}
    info.update(extra or {})
    view = ClipView(f"{entry.stem}{'' if check.passed else ' X'}", result.poses.astype(np.float32),
                    result.trans.astype(np.float32),
                    None if result.source_joints is None else result.source_joints.astype(np.float32),
                    result.source_names)
    return ClipRecord(entry, out_file, check.passed, check.reasons, check.measures, info, view, origin)


def select_round_robin(entries: list[CorpusEntry], limit: int | None) -> list[CorpusEntry]:
    """The first ``limit`` entries taking one tag at a time, so a short run covers every tag."""
    if limit is None or limit >= len(entries):
        return entries
    by_tag: dict[str, list[CorpusEntry]] = {}
    for e in entries:
        by_tag.setdefault(e.tag, []).append(e)
    chosen: list[CorpusEntry] = []
    depth = 0
    while len(chosen) < limit:
        for tag in sorted(by_tag):
            if depth < len(by_tag[tag]) and len(chosen) < limit:
                chosen.append(by_tag[tag][depth])
        depth += 1
    return chosen


def prepare_corpus_clip(entry: CorpusEntry, corpus_dir: Path, body: BodyModel, fps: float,
                        rates: dict[str, float], mappings: dict[str, Mapping]) -> tuple[Retargeted, dict]:
    motion = load_corpus_clip(corpus_dir / entry.file)
    mapping = mappings.setdefault(entry.tag, Mapping.load(entry.tag))
    entry.same_take_as = note_clip_ids(motion.meta.get("cmu_clip_guess", ""))
    playback = playback_fps(entry, motion.fps, mapping, rates)
    # A retimed clip's frames are 1/playback s apart, not 1/motion.fps: say so in the report.
    extra = {"retimed_from_fps": playback} if playback != motion.fps else {}
    motion = resample_motion(motion, fps, playback_fps=playback)
    return retarget(motion, mapping, body), extra


def prepare(out_dir: str | Path, corpus_dir: str | Path | None = None, fps: float = DEFAULT_FPS,
            limit: int | None = None, exclude_inverted: bool = False, seed: int = DEFAULT_SEED,
            extra_clips=(), sheets: bool = True, body: BodyModel | None = None, skipped=()) -> dict:
    """Run the whole preparation; returns the report dict (also written to ``report.json``).

    ``extra_clips``: callables ``(body, fps) -> (Retargeted, CorpusEntry)`` for inputs other than
    the corpus (AMASS files, a user's BVH library; ``ExtraClip`` names one in the report); they go
    through the same checks and splits. The corpus's takes are dealt to the splits first, exactly as
    in a corpus-only run, so adding extra inputs never moves a corpus clip to another split; the
    extra inputs' own takes are dealt after them, per origin (each source gets its ~80/10/10).
    ``skipped``: inputs not prepared on purpose (``{file, tag, error}``), listed with the failures.

    A clip that cannot be read or retargeted (a malformed file, a skeleton without a joint its
    mapping names, any other error of that one clip) is listed in the report's ``failures`` with the
    reason, and the run goes on with the next clip."""
    start = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    body = body or load_body()
    records: list[ClipRecord] = []
    failures: list[dict] = [dict(s) for s in skipped]
    for s in failures:
        print(f"prepare: not prepared {s['file']}: {s['error']}", file=sys.stderr, flush=True)
    if corpus_dir is not None:
        corpus_dir = Path(corpus_dir)
        entries = select_round_robin(read_manifest(corpus_dir), limit)
        rates = true_capture_rates(corpus_dir)
        mappings: dict[str, Mapping] = {}
        for entry in _progress(entries, total=len(entries), desc="retarget"):
            try:
                result, extra = prepare_corpus_clip(entry, corpus_dir, body, fps, rates, mappings)
                records.append(finish_clip(result, entry, body, out_dir, exclude_inverted, extra))
            except Exception as exc:  # noqa: BLE001 - one clip's failure must not end the run
                _note_failure(failures, entry.file, entry.tag, exc)
    for make in extra_clips:
        try:
            result, entry = make(body, fps)
            records.append(finish_clip(result, entry, body, out_dir, exclude_inverted,
                                       origin=str(getattr(make, "origin", "extra"))))
        except Exception as exc:  # noqa: BLE001 - one clip's failure must not end the run
            _note_failure(failures, str(getattr(make, "source", make)), str(getattr(make, "tag", "?")), exc)

    passed = [r for r in records if r.passed]
    groups = take_groups([r.entry for r in passed])
    file_groups = {r.out_file: groups[r.entry.file] for r in passed}
    later = {r.out_file: r.origin for r in passed if r.origin != "cmu"}
    splits = make_splits(file_groups, {r.out_file: r.entry.clip for r in passed}, seed=seed, later=later)
    (out_dir / "splits.json").write_text(json.dumps({"seed": seed, "by": "take (CMU clip id and aliases)",
                                                     **splits, "groups": file_groups}, indent=1))
    sheet_files = render_contact_sheets(body, records, out_dir) if sheets and records else []
    report = build_report(records, failures, splits, sheet_files, fps, exclude_inverted, time.time() - start)
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    (out_dir / "report.md").write_text(report_markdown(report))
    return report


def render_contact_sheets(body: BodyModel, records: list[ClipRecord], out_dir: Path) -> list[str]:
    """``contact_sheet.png`` (a few clips of every tag) and ``contact_sheet_<tag>.png`` (all)."""
    by_tag: dict[str, list[ClipRecord]] = {}
    for r in records:
        by_tag.setdefault(r.entry.tag, []).append(r)
    overview = []
    for tag in sorted(by_tag):
        ok = [r for r in by_tag[tag] if r.passed]
        overview += (ok or by_tag[tag])[:OVERVIEW_CLIPS_PER_TAG]
    jobs = [("contact_sheet.png", overview, OVERVIEW_PANEL)]
    jobs += [(f"contact_sheet_{tag}.png", clips, TAG_SHEET_PANEL) for tag, clips in sorted(by_tag.items())]
    bar = _progress(total=sum(len(c) for _, c, _ in jobs), desc="contact sheets")
    written = []
    for name, clips, size in jobs:
        image = render_sheet(body, [r.view for r in clips], panel_size=size, columns=SHEET_COLUMNS,
                             progress=None if bar is None else (lambda: bar.update(1)))
        write_png(out_dir / name, image)
        written.append(name)
    if bar is not None:
        bar.close()
    return written


def build_report(records: list[ClipRecord], failures: list[dict], splits: dict, sheets: list[str],
                 fps: float, exclude_inverted: bool, seconds: float) -> dict:
    tags: dict[str, dict] = {}
    for r in records:
        t = tags.setdefault(r.entry.tag, {"files": 0, "passed": 0, "excluded": 0, "usable_minutes": 0.0,
                                          "excluded_minutes": 0.0, "missing_joints": r.retarget_info["missing_joints"]})
        t["files"] += 1
        minutes = r.measures.get("seconds", 0.0) / 60
        if r.passed:
            t["passed"] += 1
            t["usable_minutes"] = round(t["usable_minutes"] + minutes, 3)
        else:
            t["excluded"] += 1
            t["excluded_minutes"] = round(t["excluded_minutes"] + minutes, 3)
    sources: dict[str, dict] = {}
    for r in records:
        s = sources.setdefault(r.origin, {"files": 0, "passed": 0, "usable_minutes": 0.0, "excluded_minutes": 0.0})
        s["files"] += 1
        s["passed"] += int(r.passed)
        key = "usable_minutes" if r.passed else "excluded_minutes"
        s[key] = round(s[key] + r.measures.get("seconds", 0.0) / 60, 3)
    clips = [{"file": r.out_file if r.passed else None, "source_file": r.entry.file, "tag": r.entry.tag,
              "origin": r.origin, "clip_id": r.entry.clip,
              "description": r.entry.description, "passed": r.passed, "reasons": r.reasons,
              **r.measures, **{k: v for k, v in r.retarget_info.items() if k != "missing_joints"}}
             for r in records]
    return {
        "settings": {"fps": fps, "exclude_inverted": exclude_inverted},
        "run_seconds": round(seconds, 1),
        "totals": {"files": len(records), "passed": sum(r.passed for r in records),
                   "excluded": sum(not r.passed for r in records), "failed_to_read": len(failures),
                   "usable_minutes": round(sum(t["usable_minutes"] for t in tags.values()), 2)},
        "tags": tags,
        "sources": sources,
        "splits": {k: len(v) for k, v in splits.items()},
        "contact_sheets": sheets,
        "failures": failures,
        "clips": clips,
    }


def report_markdown(report: dict) -> str:
    lines = ["# Prepared corpus report", ""]
    tot = report["totals"]
    lines += [f"{tot['files']} clips: {tot['passed']} passed, {tot['excluded']} excluded, "
              f"{tot['failed_to_read']} not prepared; {tot['usable_minutes']:.1f} usable minutes at "
              f"{report['settings']['fps']:g} fps. Run time {report['run_seconds'] / 60:.1f} min.", ""]
    lines += ["| tag | files | passed | excluded | usable min | excluded min | joints at rest |",
              "|---|---|---|---|---|---|---|"]
    for tag, t in sorted(report["tags"].items()):
        lines.append(f"| {tag} | {t['files']} | {t['passed']} | {t['excluded']} | {t['usable_minutes']:.2f} | "
                     f"{t['excluded_minutes']:.2f} | {', '.join(t['missing_joints'])} |")
    if len(report.get("sources", {})) > 1:
        lines += ["", "| source | files | passed | usable min | excluded min |", "|---|---|---|---|---|"]
        for name, s in sorted(report["sources"].items()):
            lines.append(f"| {name} | {s['files']} | {s['passed']} | {s['usable_minutes']:.2f} | {s['excluded_minutes']:.2f} |")
    lines += ["", f"Splits (files): " + ", ".join(f"{k} {v}" for k, v in report["splits"].items()), ""]
    excluded = [c for c in report["clips"] if not c["passed"]]
    if excluded:
        lines += ["## Excluded", "", "| file | reasons |", "|---|---|"]
        lines += [f"| {c['source_file']} | {'; '.join(c['reasons'])} |" for c in excluded]
        lines.append("")
    if report["failures"]:
        lines += ["## Not prepared (unreadable, the mapping does not fit the skeleton, or skipped)", ""]
        lines += [f"- {f['file']} ({f['tag']}): {f['error']}" for f in report["failures"]] + [""]
    inverted = [c for c in report["clips"] if c.get("inverted_frames")]
    if inverted:
        lines += ["## Inverted frames (kept unless --inverted exclude)", "",
                  "Frames whose trunk points down: cartwheels, handstands, flips, get-ups. "
                  "They are reached smoothly (no orientation flip), i.e. real motion.", ""]
        lines += [f"- {c['source_file']}: {c['inverted_frames']} frames" for c in inverted]
        lines.append("")
    lines += ["## Per clip", "",
              "| file | pass | s | sole p5 cm | max speed m/s | skate m/s | facing | penetr. | floor shift m |",
              "|---|---|---|---|---|---|---|---|---|"]
    for c in report["clips"]:
        facing = "" if c.get("facing_travel") is None else f"{c['facing_travel']:.2f}"
        lines.append(f"| {c['source_file']} | {'yes' if c['passed'] else 'NO'} | {c.get('seconds', 0):.1f} | "
                     f"{c.get('sole_p5_cm', float('nan')):.1f} | {c.get('max_joint_speed', 0):.1f} | "
                     f"{c.get('foot_skate', 0):.2f} | {facing} | {c.get('penetration_fraction', 0):.2f} | "
                     f"{c.get('floor_offset_m', 0):.3f} |")
    lines += ["", "Contact sheets: " + ", ".join(report["contact_sheets"]), ""]
    return "\n".join(lines)

