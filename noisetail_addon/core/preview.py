"""Dependency-free preview images: a small z-buffered triangle rasterizer and a PNG writer.

Used by the CLI (body and solve previews) so that pictures need neither matplotlib nor Blender.
Orthographic views of the core frame (Y up): "front" looks along -Z (the body faces +Z, so we see
its front, its left on the image right), "side" looks along -X (the body's left side).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BACKGROUND = (250, 250, 250)
SKIN = np.array([206, 170, 150], dtype=np.float64)
BONE_COLOUR = (30, 60, 200)
MARKER_COLOUR = (220, 30, 30)
LIGHT_DIRECTION = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])
AMBIENT = 0.35
# Depth slack (metres) for drawing points on the surface: markers stand ~1 cm off the skin.
OCCLUSION_TOLERANCE = 0.03
# View name -> (image-right axis, image-up axis, towards-viewer axis) as rows of a rotation.
VIEWS = {
    "front": np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
    "side": np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]]),
    "back": np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]),
    "top": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
}


@dataclass
class Panel:
    """One orthographic view: a mesh (optional), bone segments, and marker dots."""

    vertices: np.ndarray | None = None  # (V, 3)
    faces: np.ndarray | None = None  # (F, 3)
    segments: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (K,3) starts, ends
    points: list[tuple[np.ndarray, tuple[int, int, int]]] = field(default_factory=list)  # (P,3), colour
    view: str = "front"
    title: str = ""


def render_panels(panels: list[Panel], panel_size: int = 360, margin: float = 0.06) -> np.ndarray:
    """Render panels side by side with one shared scale (so sizes compare). Returns (H, W, 3) uint8."""
    projected = []
    for panel in panels:
        rot = VIEWS[panel.view]
        clouds = [p for p, _ in panel.points] + [s for seg in panel.segments for s in seg]
        if panel.vertices is not None:
            clouds.append(panel.vertices)
        all_pts = np.concatenate([np.asarray(c).reshape(-1, 3) for c in clouds]) @ rot.T
        projected.append((rot, all_pts.min(0), all_pts.max(0)))
    extent = max((hi - lo)[:2].max() for _, lo, hi in projected)
    scale = panel_size * (1 - 2 * margin) / max(extent, 1e-9)
    images = []
    for panel, (rot, lo, hi) in zip(panels, projected):
        centre = (lo + hi) / 2
        image = np.empty((panel_size, panel_size, 3), dtype=np.uint8)
        image[:] = BACKGROUND

        def to_pixels(pts):
            local = (np.asarray(pts).reshape(-1, 3) @ rot.T) - centre
            return np.stack([panel_size / 2 + local[:, 0] * scale, panel_size / 2 - local[:, 1] * scale, local[:, 2]], -1)

        depth = np.full(panel_size * panel_size, -np.inf)
        if panel.vertices is not None and panel.faces is not None:
            depth = _rasterize(image, to_pixels(panel.vertices), np.asarray(panel.faces), panel.vertices @ rot.T)
        for starts, ends in panel.segments:
            for a, b in zip(to_pixels(starts), to_pixels(ends)):
                _draw_line(image, a[:2], b[:2], BONE_COLOUR, width=2)
        for pts, colour in panel.points:
            for p in to_pixels(pts):
                col, row = int(round(p[0])), int(round(p[1]))
                inside = 0 <= col < panel_size and 0 <= row < panel_size
                # Points hidden behind the surface (markers on the far side) are not drawn.
                if inside and p[2] >= depth[row * panel_size + col] - OCCLUSION_TOLERANCE:
                    _draw_disk(image, p[:2], 3, colour)
        images.append(image)
    return np.concatenate(images, axis=1)


def _rasterize(image: np.ndarray, pix: np.ndarray, faces: np.ndarray, view_space: np.ndarray) -> np.ndarray:
    """Flat-shaded, z-buffered triangles, vectorised over (triangle, covered pixel) pairs.

    Returns the flat depth buffer (towards the viewer is larger; -inf where empty)."""
    height, width = image.shape[:2]
    tri = pix[faces]  # (F, 3, 3): x, y, depth
    edge1 = view_space[faces[:, 1]] - view_space[faces[:, 0]]
    edge2 = view_space[faces[:, 2]] - view_space[faces[:, 0]]
    normal = np.cross(edge1, edge2)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    facing = normal[:, 2] > 0
    tri, normal = tri[facing], normal[facing]
    lo = np.clip(np.floor(tri[:, :, :2].min(1)).astype(int), 0, [width - 1, height - 1])
    hi = np.clip(np.ceil(tri[:, :, :2].max(1)).astype(int), 0, [width - 1, height - 1])
    size = hi - lo + 1
    counts = size[:, 0] * size[:, 1]
    tri_id = np.repeat(np.arange(len(tri)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    px = lo[tri_id, 0] + local % size[tri_id, 0] + 0.5
    py = lo[tri_id, 1] + local // size[tri_id, 0] + 0.5
    a, b, c = tri[tri_id, 0], tri[tri_id, 1], tri[tri_id, 2]
    denom = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    denom = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    w0 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / denom
    w1 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / denom
    w2 = 1 - w0 - w1
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    depth = w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2]
    tri_id, px, py, depth = tri_id[inside], px[inside].astype(int), py[inside].astype(int), depth[inside]
    pixel = py * width + px
    order = np.lexsort((-depth, pixel))  # nearest (largest depth toward viewer) first per pixel
    pixel, tri_id = pixel[order], tri_id[order]
    first = np.concatenate([[True], pixel[1:] != pixel[:-1]])
    shade = AMBIENT + (1 - AMBIENT) * np.clip(normal[tri_id[first]] @ LIGHT_DIRECTION, 0, 1)
    flat = image.reshape(-1, 3)
    flat[pixel[first]] = np.clip(SKIN[None] * shade[:, None], 0, 255).astype(np.uint8)
    depth_buffer = np.full(height * width, -np.inf)
    depth_buffer[pixel[first]] = depth[order][first]
    return depth_buffer


def _draw_disk(image: np.ndarray, centre, radius: int, colour) -> None:
    h, w = image.shape[:2]
    cx, cy = int(round(centre[0])), int(round(centre[1]))
    ys, xs = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    keep = xs ** 2 + ys ** 2 <= radius ** 2
    xs, ys = xs[keep] + cx, ys[keep] + cy
    ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    image[ys[ok], xs[ok]] = colour


def _draw_line(image: np.ndarray, a, b, colour, width: int = 1) -> None:
    steps = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) + 1
    for t in np.linspace(0, 1, steps):
        _draw_disk(image, (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t), width // 2, colour)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as an 8-bit RGB PNG (zlib only)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = image.shape[:2]
    raw = b"".join(b"\x00" + image[row].tobytes() for row in range(height))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
