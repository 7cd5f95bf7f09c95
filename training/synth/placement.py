"""Marker placement as wide as real subjects (issue 23): every sample a new subject's placement.

A lab places each marker by hand, so its site differs between subjects and sessions by a few
centimetres, independently on the two sides. The CMU set tells left from right by putting the
thigh, shin and forearm markers at different heights on the two sides, and real takes have those
heights reversed as often as not (issue 23: LTHI/RTHI at 0.72/0.59 of the thigh on CMU subject 2
against 0.50/0.68 in the layout). A network trained on the layout's own sites learns "the higher
thigh marker is the left one" and swaps the legs of such subjects. Here, with probability
``PlacementConfig.prob`` per sample:

* each along-segment marker (``along_segment``: marker, from joint, to joint) moves to the rest
  vertex at a fraction t ~ U(``along_range``) of its segment, drawn per marker (either side
  higher), on the same side of the limb as the layout's vertex (``SegmentSites``);
* every marker slides in the skin's tangent plane by a Gaussian offset (``skin_offset_sigma``,
  clamped to ``skin_offset_max``) in the rest frame, carried by the skinning rotation (the layout's
  own offsets ride the same way, ``lbs_torch.markers_on_skin``). Samples are single frames, so
  this also stands for soft-tissue wobble;
* each along-segment marker is missing from the input with ``missing_prob`` (its target stays:
  the network still answers where it would be).

Inputs and targets are the same moved markers: they are where this subject wears them, and the
labels a real take is scored on are those points. Joints do not move.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from noisetail_addon.core.body import BodyModel, vertex_normals
from noisetail_addon.core.layouts import Layout

from .config import PlacementConfig

SEGMENT_BINS = 24  # sites kept along a segment (the mesh has a vertex every 1-3 cm there; see SegmentSites)
# A site on the segment is on the layout marker's side of the limb: within this angle of the marker's
# direction about the segment axis (ours: the thigh marker stays lateral-front, it does not wrap round).
MAX_SITE_ANGLE_DEG = 25.0
# ... and facing outwards (rest normal within 60 degrees of the radial direction), not in a crease.
MIN_OUTWARD_COSINE = 0.5


class SegmentSites:
    """For each along-segment marker of ``layout``, ``SEGMENT_BINS`` rest vertices on the marker's
    side of its limb, the nearest to evenly spaced fractions of ``along_range``. The body's mesh is
    coarse there (a vertex every 1-3 cm in the marker's wedge), so a drawn fraction t takes the site
    of its bin plus the rest offset ``(t - site_t) * axis`` along the segment: t is then exact.

    ``markers`` (K,) layout marker indices, ``vertices`` / ``site_t`` (K, SEGMENT_BINS) the sites
    and the fractions of a marker there, ``axis`` (K, 3) the rest segment (end - start joint),
    ``fractions`` (K,) the layout's own markers' fractions (all on the rest body)."""

    def __init__(self, body: BodyModel, layout: Layout, config: PlacementConfig):
        rest = body.v_template
        normals = vertex_normals(rest[None], body.faces)[0]
        joints = body.J_template
        dominant = np.argmax(body.weights, axis=1)
        low, high = config.along_range
        centres = low + (np.arange(SEGMENT_BINS) + 0.5) * (high - low) / SEGMENT_BINS
        labels = layout.marker_labels
        markers, vertices, site_t, axes, fractions = [], [], [], [], []
        for label, start, end in config.along_segment:
            if label not in labels:
                continue  # a layout without this marker has nothing to move
            for joint in (start, end):
                if joint not in body.joint_names:
                    raise ValueError(f"placement.along_segment: '{label}' names joint '{joint}', which body "
                                     f"'{body.name}' does not have (joints: {', '.join(body.joint_names)})")
            index = labels.index(label)
            a, c = joints[body.joint_index(start)], joints[body.joint_index(end)]
            axis = c - a
            rel = rest - a
            t = rel @ axis / float(axis @ axis)
            radial = rel - t[:, None] * axis
            radius = np.linalg.norm(radial, axis=1).clip(min=1e-9)
            own = int(layout.vertex_ids[index])
            on_side = (radial @ (radial[own] / radius[own])) / radius
            outward = np.einsum("vc,vc->v", normals, radial) / radius
            limb = np.isin(dominant, [body.joint_index(start), body.joint_index(end)])
            ok = np.flatnonzero(limb & (on_side >= math.cos(math.radians(MAX_SITE_ANGLE_DEG)))
                                & (outward >= MIN_OUTWARD_COSINE))
            if len(ok) == 0:
                raise ValueError(f"placement.along_segment: no vertex of body '{body.name}' lies on the "
                                 f"{start}->{end} segment on marker '{label}'s side")
            sites = ok[np.abs(t[ok][None, :] - centres[:, None]).argmin(axis=1)]
            # The fraction of the marker itself at each site (vertex + stand-off along the normal + the
            # layout's offset), so that a drawn fraction is the marker's, not its vertex's.
            point = rest[sites] + layout.distances[index] * normals[sites] + layout.offsets[index]
            markers.append(index)
            vertices.append(sites)
            site_t.append((point - a) @ axis / float(axis @ axis))
            axes.append(axis)
            own_point = rest[own] + layout.distances[index] * normals[own] + layout.offsets[index]
            fractions.append(float((own_point - a) @ axis / float(axis @ axis)))
        count = len(markers)
        self.markers = np.asarray(markers, dtype=np.int64)
        self.vertices = np.asarray(vertices, dtype=np.int64).reshape(count, SEGMENT_BINS)
        self.site_t = np.asarray(site_t, dtype=np.float64).reshape(count, SEGMENT_BINS)
        self.axis = np.asarray(axes, dtype=np.float64).reshape(count, 3)
        self.fractions = np.asarray(fractions)


class WidePlacement:
    """Draws a new placement per sample (see the module docstring). ``query_vertices`` are the rest
    vertices it needs skinned beyond the layout's own; ``bind(slot_of)`` maps them to skinner slots."""

    def __init__(self, body: BodyModel, layout: Layout, config: PlacementConfig, device):
        self.config, self.device = config, torch.device(device)
        self.sites = SegmentSites(body, layout, config)
        self.num_markers = layout.num_markers
        self.layout_vertices = np.asarray(layout.vertex_ids, dtype=np.int64)
        self.rest_normals = vertex_normals(body.v_template[None], body.faces)[0]

    @property
    def query_vertices(self) -> np.ndarray:
        return self.sites.vertices.reshape(-1)

    def bind(self, slot_of, layout_slots: torch.Tensor, layout_offsets: torch.Tensor | None) -> None:
        """``slot_of`` (vertex ids -> skinner slots), the layout markers' slots and rest offsets."""
        as_long = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.long, device=self.device)  # noqa: E731
        as_float = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=self.device)  # noqa: E731
        self.layout_slots = layout_slots
        self.layout_offsets = (layout_offsets if layout_offsets is not None
                               else torch.zeros((self.num_markers, 3), device=self.device))
        self.moved = as_long(self.sites.markers)
        self.site_slots = as_long(slot_of(self.sites.vertices))  # (K, SEGMENT_BINS)
        self.site_t = as_float(self.sites.site_t)
        self.axis = as_float(self.sites.axis)
        # Rest normals of every candidate site per marker: the layout's vertex in column 0, the
        # along-segment sites after it (a marker's tangent plane is its chosen vertex's).
        normals = np.repeat(self.rest_normals[self.layout_vertices][:, None], 1 + SEGMENT_BINS, axis=1)
        normals[self.sites.markers, 1:] = self.rest_normals[self.sites.vertices]
        self.site_normals = as_float(normals)  # (M, 1 + SEGMENT_BINS, 3)

    def draw(self, batch: int, gen: torch.Generator):
        """-> slots (B, M), rest offsets (B, M, 3), input present (B, M), placed (B,) bool."""
        cfg, dev, num = self.config, self.device, self.num_markers
        placed = torch.rand(batch, generator=gen, device=dev) < cfg.prob
        low, high = cfg.along_range
        where = torch.rand((batch, len(self.moved)), generator=gen, device=dev)  # (B, K): position in the range
        bins = (where * SEGMENT_BINS).long().clamp(max=SEGMENT_BINS - 1)  # rand < 1, but float rounding
        kept = torch.arange(len(self.moved), device=dev)
        along = (low + where * (high - low) - self.site_t[kept, bins])[..., None] * self.axis  # (B, K, 3)
        column = torch.zeros((batch, num), dtype=torch.long, device=dev)
        column[:, self.moved] = torch.where(placed[:, None], bins + 1, torch.zeros_like(bins))
        slots = self.layout_slots.expand(batch, -1).clone()
        slots[:, self.moved] = torch.where(placed[:, None], self.site_slots[kept, bins], slots[:, self.moved])
        normal = self.site_normals[torch.arange(num, device=dev)[None], column]  # (B, M, 3)
        slide = torch.randn((batch, num, 3), generator=gen, device=dev) * cfg.skin_offset_sigma
        slide = slide - (slide * normal).sum(-1, keepdim=True) * normal  # in the tangent plane
        length = slide.norm(dim=-1, keepdim=True)
        slide = slide * (cfg.skin_offset_max / length.clamp(min=cfg.skin_offset_max))  # clamp the length
        slide[:, self.moved] += along
        offsets = self.layout_offsets + torch.where(placed[:, None, None], slide, torch.zeros_like(slide))
        missing = torch.rand((batch, len(self.moved)), generator=gen, device=dev) < cfg.missing_prob
        present = torch.ones((batch, num), dtype=torch.bool, device=dev)
        present[:, self.moved] = ~(missing & placed[:, None])
        return slots, offsets, present, placed
