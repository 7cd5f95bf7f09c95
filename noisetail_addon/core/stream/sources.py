"""Live sources: one socket each, polled by the receiver thread (never by Blender's UI).

``open_source("qtm:192.168.1.20")`` etc. (see ``parse_source``). Every source validates every
packet with its protocol's decoder and counts the malformed ones in ``malformed`` by reason;
a packet never raises out of ``poll``. ``poll`` raises ConnectionError / OSError only when the
connection itself is gone; the receiver then closes and reopens the source.

Binding: the NoiseTail UDP source binds to loopback (127.0.0.1) unless given an interface; the
client sources (NoiseTail TCP, QTM, NatNet unicast) connect to the server they are given, and a
NatNet unicast socket is ``connect``-ed so that the kernel drops datagrams from anyone else.
"""

from __future__ import annotations

import select
import socket
import time
from collections import Counter

import numpy as np

from ..io.axes import to_core
from . import natnet, noisetail_format, qtm
from .frames import CLOCK_SOURCE, CloudFrame, PacketError

LOOPBACK = "127.0.0.1"
MAX_BATCH = 512            # datagrams decoded per poll before the receiver looks at its stop flag
RECEIVE_BUFFER = 1 << 21   # bytes of kernel buffer asked for (bounded: a flood is dropped by the kernel)
HANDSHAKE_TIMEOUT = 3.0
SUPERSEDE_KEEP = 4         # of one read's datagrams, the newest this many are decoded in full


class Source:
    kind = "source"

    def __init__(self, host: str, port: int):
        self.host, self.port = host, int(port)
        self.malformed: Counter = Counter()
        self.packets = 0
        self.sock: socket.socket | None = None
        self.status = "closed"
        self.info: dict = {}
        self.keep_all = False  # the receiver sets it while recording: decode every frame

    @property
    def is_open(self) -> bool:
        return self.sock is not None

    def describe(self) -> str:
        return f"{self.kind} {self.host}:{self.port}"

    def open(self) -> None:
        raise NotImplementedError

    def poll(self, timeout: float) -> list[CloudFrame]:
        raise NotImplementedError

    def close(self) -> None:
        sock, self.sock = self.sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass
        self.status = "closed"

    def _bad(self, exc: PacketError) -> None:
        self.malformed[exc.reason] += 1

    @staticmethod
    def _readable(sock, timeout: float) -> bool:
        try:
            ready, _, _ = select.select([sock], [], [], max(0.0, timeout))
        except (ValueError, OSError):  # closed under us (stop)
            raise ConnectionError("socket closed") from None
        return bool(ready)


# ====================================================================================== NoiseTail
class NoiseTailUdpSource(Source):
    """Binds ``host:port`` (loopback by default) and reads one NTLC message per datagram."""

    kind = "noisetail"

    def __init__(self, host: str = LOOPBACK, port: int = noisetail_format.DEFAULT_PORT):
        super().__init__(host or LOOPBACK, port)

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            sock.bind((self.host, self.port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self.port = sock.getsockname()[1]  # port 0: the one the kernel gave
        self.sock = sock
        self.status = f"listening on {self.host}:{self.port}"

    def poll(self, timeout: float) -> list[CloudFrame]:
        sock = self.sock
        if sock is None or not self._readable(sock, timeout):
            return []
        datagrams = []
        for _ in range(MAX_BATCH):
            try:
                datagrams.append(sock.recv(noisetail_format.MAX_DATAGRAM + 1))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                if self.sock is None:
                    raise ConnectionError("socket closed") from None
                continue  # e.g. ICMP errors surfaced on a UDP socket
        self.packets += len(datagrams)
        # Under a burst or a flood only the newest few are decoded in full (unless every frame is
        # kept): the older ones would be dropped by the newest-wins queue anyway, and decoding them
        # would take the CPU the solver needs. Their headers still count for loss bookkeeping.
        full_from = 0 if self.keep_all else max(0, len(datagrams) - SUPERSEDE_KEEP)
        out = []
        for i, data in enumerate(datagrams):
            try:
                if i < full_from:
                    out.append(CloudFrame(points=None, sequence=noisetail_format.peek_sequence(data),
                                          capture_time=0.0))
                else:
                    out.append(noisetail_format.decode_frame(data))
            except PacketError as exc:
                self._bad(exc)
        return out


class NoiseTailTcpSource(Source):
    """Connects to a NoiseTail TCP sender and reads length-prefixed NTLC messages."""

    kind = "noisetail-tcp"

    def __init__(self, host: str = LOOPBACK, port: int = noisetail_format.DEFAULT_PORT):
        super().__init__(host or LOOPBACK, port)
        self._deframer = noisetail_format.TcpDeframer()

    def open(self) -> None:
        sock = socket.create_connection((self.host, self.port), timeout=HANDSHAKE_TIMEOUT)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        sock.setblocking(False)
        self._deframer = noisetail_format.TcpDeframer()
        self.sock = sock
        self.status = f"connected to {self.host}:{self.port}"

    def poll(self, timeout: float) -> list[CloudFrame]:
        sock = self.sock
        if sock is None or not self._readable(sock, timeout):
            return []
        try:
            data = sock.recv(1 << 20)
        except (BlockingIOError, InterruptedError):
            return []
        if not data:
            raise ConnectionError("the sender closed the connection")
        try:
            messages = self._deframer.feed(data)
        except PacketError as exc:
            self._bad(exc)
            raise ConnectionError(f"stream out of sync ({exc})") from None
        out = []
        for msg in messages:
            self.packets += 1
            try:
                out.append(noisetail_format.decode_frame(msg))
            except PacketError as exc:
                self._bad(exc)
        if self._deframer.error is not None:
            self._bad(self._deframer.error)
            self.close()  # the frames before the break are still handed on; the next poll reconnects
        return out


# ====================================================================================== QTM
class QtmSource(Source):
    """QTM's RT protocol over TCP: Version, GetParameters General 3D, StreamFrames AllFrames.

    ``component``: '3dnolabels' (the raw cloud with QTM's point ids; default), or '3d' (QTM's
    labeled trajectories, NaN where missing, one slot per label). Points are converted from
    millimetres and QTM's AxisUpwards to core metres, Y up."""

    kind = "qtm"

    def __init__(self, host: str = LOOPBACK, port: int = qtm.PORT, component: str = "3dnolabels"):
        super().__init__(host or LOOPBACK, port)
        if component.lower() not in qtm.COMPONENT_NAMES:
            raise ValueError(f"unknown QTM component {component!r} (one of {', '.join(qtm.COMPONENT_NAMES)})")
        self.component_name = component.lower()
        self.component = qtm.COMPONENT_NAMES[self.component_name]
        self._deframer = qtm.Deframer()
        self.axis_upwards = "+Z"

    def _send(self, text: str) -> None:
        self.sock.sendall(qtm.text_packet(qtm.TYPE_COMMAND, text))

    def _expect(self, wanted: tuple[int, ...], deadline: float) -> tuple[int, bytes]:
        """The next packet of one of the ``wanted`` types (events and data are skipped)."""
        while True:
            while self._pending:
                packet_type, payload = self._pending.pop(0)
                if packet_type == qtm.TYPE_ERROR:
                    raise ConnectionError(f"QTM: {qtm.decode_text(payload)}")
                if packet_type in wanted:
                    return packet_type, payload
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ConnectionError("QTM: no answer")
            self.sock.settimeout(remaining)
            data = self.sock.recv(1 << 16)
            if not data:
                raise ConnectionError("QTM closed the connection")
            self._pending.extend(self._deframer.feed(data))

    def open(self) -> None:
        self._deframer = qtm.Deframer()
        self._pending = []
        sock = socket.create_connection((self.host, self.port), timeout=HANDSHAKE_TIMEOUT)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        try:
            deadline = time.monotonic() + HANDSHAKE_TIMEOUT
            self._expect((qtm.TYPE_COMMAND,), deadline)  # "QTM RT Interface connected"
            self._send(f"Version {qtm.PROTOCOL_VERSION}")
            self._expect((qtm.TYPE_COMMAND,), deadline)
            self._send("GetParameters General 3D")
            _, xml = self._expect((qtm.TYPE_XML,), deadline)
            params = qtm.parse_parameters(qtm.decode_text(xml))
            self.axis_upwards = params["axis_upwards"]
            self.info = params
            self._send(f"StreamFrames AllFrames {self.component_name}")
        except (PacketError, OSError, ConnectionError):
            self.close()
            raise
        sock.settimeout(None)
        sock.setblocking(False)
        self.status = f"QTM {self.host}:{self.port}, {len(params['labels'])} labels, " \
                      f"{params['frequency'] or '?'} Hz, {self.axis_upwards} up"

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.setblocking(True)
                self.sock.settimeout(0.2)
                self._send("StreamFrames Stop")
            except OSError:
                pass
        super().close()

    def poll(self, timeout: float) -> list[CloudFrame]:
        sock = self.sock
        if sock is None or not self._readable(sock, timeout):
            return []
        try:
            data = sock.recv(1 << 20)
        except (BlockingIOError, InterruptedError):
            return []
        if not data:
            raise ConnectionError("QTM closed the connection")
        try:
            packets = self._pending + self._deframer.feed(data)
        except PacketError as exc:
            self._bad(exc)
            raise ConnectionError(f"QTM stream out of sync ({exc})") from None
        self._pending = []
        out = []
        for packet_type, payload in packets:
            if packet_type == qtm.TYPE_NO_MORE_DATA:
                self.status = "QTM: no measurement running"
            if packet_type != qtm.TYPE_DATA:
                continue
            self.packets += 1
            try:
                frame = qtm.decode_data(payload)
                markers = frame.components.get(self.component)
                if markers is None:
                    raise PacketError("component", f"no {self.component_name} component")
                out.append(CloudFrame(points=qtm.qtm_to_core(markers.points_mm, self.axis_upwards),
                                      sequence=frame.frame_number, capture_time=frame.timestamp_us * 1e-6,
                                      clock=CLOCK_SOURCE))
            except PacketError as exc:
                self._bad(exc)
        if self._deframer.error is not None:
            self._bad(self._deframer.error)
            self.close()  # the frames before the break are still handed on; the next poll reconnects
        return out


# ====================================================================================== NatNet
class NatNetSource(Source):
    """NatNet: NAT_CONNECT to the server's command port, frames on the same (connected, so
    filtered) socket; or, with ``multicast`` (a group such as 239.255.42.99), frames from the
    group on ``data_port`` through ``interface``. ``units`` / ``up_axis``: Motive's streaming
    settings (metres, Y up by default)."""

    kind = "natnet"
    KEEPALIVE_S = 1.0

    def __init__(self, host: str = LOOPBACK, port: int = natnet.COMMAND_PORT, multicast: str | None = None,
                 data_port: int = natnet.DATA_PORT, interface: str = LOOPBACK, units: str = "m",
                 up_axis: str = "y"):
        super().__init__(host or LOOPBACK, port)
        self.multicast, self.data_port, self.interface = multicast, int(data_port), interface
        self.units, self.up_axis = units, up_axis
        self.version = natnet.DEFAULT_VERSION
        self.data_sock: socket.socket | None = None
        self._buffer = bytearray(natnet.MAX_DATAGRAM + 1)
        self._last_keepalive = 0.0

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            sock.connect((self.host, self.port))
            sock.settimeout(HANDSHAKE_TIMEOUT)
            sock.send(natnet.message(natnet.NAT_CONNECT, b"Ping\0"))
            deadline = time.monotonic() + HANDSHAKE_TIMEOUT
            while True:
                sock.settimeout(max(0.01, deadline - time.monotonic()))
                data = sock.recv(natnet.MAX_DATAGRAM + 1)
                try:
                    message_id, payload = natnet.split_message(data)
                except PacketError as exc:
                    self._bad(exc)
                    continue
                if message_id == natnet.NAT_SERVERINFO:
                    self.info = natnet.parse_server_info(payload)
                    break
        except (OSError, PacketError) as exc:
            sock.close()
            raise ConnectionError(f"NatNet server {self.host}:{self.port} did not answer ({exc})") from None
        self.version = self.info["natnet_version"]
        if tuple(self.version[:2]) not in natnet.SUPPORTED:
            sock.close()
            raise ConnectionError(f"NatNet {'.'.join(map(str, self.version))} is not decoded (3.0, 3.1, 4.0 are)")
        sock.setblocking(False)
        self.sock = sock
        if self.multicast:
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            data.bind((self.multicast, self.data_port))
            membership = socket.inet_aton(self.multicast) + socket.inet_aton(self.interface)
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            data.setblocking(False)
            self.data_sock = data
        self._last_keepalive = time.monotonic()
        self.status = f"{self.info['app_name']} (NatNet {'.'.join(map(str, self.version))}) at {self.host}:{self.port}"

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.send(natnet.message(natnet.NAT_DISCONNECT))
            except OSError:
                pass
        data, self.data_sock = self.data_sock, None
        if data is not None:
            data.close()
        super().close()

    def poll(self, timeout: float) -> list[CloudFrame]:
        sock = self.sock
        if sock is None:
            return []
        now = time.monotonic()
        if now - self._last_keepalive > self.KEEPALIVE_S:
            self._last_keepalive = now
            try:
                sock.send(natnet.message(natnet.NAT_KEEPALIVE))
            except OSError:
                pass
        socks = [s for s in (sock, self.data_sock) if s is not None]
        try:
            ready, _, _ = select.select(socks, [], [], max(0.0, timeout))
        except (ValueError, OSError):
            raise ConnectionError("socket closed") from None
        out = []
        for s in ready:
            for _ in range(MAX_BATCH):
                try:
                    size = s.recv_into(self._buffer)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:
                    raise ConnectionError("the NatNet server is gone") from None
                except OSError:
                    if self.sock is None:
                        raise ConnectionError("socket closed") from None
                    break
                frame = self._decode(memoryview(self._buffer)[:size])
                if frame is not None:
                    out.append(frame)
        return out

    def _decode(self, data) -> CloudFrame | None:
        try:
            message_id, payload = natnet.split_message(data)
            if message_id == natnet.NAT_SERVERINFO:
                self.info = natnet.parse_server_info(payload)
                return None
            if message_id != natnet.NAT_FRAMEOFDATA:
                return None
            self.packets += 1
            decoded = natnet.decode_frame(payload, self.version)
        except PacketError as exc:
            self._bad(exc)
            return None
        points = to_core(decoded["points"], self.units, self.up_axis)
        if points.size and np.abs(points).max() > 1000.0:
            self._bad(PacketError("range"))
            return None
        return CloudFrame(points=points, sequence=decoded["frame"] & 0xFFFFFFFF, capture_time=decoded["timestamp"],
                          clock=CLOCK_SOURCE)


# ====================================================================================== factory
SOURCE_KINDS = {"noisetail": NoiseTailUdpSource, "noisetail-tcp": NoiseTailTcpSource, "qtm": QtmSource,
                "natnet": NatNetSource}
DEFAULT_PORTS = {"noisetail": noisetail_format.DEFAULT_PORT, "noisetail-tcp": noisetail_format.DEFAULT_PORT,
                 "qtm": qtm.PORT, "natnet": natnet.COMMAND_PORT}


def parse_source(spec: str) -> tuple[str, str, int]:
    """'KIND[:HOST[:PORT]]' -> (kind, host, port); KIND one of noisetail (UDP, HOST = the local
    interface to bind), noisetail-tcp, qtm, natnet (HOST = the server)."""
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    if kind not in SOURCE_KINDS:
        raise ValueError(f"unknown source {kind!r} (one of {', '.join(SOURCE_KINDS)})")
    host = parts[1] if len(parts) > 1 and parts[1] else LOOPBACK
    try:
        port = int(parts[2]) if len(parts) > 2 and parts[2] else DEFAULT_PORTS[kind]
    except ValueError:
        raise ValueError(f"bad port in {spec!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range")
    if len(parts) > 3:
        raise ValueError(f"bad source {spec!r} (KIND[:HOST[:PORT]])")
    return kind, host, port


def open_source(spec, **options) -> Source:
    """A source from 'KIND[:HOST[:PORT]]' (or a Source, returned as it is); ``options`` go to
    the source class (e.g. component='3d' for QTM, multicast=... for NatNet)."""
    if isinstance(spec, Source):
        return spec
    kind, host, port = parse_source(spec)
    return SOURCE_KINDS[kind](host, port, **options)
