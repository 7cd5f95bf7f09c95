"""Training samples: body parameters -> augmented, skinned, corrupted, normalized and rendered.

Pipeline per batch (all batched torch on one device, no per-sample Python loops):

1. parameters from a ``MotionSource`` (or ``RandomPoseSource``);
2. augmentation (``augment``): shape, handedness flip, random yaw;
3. skinning (``lbs_torch``): the canonical layout's markers and joints are the targets, in landmark
   order; the input markers are the same markers, or (layout randomization) a random subset of a
   larger layout with per-marker placement jitter;
4. corruption (``corrupt``): occlusion, ghosts, shift, jitter; the cloud is shuffled, visible
   points first, padded with NaN to a fixed capacity (mask says which are real);
5. normalization from the input cloud alone, depth maps of both views, heatmap targets (kept as
   separable profiles; ``SynthBatch.heatmaps`` builds the dense maps where they are needed).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.spatial import cKDTree

from noisetail_addon.core.body import BodyModel, vertex_normals
from noisetail_addon.core.layouts import Layout, load_layout

from .augment import augment_pose, augment_shape, mirror_label_permutation, random_subset, uniform_int
from .config import SynthConfig
from .corrupt import corrupt
from .lbs_torch import TorchSkinner, markers_on_skin
from .motion import MotionFrames, RandomPoseSource
from .placement import WidePlacement
from .render_torch import (
    DepthRenderer, gaussian_profiles, heatmaps_from_profiles, normalization_params, normalize, uv_to_pixels,
    view_coordinates,
)

GHOST_LABEL = -1  # ``cloud_labels`` of a ghost point
PAD_LABEL = -2  # ``cloud_labels`` of a padding slot
# Placement jitter stays on the same side of the surface: candidate vertices whose rest normal is
# more than 60 degrees off the marker vertex's (the other thigh, a neighbouring finger) are refused.
MIN_NORMAL_COSINE = 0.5
MAX_PLACEMENT_CANDIDATES = 32  # nearest vertices kept per marker for placement jitter


@dataclass
class SynthBatch:
    """One batch. V = 2 views (``core.render.VIEW_NAMES``), L landmarks (markers then joints),
    P cloud capacity (input markers + max ghosts), R resolution.

    The model's "views in batch" layout (both passes of one network flattened into the batch,
    view-major within each sample: row 2b + v) is ``views_in_batch()``."""

    depth: torch.Tensor  # (B, V, R, R) float32, normalized depth in [0, 1], 0 = empty
    heatmap_x: torch.Tensor  # (B, V, L, R) column profiles of the target heatmaps ...
    heatmap_y: torch.Tensor  # (B, V, L, R) ... and row profiles: see ``heatmaps``
    targets_norm: torch.Tensor  # (B, L, 3) landmarks in the cube
    targets_world: torch.Tensor  # (B, L, 3) metres
    targets_uv: torch.Tensor  # (B, V, L, 2) un-quantized view coordinates of the targets
    target_in_view: torch.Tensor  # (B, L) bool: inside the cube (its heatmaps are not truncated)
    centre: torch.Tensor  # (B, 3) normalization: norm = (world - centre) / scale + 0.5
    scale: torch.Tensor  # (B,)
    cloud: torch.Tensor  # (B, P, 3) world input, shuffled, real points first, NaN padding
    mask: torch.Tensor  # (B, P) bool
    cloud_labels: torch.Tensor  # (B, P) index into ``input_labels``; GHOST_LABEL, PAD_LABEL
    markers_clean: torch.Tensor  # (B, M_in, 3) the input layout's markers before corruption
    marker_present: torch.Tensor  # (B, M_in) bool: in this sample's input layout (all, unless randomized)
    marker_visible: torch.Tensor  # (B, M_in) bool: present and not occluded
    betas: torch.Tensor  # (B, S) after augmentation
    poses: torch.Tensor  # (B, J, 3) axis-angle after augmentation
    trans: torch.Tensor  # (B, 3) after augmentation
    flipped: torch.Tensor  # (B,) bool
    shape_augmented: torch.Tensor  # (B,) bool
    yaw: torch.Tensor  # (B,) radians
    occluded: torch.Tensor  # (B,) markers removed
    ghosts: torch.Tensor  # (B,) ghosts added
    shifted: torch.Tensor  # (B,) markers shifted
    clip: torch.Tensor  # (B,) clip index in the motion source (0 for random poses)
    frame: torch.Tensor  # (B,) frame within the clip (-1 for random poses)
    weights: torch.Tensor  # (B,) per-sample loss weights: ``MotionFrames.weights`` (ones unless a source sets them)
    landmark_labels: list[str]
    input_labels: list[str]
    num_markers: int  # landmarks [0, num_markers) are the layout's markers, the rest its joints
    # (B,) bool: the sample's markers were placed anew (``config.placement``); None when that is off
    placed: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.depth.shape[0]

    @property
    def heatmaps(self) -> torch.Tensor:
        """(B, V, L, R, R) target heatmaps: normalized Gaussians (each map sums to 1) at the
        un-quantized target pixels. Built on demand from the separable profiles, on their device
        (at 160 px a batch of 64 is ~0.85 GB: move the batch to the GPU first)."""
        return heatmaps_from_profiles(self.heatmap_x, self.heatmap_y)

    def views_in_batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        """depth (B*V, 1, R, R) and heatmaps (B*V, L, R, R), as the network consumes them."""
        b, v, r = self.depth.shape[0], self.depth.shape[1], self.depth.shape[-1]
        return self.depth.reshape(b * v, 1, r, r), self.heatmaps.reshape(b * v, -1, r, r)

    def to(self, device) -> "SynthBatch":
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return SynthBatch(**{k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in values.items()})


class StageTimer:
    """Accumulates wall time per pipeline stage (synchronizing CUDA so the split is honest)."""

    def __init__(self, totals: dict | None, device: torch.device):
        self.totals, self.device = totals, device

    @contextmanager
    def __call__(self, name: str):
        if self.totals is None:
            yield
            return
        self._sync()
        start = time.perf_counter()
        yield
        self._sync()
        self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - start

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


class PlacementJitter:
    """Layout randomization: for each marker of ``layout``, the rest-pose vertices within
    ``radius`` on the same side of the surface (always including its own vertex)."""

    def __init__(self, body: BodyModel, layout: Layout, radius: float):
        rest = body.v_template
        normals = vertex_normals(rest[None], body.faces)[0]
        tree = cKDTree(rest)
        own = layout.vertex_ids
        distance, near = tree.query(rest[own], k=MAX_PLACEMENT_CANDIDATES, distance_upper_bound=radius)
        ok = np.isfinite(distance)
        near = np.where(ok, near, own[:, None])
        ok &= np.einsum("mkc,mc->mk", normals[near], normals[own]) >= MIN_NORMAL_COSINE
        ok[:, 0] = True  # the nearest is the vertex itself
        # Valid candidates first, each row padded with its own vertex.
        order = np.argsort(~ok, axis=1, kind="stable")
        self.candidates = np.where(np.take_along_axis(ok, order, 1), np.take_along_axis(near, order, 1), own[:, None])
        self.counts = ok.sum(axis=1)


class Synthesizer:
    """Makes ``SynthBatch`` es for one body and one canonical (target) layout.

    ``motion``: a ``MotionSource`` or ``RandomPoseSource`` (default). One seed drives both the
    numpy frame sampler and the torch generator, so a (seed, config, device) triple is
    reproducible."""

    def __init__(self, body: BodyModel, layout: Layout, config: SynthConfig | None = None, motion=None,
                 device: str | torch.device = "cpu", seed: int = 0, input_layout: Layout | None = None):
        self.config = config or SynthConfig()
        self.body, self.layout = body, layout.check_against(body)
        self.device = torch.device(device)
        self.motion = motion if motion is not None else RandomPoseSource(body.num_betas)
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator(device=self.device).manual_seed(seed)

        randomization = self.config.layout_randomization
        if randomization.enabled:
            self.input_layout = (input_layout or load_layout(randomization.layout, body)).check_against(body)
            self.placement = PlacementJitter(body, self.input_layout, randomization.radius)
            input_vertices = self.placement.candidates.reshape(-1)
        else:
            self.input_layout, self.placement = self.layout, None
            input_vertices = layout.vertex_ids
        self.wide = None
        if self.config.placement.enabled:
            if randomization.enabled:
                raise ValueError("placement (wide per-subject marker placement) and layout_randomization are "
                                 "two ways to move the input markers: enable one of them")
            self.wide = WidePlacement(body, layout, self.config.placement, self.device)
            input_vertices = np.concatenate([layout.vertex_ids, self.wide.query_vertices])
        query, inverse = np.unique(np.concatenate([layout.vertex_ids, input_vertices]), return_inverse=True)
        self.skinner = TorchSkinner(body, query, self.device)
        as_long = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.long, device=self.device)  # noqa: E731
        as_float = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=self.device)  # noqa: E731
        num_target = layout.num_markers
        self.target_slots = as_long(inverse[:num_target])
        self.target_distances = as_float(layout.distances)
        self.target_offsets = as_float(layout.offsets) if np.any(layout.offsets) else None
        self.input_distances = as_float(self.input_layout.distances)
        self.input_offsets = as_float(self.input_layout.offsets) if np.any(self.input_layout.offsets) else None
        if self.placement is not None:
            self.candidate_slots = as_long(inverse[num_target:].reshape(self.placement.candidates.shape))
            self.candidate_counts = as_long(self.placement.counts)
            self.canonical_slots = as_long(self._canonical_slots()) if randomization.canonical_share > 0 else None
        if self.wide is not None:
            self.wide.bind(lambda ids: np.searchsorted(query, ids), self.target_slots, self.target_offsets)
        self.joint_ids = as_long([body.joint_index(n) for n in layout.joints])
        self.joint_perm = mirror_label_permutation(body.joint_names)
        self.renderer = DepthRenderer(self.config.render, self.device)
        self.landmark_labels = layout.landmark_labels
        self.input_labels = self.input_layout.marker_labels

    @property
    def cloud_capacity(self) -> int:
        return self.input_layout.num_markers + self.config.corruption.max_ghosts

    # ------------------------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, timings: dict | None = None) -> SynthBatch:
        timer = StageTimer(timings, self.device)
        with timer("motion"):
            frames = self.motion.sample(batch_size, self.rng)
        return self.synthesize(frames, timings)

    def synthesize(self, frames: MotionFrames, timings: dict | None = None) -> SynthBatch:
        """Augment, skin, corrupt and render given body parameters (one sample per frame)."""
        config, timer, dev = self.config, StageTimer(timings, self.device), self.device
        with timer("augment"):
            betas = _fit_betas(torch.as_tensor(frames.betas, dtype=torch.float32, device=dev), self.body.num_betas)
            pose = torch.as_tensor(frames.poses, dtype=torch.float32, device=dev).reshape(-1, self.body.num_joints, 3)
            trans = torch.as_tensor(frames.trans, dtype=torch.float32, device=dev)
            betas, shape_augmented = augment_shape(betas, config.augment, self.gen)
            pelvis_rest = self.skinner.rest_joints(betas)[:, 0]
            pose, trans, flipped, yaw = augment_pose(pose, trans, pelvis_rest, config.augment, self.joint_perm,
                                                     self.gen)
        with timer("lbs"):
            need_rot = self.target_offsets is not None or self.input_offsets is not None or self.wide is not None
            joints, verts, normals, rot = self.skinner.forward(betas, pose, trans, blended_rotations=need_rot)
            placed = None
            if self.wide is None:
                pick = lambda t, slots: None if t is None else t[:, slots]  # noqa: E731
                slots = self.target_slots
                markers = markers_on_skin(verts[:, slots], normals[:, slots], self.target_distances,
                                          self.target_offsets, pick(rot, slots))
                present = torch.ones(markers.shape[:2], dtype=torch.bool, device=dev)
            else:  # this subject's own placement: inputs and targets are its markers
                slots, offsets, present, placed = self.wide.draw(len(betas), self.gen)
                take = lambda t: t[torch.arange(len(betas), device=dev)[:, None], slots]  # noqa: E731
                markers = markers_on_skin(take(verts), take(normals), self.target_distances, offsets, take(rot))
            targets_world = torch.cat([markers, joints[:, self.joint_ids]], dim=1)
            if self.placement is None:
                inputs = markers
            else:
                inputs, present = self._randomized_inputs(verts, normals, rot)
                inputs, present = self._canonical_rows(inputs, present, markers)
        with timer("corruption"):
            bad = corrupt(inputs, present, config.corruption, self.gen)
            cloud, mask, labels = self._assemble_cloud(bad)
        with timer("normalization"):
            centre, scale = normalization_params(cloud, mask)
            cloud_norm = normalize(cloud, centre, scale)
            targets_norm = normalize(targets_world, centre, scale)
        targets_uv = view_coordinates(targets_norm)[..., :2]
        in_view = ((targets_norm >= 0) & (targets_norm <= 1)).all(dim=-1)
        if config.render_views:
            with timer("rendering"):
                depth = self.renderer(cloud_norm)
            with timer("heatmap_profiles"):
                heatmap_x, heatmap_y = gaussian_profiles(uv_to_pixels(targets_uv, config.render.resolution),
                                                         config.render.resolution, config.sigma)
        else:  # a point model: the views are never looked at
            views, count = targets_uv.shape[1], targets_norm.shape[0]
            depth = torch.zeros((count, views, 0, 0), device=dev)
            heatmap_x = heatmap_y = torch.zeros((count, views, targets_norm.shape[1], 0), device=dev)
        batch = len(betas)
        long = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.long, device=dev)  # noqa: E731
        return SynthBatch(
            depth=depth, heatmap_x=heatmap_x, heatmap_y=heatmap_y, targets_norm=targets_norm,
            targets_world=targets_world,
            targets_uv=targets_uv, target_in_view=in_view, centre=centre, scale=scale, cloud=cloud, mask=mask,
            cloud_labels=labels, markers_clean=inputs, marker_present=present, marker_visible=bad.visible,
            betas=betas, poses=pose,
            trans=trans, flipped=flipped, shape_augmented=shape_augmented, yaw=yaw, occluded=bad.occluded,
            ghosts=bad.ghost_count, shifted=bad.shifted, clip=long(frames.clip), frame=long(frames.frame),
            weights=_frame_weights(frames, batch, dev), landmark_labels=list(self.landmark_labels),
            input_labels=list(self.input_labels), num_markers=self.layout.num_markers, placed=placed)

    # ------------------------------------------------------------------------------------ helpers
    def _randomized_inputs(self, verts, normals, rot):
        """A random subset of the input layout, each marker on a random nearby vertex."""
        batch, dev = verts.shape[0], verts.device
        count = self.input_layout.num_markers
        low, high = (min(max(c, 1), count) for c in self.config.layout_randomization.count)
        chosen = random_subset(torch.ones((batch, count), dtype=torch.bool, device=dev),
                               uniform_int(low, high, batch, self.gen, dev), self.gen)
        which = (torch.rand((batch, count), generator=self.gen, device=dev) * self.candidate_counts).long()
        which = torch.minimum(which, self.candidate_counts - 1)  # rand < 1, but float rounding
        slots = self.candidate_slots[torch.arange(count, device=dev), which]  # (B, M_in)
        take = lambda t: t[torch.arange(batch, device=dev)[:, None], slots]  # noqa: E731
        markers = markers_on_skin(take(verts), take(normals), self.input_distances, self.input_offsets,
                                  None if rot is None else take(rot))
        return markers, chosen

    def _canonical_slots(self) -> list[int]:
        """For each canonical marker, the input-layout slot of the same label."""
        slot = {label: i for i, label in enumerate(self.input_layout.marker_labels)}
        missing = [label for label in self.layout.marker_labels if label not in slot]
        if missing:
            raise ValueError(f"layout_randomization.canonical_share needs every marker of layout "
                             f"'{self.layout.name}' in the randomization layout '{self.input_layout.name}'; "
                             f"missing: {', '.join(missing)}")
        return [slot[label] for label in self.layout.marker_labels]

    def _canonical_rows(self, inputs, present, canonical):
        """Replace a ``canonical_share`` of the samples by the canonical markers, each in the input
        slot of its label (so the cloud's labels stay input-layout labels)."""
        if self.canonical_slots is None:
            return inputs, present
        batch, dev = inputs.shape[0], inputs.device
        rows = torch.rand(batch, generator=self.gen, device=dev) < self.config.layout_randomization.canonical_share
        own_inputs = inputs.clone()
        own_inputs[:, self.canonical_slots] = canonical
        own_present = torch.zeros_like(present)
        own_present[:, self.canonical_slots] = True
        return (torch.where(rows[:, None, None], own_inputs, inputs),
                torch.where(rows[:, None], own_present, present))

    def _assemble_cloud(self, bad):
        """Real visible markers and ghosts, shuffled with the real points first, NaN padded."""
        batch, num_markers = bad.visible.shape
        dev = bad.markers.device
        points = torch.cat([bad.markers, bad.ghosts], dim=1)
        valid = torch.cat([bad.visible, bad.ghost_valid], dim=1)
        marker_ids = torch.arange(num_markers, device=dev).expand(batch, -1)
        labels = torch.cat([marker_ids, torch.full_like(bad.ghost_valid, GHOST_LABEL, dtype=torch.long)], dim=1)
        keys = torch.rand(valid.shape, generator=self.gen, device=dev) + (~valid).float() * 2.0
        order = keys.argsort(dim=1)
        points = torch.gather(points, 1, order[..., None].expand(-1, -1, 3))
        valid = torch.gather(valid, 1, order)
        labels = torch.where(valid, torch.gather(labels, 1, order), torch.full_like(labels, PAD_LABEL))
        points = torch.where(valid[..., None], points, torch.full_like(points, float("nan")))
        return points, valid, labels


def _frame_weights(frames: MotionFrames, batch: int, device) -> torch.Tensor:
    """The frames' loss weights (ones for frame sources that carry none)."""
    weights = getattr(frames, "weights", None)
    if weights is None:
        return torch.ones(batch, device=device)
    return torch.as_tensor(np.asarray(weights), dtype=torch.float32, device=device).reshape(batch)


def _fit_betas(betas: torch.Tensor, num_betas: int) -> torch.Tensor:
    """Pad with zeros / truncate the corpus' shape vectors to the body's dimension."""
    if betas.shape[1] >= num_betas:
        return betas[:, :num_betas]
    return torch.nn.functional.pad(betas, (0, num_betas - betas.shape[1]))
