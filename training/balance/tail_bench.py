"""The tail benchmark: the highest-relevance frames of a held-out split, as a benchset.

    python -m training.balance tail-bench --corpus DIR --relevance REL.npz --out DIR --noise paper
        [--frames 500] [--split val] [--seed 0] [--layout cmu41] [--max-per-clip N]

``REL.npz`` is the relevance table of that split (``python -m training.balance relevance --split val``,
the same prior as the training table; ``--sigma-from`` the training table keeps rho on the training
scale, the ranking does not depend on it). The ``--frames`` frames of highest rho are written by
``training.data.benchset.build_benchset`` (the same format, noise presets and seeding as every
benchset; ``bench.json`` records the selection), so ``training.evaluate`` reads it like any other.
``--max-per-clip`` caps the frames of one clip: the rarest frames cluster in a few takes (on the
CMU val split 381 of the top 500 are one breakdance take, 85_04), so without a cap the tail
benchmark measures those takes. The common benchmark is a plain benchset of the same split
(``python -m training.data benchset``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from training.balance.anchors import DEFAULT_ANCHOR_K, anchor_threshold
from training.balance.relevance import RelevanceTable
from training.data.benchset import DEFAULT_LAYOUT, DEFAULT_SEED, build_benchset

DEFAULT_TAIL_FRAMES = 500
DEFAULT_TAIL_SPLIT = "val"


def highest_relevance_rows(table: RelevanceTable, count: int, max_per_clip: int | None = None) -> np.ndarray:
    """Table rows of the ``count`` highest rho, at most ``max_per_clip`` from one clip. Ranked by
    epsilon (rho grows with it), because the clamp at ``rho_max`` ties the rarest frames (11 % of
    the CMU val split on the training scale)."""
    order = np.argsort(-table.epsilon.astype(np.float64), kind="stable")
    if max_per_clip is not None:
        rank_in_clip = np.empty(len(order), dtype=np.int64)
        seen: dict[int, int] = {}
        for position, row in enumerate(order):
            clip = int(table.clip[row])
            rank_in_clip[position] = seen.get(clip, 0)
            seen[clip] = rank_in_clip[position] + 1
        order = order[rank_in_clip < max_per_clip]
    return order[:min(int(count), len(order))]


def build_tail_bench(corpus, relevance, out, noise: str, frames: int = DEFAULT_TAIL_FRAMES,
                     split: str = DEFAULT_TAIL_SPLIT, seed: int = DEFAULT_SEED, layout: str = DEFAULT_LAYOUT,
                     body: str | None = None, max_per_clip: int | None = None) -> dict:
    table = RelevanceTable.load(relevance)
    table_split = table.meta.get("split")
    if table_split != split:
        raise ValueError(f"{relevance} is the relevance of split '{table_split}', not '{split}'")
    rows = highest_relevance_rows(table, frames, max_per_clip)

    def select(source) -> np.ndarray:
        index_of = {(source.files[c], int(f)): i for i, (c, f) in enumerate(zip(source.clip_of_frame, source.frame_in_clip))}
        try:
            return np.array([index_of[(str(table.files[table.clip[r]]), int(table.frame[r]))] for r in rows])
        except KeyError as missing:
            raise ValueError(f"{relevance} lists frame {missing} that the corpus split does not have") from None

    chosen = table.rho[rows]
    selection = {"kind": "tail", "relevance": str(Path(relevance).resolve()), "prior": table.meta.get("prior"),
                 "table_frames": int(len(table)), "share_of_split": float(len(rows) / len(table)),
                 "max_per_clip": max_per_clip, "clips": int(len(np.unique(table.clip[rows]))),
                 "rho_min": float(chosen.min()), "rho_max": float(chosen.max()),
                 "epsilon_min": float(table.epsilon[rows].min()),
                 "anchor_threshold": {"k": DEFAULT_ANCHOR_K, "rho": anchor_threshold(table.rho, DEFAULT_ANCHOR_K)}}
    return build_benchset(corpus, out, noise, frames=len(rows), split=split, seed=seed, layout=layout, body=body,
                          select=select, selection=selection)
