"""Contact sheets of a prepared corpus: a few frames per clip, mesh and skeleton, source beside it.

Each clip is one tile: the source skeleton's mapped joints (points) at the middle frame, then the
retargeted body (mesh and bones) at a few frames seen from the front, then the middle frame from the
side. Every panel is turned about Y so that the body faces the viewer (its left on the image right);
joints are coloured by side - left green, right red - in both the source and the target, so a
left/right swap shows as green on the image left. Grey dots mark the floor (y = 0): a cross under
the pelvis, so that both the front and the side view show it as a line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel
from noisetail_addon.core.preview import BACKGROUND, Panel, render_panels

LEFT_COLOUR = (20, 160, 40)
RIGHT_COLOUR = (210, 40, 40)
CENTRE_COLOUR = (40, 40, 40)
FLOOR_COLOUR = (150, 150, 150)
TEXT_COLOUR = (0, 0, 0)
# Floor dots: a cross on y = 0 under the pelvis, this wide (metres) each way and this dense.
FLOOR_HALF_WIDTH = 0.7
FLOOR_DOTS = 15
FRAME_FRACTIONS = (0.15, 0.5, 0.85)
LABEL_HEIGHT = 9  # pixels of the caption strip above each tile (5-pixel glyphs, scaled 1)

# 3x5 glyphs, rows top to bottom, for captions (no font dependency).
_GLYPHS = {
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111", "A": "010101111101101", "B": "110101110101110",
    "C": "011100100100011", "D": "110101101101110", "E": "111100110100111", "F": "111100110100100",
    "G": "011100101101011", "H": "101101111101101", "I": "111010010010111", "J": "001001001101010",
    "K": "101101110101101", "L": "100100100100111", "M": "101111111101101", "N": "110101101101101",
    "O": "010101101101010", "P": "110101110100100", "Q": "010101101110011", "R": "110101110101101",
    "S": "011100010001110", "T": "111010010010010", "U": "101101101101111", "V": "101101101101010",
    "W": "101101111111101", "X": "101101010101101", "Y": "101101010010010", "Z": "111001010100111",
    "_": "000000000000111", "-": "000000111000000", ".": "000000000000010", " ": "000000000000000",
    ":": "000010000010000", "/": "001001010100100",
}


def draw_text(image: np.ndarray, text: str, x: int, y: int, colour=TEXT_COLOUR) -> None:
    """Write upper-cased ``text`` with the 3x5 glyphs at pixel (x, y) (top-left), clipped."""
    height, width = image.shape[:2]
    for k, char in enumerate(text.upper()):
        glyph = _GLYPHS.get(char, _GLYPHS[" "])
        for bit, on in enumerate(glyph):
            px, py = x + 4 * k + bit % 3, y + bit // 3
            if on == "1" and 0 <= px < width and 0 <= py < height:
                image[py, px] = colour


def _side_colour(name: str):
    return LEFT_COLOUR if name.startswith("left") else RIGHT_COLOUR if name.startswith("right") else CENTRE_COLOUR


def _facing_yaw(pelvis_rot: np.ndarray) -> np.ndarray:
    """The rotation about Y that turns the pelvis's forward (+Z) axis towards +Z (the viewer)."""
    forward = pelvis_rot[:, 2]
    angle = np.arctan2(forward[0], forward[2])
    c, s = np.cos(-angle), np.sin(-angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _floor_points() -> np.ndarray:
    line = np.linspace(-FLOOR_HALF_WIDTH, FLOOR_HALF_WIDTH, FLOOR_DOTS)
    zero = np.zeros_like(line)
    return np.concatenate([np.stack([line, zero, zero], 1), np.stack([zero, zero, line], 1)])


def _coloured_points(points: np.ndarray, names) -> list:
    groups = {}
    for p, name in zip(points, names):
        groups.setdefault(_side_colour(name), []).append(p)
    return [(np.array(v), colour) for colour, v in groups.items()]


@dataclass
class ClipView:
    """What a tile needs from one prepared clip."""

    title: str
    poses: np.ndarray
    trans: np.ndarray
    source_points: np.ndarray | None = None  # (F, K, 3), scaled and floored like the target
    source_names: tuple[str, ...] = ()


def clip_panels(body: BodyModel, clip: ClipView, fractions=FRAME_FRACTIONS, side_view: bool = True) -> list[Panel]:
    frames = len(clip.poses)
    picks = sorted({min(frames - 1, int(round(f * (frames - 1)))) for f in fractions})
    middle = picks[len(picks) // 2]
    out = body.forward(None, clip.poses[picks], clip.trans[picks], vertex_ids="all")
    parents = np.array(SMPL_PARENTS[1:])
    panels = []

    def target_panel(k: int, view: str) -> Panel:
        yaw = _facing_yaw(out.rotations[k, 0])
        centre = out.joints[k, 0] * [1, 0, 1]
        joints = (out.joints[k] - centre) @ yaw.T
        verts = (out.vertices[k] - centre) @ yaw.T
        bones = (joints[parents], joints[1:])
        points = _coloured_points(joints, SMPL_JOINT_NAMES) + [(_floor_points(), FLOOR_COLOUR)]
        return Panel(verts, body.faces, [bones], points, view=view)

    if clip.source_points is not None:
        k = picks.index(middle)
        yaw = _facing_yaw(out.rotations[k, 0])
        centre = out.joints[k, 0] * [1, 0, 1]
        src = (clip.source_points[middle] - centre) @ yaw.T
        points = _coloured_points(src, clip.source_names) + [(_floor_points(), FLOOR_COLOUR)]
        panels.append(Panel(points=points, view="front"))
    panels.extend(target_panel(k, "front") for k in range(len(picks)))
    if side_view:
        panels.append(target_panel(picks.index(middle), "side"))
    return panels


def render_tile(body: BodyModel, clip: ClipView, panel_size: int, fractions=FRAME_FRACTIONS,
                side_view: bool = True) -> np.ndarray:
    """One clip's panels in a row with its caption above (``fractions``, ``side_view``: ``clip_panels``)."""
    row = render_panels(clip_panels(body, clip, fractions, side_view), panel_size=panel_size)
    caption = np.empty((LABEL_HEIGHT, row.shape[1], 3), dtype=np.uint8)
    caption[:] = BACKGROUND
    draw_text(caption, clip.title, 2, 2)
    tile = np.concatenate([caption, row], axis=0)
    tile[:, -1] = 200  # a thin separator between tiles
    tile[-1, :] = 200
    return tile


def render_sheet(body: BodyModel, clips: list[ClipView], panel_size: int = 96, columns: int = 3,
                 progress=None, fractions=FRAME_FRACTIONS, side_view: bool = True) -> np.ndarray:
    """Tiles in a grid, ``columns`` clips per row."""
    tiles = []
    for clip in clips:
        tiles.append(render_tile(body, clip, panel_size, fractions, side_view))
        if progress is not None:
            progress()
    if not tiles:
        raise ValueError("no clips to draw")
    height = max(t.shape[0] for t in tiles)
    width = max(t.shape[1] for t in tiles)
    rows = []
    for start in range(0, len(tiles), columns):
        row = np.empty((height, width * columns, 3), dtype=np.uint8)
        row[:] = BACKGROUND
        for k, tile in enumerate(tiles[start:start + columns]):
            row[:tile.shape[0], k * width:k * width + tile.shape[1]] = tile
        rows.append(row)
    return np.concatenate(rows, axis=0)
