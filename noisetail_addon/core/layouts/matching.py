"""A take's labels matched to a layout's markers: by label, case-insensitive, subject prefixes
already stripped by the readers, and through the layout's ``label_aliases`` (data in the layout
file: other labs' names for the same site, e.g. Plug-in Gait's LASI for CMU's LFWT).
"""

from __future__ import annotations

import numpy as np

from .layout import Layout


def layout_aliases(layout: Layout) -> dict[str, list[str]]:
    """{marker label (upper case): [other names (upper case)]} from the layout's ``label_aliases``."""
    raw = layout.extra.get("label_aliases", {}) or {}
    return {str(k).upper(): [str(a).upper() for a in v] for k, v in raw.items()}


def marker_columns(layout: Layout, labels) -> list[int]:
    """For each layout marker, the index of the take label that names it (its own label first, then
    its aliases), -1 where none does."""
    columns = {}
    for i, label in enumerate(labels):
        columns.setdefault(str(label).upper(), i)
    aliases = layout_aliases(layout)
    out = []
    for m in layout.markers:
        names = [m.label.upper()] + aliases.get(m.label.upper(), [])
        out.append(next((columns[n] for n in names if n in columns), -1))
    return out


def match_markers(layout: Layout, take, min_matched_fraction: float = 0.5) -> np.ndarray:
    """(F, M, 3) take points in layout-marker order (NaN where the take lacks the label)."""
    if take.labels is None:
        raise ValueError(f"{take.source_path}: matching markers needs a labeled take; this one has no labels")
    index = marker_columns(layout, take.labels)
    matched = sum(i >= 0 for i in index)
    if matched < min_matched_fraction * layout.num_markers:
        missing = [m.label for m, i in zip(layout.markers, index) if i < 0]
        raise ValueError(f"{take.source_path}: only {matched} of layout '{layout.name}''s {layout.num_markers} "
                         f"labels are in the take; missing: {', '.join(missing)}")
    out = np.full((take.num_frames, layout.num_markers, 3), np.nan)
    for m, i in enumerate(index):
        if i >= 0:
            out[:, m] = take.points[:, i]
    return out
