"""Marker discovery: find where a subject wears a marker that tracking never assigned.

A lab may place a marker far from the layout's site (a thigh wand 10-15 cm lower, say). Its
point is then outside every gate, tracking leaves it unassigned in every frame, and calibration,
which only sees assigned points, cannot move the site. But the point is still there, moving
rigidly with its body segment: carried into the rest pose by the skinning of the marker's site
(the tracked pose undone), a real marker's leftover points pile up at one place, while ghosts and
other people's markers scatter. The densest such pile within reach of the site, seen in most of
the frames, is taken as the marker's placement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..body.model import vertex_normals
from ..layouts.layout import Layout, LayoutMarker


@dataclass
class DiscoveryOptions:
    max_assigned_share: float = 0.3  # markers assigned in fewer of the frames are searched for
    reach: float = 0.25  # metres (rest pose): how far from its layout site a marker may be found
    cluster_radius: float = 0.02  # metres: leftover points this close in the rest pose are one pile
    min_support: float = 0.5  # share of the frames a pile must be seen in
    keep_clear: float = 0.03  # metres: a pile this close to another marker's site is that marker's
    max_frames: int = 120


def discover_markers(body, layout: Layout, betas: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                     points: np.ndarray, point_of_marker: np.ndarray, options: DiscoveryOptions | None = None):
    """``rot`` (F, J, 3, 3), ``trans`` (F, 3): the tracked poses of F confident frames; ``points``
    (F, N, 3) and ``point_of_marker`` (F, M) their points and assignment. Returns (layout with the
    found markers placed, [labels found])."""
    from ..layouts.landmarks import LayoutLandmarks

    o = options or DiscoveryOptions()
    num_frames = len(points)
    if num_frames == 0:
        return layout, []
    if num_frames > o.max_frames:
        pick = np.linspace(0, num_frames - 1, o.max_frames).round().astype(int)
        rot, trans, points, point_of_marker = rot[pick], trans[pick], points[pick], point_of_marker[pick]
        num_frames = len(pick)
    share = (point_of_marker >= 0).mean(0)
    wanted = np.flatnonzero(share < o.max_assigned_share)
    if len(wanted) == 0:
        return layout, []
    leftover = np.isfinite(points).all(-1)
    rows, cols = np.nonzero(point_of_marker >= 0)
    leftover[rows, point_of_marker[rows, cols]] = False
    if not leftover.any():
        return layout, []
    sites = LayoutLandmarks(body, layout.with_joints([]))(betas)[0]  # (M, 3) rest-pose sites
    rest_all = body.shaped_vertices(betas)[0]
    normals_all = vertex_normals(rest_all[None], body.faces)[0]
    out = body.forward(betas, rot, trans)
    markers = list(layout.markers)
    found = []
    for m in wanted:
        marker = layout.markers[m]
        blended = np.einsum("j,bjrc->brc", body.weights[marker.vertex], out.skinning)  # (F, 3, 4)
        frame_of, local = [], []
        for f in range(num_frames):
            p = points[f, leftover[f]]
            if len(p) == 0:
                continue
            q = np.linalg.solve(blended[f, :, :3], (p - blended[f, :, 3]).T).T
            near = np.linalg.norm(q - sites[m], axis=-1) < o.reach
            local.append(q[near])
            frame_of.append(np.full(int(near.sum()), f))
        if not local or sum(len(x) for x in local) == 0:
            continue
        local, frame_of = np.concatenate(local), np.concatenate(frame_of)
        tree = cKDTree(local)
        neighbours = tree.query_ball_point(local, o.cluster_radius)
        support = np.array([len(np.unique(frame_of[n])) for n in neighbours])
        best = int(np.argmax(support))
        if support[best] < o.min_support * num_frames:
            continue
        centre = np.median(local[neighbours[best]], axis=0)
        others = np.delete(sites, m, axis=0)
        if len(others) and np.linalg.norm(others - centre, axis=-1).min() < o.keep_clear:
            continue
        # The placement: the nearest vertex, the pile's height over it along the normal as the
        # stand-off (as the calibration's placement step does), the rest as a skinned offset.
        vertex = int(np.argmin(np.linalg.norm(rest_all - centre, axis=-1)))
        standoff = float(np.clip(np.dot(centre - rest_all[vertex], normals_all[vertex]), 0.0, 0.08))
        offset = centre - rest_all[vertex] - standoff * normals_all[vertex]
        markers[m] = LayoutMarker(marker.label, vertex, standoff, tuple(float(c) for c in offset))
        found.append(marker.label)
    if not found:
        return layout, []
    return Layout(layout.name, layout.body, markers, list(layout.joints), layout.description, layout.source_path,
                  dict(layout.extra)), found
