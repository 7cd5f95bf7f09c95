"""A picture of a few synthesized samples, to check the pipeline by eye (matplotlib).

One row per sample: the 3D input cloud (real markers, ghosts in red, occluded markers as hollow
circles at their true place), both depth maps, and the target heatmaps summed over landmarks
with the targets' un-quantized pixel positions dotted on top (the peaks should sit under them).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from noisetail_addon.core.render import VIEW_NAMES

from .render_torch import uv_to_pixels
from .synth import GHOST_LABEL, SynthBatch

REAL_COLOUR, GHOST_COLOUR, MISSING_COLOUR, JOINT_COLOUR = "tab:blue", "tab:red", "0.45", "black"
TARGET_DOT_COLOUR = "red"
PANEL_INCHES = 2.6
# Camera of the 3D panel (degrees): from the front-left of the world (-90 would be straight from +z).
VIEW_ELEVATION, VIEW_AZIMUTH = 15.0, -60.0


def preview_figure(batch: SynthBatch, path: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = batch.batch_size
    res = batch.depth.shape[-1]
    cols = 1 + 2 * len(VIEW_NAMES)
    fig = plt.figure(figsize=(cols * PANEL_INCHES, rows * PANEL_INCHES))
    pixels = uv_to_pixels(batch.targets_uv, res).cpu().numpy()  # (B, V, L, 2)
    heatmaps = batch.heatmaps
    num_markers = batch.num_markers
    for i in range(rows):
        ax = fig.add_subplot(rows, cols, i * cols + 1, projection="3d")
        _cloud_panel(ax, batch, i, num_markers)
        for v, view in enumerate(VIEW_NAMES):
            ax = fig.add_subplot(rows, cols, i * cols + 2 + v)
            ax.imshow(batch.depth[i, v].cpu().numpy(), cmap="magma", vmin=0, vmax=1, extent=(0, res, res, 0),
                      interpolation="nearest")
            ax.set_title(f"depth {view}", fontsize=8)
            ax.set_axis_off()
            ax = fig.add_subplot(rows, cols, i * cols + 2 + len(VIEW_NAMES) + v)
            ax.imshow(heatmaps[i, v].sum(0).cpu().numpy(), cmap="viridis", extent=(0, res, res, 0),
                      interpolation="nearest")
            ax.scatter(pixels[i, v, :, 0], pixels[i, v, :, 1], s=2, c=TARGET_DOT_COLOUR, linewidths=0)
            ax.set_xlim(0, res)
            ax.set_ylim(res, 0)
            ax.set_title(f"heatmaps {view} (sum)", fontsize=8)
            ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cloud_panel(ax, batch: SynthBatch, i: int, num_markers: int) -> None:
    """3D scatter, y drawn vertical: world (x, y, z) -> matplotlib (x, -z, y), a proper rotation
    (a plain swap of y and z would show the mirror image)."""
    cloud = batch.cloud[i][batch.mask[i]].cpu().numpy()
    labels = batch.cloud_labels[i][batch.mask[i]].cpu().numpy()
    missing = batch.markers_clean[i][batch.marker_present[i] & ~batch.marker_visible[i]].cpu().numpy()
    joints = batch.targets_world[i, num_markers:].cpu().numpy()
    show = lambda p, **kw: ax.scatter(p[:, 0], -p[:, 2], p[:, 1], **kw)  # noqa: E731
    real, ghost = cloud[labels != GHOST_LABEL], cloud[labels == GHOST_LABEL]
    show(real, s=5, c=REAL_COLOUR, depthshade=False)
    if len(ghost):
        show(ghost, s=14, c=GHOST_COLOUR, marker="^", depthshade=False)
    if len(missing):
        show(missing, s=20, facecolors="none", edgecolors=MISSING_COLOUR, depthshade=False)
    show(joints, s=2, c=JOINT_COLOUR, depthshade=False)
    everything = np.concatenate([cloud, missing, joints]) if len(missing) else np.concatenate([cloud, joints])
    centre = 0.5 * (everything.max(0) + everything.min(0))
    half = 0.5 * (everything.max(0) - everything.min(0)).max()
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(-centre[2] - half, -centre[2] + half)
    ax.set_zlim(centre[1] - half, centre[1] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=VIEW_ELEVATION, azim=VIEW_AZIMUTH)
    ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
    flags = (f"{'flipped ' if bool(batch.flipped[i]) else ''}yaw {math.degrees(float(batch.yaw[i])):.0f}\n"
             f"occl {int(batch.occluded[i])} ghosts {int(batch.ghosts[i])} shifted {int(batch.shifted[i])}")
    ax.set_title(flags, fontsize=7)
