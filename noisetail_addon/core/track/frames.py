"""The per-frame arrays a tracking pass writes, and the names of how a frame was labeled."""

from __future__ import annotations

import numpy as np

TRACK_SEED = "seed"
TRACK_FORWARD = "forward"
TRACK_BACKWARD = "backward"
TRACK_REACQUIRED = "reacquired"  # the network re-acquired the frame after tracking lost hold
TRACK_LOST = "lost"  # solved, but neither tracking nor the network held the frame
TRACK_UNUSABLE = "unusable"  # invalid frame or too few points
TRACK_LABELS = "recorded_labels"  # the recording's own labels (a labeled solve)
TRACK_STATES = (TRACK_SEED, TRACK_FORWARD, TRACK_BACKWARD, TRACK_REACQUIRED, TRACK_LOST, TRACK_UNUSABLE,
                TRACK_LABELS)



_FIELDS = ("assign", "conf", "dist", "rot", "trans", "sigma", "body", "residual", "marker_residual", "hypothesis",
           "visible", "done", "state")


class Frames:
    """The per-frame arrays one pass writes."""

    def __init__(self, num_frames, num_markers, num_landmarks, num_joints, state=TRACK_UNUSABLE):
        self.assign = np.full((num_frames, num_markers), -1, dtype=np.int64)
        self.conf = np.full((num_frames, num_markers), np.nan)
        self.dist = np.full((num_frames, num_markers), np.nan)
        self.rot = np.broadcast_to(np.eye(3), (num_frames, num_joints, 3, 3)).copy()
        self.trans = np.zeros((num_frames, 3))
        self.sigma = np.full((num_frames, num_landmarks), np.nan)
        self.body = np.full((num_frames, num_markers, 3), np.nan)  # the fitted body's markers
        self.residual = np.full(num_frames, np.inf)
        self.marker_residual = np.full((num_frames, num_markers), np.nan)
        self.visible = np.zeros(num_frames, dtype=np.int64)  # observed points in the frame
        self.done = np.zeros(num_frames, dtype=bool)
        self.state = np.full(num_frames, state, dtype=object)
        self.hypothesis = np.full(num_frames, "", dtype=object)  # the seed start a frame was labeled from
        self.tried = np.zeros(num_frames, dtype=bool)  # the network was asked for this frame (a step's output)

    def count(self, idx=slice(None)):
        return (self.assign[idx] >= 0).sum(-1)

    def score(self, radius: float, idx=slice(None)):
        """Assigned markers the fitted body explains within ``radius``."""
        return ((self.assign[idx] >= 0) & (np.nan_to_num(self.marker_residual[idx], nan=np.inf) < radius)).sum(-1)

    def copy_rows(self, other: "Frames", rows, other_rows=None):
        """This object's ``rows`` take ``other``'s ``other_rows`` (default: the same rows)."""
        other_rows = rows if other_rows is None else other_rows
        for name in _FIELDS:
            getattr(self, name)[rows] = getattr(other, name)[other_rows]

