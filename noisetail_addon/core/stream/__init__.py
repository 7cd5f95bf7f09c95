"""Live input: protocols (NoiseTail's NTLC, QTM RT, NatNet), the receiver thread, the replay
server, recording, the real-time solver loop and One-Euro smoothing. numpy only (no bpy)."""

from .frames import CLOCK_SOURCE, CLOCK_UNIX, MAX_POINTS, CloudFrame, PacketError
from .live import LiveOptions, LivePose, LiveSolver, default_tracker_factory, status_line
from .one_euro import OneEuro, PoseSmoother
from .receiver import FrameQueue, Receiver
from .record import StreamRecorder
from .replay import FORMATS, Replay
from .sources import SOURCE_KINDS, open_source, parse_source

__all__ = [
    "CLOCK_SOURCE", "CLOCK_UNIX", "MAX_POINTS", "CloudFrame", "PacketError", "LiveOptions", "LivePose",
    "LiveSolver", "default_tracker_factory", "status_line", "OneEuro", "PoseSmoother", "FrameQueue", "Receiver",
    "StreamRecorder", "FORMATS", "Replay", "SOURCE_KINDS", "open_source", "parse_source",
]
