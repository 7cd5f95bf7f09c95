"""A self-check of the landmark network's left/right labels, per limb pair (issue 23), for the
tracking solve: where a limb pair's labels are ambiguous, try the swap instead of trusting them.

    from noisetail_addon.core.infer.selfcheck import limb_ambiguity
    scores = limb_ambiguity(model, clouds)          # {"legs": (B,), "arms": (B,), "feet": (B,)} in [0, 1]
    scores = limb_ambiguity(model, clouds, estimate=est)   # reuse an estimate of the same clouds

The test: are the network's left limbs on the body's left? The body's left comes from what does not
change between subjects and has no left/right label to get wrong: the vertical from the network's
own pelvis to its neck joint, the facing from its front midline markers (CLAV, STRN) against its
back ones (C7, T10), and left = up x forward (Y up, facing +z: left is +x, as on the rest body).
Each limb's markers (``real_check.limb_groups``) are measured along that axis from the pelvis; the
margin of a pair is mean(left limb) - mean(right limb), positive where the labels agree with the
anatomy, and the ambiguity is ``1 / (1 + exp(margin / SIDE_SOFTNESS_M))``: ~0 for well separated
limbs on their own sides, 0.5 where they overlap (crossed legs), ~1 where the labels have the
limbs on the wrong sides (a leg swap). A frame whose torso frame cannot be formed (a midline
marker or the joints missing / degenerate) gets 0.5: it cannot tell.

Why not the network on the mirrored cloud (x -> -x of the normalized cloud; any vertical mirror
plane is that one followed by a turn about +y, and the network is trained on every facing): a
network that reads left from right from anatomy labels the mirror image as the mirror labels, but
the shipped one does not, even where it is right. Measured on its assignments (share of markers
whose label on the mirrored cloud is not its partner's on the original), median over frames: CMU
01_01 (read right) torso 0.97, legs 1.0; CMU 02_05 (legs swapped) torso 0.54, legs 1.0. It
measures how much a network leans on the layout's own asymmetries (RBAC, the marker heights), not
whether a frame's limbs are swapped, so it cannot tell 01_01 from 02_05.
"""

from __future__ import annotations

import numpy as np

from .real_check import LIMB_PAIRS, _side_and_suffix, limb_groups

# Softness of the side test (metres): a pair whose limbs' centres are this far apart along the
# body's left axis, on their own sides, scores 1 / (1 + e) = 0.27; at 3x (9 cm, legs at rest are
# ~18 cm apart at the knee) 0.05. Crossed limbs (margin ~0) score 0.5.
SIDE_SOFTNESS_M = 0.03
UNDECIDED = 0.5  # the score of a frame whose torso frame cannot be formed
UP_JOINTS = ("pelvis", "neck")  # the body's vertical: pelvis -> neck (predicted joints, no side)
MIN_AXIS_M = 1e-3  # an up or forward axis shorter than this is degenerate


class LimbSideCheck:
    """The side test for one layout: ``labels`` the model's landmark labels (markers, then joints),
    ``rest_markers`` (M, 3) the layout's markers on the rest body (Y up, facing +z), which says
    which midline markers are at the front."""

    def __init__(self, labels, num_markers: int, rest_markers: np.ndarray):
        labels = list(labels)
        self.num_markers = int(num_markers)
        markers = labels[:self.num_markers]
        rest = np.asarray(rest_markers, dtype=np.float64)
        if rest.shape != (self.num_markers, 3):
            raise ValueError(f"LimbSideCheck: rest_markers has shape {rest.shape}, the layout has "
                             f"{self.num_markers} markers")
        self.groups = limb_groups(markers)
        torso = self.groups.groups["torso_head"]
        midline = np.array([i for i in torso if _side_and_suffix(markers[i])[0] is None], dtype=np.int64)
        if len(midline) < 2:
            names = ", ".join(markers[i] for i in midline) or "none"
            raise ValueError(f"LimbSideCheck: the layout has {len(midline)} midline torso marker(s) ({names}); "
                             f"the facing needs front and back ones")
        depth = rest[midline, 2]
        self.front, self.back = midline[depth > depth.mean()], midline[depth <= depth.mean()]
        if len(self.front) == 0 or len(self.back) == 0:
            raise ValueError("LimbSideCheck: the layout's midline markers are not both before and behind the body")
        missing = [j for j in UP_JOINTS if j not in labels[self.num_markers:]]
        if missing:
            raise ValueError(f"LimbSideCheck: the model predicts no {', '.join(missing)} joint (needed for the body's "
                             f"vertical)")
        self.pelvis, self.neck = (labels.index(j) for j in UP_JOINTS)

    def margins(self, landmarks: np.ndarray) -> dict[str, np.ndarray]:
        """(B, L, 3) world landmarks -> per limb pair (B,) metres, left limb minus right limb along
        the body's left axis (NaN where the torso frame cannot be formed)."""
        lm = np.asarray(landmarks, dtype=np.float64)
        pelvis = lm[:, self.pelvis]
        up = lm[:, self.neck] - pelvis
        forward = _nanmean(lm[:, self.front]) - _nanmean(lm[:, self.back])
        up_len = np.linalg.norm(up, axis=-1, keepdims=True)
        up = up / np.where(up_len > MIN_AXIS_M, up_len, np.nan)
        forward = forward - (forward * up).sum(-1, keepdims=True) * up
        fwd_len = np.linalg.norm(forward, axis=-1, keepdims=True)
        forward = forward / np.where(fwd_len > MIN_AXIS_M, fwd_len, np.nan)
        left = np.cross(up, forward)
        lateral = ((lm[:, :self.num_markers] - pelvis[:, None]) * left[:, None]).sum(-1)  # (B, M)
        out = {}
        for pair, (left_limb, right_limb) in LIMB_PAIRS.items():
            a, b = self.groups.groups[left_limb], self.groups.groups[right_limb]
            if len(a) == 0 or len(b) == 0:
                continue
            out[pair] = _nanmean(lateral[:, a]) - _nanmean(lateral[:, b])
        return out

    def ambiguity(self, landmarks: np.ndarray) -> dict[str, np.ndarray]:
        """(B, L, 3) world landmarks -> per limb pair (B,) in [0, 1] (module docstring)."""
        out = {}
        for pair, margin in self.margins(landmarks).items():
            score = 1.0 / (1.0 + np.exp(np.clip(margin / SIDE_SOFTNESS_M, -50.0, 50.0)))
            out[pair] = np.where(np.isfinite(margin), score, UNDECIDED)
        return out


def _nanmean(values: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of the finite entries; NaN (without a warning) where there is none."""
    finite = np.isfinite(values)
    count = finite.sum(axis=1)
    total = np.where(finite, values, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def side_check_for(model, body=None, layout=None) -> LimbSideCheck:
    """The side test for a ``LandmarkModel``: its layout (from its metadata unless given) on the
    body (the default body unless given). Build it once per model and reuse it."""
    from ..body import BodyModel, load_body
    from ..layouts import Layout, LayoutLandmarks, load_layout

    body = body if isinstance(body, BodyModel) else load_body(body)
    if not isinstance(layout, Layout):
        layout = load_layout(layout or model.metadata.layout, body)
    if layout.marker_labels != list(model.labels[:model.num_markers]):
        raise ValueError(f"side_check_for: layout '{layout.name}' has other markers than model {model.path.name}")
    rest = LayoutLandmarks(body, layout)().reshape(-1, 3)[:layout.num_markers]
    return LimbSideCheck(model.labels, model.num_markers, rest)


def limb_ambiguity(model, points, mask=None, estimate=None,
                   check: LimbSideCheck | None = None) -> dict[str, np.ndarray]:
    """Per limb pair ("legs", "arms", "feet") a (B,) score in [0, 1]: how likely the network's
    left/right labels of that pair are swapped (module docstring). ``points``: clouds as
    ``LandmarkModel.predict`` takes them ((B, N, 3) NaN-padded, or a list); ``estimate``: the
    model's ``LandmarkEstimate`` of the same clouds, if the caller has it (no second run);
    ``check``: a prepared ``side_check_for(model)``."""
    if estimate is None:
        estimate = model.predict(points, mask)
    check = check or side_check_for(model)
    return check.ambiguity(estimate.positions)
