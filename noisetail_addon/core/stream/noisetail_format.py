"""NoiseTail's own live format (NTLC, version 1): one marker cloud per UDP datagram, or the same
messages length-prefixed on a TCP stream for clouds too large for a datagram.

Message (little endian; the layout is documented in docs/live.md):

    offset  size  field
    0       4     magic b"NTLC"
    4       2     version (1)
    6       2     flags: bit 0 per-point confidence follows the points;
                         bit 1 the timestamp is the sender's own clock, not Unix time;
                         the other bits are reserved and must be 0
    8       4     sequence (uint32, +1 per frame, wraps)
    12      4     point count N (uint32)
    16      8     capture timestamp (int64, microseconds; since the Unix epoch unless bit 1)
    24      12 N  points: float32 x, y, z per point, metres, Y up (NoiseTail's core convention);
                  a point with all three NaN is a missing slot, anything else non-finite is malformed
    24+12N  4 N   confidence: float32 in [0, 1] per point (only with flag bit 0)

A datagram is exactly one message (its length must equal 24 + 12 N [+ 4 N]). On TCP each
message is preceded by its length as uint32 (little endian), at most ``MAX_MESSAGE`` bytes.
"""

from __future__ import annotations

import struct
import time

import numpy as np

from .frames import CLOCK_SOURCE, CLOCK_UNIX, MAX_POINTS, CloudFrame, PacketError, check_confidence, check_count, \
    check_points

MAGIC = b"NTLC"
VERSION = 1
FLAG_CONFIDENCE = 0x1
FLAG_SOURCE_CLOCK = 0x2
KNOWN_FLAGS = FLAG_CONFIDENCE | FLAG_SOURCE_CLOCK
HEADER = struct.Struct("<4sHHIIq")
LENGTH = struct.Struct("<I")
DEFAULT_PORT = 9763
MAX_DATAGRAM = 65507  # the largest UDP payload over IPv4
MAX_MESSAGE = HEADER.size + 16 * MAX_POINTS
MAX_DATAGRAM_POINTS = (MAX_DATAGRAM - HEADER.size) // 12  # without confidence


def encode_frame(points, sequence: int, timestamp_us: int | None = None, confidence=None,
                 source_clock: bool = False) -> bytes:
    """One NTLC message. ``points`` (N, 3) metres, Y up (NaN rows = missing slots);
    ``timestamp_us`` default: now, Unix microseconds."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    count = len(xyz)
    if count > MAX_POINTS:
        raise ValueError(f"{count} points: NTLC carries at most {MAX_POINTS} per frame")
    flags = FLAG_SOURCE_CLOCK if source_clock else 0
    parts = [None, xyz.tobytes()]
    if confidence is not None:
        conf = np.ascontiguousarray(np.asarray(confidence, dtype=np.float32).reshape(-1))
        if conf.shape != (count,):
            raise ValueError(f"confidence has {conf.shape[0]} values for {count} points")
        flags |= FLAG_CONFIDENCE
        parts.append(conf.tobytes())
    if timestamp_us is None:
        timestamp_us = time.time_ns() // 1000
    parts[0] = HEADER.pack(MAGIC, VERSION, flags, int(sequence) & 0xFFFFFFFF, count, int(timestamp_us))
    return b"".join(parts)


def message_size(count: int, confidence: bool) -> int:
    return HEADER.size + (16 if confidence else 12) * count


def decode_frame(data) -> CloudFrame:
    """Validate and decode one NTLC message (a datagram, or a TCP message without its length)."""
    view = memoryview(data)
    if len(view) < HEADER.size:
        raise PacketError("size", f"{len(view)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, flags, sequence, count, timestamp_us = HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise PacketError("magic", repr(bytes(magic)))
    if version != VERSION:
        raise PacketError("version", f"version {version} (this receiver reads {VERSION})")
    if flags & ~KNOWN_FLAGS:
        raise PacketError("flags", f"reserved flag bits set: {flags:#06x}")
    check_count(count)
    with_conf = bool(flags & FLAG_CONFIDENCE)
    if len(view) != message_size(count, with_conf):
        raise PacketError("size", f"{len(view)} bytes for {count} points (expected {message_size(count, with_conf)})")
    xyz = np.frombuffer(view, dtype="<f4", count=3 * count, offset=HEADER.size).reshape(count, 3)
    xyz = check_points(xyz)
    conf = None
    if with_conf:
        conf = check_confidence(np.frombuffer(view, dtype="<f4", count=count, offset=HEADER.size + 12 * count))
        conf = conf.astype(np.float64)
    clock = CLOCK_SOURCE if flags & FLAG_SOURCE_CLOCK else CLOCK_UNIX
    return CloudFrame(points=xyz.astype(np.float64), sequence=int(sequence), capture_time=timestamp_us * 1e-6,
                      clock=clock, confidence=conf)


def peek_sequence(data) -> int:
    """The sequence number of a message whose header and size are sound (PacketError otherwise),
    without decoding its points: for datagrams superseded by newer ones in the same read."""
    view = memoryview(data)
    if len(view) < HEADER.size:
        raise PacketError("size", f"{len(view)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, flags, sequence, count, _ = HEADER.unpack_from(view, 0)
    if magic != MAGIC or version != VERSION or flags & ~KNOWN_FLAGS or count > MAX_POINTS \
            or len(view) != message_size(count, bool(flags & FLAG_CONFIDENCE)):
        return decode_frame(data).sequence  # raises the precise PacketError
    return int(sequence)


def tcp_message(message: bytes) -> bytes:
    """A message with its TCP length prefix."""
    if len(message) > MAX_MESSAGE:
        raise ValueError(f"{len(message)}-byte message exceeds {MAX_MESSAGE}")
    return LENGTH.pack(len(message)) + message


class TcpDeframer:
    """Cuts a TCP byte stream into NTLC messages. A length prefix beyond ``MAX_MESSAGE`` (or
    below the header size) means the stream is not NTLC or lost sync: ``feed`` raises
    PacketError and the connection must be dropped. Holds at most one partial message."""

    def __init__(self, max_message: int = MAX_MESSAGE):
        self.max_message = max_message
        self._buffer = bytearray()
        self.error: PacketError | None = None  # set when the stream broke after sound packets

    def feed(self, data: bytes) -> list[bytes]:
        self._buffer += data
        out = []
        while len(self._buffer) >= LENGTH.size:
            (size,) = LENGTH.unpack_from(self._buffer, 0)
            if not HEADER.size <= size <= self.max_message:
                self._buffer.clear()
                if out:  # hand on the sound messages before it; the stream is broken from here
                    self.error = PacketError("framing", f"length prefix {size}")
                    break
                raise PacketError("framing", f"length prefix {size}")
            if len(self._buffer) < LENGTH.size + size:
                break
            out.append(bytes(self._buffer[LENGTH.size:LENGTH.size + size]))
            del self._buffer[:LENGTH.size + size]
        return out
