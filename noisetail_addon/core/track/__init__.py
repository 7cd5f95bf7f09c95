"""Tracking: observed points <-> layout markers (gated optimal assignment) and the temporal
prediction that feeds it, offline (lanes, both directions, repair passes) and causal (live)."""

from .associate import UNASSIGNED, Association, associate, observed_markers, point_labels  # noqa: F401
from .tracker import (  # noqa: F401
    TRACK_BACKWARD, TRACK_FORWARD, TRACK_LABELS, TRACK_LOST, TRACK_REACQUIRED, TRACK_SEED, TRACK_STATES,
    TRACK_UNUSABLE, CausalFrame, CausalTracker, TrackOptions, Tracker, TrackResult, TrackState, track_take,
)
