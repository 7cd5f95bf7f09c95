"""Qualisys QTM real-time protocol (little-endian port): the packets NoiseTail reads and serves.

Decoded from the protocol's documentation (QTM RT server protocol, versions 1.8 - 1.25), not
through Qualisys' client package: the receiver must validate every byte itself, without an
event loop, and the add-on ships no extra dependency. The tests point the vendor's own client
(``qtm-rt``, MIT) at NoiseTail's replay server to check both directions.

Every packet: uint32 size (including this 8-byte header), uint32 type, payload. Commands,
command responses, errors and XML are NUL-terminated text. A data packet is int64 timestamp
(microseconds), uint32 frame number, uint32 component count, then components, each uint32
size (including its 8-byte header), uint32 component type, body. The 3D components carry
uint32 marker count, uint16 2D drop rate, uint16 2D out-of-sync rate, then per marker float32
x, y, z in millimetres (QTM's axes; labeled "3D" sends NaN for a missing trajectory), plus a
uint32 id ("3D no labels") and/or a float32 residual ("... res").
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from .frames import MAX_POINTS, PacketError, check_count, check_points

PORT = 22223                 # little-endian RT port (22222 is the legacy 1.0 protocol)
PROTOCOL_VERSION = "1.25"
HEADER = struct.Struct("<II")
DATA_HEADER = struct.Struct("<qII")
COMPONENT_HEADER = struct.Struct("<II")
MARKERS_HEADER = struct.Struct("<IHH")
MAX_PACKET = 8 * 1024 * 1024  # larger than any 3D frame NoiseTail accepts (65536 markers x 20 bytes)
MAX_TEXT = 1024 * 1024        # commands, responses, XML

TYPE_ERROR, TYPE_COMMAND, TYPE_XML, TYPE_DATA, TYPE_NO_MORE_DATA, TYPE_C3D, TYPE_EVENT = 0, 1, 2, 3, 4, 5, 6
PACKET_TYPES = {TYPE_ERROR, TYPE_COMMAND, TYPE_XML, TYPE_DATA, TYPE_NO_MORE_DATA, TYPE_C3D, TYPE_EVENT, 7, 8, 9}

COMPONENT_3D, COMPONENT_3D_NO_LABELS, COMPONENT_3D_RES, COMPONENT_3D_NO_LABELS_RES = 1, 2, 9, 10
COMPONENT_NAMES = {"3d": COMPONENT_3D, "3dnolabels": COMPONENT_3D_NO_LABELS, "3dres": COMPONENT_3D_RES,
                   "3dnolabelsres": COMPONENT_3D_NO_LABELS_RES}
# per-marker bytes and (has id, has residual)
_MARKER_LAYOUT = {COMPONENT_3D: (12, False, False), COMPONENT_3D_NO_LABELS: (16, True, False),
                  COMPONENT_3D_RES: (16, False, True), COMPONENT_3D_NO_LABELS_RES: (20, True, True)}
_MARKER_DTYPES = {
    COMPONENT_3D: np.dtype([("xyz", "<f4", 3)]),
    COMPONENT_3D_NO_LABELS: np.dtype([("xyz", "<f4", 3), ("id", "<u4")]),
    COMPONENT_3D_RES: np.dtype([("xyz", "<f4", 3), ("residual", "<f4")]),
    COMPONENT_3D_NO_LABELS_RES: np.dtype([("xyz", "<f4", 3), ("id", "<u4"), ("residual", "<f4")]),
}

EVENT_CONNECTED, EVENT_CONNECTION_CLOSED = 1, 2
EVENT_RT_FROM_FILE_STARTED, EVENT_RT_FROM_FILE_STOPPED = 8, 9

# QTM's "AxisUpwards" -> the rotation taking QTM coordinates to core (Y up), all proper rotations.
_UP_ROTATIONS = {
    "+Y": np.eye(3),
    "-Y": np.diag([1.0, -1.0, -1.0]),
    "+Z": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),   # (x, y, z) -> (x, z, -y), as core.io.axes
    "-Z": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
    "+X": np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]),
    "-X": np.array([[0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]]),
}
MM = 1e-3


def up_rotation(axis_upwards: str) -> np.ndarray:
    key = axis_upwards.strip().upper()
    if key in ("X", "Y", "Z"):
        key = "+" + key
    if key not in _UP_ROTATIONS:
        raise PacketError("parameters", f"unknown AxisUpwards {axis_upwards!r}")
    return _UP_ROTATIONS[key]


def qtm_to_core(points_mm: np.ndarray, axis_upwards: str = "+Z") -> np.ndarray:
    return (np.asarray(points_mm, dtype=np.float64) * MM) @ up_rotation(axis_upwards).T


def core_to_qtm(points_m: np.ndarray, axis_upwards: str = "+Z") -> np.ndarray:
    return (np.asarray(points_m, dtype=np.float64) @ up_rotation(axis_upwards)) / MM


# ================================================================================ encoding
def packet(packet_type: int, payload: bytes) -> bytes:
    return HEADER.pack(HEADER.size + len(payload), packet_type) + payload


def text_packet(packet_type: int, text: str) -> bytes:
    return packet(packet_type, text.encode("utf-8") + b"\0")


def event_packet(event: int) -> bytes:
    return packet(TYPE_EVENT, bytes([event]))


def marker_component(component: int, points_mm: np.ndarray, ids=None, residuals=None) -> bytes:
    """One 3D component: ``points_mm`` (N, 3) in QTM's axes, NaN rows for missing markers."""
    dtype = _MARKER_DTYPES[component]
    xyz = np.asarray(points_mm, dtype=np.float32).reshape(-1, 3)
    body = np.zeros(len(xyz), dtype=dtype)
    body["xyz"] = xyz
    _, has_id, has_res = _MARKER_LAYOUT[component]
    if has_id:
        body["id"] = np.arange(1, len(xyz) + 1) if ids is None else ids
    if has_res:
        body["residual"] = np.where(np.isnan(xyz[:, 0]), -1.0, 0.0) if residuals is None else residuals
    payload = MARKERS_HEADER.pack(len(xyz), 0, 0) + body.tobytes()
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(payload), component) + payload


def data_packet(timestamp_us: int, frame_number: int, components: list[bytes]) -> bytes:
    return packet(TYPE_DATA, DATA_HEADER.pack(int(timestamp_us), int(frame_number) & 0xFFFFFFFF, len(components))
                  + b"".join(components))


def parameters_xml(parts, frequency: float, labels: list[str], axis_upwards: str = "+Z",
                   version: str = PROTOCOL_VERSION) -> str:
    """The XML QTM answers ``GetParameters`` with, for the General and 3D parts NoiseTail serves."""
    root = ET.Element(f"QTM_Parameters_Ver_{version}")
    parts = {p.lower() for p in parts}
    if parts & {"all", "general"}:
        general = ET.SubElement(root, "General")
        ET.SubElement(general, "Frequency").text = f"{frequency:g}"
        ET.SubElement(general, "Capture_Time").text = "0"
        ET.SubElement(general, "Start_On_External_Trigger").text = "false"
    if parts & {"all", "3d"}:
        the_3d = ET.SubElement(root, "The_3D")
        ET.SubElement(the_3d, "AxisUpwards").text = axis_upwards
        ET.SubElement(the_3d, "CalibrationTime").text = ""
        ET.SubElement(the_3d, "Labels").text = str(len(labels))
        for name in labels:
            label = ET.SubElement(the_3d, "Label")
            ET.SubElement(label, "Name").text = name
            ET.SubElement(label, "RGBColor").text = "16711680"
            ET.SubElement(label, "Trajectory_Type").text = "Measured"
    return ET.tostring(root, encoding="unicode")


# ================================================================================ decoding
class Deframer:
    """Cuts the TCP stream into (type, payload) packets; a size outside [8, MAX_PACKET] or an
    unknown type means the stream cannot be trusted: PacketError, drop the connection."""

    def __init__(self, max_packet: int = MAX_PACKET):
        self.max_packet = max_packet
        self._buffer = bytearray()
        self.error: PacketError | None = None  # set when the stream broke after sound packets

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buffer += data
        out = []
        while len(self._buffer) >= HEADER.size:
            size, packet_type = HEADER.unpack_from(self._buffer, 0)
            problem = None
            if not HEADER.size <= size <= self.max_packet or packet_type not in PACKET_TYPES:
                problem = f"packet size {size}, type {packet_type}"
            elif packet_type in (TYPE_COMMAND, TYPE_ERROR, TYPE_XML) and size > HEADER.size + MAX_TEXT:
                problem = f"{size}-byte text packet"
            if problem is not None:
                self._buffer.clear()
                if out:  # hand on the sound packets before it; the stream is broken from here
                    self.error = PacketError("framing", problem)
                    break
                raise PacketError("framing", problem)
            if len(self._buffer) < size:
                break
            out.append((packet_type, bytes(self._buffer[HEADER.size:size])))
            del self._buffer[:size]
        return out


def decode_text(payload: bytes) -> str:
    return payload.rstrip(b"\0").decode("utf-8", errors="replace")


@dataclass
class Markers:
    points_mm: np.ndarray          # (N, 3) float32 in QTM's axes, NaN rows missing
    ids: np.ndarray | None = None  # (N,) uint32 ("no labels" components)
    residuals: np.ndarray | None = None


@dataclass
class DataFrame:
    timestamp_us: int
    frame_number: int
    components: dict = field(default_factory=dict)  # component type -> Markers (3D kinds only)


def decode_data(payload: bytes, max_markers: int = MAX_POINTS) -> DataFrame:
    """A data packet's payload (after the 8-byte header). Every component's size must fit the
    packet; a 3D component's size must equal its header plus count x marker size exactly."""
    view = memoryview(payload)
    if len(view) < DATA_HEADER.size:
        raise PacketError("size", f"{len(view)}-byte data packet")
    timestamp, frame_number, count = DATA_HEADER.unpack_from(view, 0)
    check_count(count, 32, "components")
    frame = DataFrame(int(timestamp), int(frame_number))
    position = DATA_HEADER.size
    for _ in range(count):
        if position + COMPONENT_HEADER.size > len(view):
            raise PacketError("size", "component header beyond the packet")
        size, component = COMPONENT_HEADER.unpack_from(view, position)
        if size < COMPONENT_HEADER.size or position + size > len(view):
            raise PacketError("size", f"component of {size} bytes at {position} in a {len(view)}-byte packet")
        body = view[position + COMPONENT_HEADER.size:position + size]
        position += size
        if component not in _MARKER_LAYOUT:
            continue  # other components (6D, analog, ...) are skipped, not decoded
        if component in frame.components:
            raise PacketError("component", f"component {component} twice")
        if len(body) < MARKERS_HEADER.size:
            raise PacketError("size", "3D component shorter than its header")
        markers, _drop, _sync = MARKERS_HEADER.unpack_from(body, 0)
        check_count(markers, max_markers, "markers")
        stride, has_id, has_res = _MARKER_LAYOUT[component]
        if len(body) != MARKERS_HEADER.size + stride * markers:
            raise PacketError("size", f"3D component of {len(body)} bytes for {markers} markers")
        rows = np.frombuffer(body, dtype=_MARKER_DTYPES[component], count=markers, offset=MARKERS_HEADER.size)
        xyz = check_points(np.array(rows["xyz"], dtype=np.float32), metres_per_unit=MM, allow_missing=True)
        frame.components[component] = Markers(xyz, rows["id"].copy() if has_id else None,
                                              rows["residual"].copy() if has_res else None)
    if position != len(view):
        raise PacketError("size", f"{len(view) - position} bytes after the last component")
    return frame


def parse_parameters(xml_text: str) -> dict:
    """Frequency, 3D labels and AxisUpwards from a GetParameters answer (PacketError when the
    XML does not parse)."""
    if len(xml_text) > MAX_TEXT:
        raise PacketError("parameters", "XML too large")
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise PacketError("parameters", f"XML: {exc}") from None
    out = {"frequency": None, "labels": [], "axis_upwards": "+Z"}
    frequency = root.findtext("./General/Frequency")
    if frequency:
        try:
            out["frequency"] = float(frequency)
        except ValueError:
            raise PacketError("parameters", f"frequency {frequency!r}") from None
    the_3d = root.find("./The_3D")
    if the_3d is not None:
        axis = the_3d.findtext("AxisUpwards")
        if axis:
            up_rotation(axis)  # validates
            out["axis_upwards"] = axis.strip().upper()
        out["labels"] = [label.findtext("Name") or "" for label in the_3d.findall("Label")][:MAX_POINTS]
    return out
