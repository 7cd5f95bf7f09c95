"""C3D reader and writer in pure numpy + struct.

Why our own: the pure-Python ``c3d`` package (0.6) asserts on CMU files whose header
declares analog data that the file does not contain, and ezc3d is a compiled extension we
would have to build and bundle per platform and Python version for Blender. We only need
the 3D points, so a small reader that never touches analog data is the robust choice.

Layout (all offsets in 512-byte blocks, numbers 1-based): block 1 is the header, the
parameter section starts at the block named by header byte 1, the data at the block named
by header word 9. Each frame holds N points of (x, y, z, residual word) followed by the
analog samples of that frame, which we skip. Number formats depend on the processor byte of
the parameter section: Intel (little-endian IEEE), DEC (little-endian integers, VAX F
floats) or MIPS (big-endian IEEE). POINT:SCALE < 0 means float32 coordinates; > 0 means
int16 coordinates to multiply by the scale.

How the reader follows the C3D User Guide (c3d.org) where files disagree with themselves:

- Residual word. A point is missing when its fourth word, read as a signed 16-bit integer,
  is negative. Float files store that integer as a float, so 65535.0 (0xFFFF, how Vicon and
  Qualisys write gaps at (0, 0, 0)) is -1: missing. A point whose three coordinates are NaN
  is missing whatever its residual (Vicon writes model outputs it could not compute so).
- Frame layout. POINT:USED is the number of points per frame; the header's word 2 is a copy
  that "must always be identical". The analog words per frame are header word 3, which
  should equal ANALOG:USED x ANALOG:RATE / POINT:RATE. Writers get one or the other wrong
  (Kyowa Dengyo: POINT:USED 12, header and labels 11; MotionMonitor: header 16 analog
  words, parameters 112; evart: ANALOG:RATE / POINT:RATE is not an integer, the header's
  476 is right). The data section's size decides: the layout whose frames fill it exactly
  (up to one 512-byte block of padding) wins, and a warning names the field that was wrong.
  When none fills it (a cut file) the candidates are compared on the data itself (the
  residual words of float files are integers; points move little from frame to frame).
- Frame count. POINT:LONG_FRAMES, then POINT:FRAMES (read as unsigned when it is int16, or
  float), TRIAL:ACTUAL_START_FIELD / END_FIELD (two unsigned 16-bit words each: low +
  65536 x high), then the header's first / last frame; again the count that fills the data
  section wins, a 16-bit count that wrapped past 65535 is recovered from the data size, and
  frames the declared count promises but the file does not hold are counted as truncated
  (``SKIP_TRUNCATED``) with a warning.
- POINT:SCALE and POINT:RATE are the parameters; the header copies are used when the
  parameter is absent, and a disagreement is reported. The data start is header word 9
  (POINT:DATA_START when the header's is impossible).
- POINT:UNITS: 'mm', 'cm', 'm' or spelled out, also truncated by a short field ('mete').
  Absent: millimetres (the C3D default). A take whose subject would be absurdly small or
  large in the declared units (metres labelled millimetres: a subject 1.8 mm tall) is read
  in the units that make it plausible, with a warning (``units=`` forces the file's units).
- Up axis. POINT:Y_SCREEN names the axis drawn bottom-to-top on screen (+X, -Y, +Z, ...);
  for the usual front view that is the vertical, but some writers describe a top view
  (ART: X_SCREEN +X, Y_SCREEN +Y for Z-up data, so the vertical is X_SCREEN x Y_SCREEN,
  the axis out of the screen), and Phoenix stores X-up data under Y_SCREEN +Z. The data
  decide when they clearly disagree with Y_SCREEN: head markers above feet markers (by
  label), or a floor (nearly all points on one side of 0 along an axis, the lowest near it:
  labs put the origin on the floor) on an axis that carries the subject's largest per-frame
  extent while Y_SCREEN's axis has neither. Where the metadata is silent the vertical comes
  from the same evidence (default +Z), with a warning. Any signed axis is turned to +Z (or
  +Y) by a proper rotation before the usual conversion to core; ``source_vertical`` records it.
- Non-marker entries. A take holds what was measured. Model outputs stored as POINT entries
  are not marker positions: those listed by POINT:ANGLES, FORCES, MOMENTS, POWERS, SCALARS,
  REACTIONS, MODELED_MARKERS and whatever POINT:TYPE_GROUPS names, and the segment frames no
  group lists (Plug-in Gait's PELO/PELA/PELL/PELP ...: ``SEGMENT_FRAME_SPELLINGS``). They are
  left out of the take and listed in ``MarkerTake.non_markers`` by group
  (``keep_non_markers=True`` reads them as points); they never invalidate a frame.
- A file none of whose points is measured (every residual word negative, every coordinate
  0: the suite's 16bitanalog.c3d, "does not contain any valid 3D data points") is refused by
  name, like a file of analog data only: there is nothing to solve.

What we read: points, POINT:LABELS (+LABELS2, ...), the settings above, the first frame
(TRIAL:ACTUAL_START_FIELD, else the header's). The data section is read in chunks straight
into the take's float64 array: memory stays at about one copy of the points.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import axes
from .take import (SKIP_TRUNCATED, SUBJECT_MARKERS, MarkerTake, TakeReadError, assemble_take, checked_units,
                   plausible_units, strip_subject_prefix)

BLOCK_BYTES = 512
HEADER_MAGIC = 0x50  # header byte 2 (also the second byte of the parameter section)
PROCESSOR_INTEL = 84
PROCESSOR_DEC = 85
PROCESSOR_MIPS = 86
PROCESSOR_NAMES = {"intel": PROCESSOR_INTEL, "dec": PROCESSOR_DEC, "mips": PROCESSOR_MIPS}

# Plausible |POINT:SCALE|. Float files use it only for residuals; int16 files multiply every
# coordinate by it, and int16 * scale must span a capture volume (0.1 mm .. 1 km steps).
MIN_ABS_POINT_SCALE = 1e-6
MAX_ABS_POINT_SCALE = 1e4

DEFAULT_UNITS = "mm"          # C3D convention when POINT:UNITS is absent
DEFAULT_VERTICAL = "+Z"       # most labs (Vicon, Qualisys, CMU) are Z up
MAX_LABELS_PER_PARAMETER = 255  # parameter dimensions are single bytes
MAX_PARAMETER_DATA_BYTES = 32000  # a record's next-offset is int16
MAX_PARAMETER_BLOCKS = 255    # the parameter section's block count is one byte

# Parameter data type codes.
TYPE_CHAR, TYPE_BYTE, TYPE_INT16, TYPE_FLOAT = -1, 1, 2, 4

# Header field byte offsets (word k of the header starts at byte 2 * (k - 1)).
HEADER_POINT_COUNT = 2
HEADER_ANALOG_WORDS = 4     # analog samples per 3D frame, all channels together
HEADER_FIRST_FRAME = 6
HEADER_LAST_FRAME = 8
HEADER_SCALE = 12
HEADER_DATA_START = 16
HEADER_RATE = 20

# Residual words written for present / missing points.
RESIDUAL_PRESENT = 0.0
RESIDUAL_MISSING = -1.0
FLOAT_FORMAT_SCALE = -1.0  # negative: float data; magnitude scales residuals (ours are 0/-1)

# POINT parameters listing entries that are not marker positions (Vicon Plug-in Gait and
# others); POINT:TYPE_GROUPS may name more.
NON_MARKER_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS",
                     "MODELED_MARKERS", "MODELLED_MARKERS", "VIRTUAL_MARKERS")
MARKER_GROUPS = ("MARKERS", "LABELS")

# Segment frames: a model's output of one segment's pose as four virtual points, its origin
# and one point along each of three axes. No POINT group lists them (Vicon writes none), so
# they are known by their names, and only as a complete set of four for one segment name:
# - Vicon Plug-in Gait / BodyBuilder "bones": <segment>O, A, L, P (Origin, Anterior, Lateral,
#   Proximal; PELO, PELA, PELL, PELP, LFEO, ..., and pyCGM2's PELVIS_CGM_2.4O ...), as
#   Vicon lists them (docs.vicon.com/display/Nexus215/Plug-in+Gait+bones);
# - BodyBuilder axis points spelled out: o_, x_, y_, z_<segment> (sample_11's trunk model)
#   and ORIGIN, AXISX, AXISY, AXISZ<segment> (sample_33's Oxford Foot Model).
# Each spelling: (role affixes, the affixes are suffixes, shortest segment name).
SEGMENT_FRAME_GROUP = "SEGMENT_FRAMES"
SEGMENT_FRAME_SPELLINGS = (
    (("O", "A", "L", "P"), True, 3),   # Vicon's segment codes are three letters (PEL, LFE, HED)
    (("o_", "x_", "y_", "z_"), False, 1),
    (("ORIGIN", "AXISX", "AXISY", "AXISZ"), False, 1),
)

# Units spelled out, for truncated POINT:UNITS fields ('mete' in a 4-character field).
UNIT_WORDS = {"millimeters": "mm", "millimetres": "mm", "centimeters": "cm", "centimetres": "cm",
              "meters": "m", "metres": "m"}
MIN_TRUNCATED_UNIT = 3

# A data section may end with up to one block of padding after the last frame.
DATA_PADDING_BYTES = BLOCK_BYTES
READ_CHUNK_BYTES = 1 << 20         # the data section is read this much at a time
SAMPLE_FRAMES = 200                # frames sampled for the units / up-axis evidence
ALIGNMENT_FRAMES = 64              # frames decoded to compare candidate layouts

# Marker names (prefix stripped, upper case) that tell head from feet.
HEAD_NAMES = ("HEAD", "TOP", "C7", "HEADTOP", "HEAD_TOP")   # the whole name
HEAD_PARTS = ("HEAD", "FHD", "BHD")                         # contained (LFHD, Human1:HEAD)
FOOT_PARTS = ("TOE", "HEE", "ANK", "MT1", "MT5", "MT_1", "MT_5", "MTH", "FOOT")
FOOT_ENDS = ("FOO",)                                        # ART's LFOO / RFOO


@dataclass(frozen=True)
class _NumberFormat:
    """How one processor type stores int16 and float32."""

    processor: int
    int16: np.dtype
    float32: np.dtype
    vax_floats: bool

    @classmethod
    def for_processor(cls, processor: int) -> _NumberFormat:
        if processor == PROCESSOR_MIPS:
            return cls(processor, np.dtype(">i2"), np.dtype(">f4"), vax_floats=False)
        return cls(processor, np.dtype("<i2"), np.dtype("<f4"), vax_floats=processor == PROCESSOR_DEC)

    def ints(self, raw: bytes | np.ndarray) -> np.ndarray:
        return np.frombuffer(memoryview(raw).cast("B"), dtype=self.int16).astype(np.int64)

    def floats(self, raw: bytes | np.ndarray) -> np.ndarray:
        """Decode float32 values to float64."""
        raw = np.frombuffer(memoryview(raw).cast("B"), dtype=np.uint8)
        if not self.vax_floats:
            return raw.view(self.float32).astype(np.float64)
        # VAX F: the 16-bit word holding sign/exponent comes first, and the value is 1/4 of
        # the IEEE number with the same bits (bias 128 with a 0.1f mantissa vs 127 with 1.f).
        words = raw.reshape(-1, 2, 2)[:, ::-1].reshape(-1)
        values = words.view("<f4").astype(np.float64) / 4.0
        quads = raw.reshape(-1, 4)
        exponent_zero = ((quads[:, 1] & 0x7F) == 0) & ((quads[:, 0] & 0x80) == 0)
        values[exponent_zero] = 0.0  # VAX exponent 0 is zero (or reserved), never a denormal
        return values

    def encode_ints(self, values) -> bytes:
        return np.asarray(values, dtype=np.int64).astype(self.int16).tobytes()

    def encode_floats(self, values) -> bytes:
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if not self.vax_floats:
            return values.astype(self.float32).tobytes()
        ieee = (values * 4.0).astype("<f4").view(np.uint8).reshape(-1, 2, 2)[:, ::-1]
        out = np.ascontiguousarray(ieee).reshape(-1, 4)
        out[values == 0.0] = 0
        return out.tobytes()


@dataclass
class _Parameter:
    type_code: int
    dims: tuple[int, ...]
    raw: bytes

    def strings(self) -> list[str]:
        """Char arrays: first dimension is the string length, the rest index strings."""
        if self.type_code != TYPE_CHAR:
            return []
        if len(self.dims) <= 1:
            return [self.raw.decode("latin-1").rstrip(" \x00")]
        length = self.dims[0]
        if length == 0:
            return []
        return [self.raw[i:i + length].decode("latin-1").rstrip(" \x00")
                for i in range(0, len(self.raw), length)]

    def numbers(self, number_format: _NumberFormat) -> np.ndarray:
        if self.type_code == TYPE_FLOAT:
            return number_format.floats(self.raw)
        if self.type_code == TYPE_INT16:
            return number_format.ints(self.raw).astype(np.float64)
        if self.type_code == TYPE_BYTE:
            return np.frombuffer(self.raw, dtype=np.uint8).astype(np.float64)
        return np.zeros(0)


def _read_parameters(data: bytes, start: int, number_format: _NumberFormat, path) -> dict[str, _Parameter]:
    """Walk the parameter records from `start` (the section's first byte) -> 'GROUP:NAME' map."""
    # Stop at the section's declared end; some writers leave the block count at 0.
    declared_end = start + data[start + 2] * BLOCK_BYTES if data[start + 2] else len(data)
    group_names: dict[int, str] = {}
    by_group_id: list[tuple[int, str, _Parameter]] = []

    def need(end: int, what: str) -> None:
        if end > len(data):
            raise TakeReadError(path, f"file ends inside the parameter section ({what} needs byte "
                                f"{end}, file has {len(data)})", field="parameter section")

    position = start + 4
    while position < declared_end:
        need(position + 2, "record header")
        name_length = abs(struct.unpack_from("b", data, position)[0])
        group_id = struct.unpack_from("b", data, position + 1)[0]
        if name_length == 0:
            break
        name_start = position + 2
        offset_at = name_start + name_length
        need(offset_at + 2, "record name")
        name = data[name_start:offset_at].decode("latin-1").strip().upper()
        next_offset = int(number_format.ints(data[offset_at:offset_at + 2])[0])
        body = offset_at + 2
        if group_id < 0:
            group_names[-group_id] = name
        elif group_id > 0:
            need(body + 2, f"parameter {name}")
            type_code = struct.unpack_from("b", data, body)[0]
            num_dims = data[body + 1]
            need(body + 2 + num_dims, f"parameter {name} dimensions")
            dims = tuple(data[body + 2:body + 2 + num_dims])
            if type_code not in (TYPE_CHAR, TYPE_BYTE, TYPE_INT16, TYPE_FLOAT):
                raise TakeReadError(path, f"parameter {name!r} has unknown data type {type_code}",
                                    field="parameter section")
            data_start = body + 2 + num_dims
            data_end = data_start + abs(type_code) * math.prod(dims)
            need(data_end, f"parameter {name} data")
            by_group_id.append((group_id, name, _Parameter(type_code, dims, data[data_start:data_end])))
        if next_offset == 0:
            break
        if next_offset < 0:
            raise TakeReadError(path, f"record {name!r} at byte {position} points backwards ({next_offset}): "
                                "the parameter section is corrupt", field="parameter section")
        position = offset_at + next_offset
        need(position, f"record after {name}")

    return {f"{group_names.get(group_id, f'GROUP{group_id}')}:{name}": parameter
            for group_id, name, parameter in by_group_id}


@dataclass
class _Layout:
    """What the header, the parameters and the data section's size say about the frames."""

    number_format: _NumberFormat
    parameters: dict[str, _Parameter]
    num_points: int
    analog_words: int
    word_bytes: int              # 2: int16 coordinates x scale; 4: float32
    scale: float
    scale_field: str
    data_start: int              # byte offset of the data section
    available: int               # bytes from data_start to the end of the file
    num_frames: int              # frames the file declares (after the data size decided)
    complete_frames: int         # frames the file holds
    first_frame: int
    rate: float
    rate_field: str
    notes: list[tuple[str, str]] = field(default_factory=list)

    @property
    def point_bytes(self) -> int:
        return self.num_points * 4 * self.word_bytes

    @property
    def stride(self) -> int:
        return self.point_bytes + self.analog_words * self.word_bytes


class _Declared:
    """Typed access to the parameters and the header words."""

    def __init__(self, head: bytes, number_format: _NumberFormat, parameters: dict[str, _Parameter]):
        self.head = head
        self.format = number_format
        self.parameters = parameters

    def header_uint(self, offset: int) -> int:
        return int(self.format.ints(self.head[offset:offset + 2])[0]) & 0xFFFF

    def header_float(self, offset: int) -> float:
        return float(self.format.floats(self.head[offset:offset + 4])[0])

    def numbers(self, key: str) -> np.ndarray:
        parameter = self.parameters.get(key)
        return parameter.numbers(self.format) if parameter is not None else np.zeros(0)

    def number(self, key: str) -> float | None:
        values = self.numbers(key)
        return float(values[0]) if values.size else None

    def count(self, key: str) -> int | None:
        """A non-negative count; int16 parameters are read unsigned (the guide's rule)."""
        value = self.number(key)
        if value is None or not math.isfinite(value):
            return None
        if self.parameters[key].type_code == TYPE_INT16:
            return int(value) & 0xFFFF
        return int(value) if 0 <= value < 2**31 else None

    def long_frame(self, key: str) -> int | None:
        """TRIAL:ACTUAL_*_FIELD: two unsigned 16-bit words, low first."""
        values = self.numbers(key)
        if values.size < 2 or not np.isfinite(values[:2]).all():
            return None
        return (int(values[0]) & 0xFFFF) + 65536 * (int(values[1]) & 0xFFFF)

    def string(self, key: str) -> str:
        parameter = self.parameters.get(key)
        return next(iter(parameter.strings()), "").strip() if parameter is not None else ""


def _read_head(handle, size: int, path) -> tuple[bytes, _NumberFormat, int]:
    """(header + parameter bytes, number format, parameter start byte) from an open file."""
    header = handle.read(BLOCK_BYTES)
    if len(header) < BLOCK_BYTES:
        raise TakeReadError(path, f"file is {size} bytes, shorter than the {BLOCK_BYTES}-byte C3D header",
                            field="header")
    if header[1] != HEADER_MAGIC:
        raise TakeReadError(path, f"byte 2 is 0x{header[1]:02x}, expected 0x{HEADER_MAGIC:02x}: "
                            "not a C3D file", field="header")
    parameter_block = header[0]
    parameter_start = (parameter_block - 1) * BLOCK_BYTES
    if parameter_block < 2 or parameter_start + 4 > size:
        raise TakeReadError(path, f"parameter-block pointer {parameter_block} is outside the file "
                            f"({size} bytes)", field="header byte 1")
    # Everything the parameter walk can reach: the section is at most 255 blocks.
    handle.seek(0)
    head = handle.read(min(size, parameter_start + MAX_PARAMETER_BLOCKS * BLOCK_BYTES))
    processor = head[parameter_start + 3]
    if processor not in PROCESSOR_NAMES.values():
        raise TakeReadError(path, f"processor byte is {processor}, expected 84 (Intel), 85 (DEC) or "
                            f"86 (MIPS); header byte 1 (parameter block {parameter_block}) may be wrong",
                            field="parameter section")
    return head, _NumberFormat.for_processor(processor), parameter_start


def _fits(frames: int, stride: int, available: int) -> bool:
    """`frames` frames of `stride` bytes fill the data section (up to the block padding)."""
    return frames > 0 and stride > 0 and 0 <= available - frames * stride <= DATA_PADDING_BYTES


def _read_layout(handle, size: int, path) -> _Layout:
    head, number_format, parameter_start = _read_head(handle, size, path)
    parameters = _read_parameters(head, parameter_start, number_format, path)
    declared = _Declared(head, number_format, parameters)
    notes: list[tuple[str, str]] = []

    header_points = declared.header_uint(HEADER_POINT_COUNT)
    used_points = declared.count("POINT:USED")
    if not header_points and not used_points:
        analog = declared.count("ANALOG:USED")
        analog_rate = declared.number("ANALOG:RATE")
        what = (f"only analog data ({analog} channels" + (f" at {analog_rate:g} Hz" if analog_rate else "") + ")"
                if analog else "no analog data either")
        raise TakeReadError(path, f"the file holds no 3D points, {what}", field="POINT:USED")

    # Scale: the parameter, else the header's copy.
    scale, scale_field = declared.number("POINT:SCALE"), "POINT:SCALE"
    header_scale = declared.header_float(HEADER_SCALE)
    if scale is None:
        scale, scale_field = header_scale, "header scale (words 7-8)"
    elif math.isfinite(header_scale) and header_scale != 0 and not math.isclose(header_scale, scale, rel_tol=1e-5):
        notes.append(("POINT:SCALE", f"{scale:g} disagrees with the header's copy {header_scale:g}; "
                      "using POINT:SCALE"))
    if not (math.isfinite(scale) and MIN_ABS_POINT_SCALE <= abs(scale) <= MAX_ABS_POINT_SCALE):
        raise TakeReadError(path, f"scale {scale!r} is not a plausible C3D point scale "
                            f"(|scale| in [{MIN_ABS_POINT_SCALE:g}, {MAX_ABS_POINT_SCALE:g}])",
                            field=scale_field)
    word_bytes = 4 if scale < 0 else 2

    # Data start: header word 9 (POINT:DATA_START is its copy, and often wrong: Phoenix writes 0).
    data_block = declared.header_uint(HEADER_DATA_START)
    parameter_block = parameter_start // BLOCK_BYTES + 1
    if data_block <= parameter_block:
        parameter_data_block = declared.count("POINT:DATA_START")
        if parameter_data_block and parameter_data_block > parameter_block:
            notes.append(("header word 9", f"data-start block {data_block} is not after the parameter "
                          f"block; using POINT:DATA_START {parameter_data_block}"))
            data_block = parameter_data_block
        else:
            raise TakeReadError(path, f"data-start block {data_block} is not after the parameter block "
                                f"{parameter_block}", field="header word 9")
    data_start = (data_block - 1) * BLOCK_BYTES
    available = max(size - data_start, 0)

    # Rate: POINT:RATE, else the header's copy.
    rate, rate_field = declared.number("POINT:RATE"), "POINT:RATE"
    header_rate = declared.header_float(HEADER_RATE)
    if rate is None or not rate > 0:
        rate, rate_field = header_rate, "header frame rate (words 11-12)"
    elif math.isfinite(header_rate) and header_rate > 0 and not math.isclose(header_rate, rate, rel_tol=1e-3):
        notes.append(("POINT:RATE", f"{rate:g} Hz disagrees with the header's {header_rate:g} Hz; "
                      "using POINT:RATE"))
    if not (math.isfinite(rate) and rate > 0):
        rate = float("nan")  # assemble_take names the field

    # Candidate point counts, analog words per frame and frame counts, most trusted first.
    point_counts = _unique([used_points, header_points])
    point_counts = [count for count in point_counts if count]
    num_labels = len(_point_labels(parameters, 0, pad=False) or [])
    analog_words = _analog_word_candidates(declared, rate)
    header_first, header_last = declared.header_uint(HEADER_FIRST_FRAME), declared.header_uint(HEADER_LAST_FRAME)
    trial_first, trial_last = declared.long_frame("TRIAL:ACTUAL_START_FIELD"), declared.long_frame("TRIAL:ACTUAL_END_FIELD")
    frame_counts = []  # (field, count, stored in 16 bits)
    if declared.count("POINT:LONG_FRAMES"):
        frame_counts.append(("POINT:LONG_FRAMES", declared.count("POINT:LONG_FRAMES"), False))
    if declared.count("POINT:FRAMES"):
        frame_counts.append(("POINT:FRAMES", declared.count("POINT:FRAMES"),
                             parameters["POINT:FRAMES"].type_code == TYPE_INT16))
    if trial_first is not None and trial_last is not None and trial_last >= trial_first:
        frame_counts.append(("TRIAL:ACTUAL_START_FIELD/END_FIELD", trial_last - trial_first + 1, False))
    if header_last >= header_first:
        frame_counts.append(("header first/last frame", header_last - header_first + 1, True))
    if not frame_counts:
        raise TakeReadError(path, f"zero frames (first {header_first}, last {header_last})",
                            field="header frame range")

    # Layouts in order of trust; a layout that fills the data section exactly beats one that
    # does not, and the data itself breaks ties between distinct strides.
    layouts = []
    extra_points = [num_labels] if num_labels and num_labels not in point_counts else []
    for points in point_counts + extra_points:
        for analog in analog_words:
            stride = word_bytes * (4 * points + analog)
            fitting = None
            for field_name, count, sixteen_bits in frame_counts:
                if _fits(count, stride, available):
                    fitting = (field_name, count)
                    break
                held = available // stride
                # A 16-bit count that wrapped (or was clamped to 65535) past 65535 frames.
                if sixteen_bits and held > 0xFFFF and _fits(held, stride, available) \
                        and (held % 65536 == count or count == 0xFFFF):
                    fitting = (field_name + ", its 16-bit count wrapped past 65535", held)
                    break
            layouts.append((points, analog, stride, fitting))
    primary = layouts[0]
    fitting_layouts = [layout for layout in layouts if layout[3] is not None]

    def score(layout) -> float:
        return _alignment_score(handle, data_start, available, layout[0], layout[2], word_bytes,
                                number_format, scale)

    declared_layouts = [layout for layout in layouts if layout[0] in point_counts]
    if fitting_layouts:
        best = fitting_layouts[0]
        if len({layout[2] for layout in fitting_layouts}) > 1:
            scores = [score(layout) for layout in fitting_layouts]
            best = fitting_layouts[int(np.argmin(scores))]
        if best is not primary:
            # The declared layout does not fill the file but another does: a cut file can fit a
            # wrong layout by chance, so a declared layout wins if the data clearly prefer it.
            challengers = [layout for layout in declared_layouts if layout[3] is None and layout[2] != best[2]]
            if challengers:
                scores = [score(layout) for layout in challengers]
                if min(scores) < 0.5 * score(best):
                    best = challengers[int(np.argmin(scores))]
    else:
        best = declared_layouts[0]
        if len({layout[2] for layout in declared_layouts}) > 1:
            scores = [score(layout) for layout in declared_layouts]
            best = declared_layouts[int(np.argmin(scores))]
    num_points, analog, stride, fitting = best

    if fitting is not None:
        frames_field, num_frames = fitting
    else:
        frames_field, num_frames = _declared_frames(frame_counts, available // stride)
    complete = min(num_frames, available // stride) if stride else 0

    # Say what disagreed and what was chosen.
    if (used_points is not None and used_points != header_points) or num_points not in point_counts:
        said = (f"POINT:USED and header word 2 say {used_points} points per frame" if used_points == header_points
                else f"POINT:USED says {used_points} points per frame, header word 2 says {header_points}")
        how = f"{num_frames} frames of {num_points} points fill it exactly" if fitting \
            else f"its frames line up as {num_points} points"
        notes.append(("POINT:USED", f"{said}; the data section disagrees ({how}): "
                      f"reading {num_points}"))
    if analog != analog_words[0]:
        how = "no analog data is stored" if analog == 0 else "ANALOG:USED x ANALOG:RATE / POINT:RATE"
        notes.append(("header word 3", f"says {analog_words[0]} analog words per frame; the data section holds "
                      f"{analog} ({how})"))
    disagreeing = sorted({f"{name} says {count}" for name, count, _ in frame_counts if count != num_frames})
    if fitting is not None and disagreeing:
        notes.append(("frame count", f"{'; '.join(disagreeing)}; the data section holds {num_frames} "
                      f"frames ({frames_field}): reading {num_frames}"))
    if complete < num_frames:
        notes.append(("data section", f"the file ends after {complete} of the {num_frames} frames that "
                      f"{frames_field} declares: {num_frames - complete} truncated frame(s) dropped"))
    elif fitting is None and available > num_frames * stride + DATA_PADDING_BYTES:
        extra = available - num_frames * stride
        notes.append(("data section", f"{extra} bytes ({extra // stride} frames' worth) follow the "
                      f"{num_frames} frames that {frames_field} declares; ignored"))
    if complete == 0:
        raise TakeReadError(path, f"the data section ({available} bytes from byte {data_start}) holds no "
                            f"complete frame of {stride} bytes", field="data section", frame=0)

    first_frame = header_first
    if trial_first is not None and trial_last is not None and trial_last - trial_first + 1 == num_frames:
        first_frame = trial_first

    return _Layout(number_format=number_format, parameters=parameters, num_points=num_points,
                   analog_words=analog, word_bytes=word_bytes, scale=scale, scale_field=scale_field,
                   data_start=data_start, available=available, num_frames=num_frames,
                   complete_frames=complete, first_frame=first_frame, rate=rate, rate_field=rate_field,
                   notes=notes)


def _declared_frames(frame_counts: list[tuple[str, int, bool]], held: int) -> tuple[str, int]:
    """(field, count) when no count fills the data section: the most trusted count that is
    not below what the file holds (a cut file holds fewer frames than declared, never more),
    16-bit counts unwrapped past 65535 by the data size; else the most trusted count."""
    for field_name, count, sixteen_bits in frame_counts:
        if sixteen_bits and held > 0xFFFF and count < held:
            if count == 0xFFFF:  # clamped: the true count is unknown, at least what is held
                return field_name + ", clamped at 65535 (frames from the data size)", held
            count += 65536 * -(-(held - count) // 65536)
            field_name += ", its 16-bit count wrapped past 65535"
        if count >= held:
            return field_name, count
    return frame_counts[0][0], frame_counts[0][1]


def _unique(values) -> list:
    out = []
    for value in values:
        if value is not None and value not in out:
            out.append(value)
    return out


def _analog_word_candidates(declared: _Declared, rate: float) -> list[int]:
    """Analog words per frame: header word 3, ANALOG:USED x ANALOG:RATE / POINT:RATE when
    that ratio is an integer, and 0 (CMU and others declare analog data they never wrote)."""
    candidates = [declared.header_uint(HEADER_ANALOG_WORDS)]
    channels, analog_rate = declared.count("ANALOG:USED"), declared.number("ANALOG:RATE")
    if channels is not None and analog_rate and math.isfinite(analog_rate) and math.isfinite(rate) and rate > 0:
        ratio = analog_rate / rate
        if abs(ratio - round(ratio)) < 1e-3:
            candidates.append(channels * int(round(ratio)))
    elif channels is not None and analog_rate is None:
        candidates.append(channels)  # ANALOG:RATE absent (BTS): one sample per frame
    candidates.append(0)
    return _unique(candidates)


def _read_frames(handle, layout_start: int, stride: int, first: int, count: int) -> np.ndarray:
    handle.seek(layout_start + first * stride)
    raw = handle.read(count * stride)
    count = len(raw) // stride
    return np.frombuffer(raw, dtype=np.uint8, count=count * stride).reshape(count, stride)


def _decode_values(raw: np.ndarray, num_points: int, word_bytes: int, number_format: _NumberFormat,
                   scale: float) -> np.ndarray:
    """(F, stride) frame bytes -> (F, N, 4) float64: x, y, z in file units, residual word."""
    point_data = np.ascontiguousarray(raw[:, :num_points * 4 * word_bytes])
    frames = raw.shape[0]
    if word_bytes == 4:
        return number_format.floats(point_data).reshape(frames, num_points, 4)
    values = number_format.ints(point_data).reshape(frames, num_points, 4).astype(np.float64)
    values[..., :3] *= scale
    return values


def _present(values: np.ndarray, word_bytes: int, ignore_residuals: bool) -> np.ndarray:
    """(..., 4) values -> (...) bool: the point is present (see the module docstring)."""
    xyz = values[..., :3]
    stored = ~np.isnan(xyz).all(axis=-1)
    if ignore_residuals:  # the writers' placeholders stay missing: (0, 0, 0), SIMI's (-1e9, -1e9, -1e9)
        return stored & ~((xyz[..., 0] == xyz[..., 1]) & (xyz[..., 1] == xyz[..., 2]))
    word = values[..., 3]
    if word_bytes == 2:
        return stored & (word >= 0)
    # A float residual word is a signed 16-bit integer stored as a float: 32768..65535 are
    # the negative words (65535 = -1). Values beyond 16 bits carry only their sign.
    return stored & (word >= 0) & ~((word >= 32768) & (word < 65536))


def _alignment_score(handle, data_start: int, available: int, num_points: int, stride: int, word_bytes: int,
                     number_format: _NumberFormat, scale: float) -> float:
    """How badly `stride` explains the data (lower is better, ~0 for the true layout).

    A wrong stride shifts every frame against the last: points jump between frames, and in
    float files the residual slot holds coordinates, which are rarely whole numbers. Looks at
    a few runs of consecutive frames spread over the data the file holds."""
    held = available // stride
    if held < 2:
        return math.inf
    run = min(ALIGNMENT_FRAMES // 4, held)
    starts = np.unique(np.linspace(0, held - run, 4).astype(np.int64))
    runs = [_decode_values(_read_frames(handle, data_start, stride, int(start), run), num_points, word_bytes,
                           number_format, scale) for start in starts]
    penalty = 0.0
    if word_bytes == 4:
        words = np.concatenate([values[..., 3].reshape(-1) for values in runs])
        with np.errstate(invalid="ignore"):
            in_range = np.isfinite(words) & (np.abs(words) <= 65535)
            fractional = in_range & (words != np.round(words))
        penalty += float((fractional | ~np.isfinite(words)).mean())  # huge whole words: no evidence
    steps, present = [], []
    with np.errstate(invalid="ignore"):
        for values in runs:
            xyz = np.where(_present(values, word_bytes, False)[..., None], values[..., :3], np.nan)
            xyz[~np.isfinite(xyz).all(axis=-1)] = np.nan
            step = np.abs(np.diff(xyz, axis=0)).max(axis=-1)
            steps.append(step[np.isfinite(step)])
            present.append(xyz[np.isfinite(xyz[..., 0])])
    steps, present = np.concatenate(steps), np.concatenate(present)
    if steps.size < 4 or present.shape[0] < 4:
        return penalty + 0.5  # no moving points to judge by
    spread = float((np.percentile(present, 90, axis=0) - np.percentile(present, 10, axis=0)).max())
    spread = max(spread, float(np.median(np.abs(present))) * 1e-3, 1e-12)
    moving = steps[steps > 0]  # constant values (zeros read from analog words) say nothing
    if moving.size == 0:
        return penalty + 0.5
    typical = min(float(np.median(moving)) / spread, 1.0)
    jumps = float((steps > 0.2 * spread).mean())  # a point leaping a fifth of the volume in a frame
    return penalty + 0.5 * typical + 0.5 * jumps


def _point_labels(parameters: dict[str, _Parameter], num_points: int, *, pad: bool = True) -> list[str] | None:
    """POINT:LABELS, then LABELS2, LABELS3, ... (each holds at most 255); '' where short."""
    if "POINT:LABELS" not in parameters:
        return None
    labels = list(parameters["POINT:LABELS"].strings())
    index = 2
    while f"POINT:LABELS{index}" in parameters and (len(labels) < num_points or not pad):
        labels += parameters[f"POINT:LABELS{index}"].strings()
        index += 1
    if not pad:
        return labels
    labels = labels[:num_points]
    return labels + [""] * (num_points - len(labels))


def _non_marker_groups(parameters: dict[str, _Parameter], labels: list[str] | None) -> dict[str, list[int]]:
    """Type group ('ANGLES', ...) -> indices of the POINT entries it lists (non-markers)."""
    if not labels:
        return {}
    groups = list(NON_MARKER_GROUPS)
    if "POINT:TYPE_GROUPS" in parameters:  # Vicon: (parameter, type) pairs
        for name in parameters["POINT:TYPE_GROUPS"].strings():
            name = name.strip().upper()
            if name and name not in groups and name not in MARKER_GROUPS and f"POINT:{name}" in parameters:
                groups.append(name)
    by_label: dict[str, list[int]] = {}
    for index, label in enumerate(labels):
        for key in {label.strip(), strip_subject_prefix(label)}:
            by_label.setdefault(key, []).append(index)
    out: dict[str, list[int]] = {}
    taken: set[int] = set()
    for group in groups:
        parameter = parameters.get(f"POINT:{group}")
        if parameter is None:
            continue
        indices = []
        for name in parameter.strings():
            name = name.strip()
            for index in by_label.get(name, []) if name else []:
                if index not in taken:
                    taken.add(index)
                    indices.append(index)
        if indices:
            out[group] = sorted(indices)
    frames = _segment_frame_points(labels, taken)
    if frames:
        out[SEGMENT_FRAME_GROUP] = frames
    return out


def _segment_frame_points(labels: list[str], taken: set[int]) -> list[int]:
    """Indices of the POINT entries (not in `taken`) that form complete segment frames
    (``SEGMENT_FRAME_SPELLINGS``): all four role names of one segment, per subject prefix."""
    index_of: dict[tuple[str, str], int] = {}
    for index, label in enumerate(labels):
        label = label.strip()
        if label and index not in taken:
            prefix = label.rsplit(":", 1)[0] if ":" in label else ""
            index_of.setdefault((prefix, strip_subject_prefix(label)), index)
    found: set[int] = set()
    for affixes, suffix, shortest in SEGMENT_FRAME_SPELLINGS:
        first = affixes[0]
        for prefix, name in list(index_of):
            matches = name.endswith(first) if suffix else name.startswith(first)
            segment = (name[:-len(first)] if suffix else name[len(first):]) if matches else ""
            if len(segment) < shortest:
                continue
            members = [(prefix, segment + affix if suffix else affix + segment) for affix in affixes]
            if all(member in index_of for member in members):
                found.update(index_of[member] for member in members)
    return sorted(found)


# ------------------------------------------------------------------ units and up axis


def _declared_units(text: str) -> tuple[str | None, str | None]:
    """(canonical units or None, how it was read when it needed interpreting)."""
    try:
        return axes.canonical_units(text), None
    except ValueError:
        pass
    key = text.strip().lower().rstrip(".")
    if len(key) >= MIN_TRUNCATED_UNIT:
        matches = {units for word, units in UNIT_WORDS.items() if word.startswith(key)}
        if len(matches) == 1:
            units = matches.pop()
            return units, f"{text!r} read as {units} (a unit name cut short by the field's length)"
    return None, None


_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def _signed_axis(text: str) -> tuple[int, int] | None:
    """'+Z' -> (2, +1), '-x' -> (0, -1), 'y' -> (1, +1); None if not an axis."""
    key = text.strip().lower()
    sign = -1 if key.startswith("-") else 1
    key = key.lstrip("+-").strip()
    return (_AXIS_INDEX[key], sign) if key in _AXIS_INDEX else None


def _axis_name(axis: tuple[int, int]) -> str:
    return ("+" if axis[1] > 0 else "-") + "XYZ"[axis[0]]


def _core_mapping(vertical: tuple[int, int]) -> tuple[tuple[int, int, int], tuple[float, float, float], str]:
    """(perm, signs, source_up_axis): core[..., i] = signs[i] * file[..., perm[i]].

    The file's `vertical` axis is first turned to +Z (or +Y) by a proper rotation (a signed
    axis permutation with determinant +1), then converted as usual (Z up: (x, y, z) ->
    (x, z, -y)). +Z and +Y give exactly what ``axes.to_core`` gives."""
    axis, sign = vertical
    if axis == 1:  # Y up: +Y as is; -Y turned by 180 degrees about X: (x, -y, -z)
        return (0, 1, 2), (1.0, float(sign), float(sign)), "y"
    if axis == 2:  # Z up: +Z as is; -Z turned by 180 degrees about X: (x, -y, -z)
        to_z_up = ((0, 1.0), (1, float(sign)), (2, float(sign)))
    else:          # X up: +X -> (y, z, x); -X -> (y, -z, -x) (both proper rotations)
        to_z_up = ((1, 1.0), (2, float(sign)), (0, float(sign)))
    # Z-up file (a, b, c) -> core (a, c, -b)
    (pa, sa), (pb, sb), (pc, sc) = to_z_up
    return (pa, pc, pb), (sa, sc, -sb), "z"


def _subject_evidence(sample: np.ndarray, present: np.ndarray, labels: list[str] | None,
                      raw_labels: list[str] | None) -> dict:
    """What the sampled frames say about size and vertical, in file units.

    size: median over frames (and subjects) of the largest per-axis extent of the markers;
    extents: the per-axis medians; markers: median markers per frame; values: the present
    coordinates (for the floor test); head_minus_feet: median head minus median feet."""
    evidence = {"size": None, "extents": None, "head_minus_feet": None, "values": None, "markers": 0}
    if sample.size == 0:
        return evidence
    xyz = np.where(present[..., None], sample[..., :3], np.nan)
    xyz[~np.isfinite(xyz).all(axis=-1)] = np.nan
    groups: dict[str, list[int]] = {}  # one subject per label prefix ('Human1:HEAD')
    for index, label in enumerate(raw_labels or [""] * xyz.shape[1]):
        groups.setdefault(label.rsplit(":", 1)[0] if ":" in label else "", []).append(index)
    extents = []
    for indices in groups.values():
        part = xyz[:, indices]
        counts = np.isfinite(part[..., 0]).sum(axis=1)
        frames = counts >= min(SUBJECT_MARKERS, max(2, len(indices)))
        if frames.any():
            extents.append(np.nanmax(part[frames], axis=1) - np.nanmin(part[frames], axis=1))
    if extents:
        extents = np.concatenate(extents)
        evidence["extents"] = np.median(extents, axis=0)
        evidence["size"] = float(np.median(extents.max(axis=1)))
        evidence["markers"] = int(np.median(np.isfinite(xyz[..., 0]).sum(axis=1)))
    values = xyz[np.isfinite(xyz[..., 0])]
    evidence["values"] = values if len(values) else None
    if labels:
        names = [label.upper() for label in labels]
        head = [i for i, name in enumerate(names)
                if name in HEAD_NAMES or any(part in name for part in HEAD_PARTS)]
        feet = [i for i, name in enumerate(names)
                if any(part in name for part in FOOT_PARTS) or name.endswith(FOOT_ENDS)]
        if head and feet:
            head_xyz, feet_xyz = xyz[:, head].reshape(-1, 3), xyz[:, feet].reshape(-1, 3)
            head_xyz = head_xyz[np.isfinite(head_xyz[:, 0])]
            feet_xyz = feet_xyz[np.isfinite(feet_xyz[:, 0])]
            if len(head_xyz) and len(feet_xyz):
                evidence["head_minus_feet"] = np.median(head_xyz, axis=0) - np.median(feet_xyz, axis=0)
    return evidence


class _Vertical:
    """Tests of a candidate vertical against the evidence (see ``_choose_vertical``)."""

    def __init__(self, evidence: dict):
        self.evidence = evidence
        extents, size = evidence["extents"], evidence["size"]
        self.shape_known = extents is not None and evidence["markers"] >= SUBJECT_MARKERS and extents.max() > 0
        self.by_labels = None
        difference = evidence["head_minus_feet"]
        if difference is not None and size:
            order = np.argsort(-np.abs(difference))
            if abs(difference[order[0]]) >= 2 * abs(difference[order[1]]) \
                    and abs(difference[order[0]]) >= 0.3 * size:
                self.by_labels = (int(order[0]), 1 if difference[order[0]] > 0 else -1)

    def floor(self, axis: tuple[int, int]) -> bool:
        """The subject stands on a floor at 0 along `axis`: nearly all points above it, the
        lowest close to it (labs put the origin on the floor)."""
        values, size = self.evidence["values"], self.evidence["size"]
        if not self.shape_known or values is None or not size:
            return False
        along = values[:, axis[0]] * axis[1]
        nonzero = along[along != 0]
        if nonzero.size == 0 or (nonzero > 0).mean() < 0.9:
            return False
        return abs(float(np.percentile(along, 1))) <= 0.15 * size

    def tall(self, axis: int) -> bool:
        extents = self.evidence["extents"]
        return self.shape_known and extents[axis] >= 0.67 * extents.max()

    def largest(self, axis: int) -> bool:
        return self.shape_known and axis == int(np.argmax(self.evidence["extents"]))

    def ratio(self) -> float:
        if not self.shape_known:
            return 1.0
        ordered = np.sort(self.evidence["extents"])[::-1]
        return float(ordered[0] / max(ordered[1], 1e-12))


def _choose_vertical(declared: _Declared, evidence: dict, override: str | None, path,
                     notes: list[tuple[str, str]]) -> tuple[tuple[int, int], str]:
    """(vertical signed axis, the field it came from).

    Metadata silent: head/feet labels, else the axis a floor is found on (the tallest if
    several), else the axis of the largest extent, else +Z. Metadata present: Y_SCREEN unless
    the data contradict it: head/feet labels, or Y_SCREEN's axis has neither a floor nor the
    subject's height while X_SCREEN x Y_SCREEN (a top view) or another axis has both."""
    if override is not None:
        axis = _signed_axis(override)
        if axis is None:
            raise TakeReadError(path, f"unsupported up axis {override!r} (expected 'y' or 'z', or a signed "
                                "axis such as '+Z', '-Y', '+X')", field="up_axis= argument")
        return axis, "up_axis= argument"
    y_text, x_text = declared.string("POINT:Y_SCREEN"), declared.string("POINT:X_SCREEN")
    y_screen, x_screen = _signed_axis(y_text), _signed_axis(x_text)
    test = _Vertical(evidence)
    all_axes = [(axis, sign) for axis in range(3) for sign in (1, -1)]

    if y_screen is None:
        silent = "absent" if not y_text else f"{y_text!r} is not an axis"
        floors = [axis for axis in all_axes if test.floor(axis)]
        if test.by_labels is not None:
            vertical, why = test.by_labels, "head markers above feet markers"
        elif floors:
            vertical = max(floors, key=lambda axis: evidence["extents"][axis[0]])
            why = "the subject stands on a floor along it"
        elif test.ratio() >= 1.3:
            axis = int(np.argmax(evidence["extents"]))
            vertical, why = (axis, 1), "the axis of the subject's largest extent"
        else:
            vertical, why = _signed_axis(DEFAULT_VERTICAL), "the data do not tell; the C3D convention"
        notes.append(("POINT:Y_SCREEN", f"{silent}: vertical taken as {_axis_name(vertical)} ({why})"))
        return vertical, "POINT:Y_SCREEN (absent: from the data)"

    fields = "POINT:Y_SCREEN"
    top_view = None
    if x_screen is not None and x_screen[0] != y_screen[0]:
        fields = "POINT:X_SCREEN/Y_SCREEN"
        cyclic = (x_screen[0], y_screen[0]) in ((0, 1), (1, 2), (2, 0))
        top_view = (3 - x_screen[0] - y_screen[0], x_screen[1] * y_screen[1] * (1 if cyclic else -1))
    flipped = (y_screen[0], -y_screen[1])

    def top_view_note(vertical):
        return (fields, f"{x_text!r} / {y_text!r} describe a top view: the subject stands along "
                f"{_axis_name(vertical)} (the axis out of the screen), read as up")

    if test.by_labels is not None:
        vertical = test.by_labels
        if vertical == y_screen:
            return vertical, "POINT:Y_SCREEN"
        if top_view is not None and vertical[0] == top_view[0]:
            notes.append(top_view_note(vertical))
        else:
            notes.append((fields, f"Y_SCREEN says {y_text!r} but head markers are above feet markers along "
                          f"{_axis_name(vertical)}: read {_axis_name(vertical)} as up"))
        return vertical, "POINT:Y_SCREEN (corrected from the data)"
    if not test.shape_known or (test.floor(y_screen) and test.tall(y_screen[0])):
        return y_screen, "POINT:Y_SCREEN"
    if top_view is not None:
        for vertical in (top_view, (top_view[0], -top_view[1])):
            if test.floor(vertical) and test.largest(vertical[0]):
                notes.append(top_view_note(vertical))
                return vertical, "POINT:Y_SCREEN (top view)"
    if test.floor(flipped) and test.tall(flipped[0]):
        notes.append((fields, f"Y_SCREEN says {y_text!r} but the subject stands on a floor along "
                      f"{_axis_name(flipped)}: read {_axis_name(flipped)} as up"))
        return flipped, "POINT:Y_SCREEN (sign corrected from the data)"
    for vertical in all_axes:
        if vertical[0] != y_screen[0] and test.floor(vertical) and test.largest(vertical[0]) and test.ratio() >= 1.5:
            notes.append((fields, f"{y_text!r} is not the subject's vertical: the subject stands on a floor along "
                          f"{_axis_name(vertical)}, its largest extent; read {_axis_name(vertical)} as up"))
            return vertical, "POINT:Y_SCREEN (contradicted by the data)"
    return y_screen, "POINT:Y_SCREEN"


def _choose_units(declared: _Declared, evidence: dict, override: str | None, path,
                  notes: list[tuple[str, str]]) -> tuple[str, str]:
    """(canonical units, field): the override, POINT:UNITS or the default, then plausibility."""
    if override is not None:
        return checked_units((override, "units= argument"), path), "units= argument"
    text = declared.string("POINT:UNITS")
    if text:
        units, how = _declared_units(text)
        if units is None:
            checked_units((text, "POINT:UNITS"), path)  # raises, naming the field and the override
        if how:
            notes.append(("POINT:UNITS", how))
        units_field = "POINT:UNITS"
    else:
        units, units_field = DEFAULT_UNITS, f"POINT:UNITS (absent, C3D default {DEFAULT_UNITS})"
    units_name = units_field.split(" ")[0]
    better, message = plausible_units(evidence["size"], evidence["markers"], units)
    if message:
        notes.append((units_name, message))
        return better, f"{units_name} (implausible: {units} read as {better})"
    return units, units_field


# ------------------------------------------------------------------------------- reader


def read_c3d(path, *, units: str | None = None, up_axis: str | None = None, keep_non_markers: bool = False,
             ignore_residuals: bool = False) -> MarkerTake:
    """Read the 3D points of a C3D file (see the module docstring for how fields are weighed).

    units / up_axis override POINT:UNITS / the vertical (up_axis: 'y', 'z' or a signed axis
    such as '-Z'). keep_non_markers: keep model outputs (angles, forces, ...) as points;
    they are converted like positions and never invalidate a frame. ignore_residuals: read
    every stored point (for writers that flag all points invalid, SIMI); placeholders whose
    three coordinates are equal ((0, 0, 0), (-1e9, -1e9, -1e9)) stay missing.
    """
    path = Path(path)
    with path.open("rb") as handle:
        size = os.fstat(handle.fileno()).st_size
        layout = _read_layout(handle, size, path)
        return _read_points(handle, layout, path, units=units, up_axis=up_axis,
                            keep_non_markers=keep_non_markers, ignore_residuals=ignore_residuals)


def _read_points(handle, layout: _Layout, path, *, units, up_axis, keep_non_markers, ignore_residuals) -> MarkerTake:
    notes = list(layout.notes)
    parameters = layout.parameters
    num_points, frames = layout.num_points, layout.complete_frames
    raw_labels = _point_labels(parameters, num_points)
    groups = _non_marker_groups(parameters, raw_labels)
    non_marker = np.zeros(num_points, dtype=bool)
    for indices in groups.values():
        non_marker[indices] = True
    kept = np.arange(num_points) if keep_non_markers else np.flatnonzero(~non_marker)
    columns = slice(None) if kept.size == num_points else kept  # a view, not a copy, when all are kept
    non_markers = {group: [raw_labels[i] for i in indices] for group, indices in groups.items()}
    if groups:
        count = int(non_marker.sum())
        listing = ", ".join(f"{len(labels)} {group}" for group, labels in non_markers.items())
        notes.append(("POINT entries", f"{count} of {num_points} are model outputs, not markers ({listing}): "
                      + ("kept as points" if keep_non_markers else "left out (listed in take.non_markers)")))
    if kept.size == 0:
        raise TakeReadError(path, f"all {num_points} POINT entries are model outputs ({', '.join(groups)}), "
                            "no marker; pass keep_non_markers=True to read them", field="POINT:LABELS")

    # Evidence for units and up axis, from frames spread over the take (markers only).
    markers = np.flatnonzero(~non_marker)
    picks = np.unique(np.linspace(0, frames - 1, min(frames, SAMPLE_FRAMES)).astype(np.int64))
    sample = np.concatenate([_decode_values(_read_frames(handle, layout.data_start, layout.stride, int(f), 1),
                                            num_points, layout.word_bytes, layout.number_format, layout.scale)
                             for f in picks])[:, markers]
    sample_present = _present(sample, layout.word_bytes, ignore_residuals)
    declared = _Declared(b"", layout.number_format, parameters)
    if not sample_present.any() and not ignore_residuals:
        # Nothing present in the sample: is every point of the file flagged missing although
        # coordinates are stored (SIMI)? Then say how to read them, rather than "no usable frame".
        any_present = any_stored = False
        for raw in _chunks(handle, layout, 0, frames):
            values = _decode_values(raw, num_points, layout.word_bytes, layout.number_format, layout.scale)[:, markers]
            if _present(values, layout.word_bytes, False).any():
                any_present = True
                break
            any_stored = any_stored or bool((np.isfinite(values[..., :3]).all(axis=-1)
                                             & (values[..., :3] != 0).any(axis=-1)).any())
        if any_stored and not any_present:
            raise TakeReadError(path, f"every point of all {frames} frames is flagged missing (residual word < 0) "
                                "although coordinates are stored; pass ignore_residuals=True to read them anyway",
                                field="point residuals")
        if not any_present:  # nothing flagged present, nothing but placeholders stored
            analog = declared.count("ANALOG:USED")
            holds = f"; the file holds analog data only ({analog} channels)" if analog else ""
            raise TakeReadError(path, f"none of the {markers.size} points is measured in any of the {frames} frames: "
                                "no point is flagged valid with coordinates (residual words negative, coordinates "
                                "the (0, 0, 0) placeholder or NaN)" + holds, field="point residuals")
    marker_labels = None if raw_labels is None else [strip_subject_prefix(raw_labels[i]) for i in markers]
    marker_raw = None if raw_labels is None else [raw_labels[i] for i in markers]
    evidence = _subject_evidence(sample, sample_present, marker_labels, marker_raw)
    source_units, units_field = _choose_units(declared, evidence, units, path, notes)
    vertical, up_field = _choose_vertical(declared, evidence, up_axis, path, notes)
    perm, signs, source_up_axis = _core_mapping(vertical)
    metres = axes.METRES_PER_UNIT[source_units]

    # The data section, chunk by chunk, straight into the core-convention array.
    points = np.empty((frames, kept.size, 3), dtype=np.float64)
    visible = np.empty((frames, kept.size), dtype=bool)
    exempt = non_marker[kept]
    position = 0
    for raw in _chunks(handle, layout, 0, frames):
        values = _decode_values(raw, num_points, layout.word_bytes, layout.number_format, layout.scale)[:, columns]
        end = position + values.shape[0]
        present = _present(values, layout.word_bytes, ignore_residuals)
        if exempt.any():  # model outputs never invalidate a frame: corrupt samples are missing
            present[:, exempt] &= np.isfinite(values[:, exempt, :3]).all(axis=-1)
        visible[position:end] = present
        for axis in range(3):
            column = values[..., perm[axis]] * metres
            points[position:end, :, axis] = column if signs[axis] > 0 else -column
        position = end

    return assemble_take(
        points,
        path=path,
        fps=layout.rate,
        fps_field=layout.rate_field,
        units=(source_units, units_field),
        up_axis=(source_up_axis, up_field),
        raw_labels=None if raw_labels is None else [raw_labels[i] for i in kept],
        first_frame=layout.first_frame,
        visible=visible,
        extra_skipped={SKIP_TRUNCATED: layout.num_frames - frames},
        notes=notes,
        in_core=True,
        non_markers={} if keep_non_markers else non_markers,
        source_vertical=_axis_name(vertical),
        warn_stacklevel=5,  # the caller of read_c3d
    )


def _chunks(handle, layout: _Layout, first: int, count: int):
    """The frames' bytes, (frames, stride) uint8, a few MB at a time."""
    per_chunk = max(1, READ_CHUNK_BYTES // layout.stride)
    for start in range(first, first + count, per_chunk):
        yield _read_frames(handle, layout.data_start, layout.stride, start, min(per_chunk, first + count - start))


def c3d_file_coordinates(take: MarkerTake) -> np.ndarray:
    """The take's points back in its C3D file's units and axes (inverse of the reader's
    conversion, using ``source_units`` and ``source_vertical``): for comparing with other
    readers."""
    vertical = _signed_axis(take.source_vertical or ("+Y" if take.source_up_axis == "y" else "+Z"))
    perm, signs, _ = _core_mapping(vertical)
    out = np.empty_like(take.points)
    for axis in range(3):
        out[..., perm[axis]] = take.points[..., axis] * signs[axis]
    return out / axes.METRES_PER_UNIT[take.source_units]


# ---------------------------------------------------------------------------------- writer


def _group_record(group_id: int, name: str) -> bytes:
    encoded = name.encode("latin-1")
    return struct.pack("bb", len(encoded), -group_id) + encoded


def _parameter_record(group_id: int, name: str, type_code: int, dims: tuple[int, ...], payload: bytes) -> bytes:
    encoded = name.encode("latin-1")
    return (struct.pack("bb", len(encoded), group_id) + encoded, struct.pack("bB", type_code, len(dims))
            + bytes(dims) + payload + b"\x00")  # trailing byte: empty description


def _char_parameter(strings: list[str]) -> tuple[int, tuple[int, ...], bytes]:
    encoded = [text.encode("latin-1") for text in strings]
    length = max((len(text) for text in encoded), default=0) or 1
    if length > 255:
        raise ValueError(f"C3D strings are at most 255 bytes, got {length}")
    return TYPE_CHAR, (length, len(encoded)), b"".join(text.ljust(length) for text in encoded)


def _encode_parameter_section(records: list[tuple[bytes, bytes]], number_format: _NumberFormat) -> bytes:
    """records: (name part, body after the next-offset field); the last gets offset 0."""
    out = bytearray(struct.pack("BBBB", 1, HEADER_MAGIC, 0, number_format.processor))
    for index, (head, body) in enumerate(records):
        if len(body) + 2 > 32767:
            raise ValueError("a C3D parameter record is limited to 32 KB")
        next_offset = 0 if index == len(records) - 1 else len(body) + 2
        out += head + number_format.encode_ints([next_offset]) + body
    num_blocks = -(-len(out) // BLOCK_BYTES)
    out[2] = num_blocks
    return bytes(out.ljust(num_blocks * BLOCK_BYTES, b"\x00"))


def _residual_words(residuals, missing: np.ndarray, step: float) -> np.ndarray:
    """Word 4 for per-sample residuals (file units): the residual in the low byte, in steps of
    |POINT:SCALE| (`step`), camera mask 0. Residual 0 (interpolated / not measured) stays 0,
    positive residuals become 1..255 steps (never 0), NaN or negative ones -1 (missing)."""
    residuals = np.asarray(residuals, dtype=np.float64)
    if residuals.shape != missing.shape:
        raise ValueError(f"residuals must have shape {missing.shape} (frames, points), got {residuals.shape}")
    steps = np.clip(np.rint(np.where(residuals > 0, residuals, 0.0) / step), 1, 255)
    words = np.where(residuals > 0, steps, 0.0)
    return np.where(missing | ~(residuals >= 0), RESIDUAL_MISSING, words)


def write_c3d(path, take: MarkerTake, *, units: str | None = None, up_axis: str | None = None,
              processor: str = "intel", integer_scale: float | None = None,
              residuals: np.ndarray | None = None) -> None:
    """Write `take` as C3D: points + residuals (0 present, -1 missing), labels, rate, units.

    units / up_axis default to the take's source convention. Default number format: Intel
    float32. `processor` ('intel', 'dec', 'mips') and `integer_scale` (> 0: int16 coordinates
    in steps of that many units) exist so tests can exercise every format the reader accepts.
    Invalid frames are written with every point missing.
    `residuals` (F, N) in the file's units, per sample, instead of 0 / -1 (see _residual_words).
    """
    if processor not in PROCESSOR_NAMES:
        raise ValueError(f"processor must be one of {sorted(PROCESSOR_NAMES)}, got {processor!r}")
    number_format = _NumberFormat.for_processor(PROCESSOR_NAMES[processor])
    units = axes.canonical_units(units or take.source_units)
    up_axis = axes.canonical_up_axis(up_axis or take.source_up_axis)
    if not 0 <= take.first_frame <= 0xFFFF:
        raise ValueError(f"C3D stores the first frame in 16 bits, got {take.first_frame}")
    if take.num_points > 0xFFFF:
        raise ValueError(f"C3D stores at most 65535 points, got {take.num_points}")
    if integer_scale is not None and not MIN_ABS_POINT_SCALE <= integer_scale <= MAX_ABS_POINT_SCALE:
        raise ValueError(f"integer_scale must be in [{MIN_ABS_POINT_SCALE:g}, {MAX_ABS_POINT_SCALE:g}]")

    xyz = axes.from_core(take.exported_points(), units, up_axis)
    missing = np.isnan(xyz[..., 0])
    residual = np.where(missing, RESIDUAL_MISSING, RESIDUAL_PRESENT)[..., None]
    if residuals is not None:
        residual = _residual_words(residuals, missing, integer_scale or abs(FLOAT_FORMAT_SCALE))[..., None]
        missing = residual[..., 0] < 0
    xyz = np.where(missing[..., None], 0.0, xyz)
    if integer_scale is None:
        scale = FLOAT_FORMAT_SCALE
        if not np.isfinite(xyz.astype(np.float32)).all():
            raise ValueError("coordinates overflow float32")
        point_data = number_format.encode_floats(np.concatenate([xyz, residual], axis=2))
    else:
        scale = float(integer_scale)
        steps = np.rint(xyz / scale)
        if np.abs(steps).max(initial=0) > 32767:
            raise ValueError(f"coordinates do not fit int16 at scale {scale} {units}")
        point_data = number_format.encode_ints(np.concatenate([steps, residual], axis=2))

    num_frames, num_points = take.num_frames, take.num_points
    last_frame = min(take.first_frame + num_frames - 1, 0xFFFF)
    if num_frames <= 32767:
        frames_parameter = (TYPE_INT16, (), number_format.encode_ints([num_frames]))
    else:  # beyond int16: store the count as float, as other writers do
        frames_parameter = (TYPE_FLOAT, (), number_format.encode_floats([num_frames]))

    def parameter_section(data_block: int) -> bytes:
        point_group, analog_group = 1, 2
        records = [(_group_record(point_group, "POINT"), b"\x00")]
        numeric = [
            ("USED", TYPE_INT16, (), number_format.encode_ints([num_points])),
            ("FRAMES",) + frames_parameter,
            ("DATA_START", TYPE_INT16, (), number_format.encode_ints([data_block])),
            ("SCALE", TYPE_FLOAT, (), number_format.encode_floats([scale])),
            ("RATE", TYPE_FLOAT, (), number_format.encode_floats([take.fps])),
            ("UNITS",) + _char_parameter([units]),
            ("X_SCREEN",) + _char_parameter(["+X"]),
            ("Y_SCREEN",) + _char_parameter(["+Z" if up_axis == "z" else "+Y"]),
        ]
        if take.labels is not None:
            longest = max((len(label) for label in take.labels), default=1) or 1
            per_parameter = max(1, min(MAX_LABELS_PER_PARAMETER, MAX_PARAMETER_DATA_BYTES // longest))
            for chunk_index, start in enumerate(range(0, num_points, per_parameter)):
                name = "LABELS" if chunk_index == 0 else f"LABELS{chunk_index + 1}"
                numeric.append((name,) + _char_parameter(take.labels[start:start + per_parameter]))
        records += [_parameter_record(point_group, name, type_code, dims, payload)
                    for name, type_code, dims, payload in numeric]
        records.append((_group_record(analog_group, "ANALOG"), b"\x00"))
        records.append(_parameter_record(analog_group, "USED", TYPE_INT16, (), number_format.encode_ints([0])))
        records.append(_parameter_record(analog_group, "RATE", TYPE_FLOAT, (),
                                         number_format.encode_floats([take.fps])))
        return _encode_parameter_section(records, number_format)

    parameter_block = 2
    # DATA_START's value does not change the section's size, so measure once and fill it in.
    data_block = parameter_block + len(parameter_section(0)) // BLOCK_BYTES
    parameters = parameter_section(data_block)

    header = bytearray(BLOCK_BYTES)
    header[0], header[1] = parameter_block, HEADER_MAGIC
    for offset, value in ((HEADER_POINT_COUNT, num_points), (HEADER_ANALOG_WORDS, 0),
                          (HEADER_FIRST_FRAME, take.first_frame), (HEADER_LAST_FRAME, last_frame),
                          (HEADER_DATA_START, data_block)):
        header[offset:offset + 2] = number_format.encode_ints([value])
    header[HEADER_SCALE:HEADER_SCALE + 4] = number_format.encode_floats([scale])
    header[HEADER_RATE:HEADER_RATE + 4] = number_format.encode_floats([take.fps])

    body = header + parameters + point_data
    padding = -len(body) % BLOCK_BYTES
    Path(path).write_bytes(bytes(body) + b"\x00" * padding)
