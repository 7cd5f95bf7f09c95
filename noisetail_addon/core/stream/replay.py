"""Serve a recording as a live source, paced by the clock, in each protocol NoiseTail reads.

    replay = Replay(read_take("take.c3d"), rate=120, loop=True, fmt="qtm").start()
    ...                         # point QTM's own client (qtm-rt) or NoiseTail's receiver at it
    print(replay.stop())        # {'sent': ..., 'achieved_hz': ...}

Formats: ``noisetail`` (NTLC datagrams sent to host:port), ``noisetail-tcp`` (listens on
host:port, length-prefixed NTLC to every client), ``qtm`` (a QTM RT server on host:port:
Version, QTMVersion, ByteOrder, GetState, GetParameters General/3D, GetCurrentFrame,
StreamFrames AllFrames/Frequency:n/FrequencyDivisor:n with 3D, 3DRes, 3DNoLabels, 3DNoLabelsRes,
StreamFrames Stop) and ``natnet`` (a NatNet 3.1 server on its UDP command port: NAT_CONNECT ->
NAT_SERVERINFO, then NAT_FRAMEOFDATA unicast to each connected client; NAT_REQUEST_MODELDEF,
NAT_REQUEST_FRAMEOFDATA, NAT_KEEPALIVE, NAT_DISCONNECT). Servers bind to loopback unless given
another host.

Frames are sent on an absolute schedule (frame k at start + k / rate); a sender that falls
more than 0.25 s behind re-bases its schedule and counts the frames as ``late``. NoiseTail's
own format carries each frame's scheduled capture instant (Unix microseconds; a late send
shows up as latency, as transport delay would), so a receiver on the same machine can measure
capture -> pose latency; QTM and NatNet carry the take's own
timeline (microseconds / seconds since the replay started), as those systems do.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from . import natnet, noisetail_format, qtm
from .frames import PacketError

FORMATS = ("noisetail", "noisetail-tcp", "qtm", "natnet")
DEFAULT_PORTS = {"noisetail": noisetail_format.DEFAULT_PORT, "noisetail-tcp": noisetail_format.DEFAULT_PORT,
                 "qtm": qtm.PORT, "natnet": natnet.COMMAND_PORT}
SEND_TIMEOUT = 0.5   # a client that does not read for this long is dropped (never stalls the clock)
MAX_LAG_S = 0.25


class _Output:
    def __init__(self, replay: "Replay"):
        self.replay = replay
        self.clients = 0

    def open(self):
        pass

    def send(self, k: int, points: np.ndarray, t_unix_us: int, t_take_s: float):
        raise NotImplementedError

    def close(self):
        pass


def _visible(points: np.ndarray) -> np.ndarray:
    return points[np.isfinite(points).all(axis=1)]


class _NoiseTailUdp(_Output):
    def open(self):
        r = self.replay
        widest = int(np.isfinite(r.take.points).all(-1).sum(1).max(initial=0))
        if widest > noisetail_format.MAX_DATAGRAM_POINTS:
            raise ValueError(f"{widest} points in a frame do not fit a datagram: use --format noisetail-tcp")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.target = (r.host, r.port)
        self.clients = 1

    def send(self, k, points, t_unix_us, t_take_s):
        try:
            self.sock.sendto(noisetail_format.encode_frame(_visible(points), k, t_unix_us), self.target)
        except OSError:  # nobody listening (ICMP port unreachable): a live source does not care
            pass

    def close(self):
        self.sock.close()


class _Server(_Output):
    """A listening TCP socket with an accept thread; subclasses handle each client."""

    def open(self):
        r = self.replay
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((r.host, r.port))
        self.listener.listen(8)
        r.port = self.listener.getsockname()[1]
        self.lock = threading.Lock()
        self.conns: list = []
        self.closed = threading.Event()
        threading.Thread(target=self._accept, name="NoiseTail replay accept", daemon=True).start()

    def _accept(self):
        while not self.closed.is_set():
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(SEND_TIMEOUT)
            self.welcome(conn)

    def welcome(self, conn):
        with self.lock:
            self.conns.append(conn)
            self.clients = len(self.conns)

    def drop(self, conn):
        with self.lock:
            if conn in self.conns:
                self.conns.remove(conn)
            self.clients = len(self.conns)
        try:
            conn.close()
        except OSError:
            pass

    def sendall(self, conn, data: bytes) -> bool:
        try:
            conn.sendall(data)
            return True
        except OSError:
            self.drop(conn)
            return False

    def close(self):
        self.closed.set()
        try:
            self.listener.close()
        except OSError:
            pass
        with self.lock:
            conns = list(self.conns)
        for conn in conns:
            self.drop(conn)


class _NoiseTailTcp(_Server):
    def send(self, k, points, t_unix_us, t_take_s):
        data = noisetail_format.tcp_message(noisetail_format.encode_frame(_visible(points), k, t_unix_us))
        with self.lock:
            conns = list(self.conns)
        for conn in conns:
            self.sendall(conn, data)


class _QtmClient:
    def __init__(self, conn):
        self.conn = conn
        self.components: list[int] | None = None   # streaming when set
        self.divisor = 1
        self.send_lock = threading.Lock()


class _QtmServer(_Server):
    """The QTM RT commands a client needs to read parameters and stream 3D frames."""

    def open(self):
        r = self.replay
        self.axis = "+Z" if r.take.source_up_axis == "z" else "+Y"
        self.labels = list(r.take.labels) if r.take.labels else [f"M{i + 1:03d}" for i in range(r.take.num_points)]
        self.current = None  # (k, points, t_take_s) of the last frame sent
        self.qtm_clients: dict = {}
        super().open()

    def welcome(self, conn):
        client = _QtmClient(conn)
        with self.lock:
            self.conns.append(conn)
            self.qtm_clients[conn] = client
            self.clients = len(self.conns)
        self._reply(client, qtm.text_packet(qtm.TYPE_COMMAND, "QTM RT Interface connected"))
        threading.Thread(target=self._serve, args=(client,), name="NoiseTail replay QTM client", daemon=True).start()

    def drop(self, conn):
        with self.lock:
            self.qtm_clients.pop(conn, None)
        super().drop(conn)

    def _reply(self, client, data: bytes) -> bool:
        with client.send_lock:
            return self.sendall(client.conn, data)

    def _serve(self, client):
        deframer = qtm.Deframer(qtm.MAX_TEXT + qtm.HEADER.size)
        conn = client.conn
        while not self.closed.is_set():
            try:
                data = conn.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            try:
                packets = deframer.feed(data)
            except PacketError:
                break
            for packet_type, payload in packets:
                if packet_type == qtm.TYPE_COMMAND:
                    self._command(client, qtm.decode_text(payload))
                else:
                    self._reply(client, qtm.text_packet(qtm.TYPE_ERROR, "Expected a command packet"))
        self.drop(conn)

    def _frame_packet(self, client_components, k, points, t_take_s) -> bytes:
        points_mm = qtm.core_to_qtm(points, self.axis)
        components = []
        for component in client_components:
            if component in (qtm.COMPONENT_3D, qtm.COMPONENT_3D_RES):
                components.append(qtm.marker_component(component, points_mm))
            else:
                seen = np.flatnonzero(np.isfinite(points_mm).all(axis=1))
                components.append(qtm.marker_component(component, points_mm[seen], ids=seen + 1))
        return qtm.data_packet(int(round(t_take_s * 1e6)), k + 1, components)

    def _components(self, words) -> list[int] | None:
        out = []
        for word in words:
            if word not in qtm.COMPONENT_NAMES:
                return None
            out.append(qtm.COMPONENT_NAMES[word])
        return out or None

    def _command(self, client, text: str):
        words = text.strip().lower().split()
        reply = lambda t: self._reply(client, qtm.text_packet(qtm.TYPE_COMMAND, t))  # noqa: E731
        error = lambda t: self._reply(client, qtm.text_packet(qtm.TYPE_ERROR, t))    # noqa: E731
        if not words:
            return error("Parse error")
        verb, args = words[0], words[1:]
        if verb == "version":
            if len(args) != 1:
                return error("Parse error")
            return reply(f"Version set to {args[0]}")
        if verb == "qtmversion":
            return reply("QTM Version is 2.17 (NoiseTail replay)")
        if verb == "byteorder":
            return reply("Byte order is little endian")
        if verb == "getstate":
            return self._reply(client, qtm.event_packet(qtm.EVENT_RT_FROM_FILE_STARTED))
        if verb == "getparameters":
            xml = qtm.parameters_xml(args or ["all"], self.replay.rate, self.labels, self.axis)
            return self._reply(client, qtm.text_packet(qtm.TYPE_XML, xml))
        if verb == "getcurrentframe":
            components = self._components(args)
            if components is None:
                return error("Unsupported component: the NoiseTail replay serves 3D, 3DRes, 3DNoLabels, 3DNoLabelsRes")
            current = self.current
            if current is None:
                return self._reply(client, qtm.packet(qtm.TYPE_NO_MORE_DATA, b""))
            return self._reply(client, self._frame_packet(components, *current))
        if verb == "streamframes":
            if args == ["stop"]:
                client.components = None
                return None
            if not args:
                return error("Parse error")
            rate, rest = args[0], args[1:]
            divisor = 1
            if rate.startswith("frequencydivisor:"):
                divisor = int(rate.split(":", 1)[1]) if rate.split(":", 1)[1].isdigit() else 0
            elif rate.startswith("frequency:"):
                value = rate.split(":", 1)[1]
                try:
                    divisor = max(1, int(round(self.replay.rate / float(value))))
                except (ValueError, ZeroDivisionError):
                    divisor = 0
            elif rate != "allframes":
                return error("Parse error")
            if divisor < 1:
                return error("Parse error")
            if rest and rest[0].startswith("udp"):
                return error("UDP streaming is not served by the NoiseTail replay (use TCP)")
            components = self._components(rest)
            if components is None:
                return error("Unsupported component: the NoiseTail replay serves 3D, 3DRes, 3DNoLabels, 3DNoLabelsRes")
            client.divisor = divisor
            client.components = components
            return None
        return error(f"Command not supported by the NoiseTail replay: {verb}")

    def send(self, k, points, t_unix_us, t_take_s):
        self.current = (k, points, t_take_s)
        with self.lock:
            clients = list(self.qtm_clients.values())
        for client in clients:
            components = client.components
            if components is not None and k % client.divisor == 0:
                self._reply(client, self._frame_packet(components, k, points, t_take_s))


class _NatNetServer(_Output):
    CLIENT_TIMEOUT_S = 30.0

    def open(self):
        r = self.replay
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((r.host, r.port))
        r.port = self.sock.getsockname()[1]
        self.sock.settimeout(0.2)
        self.peers: dict = {}
        self.lock = threading.Lock()
        self.closed = threading.Event()
        self.current = None
        self.labels = list(r.take.labels) if r.take.labels else []
        threading.Thread(target=self._serve, name="NoiseTail replay NatNet", daemon=True).start()

    def _serve(self):
        while not self.closed.is_set():
            try:
                data, peer = self.sock.recvfrom(natnet.MAX_DATAGRAM + 1)
            except socket.timeout:
                continue
            except OSError:
                if self.closed.is_set():
                    return
                continue
            try:
                message_id, _payload = natnet.split_message(data)
            except PacketError:
                continue
            if message_id == natnet.NAT_CONNECT:
                with self.lock:
                    self.peers[peer] = time.monotonic()
                    self.clients = len(self.peers)
                self._sendto(natnet.server_info(data_port=self.replay.port), peer)
            elif message_id == natnet.NAT_KEEPALIVE:
                with self.lock:
                    if peer in self.peers:
                        self.peers[peer] = time.monotonic()
            elif message_id == natnet.NAT_DISCONNECT:
                with self.lock:
                    self.peers.pop(peer, None)
                    self.clients = len(self.peers)
            elif message_id == natnet.NAT_REQUEST_MODELDEF:
                self._sendto(natnet.model_definitions("all", self.labels), peer)
            elif message_id == natnet.NAT_REQUEST_FRAMEOFDATA and self.current is not None:
                self._sendto(self._frame(*self.current), peer)
            else:
                self._sendto(natnet.message(natnet.NAT_UNRECOGNIZED_REQUEST), peer)

    def _sendto(self, data, peer):
        try:
            self.sock.sendto(data, peer)
        except OSError:
            with self.lock:
                self.peers.pop(peer, None)
                self.clients = len(self.peers)

    def _frame(self, k, points, t_take_s):
        seen = np.flatnonzero(np.isfinite(points).all(axis=1))
        return natnet.frame_of_data(k, points[seen], ids=seen + 1, timestamp_s=t_take_s,
                                    exposure_ticks=time.perf_counter_ns(), labeled=bool(self.labels))

    def send(self, k, points, t_unix_us, t_take_s):
        self.current = (k, points, t_take_s)
        now = time.monotonic()
        with self.lock:
            for peer, seen in list(self.peers.items()):
                if now - seen > self.CLIENT_TIMEOUT_S:
                    del self.peers[peer]
            peers = list(self.peers)
            self.clients = len(peers)
        if peers:
            data = self._frame(k, points, t_take_s)
            for peer in peers:
                self._sendto(data, peer)

    def close(self):
        self.closed.set()
        self.sock.close()


_OUTPUTS = {"noisetail": _NoiseTailUdp, "noisetail-tcp": _NoiseTailTcp, "qtm": _QtmServer, "natnet": _NatNetServer}


class Replay:
    def __init__(self, take, rate: float | None = None, loop: bool = False, fmt: str = "noisetail",
                 host: str = "127.0.0.1", port: int | None = None, frames: int | None = None,
                 duration: float | None = None, shuffle: bool = False, seed: int = 0, first_sequence: int = 0):
        if fmt not in FORMATS:
            raise ValueError(f"unknown format {fmt!r} (one of {', '.join(FORMATS)})")
        if take.num_frames == 0:
            raise ValueError("the take has no frames")
        self.take, self.fmt, self.loop = take, fmt, loop
        self.rate = float(rate or take.fps)
        if not 0 < self.rate <= 10000:
            raise ValueError(f"rate {self.rate} Hz out of range")
        self.host = host
        self.port = DEFAULT_PORTS[fmt] if port is None else int(port)
        self.max_frames, self.duration = frames, duration
        self.points = take.exported_points()
        if shuffle:  # strip the slot order (an unlabeled cloud keeps no identity)
            rng = np.random.default_rng(seed)
            self.points = np.stack([f[rng.permutation(len(f))] for f in self.points])
        self.first_sequence = int(first_sequence)
        self.sent = 0
        self.late = 0
        self._stop = threading.Event()
        self._thread = None
        self._output = _OUTPUTS[fmt](self)
        self._report = None
        self.opened = threading.Event()

    @property
    def clients(self) -> int:
        return self._output.clients

    def open(self) -> "Replay":
        self._output.open()
        self.opened.set()
        return self

    def run(self, progress=None) -> dict:
        """Send until the take ends (or ``frames`` / ``duration`` / ``stop``); returns the report."""
        if not self.opened.is_set():
            self.open()
        num = self.take.num_frames
        start = time.perf_counter()
        unix_start_us = time.time_ns() // 1000 - int((time.perf_counter() - start) * 1e6)
        base = start
        k = 0
        last = start
        try:
            while not self._stop.is_set():
                if self.max_frames is not None and k >= self.max_frames:
                    break
                if not self.loop and k >= num:
                    break
                target = base + k / self.rate
                now = time.perf_counter()
                if self.duration is not None and now - start >= self.duration:
                    break
                if target > now:
                    if self._stop.wait(target - now):
                        break
                elif now - target > MAX_LAG_S:
                    self.late += 1
                    base = now - k / self.rate
                seq = self.first_sequence + k
                # the capture instant is the schedule's (frame k at base + k / rate), not the send time
                capture_us = unix_start_us + int(round((target - start) * 1e6))
                self._output.send(seq, self.points[k % num], capture_us, seq / self.rate)
                last = time.perf_counter()
                k += 1
                self.sent = k
                if progress is not None and k % max(1, int(self.rate)) == 0:
                    progress(self.report(start, last))
        finally:
            self._output.close()
        self._report = self.report(start, last)
        return self._report

    def report(self, start: float, last: float) -> dict:
        elapsed = last - start
        return {"format": self.fmt, "host": self.host, "port": self.port, "sent": self.sent,
                "seconds": round(elapsed, 3), "rate_hz": self.rate,
                "achieved_hz": round((self.sent - 1) / elapsed, 2) if elapsed > 0 and self.sent > 1 else None,
                "late": self.late, "clients": self.clients}

    def start(self) -> "Replay":
        self.open()
        self._thread = threading.Thread(target=self.run, name=f"NoiseTail replay ({self.fmt})", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> dict | None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        return self._report

    def wait(self, timeout: float | None = None) -> dict | None:
        if self._thread is not None:
            self._thread.join(timeout)
        return self._report
