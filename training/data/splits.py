"""Train / val / test splits by take, never by file.

Files are grouped by take (``corpus.take_groups``: the CMU clip id, joined with every other id the
same performance goes by); whole groups are dealt, in a seeded random order, to whichever split is
furthest below its share of clip ids.
"""

from __future__ import annotations

import zlib

import numpy as np

SPLIT_NAMES = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)
DEFAULT_SEED = 0


def make_splits(file_groups: dict[str, str], file_clips: dict[str, str], seed: int = DEFAULT_SEED,
                fractions=DEFAULT_FRACTIONS, later: dict[str, str] | None = None) -> dict[str, list[str]]:
    """``file_groups``: file -> take group; ``file_clips``: file -> clip id (what is counted).

    ``later``: files added to a corpus (file -> stratum, e.g. their source folder). The groups of
    the other files are dealt exactly as if the later files did not exist (a later file of such a
    group joins it), so adding inputs never moves a corpus file; the groups made only of later
    files are dealt afterwards, each stratum on its own (its own ~80/10/10).

    Returns ``{"train": [...], "val": [...], "test": [...]}`` of files, each list sorted."""
    later = later or {}
    groups: dict[str, list[str]] = {}
    for file, group in file_groups.items():
        groups.setdefault(group, []).append(file)
    first = {g: [f for f in files if f not in later] for g, files in groups.items()}
    first = {g: files for g, files in first.items() if files}
    assigned = _deal(first, file_clips, np.random.default_rng(seed), fractions)
    strata: dict[str, dict[str, list[str]]] = {}
    for group, files in groups.items():
        if group not in first:
            strata.setdefault(min(later[f] for f in files), {})[group] = files
    for stratum in sorted(strata):
        rng = np.random.default_rng([seed, zlib.crc32(stratum.encode())])
        assigned.update(_deal(strata[stratum], file_clips, rng, fractions))
    out: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES}
    for group, files in groups.items():
        out[assigned[group]].extend(files)
    return {name: sorted(files) for name, files in out.items()}


def _deal(groups: dict[str, list[str]], file_clips: dict[str, str], rng, fractions) -> dict[str, str]:
    """group -> split: whole groups, in a seeded random order, to the split furthest below its share."""
    order = sorted(groups)
    rng.shuffle(order)
    target = np.asarray(fractions, dtype=float) / np.sum(fractions)
    counts = np.zeros(len(SPLIT_NAMES))
    assigned: dict[str, str] = {}
    for group in order:
        size = len({file_clips[f] for f in groups[group]})
        # The split furthest below its share once this group is added (ties go to train first).
        deficit = target * (counts.sum() + size) - counts
        choice = int(np.argmax(deficit))
        counts[choice] += size
        assigned[group] = SPLIT_NAMES[choice]
    return assigned


def clip_ids_overlap(splits: dict[str, list[str]], file_groups: dict[str, str]) -> set[str]:
    """Take groups found in more than one split (empty when the splits are clean)."""
    seen: dict[str, str] = {}
    shared = set()
    for name, files in splits.items():
        for file in files:
            group = file_groups[file]
            if seen.setdefault(group, name) != name:
                shared.add(group)
    return shared
