"""Train / val / test splits by take, never by file.

Files are grouped by take (``corpus.take_groups``: the CMU clip id, joined with every other id the
same performance goes by); whole groups are dealt, in a seeded random order, to whichever split is
furthest below its share of clip ids.
"""

from __future__ import annotations

import numpy as np

SPLIT_NAMES = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)
DEFAULT_SEED = 0


def make_splits(file_groups: dict[str, str], file_clips: dict[str, str], seed: int = DEFAULT_SEED,
                fractions=DEFAULT_FRACTIONS) -> dict[str, list[str]]:
    """``file_groups``: file -> take group; ``file_clips``: file -> clip id (what is counted).

    Returns ``{"train": [...], "val": [...], "test": [...]}`` of files, each list sorted."""
    groups: dict[str, list[str]] = {}
    for file, group in file_groups.items():
        groups.setdefault(group, []).append(file)
    order = sorted(groups)
    np.random.default_rng(seed).shuffle(order)
    target = np.asarray(fractions, dtype=float) / np.sum(fractions)
    counts = np.zeros(len(SPLIT_NAMES))
    out: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES}
    for group in order:
        files = groups[group]
        size = len({file_clips[f] for f in files})
        # The split furthest below its share once this group is added (ties go to train first).
        deficit = target * (counts.sum() + size) - counts
        choice = int(np.argmax(deficit))
        counts[choice] += size
        out[SPLIT_NAMES[choice]].extend(files)
    return {name: sorted(files) for name, files in out.items()}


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
