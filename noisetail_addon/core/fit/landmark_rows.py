"""Rows of batched forward passes (``LandmarkResult``): the fitters' Levenberg-Marquardt loops keep
each frame's evaluation at its current pose, taking the rows still iterating and merging in a
trial's rows where the step was accepted, instead of running the forward pass again at a pose
already evaluated (every row of a pass is computed on its own, so a row's numbers do not depend
on the batch it was computed in)."""

from __future__ import annotations

import numpy as np


def row_where(use_new: np.ndarray, old: np.ndarray | None, new: np.ndarray | None) -> np.ndarray | None:
    """Row-wise ``new`` where ``use_new`` (B,) else ``old`` (same rows); None stays None."""
    if old is None:
        return None
    return np.where(use_new.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)


def take_rows(result, idx):
    """The rows ``idx`` of a ``LandmarkResult`` (and of its ``BodyOutput``)."""
    body = result.body
    return type(result)(result.landmarks[idx], result.markers[idx], result.joints[idx], result.normals[idx],
                        type(body)(body.joints[idx], body.vertices[idx], body.vertex_ids, body.rotations[idx],
                                   body.skinning[idx]))


def merge_rows(old, new, use_new: np.ndarray):
    """Row-wise: the ``LandmarkResult`` ``new`` where ``use_new`` else ``old`` (same rows)."""
    bo, bn = old.body, new.body
    body = type(bo)(row_where(use_new, bo.joints, bn.joints), row_where(use_new, bo.vertices, bn.vertices),
                    bo.vertex_ids, row_where(use_new, bo.rotations, bn.rotations),
                    row_where(use_new, bo.skinning, bn.skinning))
    return type(old)(row_where(use_new, old.landmarks, new.landmarks), row_where(use_new, old.markers, new.markers),
                     row_where(use_new, old.joints, new.joints), row_where(use_new, old.normals, new.normals), body)
