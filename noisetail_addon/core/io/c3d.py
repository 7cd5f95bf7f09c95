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
int16 coordinates to multiply by the scale. A negative residual word marks a missing point.

What we read: points, POINT:LABELS (+LABELS2, ...), POINT:UNITS (default mm), POINT:RATE
(header rate first), POINT:Y_SCREEN for the up axis (default +Z), the header first frame.
Data cut off mid-file keeps the complete frames; the rest are counted as truncated.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import axes
from .take import SKIP_TRUNCATED, MarkerTake, TakeReadError, assemble_take, choose_setting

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
DEFAULT_Y_SCREEN = "+Z"       # most labs (Vicon, Qualisys, CMU) are Z up
MAX_LABELS_PER_PARAMETER = 255  # parameter dimensions are single bytes
MAX_PARAMETER_DATA_BYTES = 32000  # a record's next-offset is int16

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
                raise TakeReadError(path, f"parameter {name} has unknown data type {type_code}",
                                    field="parameter section")
            data_start = body + 2 + num_dims
            data_end = data_start + abs(type_code) * math.prod(dims)
            need(data_end, f"parameter {name} data")
            by_group_id.append((group_id, name, _Parameter(type_code, dims, data[data_start:data_end])))
        if next_offset == 0:
            break
        if next_offset < 0:
            raise TakeReadError(path, f"record {name} points backwards ({next_offset})",
                                field="parameter section")
        position = offset_at + next_offset
        need(position, f"record after {name}")

    return {f"{group_names.get(group_id, f'GROUP{group_id}')}:{name}": parameter
            for group_id, name, parameter in by_group_id}


@dataclass
class _Layout:
    """What the header and parameters say about the data section."""

    number_format: _NumberFormat
    parameters: dict[str, _Parameter]
    num_points: int
    analog_words: int
    first_frame: int
    num_frames: int
    scale: float
    scale_field: str
    data_start: int
    rate: float
    rate_field: str


def _read_layout(data: bytes, path) -> _Layout:
    if len(data) < BLOCK_BYTES:
        raise TakeReadError(path, f"file is {len(data)} bytes, shorter than the "
                            f"{BLOCK_BYTES}-byte C3D header", field="header")
    if data[1] != HEADER_MAGIC:
        raise TakeReadError(path, f"byte 2 is 0x{data[1]:02x}, expected 0x{HEADER_MAGIC:02x}: "
                            "not a C3D file", field="header")
    parameter_block = data[0]
    parameter_start = (parameter_block - 1) * BLOCK_BYTES
    if parameter_block < 2 or parameter_start + 4 > len(data):
        raise TakeReadError(path, f"parameter-block pointer {parameter_block} is outside the file "
                            f"({len(data)} bytes)", field="header byte 1")
    processor = data[parameter_start + 3]
    if processor not in PROCESSOR_NAMES.values():
        raise TakeReadError(path, f"processor byte is {processor}, expected 84 (Intel), 85 (DEC) or "
                            f"86 (MIPS); header byte 1 (parameter block {parameter_block}) may be wrong",
                            field="parameter section")
    number_format = _NumberFormat.for_processor(processor)
    parameters = _read_parameters(data, parameter_start, number_format, path)

    def header_uint(offset: int) -> int:
        return int(number_format.ints(data[offset:offset + 2])[0]) & 0xFFFF

    def header_float(offset: int) -> float:
        return float(number_format.floats(data[offset:offset + 4])[0])

    def parameter_number(key: str) -> float | None:
        parameter = parameters.get(key)
        values = parameter.numbers(number_format) if parameter else np.zeros(0)
        return float(values[0]) if values.size else None

    num_points = header_uint(HEADER_POINT_COUNT)
    if num_points == 0:
        raise TakeReadError(path, "the file holds no 3D points", field="header point count")

    first_frame = header_uint(HEADER_FIRST_FRAME)
    last_frame = header_uint(HEADER_LAST_FRAME)
    header_frames = last_frame - first_frame + 1 if last_frame >= first_frame else 0
    # The header's 16-bit last frame overflows on long takes; POINT:FRAMES (unsigned int16 or
    # float) then carries the real count.
    parameter_frames = parameter_number("POINT:FRAMES")
    if parameter_frames is not None and parameters["POINT:FRAMES"].type_code == TYPE_INT16:
        parameter_frames %= 65536
    num_frames = max(header_frames, int(parameter_frames or 0))
    if num_frames <= 0:
        raise TakeReadError(path, f"zero frames (first {first_frame}, last {last_frame})",
                            field="header frame range")

    scale, scale_field = parameter_number("POINT:SCALE"), "POINT:SCALE"
    if scale is None:
        scale, scale_field = header_float(HEADER_SCALE), "header scale"
    if not (math.isfinite(scale) and MIN_ABS_POINT_SCALE <= abs(scale) <= MAX_ABS_POINT_SCALE):
        raise TakeReadError(path, f"scale {scale!r} is not a plausible C3D point scale "
                            f"(|scale| in [{MIN_ABS_POINT_SCALE:g}, {MAX_ABS_POINT_SCALE:g}])",
                            field=scale_field)

    data_block = header_uint(HEADER_DATA_START)
    if data_block <= parameter_block:
        raise TakeReadError(path, f"data-start block {data_block} is not after the parameter block "
                            f"{parameter_block}", field="header word 9")

    rate, rate_field = header_float(HEADER_RATE), "header frame rate"
    if not (math.isfinite(rate) and rate > 0):
        rate, rate_field = parameter_number("POINT:RATE") or float("nan"), "POINT:RATE"

    return _Layout(
        number_format=number_format,
        parameters=parameters,
        num_points=num_points,
        analog_words=header_uint(HEADER_ANALOG_WORDS),
        first_frame=first_frame,
        num_frames=num_frames,
        scale=scale,
        scale_field=scale_field,
        data_start=(data_block - 1) * BLOCK_BYTES,
        rate=rate,
        rate_field=rate_field,
    )


def _frame_stride(layout: _Layout, available: int) -> tuple[int, int]:
    """(bytes per frame, bytes of point data per frame).

    CMU and other files declare analog samples in the header that were never written. If the
    data section is too short for the declared analog data but fits the points alone (up to
    the 512-byte block padding), the analog data is absent and frames hold points only.
    """
    word_bytes = 4 if layout.scale < 0 else 2
    point_bytes = layout.num_points * 4 * word_bytes
    full_stride = point_bytes + layout.analog_words * word_bytes
    points_only = layout.num_frames * point_bytes
    padded_points_only = -(-points_only // BLOCK_BYTES) * BLOCK_BYTES
    if full_stride > point_bytes and available < layout.num_frames * full_stride \
            and points_only <= available <= padded_points_only:
        return point_bytes, point_bytes
    return full_stride, point_bytes


def read_c3d(path, *, units: str | None = None, up_axis: str | None = None) -> MarkerTake:
    """Read the 3D points of a C3D file. `units` / `up_axis` override POINT:UNITS / Y_SCREEN."""
    path = Path(path)
    data = path.read_bytes()
    layout = _read_layout(data, path)

    available = max(len(data) - layout.data_start, 0)
    stride, point_bytes = _frame_stride(layout, available)
    complete_frames = min(layout.num_frames, available // stride)
    if complete_frames == 0:
        raise TakeReadError(path, f"the data section ({available} bytes from byte {layout.data_start}) "
                            f"holds no complete frame of {stride} bytes", field="data section", frame=0)

    frames = np.frombuffer(data, dtype=np.uint8, count=complete_frames * stride, offset=layout.data_start)
    point_data = np.ascontiguousarray(frames.reshape(complete_frames, stride)[:, :point_bytes])
    if layout.scale < 0:
        values = layout.number_format.floats(point_data).reshape(complete_frames, layout.num_points, 4)
        xyz = values[..., :3]
    else:
        values = layout.number_format.ints(point_data).reshape(complete_frames, layout.num_points, 4)
        xyz = values[..., :3] * layout.scale
    visible = values[..., 3] >= 0  # negative residual word: missing (NaN residual too)

    parameters = layout.parameters
    declared_units = next(iter(parameters["POINT:UNITS"].strings()), "") if "POINT:UNITS" in parameters else ""
    units_choice = choose_setting(units, declared_units or DEFAULT_UNITS, argument="units",
                                  declared_field="POINT:UNITS" if declared_units
                                  else f"POINT:UNITS (absent, C3D default {DEFAULT_UNITS})")
    y_screen = next(iter(parameters["POINT:Y_SCREEN"].strings()), "") if "POINT:Y_SCREEN" in parameters else ""
    up_axis_choice = choose_setting(up_axis, y_screen or DEFAULT_Y_SCREEN, argument="up_axis",
                                    declared_field="POINT:Y_SCREEN" if y_screen
                                    else f"POINT:Y_SCREEN (absent, assumed {DEFAULT_Y_SCREEN})")

    return assemble_take(
        xyz,
        path=path,
        fps=layout.rate,
        fps_field=layout.rate_field,
        units=units_choice,
        up_axis=up_axis_choice,
        raw_labels=_point_labels(parameters, layout.num_points),
        first_frame=layout.first_frame,
        visible=visible,
        extra_skipped={SKIP_TRUNCATED: layout.num_frames - complete_frames},
    )


def _point_labels(parameters: dict[str, _Parameter], num_points: int) -> list[str] | None:
    """POINT:LABELS, then LABELS2, LABELS3, ... (each holds at most 255); '' where short."""
    if "POINT:LABELS" not in parameters:
        return None
    labels = list(parameters["POINT:LABELS"].strings())
    index = 2
    while f"POINT:LABELS{index}" in parameters and len(labels) < num_points:
        labels += parameters[f"POINT:LABELS{index}"].strings()
        index += 1
    labels = labels[:num_points]
    return labels + [""] * (num_points - len(labels))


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


def write_c3d(path, take: MarkerTake, *, units: str | None = None, up_axis: str | None = None,
              processor: str = "intel", integer_scale: float | None = None) -> None:
    """Write `take` as C3D: points + residuals (0 present, -1 missing), labels, rate, units.

    units / up_axis default to the take's source convention. Default number format: Intel
    float32. `processor` ('intel', 'dec', 'mips') and `integer_scale` (> 0: int16 coordinates
    in steps of that many units) exist so tests can exercise every format the reader accepts.
    Invalid frames are written with every point missing.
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
