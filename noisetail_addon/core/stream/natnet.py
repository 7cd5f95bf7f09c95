"""OptiTrack NatNet (Motive's streaming protocol, NatNet 3.0 - 4.0 frame layout): decoded from
the documented packet format, served by the replay for tests.

Every message is one UDP datagram: uint16 message id, uint16 payload bytes, payload. A client
sends NAT_CONNECT to the server's command port (1510); the server answers NAT_SERVERINFO (its
name, versions, clock frequency, data port, multicast flag and group), then frames arrive as
NAT_FRAMEOFDATA, multicast to 239.255.42.99:1511 (Motive's default) or unicast.

A NAT_FRAMEOFDATA payload (3.x / 4.0): int32 frame number; marker sets (int32 count; each a
NUL-terminated name, int32 markers, float32 xyz each); legacy "other" markers (int32 count,
float32 xyz each); rigid bodies (int32 count; each int32 id, float32 xyz, float32 qx qy qz qw,
float32 mean error, int16 params); skeletons (int32 count; each int32 id, int32 bones, bones as
rigid bodies); labeled markers (int32 count; each int32 id, float32 xyz, float32 size, int16
params -- bit 0 occluded, bit 4 unlabeled --, float32 residual); force plates and devices (int32
count; each int32 id, int32 channels, per channel int32 frames and float32 values); uint32
timecode, uint32 timecode subframe, float64 timestamp (s), uint64 mid-exposure, data-received
and transmit timestamps (host clock ticks), int16 frame params, int32 end-of-data tag (0).
NatNet 4.1 adds byte counts and asset sections: not decoded here (rejected as 'version').
Positions are metres in Motive's streaming axes (Y up by default).
"""

from __future__ import annotations

import struct

import numpy as np

from .frames import MAX_POINTS, PacketError, check_count, check_points

COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_GROUP = "239.255.42.99"

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_MESSAGESTRING, NAT_DISCONNECT, NAT_KEEPALIVE, NAT_UNRECOGNIZED_REQUEST = 8, 9, 10, 100

HEADER = struct.Struct("<HH")
NAME_LENGTH = 256
SENDER = struct.Struct(f"<{NAME_LENGTH}s4B4B")            # app name, app version, NatNet version
SERVER_EXTRA = struct.Struct("<QH?4B")                    # clock frequency, data port, multicast, group
MAX_DATAGRAM = 65507
SUPPORTED = ((3, 0), (3, 1), (4, 0))
DEFAULT_VERSION = (3, 1, 0, 0)
MAX_SETS = 4096           # marker sets, rigid bodies, skeletons, plates, devices in one frame
MAX_CHANNEL_VALUES = 65536

LABELED_MARKER = np.dtype([("id", "<i4"), ("xyz", "<f4", 3), ("size", "<f4"), ("params", "<i2"),
                           ("residual", "<f4")])
PARAM_OCCLUDED, PARAM_UNLABELED = 0x01, 0x10


def message(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > 0xFFFF:
        raise ValueError(f"{len(payload)}-byte NatNet payload (the header counts 16 bits)")
    return HEADER.pack(message_id, len(payload)) + payload


def split_message(data: bytes) -> tuple[int, memoryview]:
    view = memoryview(data)
    if len(view) < HEADER.size:
        raise PacketError("size", f"{len(view)}-byte datagram")
    message_id, size = HEADER.unpack_from(view, 0)
    if len(view) != HEADER.size + size:
        raise PacketError("size", f"payload says {size} bytes, datagram holds {len(view) - HEADER.size}")
    return message_id, view[HEADER.size:]


# ================================================================================ server side
def server_info(app_name: str = "NoiseTail replay", app_version=(0, 1, 0, 0), natnet_version=DEFAULT_VERSION,
                clock_frequency: int = 1_000_000_000, data_port: int = DATA_PORT, multicast: bool = False,
                group: str = MULTICAST_GROUP) -> bytes:
    name = app_name.encode("utf-8")[:NAME_LENGTH - 1]
    payload = SENDER.pack(name, *app_version, *natnet_version) + SERVER_EXTRA.pack(
        clock_frequency, data_port, multicast, *(int(p) for p in group.split(".")))
    return message(NAT_SERVERINFO, payload)


def model_definitions(markerset: str, labels: list[str]) -> bytes:
    """NAT_MODELDEF with one marker set (type 0) naming the take's markers."""
    parts = [struct.pack("<i", 1), struct.pack("<i", 0), markerset.encode() + b"\0", struct.pack("<i", len(labels))]
    parts += [label.encode("utf-8")[:NAME_LENGTH - 1] + b"\0" for label in labels]
    return message(NAT_MODELDEF, b"".join(parts))


def frame_of_data(frame_number: int, points_m: np.ndarray, ids=None, timestamp_s: float = 0.0,
                  exposure_ticks: int = 0, labeled: bool = False) -> bytes:
    """NAT_FRAMEOFDATA (3.x layout) carrying ``points_m`` (N, 3) as labeled markers (the point
    cloud: ids are point-cloud ids, unlabeled unless ``labeled``) and the legacy marker list."""
    xyz = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)
    markers = np.zeros(len(xyz), dtype=LABELED_MARKER)
    markers["id"] = np.arange(1, len(xyz) + 1) if ids is None else ids
    markers["xyz"] = xyz
    markers["size"] = 0.014
    markers["params"] = 0 if labeled else PARAM_UNLABELED
    parts = [struct.pack("<ii", int(frame_number), 0),          # frame, no marker sets
             struct.pack("<i", len(xyz)), xyz.tobytes(),        # legacy other markers
             struct.pack("<ii", 0, 0),                          # rigid bodies, skeletons
             struct.pack("<i", len(xyz)), markers.tobytes(),    # labeled markers
             struct.pack("<ii", 0, 0),                          # force plates, devices
             struct.pack("<IIdQQQhi", 0, 0, float(timestamp_s), int(exposure_ticks), int(exposure_ticks),
                         int(exposure_ticks), 0, 0)]
    return message(NAT_FRAMEOFDATA, b"".join(parts))


# ================================================================================ client side
def parse_server_info(payload) -> dict:
    if len(payload) < SENDER.size:
        raise PacketError("size", f"{len(payload)}-byte server info")
    fields = SENDER.unpack_from(payload, 0)
    name = bytes(fields[0]).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    out = {"app_name": name, "app_version": tuple(fields[1:5]), "natnet_version": tuple(fields[5:9]),
           "clock_frequency": None, "data_port": None, "multicast": None, "group": None}
    if len(payload) >= SENDER.size + SERVER_EXTRA.size:
        freq, port, multicast, *group = SERVER_EXTRA.unpack_from(payload, SENDER.size)
        out.update(clock_frequency=freq, data_port=port, multicast=bool(multicast), group=".".join(map(str, group)))
    return out


class _Reader:
    """A bounded cursor: every read checks the bytes are there (PacketError otherwise)."""

    def __init__(self, view):
        self.view, self.pos = view, 0

    def take(self, size: int) -> memoryview:
        if size < 0 or self.pos + size > len(self.view):
            raise PacketError("size", f"read of {size} bytes at {self.pos} beyond {len(self.view)}")
        out = self.view[self.pos:self.pos + size]
        self.pos += size
        return out

    def unpack(self, fmt: struct.Struct):
        return fmt.unpack(self.take(fmt.size))

    def count(self, limit: int, what: str, item_size: int = 1) -> int:
        (n,) = self.unpack(_I32)
        check_count(n, limit, what)
        if n * item_size > len(self.view) - self.pos:
            raise PacketError("size", f"{n} {what} do not fit the packet")
        return n

    def cstring(self) -> str:
        rest = bytes(self.view[self.pos:self.pos + NAME_LENGTH])
        end = rest.find(b"\0")
        if end < 0:
            raise PacketError("string", "name without NUL within 256 bytes")
        self.pos += end + 1
        return rest[:end].decode("utf-8", errors="replace")


_I32 = struct.Struct("<i")
_RIGID_BODY = struct.Struct("<i3f4ffh")
_SUFFIX = struct.Struct("<IIdQQQhi")


def _skip_channels(r: _Reader) -> None:
    for _ in range(r.count(MAX_SETS, "plates/devices", 8)):
        r.take(4)
        for _ in range(r.count(MAX_SETS, "channels", 4)):
            r.take(4 * r.count(MAX_CHANNEL_VALUES, "channel values", 4))


def decode_frame(payload, version=(3, 1)) -> dict:
    """A NAT_FRAMEOFDATA payload -> {'frame', 'timestamp', 'exposure_ticks', 'points' (N, 3) float32
    in the stream's units, 'ids'}. The points are the labeled-marker list without occluded markers
    (all reconstructed markers in 3.x), or the legacy list when that is empty."""
    if tuple(version[:2]) not in SUPPORTED:
        raise PacketError("version", f"NatNet {'.'.join(map(str, version[:2]))} (decoded: 3.0, 3.1, 4.0)")
    r = _Reader(memoryview(payload))
    (frame_number,) = r.unpack(_I32)
    for _ in range(r.count(MAX_SETS, "marker sets", 5)):
        r.cstring()
        r.take(12 * r.count(MAX_POINTS, "markers", 12))
    legacy_count = r.count(MAX_POINTS, "markers", 12)
    legacy = np.frombuffer(r.take(12 * legacy_count), dtype="<f4").reshape(-1, 3)
    for _ in range(r.count(MAX_SETS, "rigid bodies", _RIGID_BODY.size)):
        r.take(_RIGID_BODY.size)
    for _ in range(r.count(MAX_SETS, "skeletons", 8)):
        r.take(4)
        r.take(_RIGID_BODY.size * r.count(MAX_SETS, "bones", _RIGID_BODY.size))
    labeled_count = r.count(MAX_POINTS, "labeled markers", LABELED_MARKER.itemsize)
    labeled = np.frombuffer(r.take(LABELED_MARKER.itemsize * labeled_count), dtype=LABELED_MARKER)
    _skip_channels(r)  # force plates
    _skip_channels(r)  # devices
    _tc, _sub, timestamp, exposure, _received, _transmit, _params, _eod = r.unpack(_SUFFIX)
    if r.pos != len(r.view):
        raise PacketError("size", f"{len(r.view) - r.pos} bytes after the end of the frame")
    if labeled_count:
        keep = (labeled["params"] & PARAM_OCCLUDED) == 0
        points, ids = labeled["xyz"][keep].astype(np.float32), labeled["id"][keep].copy()
    else:
        points, ids = legacy.astype(np.float32), np.arange(1, legacy_count + 1, dtype=np.int32)
    if not np.isfinite(timestamp):
        raise PacketError("non_finite", "timestamp")
    points = check_points(points, allow_missing=False)
    return {"frame": int(frame_number), "timestamp": float(timestamp), "exposure_ticks": int(exposure),
            "points": points, "ids": ids}
