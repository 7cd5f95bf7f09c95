"""Live sources on real loopback sockets: every replay format delivers the recording's points,
malformed packets of each protocol are dropped and counted while the loop keeps running, a
flood does not grow the queue or memory and the solver keeps to the newest frame, a silent sender
shows as such, stop releases the port. No test here asserts a time (benchmarks/live.py measures them)."""

import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pytest

from stream_helpers import FakeTracker, mutations, synthetic_points, wait_for
from noisetail_addon.core.io import MarkerTake, read_take
from noisetail_addon.core.stream import (FrameQueue, LiveOptions, LiveSolver, Receiver, Replay, StreamRecorder,
                                         natnet, noisetail_format as ntlc, qtm, status_line)
from noisetail_addon.core.stream.sources import NoiseTailUdpSource


def _take(num_frames=90, num_points=25):
    return MarkerTake(points=synthetic_points(num_frames, num_points), fps=120.0,
                      labels=[f"m{i}" for i in range(num_points)])


@pytest.mark.parametrize("fmt", ["noisetail", "noisetail-tcp", "qtm", "natnet"])
def test_replay_delivers_the_points(fmt, tmp_path):
    take = _take()
    recorder = StreamRecorder()
    if fmt == "noisetail":
        receiver = Receiver("noisetail:127.0.0.1:0", FrameQueue(256), recorder=recorder)
        receiver.source.open()
        replay = Replay(take, rate=240, fmt=fmt, port=receiver.source.port)
        receiver.start()
        replay.start()
    else:
        replay = Replay(take, rate=240, fmt=fmt, port=0, loop=True).start()
        receiver = Receiver(f"{fmt}:127.0.0.1:{replay.port}", FrameQueue(256), recorder=recorder).start()
        assert wait_for(lambda: receiver.stats.frames > 0)
    assert wait_for(lambda: receiver.stats.frames >= 60, 10)
    report = replay.stop()
    receiver.stop()
    assert not receiver.malformed and receiver.stats.lost == 0
    # each recorded frame is the take's frame with that sequence number, visible points in slot order
    frames = recorder._frames
    first = recorder._last_sequence - len(frames) + 1 - (1 if fmt == "qtm" else 0)  # QTM counts frames from 1
    for k in range(0, len(frames), 7):
        expected = take.points[(first + k) % take.num_frames]
        expected = expected[np.isfinite(expected).all(1)] if fmt != "qtm" else expected
        got = frames[k][np.isfinite(frames[k]).all(1)] if fmt == "qtm" else frames[k]
        exp = expected[np.isfinite(expected).all(1)]
        assert got.shape == exp.shape
        np.testing.assert_allclose(got, exp, atol=2e-6)  # float32 on the wire (mm for QTM)
    if report is not None:
        assert report["sent"] >= 60
    # and what arrived is written as a take
    written = recorder.write(tmp_path / "rec.c3d")
    back = read_take(tmp_path / "rec.c3d")
    assert back.num_frames == written.num_frames == len(frames) and back.fps == 240.0
    np.testing.assert_allclose(back.points, written.points, atol=1e-5, equal_nan=True)


def test_stop_releases_the_port_and_restart_resets_sequence():
    receiver = Receiver("noisetail:127.0.0.1:0").start()
    assert wait_for(lambda: receiver.source.is_open)
    port = receiver.source.port
    receiver.stop()
    assert not receiver.running
    again = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    again.bind(("127.0.0.1", port))  # free again
    again.close()
    # sequence bookkeeping: a gap counts as lost, a small step back is dropped, a big one is a restart
    source = NoiseTailUdpSource("127.0.0.1", 0)
    receiver = Receiver(source, FrameQueue(64))
    source.open()
    receiver.start()
    send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for seq in (5000, 5001, 5004, 5002, 5005, 3):
        send.sendto(ntlc.encode_frame(np.ones((3, 3)), seq, 1), ("127.0.0.1", source.port))
        time.sleep(0.01)
    assert wait_for(lambda: receiver.stats.frames == 5)
    receiver.stop()
    send.close()
    assert (receiver.stats.lost, receiver.stats.out_of_order, receiver.stats.restarts) == (2, 1, 1)


# ------------------------------------------------------------------------------------------ fuzz on sockets
def _valid_ntlc(seq):
    return ntlc.encode_frame(synthetic_points(1, 10, seed=seq)[0], seq, 1)


def test_fuzz_noisetail_udp():
    rng = np.random.default_rng(5)
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=FakeTracker())
    solver.receiver.source.open()
    port = solver.receiver.source.port
    solver.start()
    send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bad = list(mutations(_valid_ntlc(1), rng, 3000))
    for i, data in enumerate(bad):
        send.sendto(data, ("127.0.0.1", port))
        if i % 100 == 0:
            send.sendto(_valid_ntlc(1000 + i), ("127.0.0.1", port))
            time.sleep(0.002)
    assert wait_for(lambda: solver.receiver.stats.frames >= 25 and solver.stats()["malformed"] > 1000)
    assert solver.receiver.running and solver.running and not solver.error
    send.sendto(_valid_ntlc(99999), ("127.0.0.1", port))
    assert wait_for(lambda: solver.latest is not None and solver.latest.sequence == 99999)
    solver.stop()
    send.close()


def test_fuzz_noisetail_tcp_reconnects_after_garbage():
    rng = np.random.default_rng(6)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(4)
    port = listener.getsockname()[1]
    receiver = Receiver(f"noisetail-tcp:127.0.0.1:{port}", FrameQueue(8), retry_s=0.05).start()
    for round_ in range(4):
        conn, _ = listener.accept()
        for data in mutations(_valid_ntlc(round_), rng, 30):  # unframed garbage and mutated messages
            try:
                conn.sendall(ntlc.tcp_message(data) if rng.random() < 0.7 else data)
                conn.sendall(ntlc.tcp_message(_valid_ntlc(round_ * 100 + 1)))
            except OSError:
                break
        try:
            conn.sendall(struct.pack("<I", 0xFFFFFFF0))  # a length no message has: the receiver hangs up
        except OSError:
            pass  # it already did
        time.sleep(0.05)
        conn.close()
    assert wait_for(lambda: receiver.stats.connects >= 4)
    receiver.stop()
    listener.close()
    assert receiver.stats.frames > 0 and sum(receiver.malformed.values()) > 0


def _fake_qtm_server(listener, rng, rounds, stop):
    """Answers QTM's handshake properly, then streams valid data packets mixed with mutated ones
    (and, once per connection, a broken packet header)."""
    mm = qtm.core_to_qtm(synthetic_points(1, 10)[0])
    valid = qtm.data_packet(1, 1, [qtm.marker_component(qtm.COMPONENT_3D_NO_LABELS, mm[np.isfinite(mm).all(1)])])
    for _ in range(rounds):
        try:
            conn, _ = listener.accept()
        except OSError:
            return
        conn.settimeout(2)
        deframer = qtm.Deframer()
        conn.sendall(qtm.text_packet(qtm.TYPE_COMMAND, "QTM RT Interface connected"))
        streaming = False
        while not streaming and not stop.is_set():
            for _, payload in deframer.feed(conn.recv(4096)):
                text = qtm.decode_text(payload).lower()
                if text.startswith("version"):
                    conn.sendall(qtm.text_packet(qtm.TYPE_COMMAND, "Version set to 1.25"))
                elif text.startswith("getparameters"):
                    conn.sendall(qtm.text_packet(qtm.TYPE_XML, qtm.parameters_xml(["all"], 120, ["a"] * 10)))
                elif text.startswith("streamframes"):
                    streaming = True
        frame = 1
        for data in mutations(valid[8:], rng, 60):  # mutated payloads inside sound packet headers
            frame += 1
            try:
                conn.sendall(qtm.packet(qtm.TYPE_DATA, data))
                conn.sendall(valid[:16] + struct.pack("<I", frame) + valid[20:])  # a sound frame, next number
            except OSError:
                break
        try:
            conn.sendall(struct.pack("<II", 3, 99))  # a header no packet has: out of sync
        except OSError:
            pass
        time.sleep(0.05)
        conn.close()


def test_fuzz_qtm_tcp():
    rng = np.random.default_rng(7)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(4)
    stop = threading.Event()
    server = threading.Thread(target=_fake_qtm_server, args=(listener, rng, 3, stop), daemon=True)
    server.start()
    receiver = Receiver(f"qtm:127.0.0.1:{listener.getsockname()[1]}", FrameQueue(8), retry_s=0.05).start()
    assert wait_for(lambda: receiver.stats.connects >= 3 and receiver.stats.frames > 50, 15)
    stop.set()
    receiver.stop()
    listener.close()
    assert sum(receiver.malformed.values()) > 20 and receiver.malformed["framing"] >= 2


def test_fuzz_natnet_udp():
    rng = np.random.default_rng(8)
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(3)
    receiver = Receiver(f"natnet:127.0.0.1:{server.getsockname()[1]}", FrameQueue(8)).start()
    data, client = server.recvfrom(1024)
    assert natnet.split_message(data)[0] == natnet.NAT_CONNECT
    server.sendto(natnet.server_info(), client)
    points = synthetic_points(1, 10)[0]
    valid = natnet.frame_of_data(1, points[np.isfinite(points).all(1)], timestamp_s=0.1)
    for i, bad in enumerate(mutations(valid, rng, 2000)):
        server.sendto(bad, client)
        if i % 100 == 0:
            server.sendto(natnet.frame_of_data(10_000 + i, points[np.isfinite(points).all(1)], timestamp_s=0.1), client)
            time.sleep(0.002)
    assert wait_for(lambda: receiver.stats.frames >= 15 and sum(receiver.malformed.values()) > 500)
    assert receiver.running
    time.sleep(0.5)  # the fuzz backlog is drained
    seen = receiver.stats.frames
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(200):  # valid frames, but not from the server: the connected socket never sees them
        stranger.sendto(natnet.frame_of_data(90_000 + i, points[np.isfinite(points).all(1)]), client)
    time.sleep(0.3)
    receiver.stop()
    server.close()
    stranger.close()
    assert receiver.stats.frames == seen


# ------------------------------------------------------------------------------------------ flood, silence
_FLOODER = """
import socket, struct, sys, time
sys.path.insert(0, sys.argv[3])
import numpy as np
from stream_helpers import synthetic_points
from noisetail_addon.core.stream import noisetail_format as ntlc
port, seconds = int(sys.argv[1]), float(sys.argv[2])
send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
message = bytearray(ntlc.encode_frame(synthetic_points(1, 200)[0], 0, 0))
sent, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    for _ in range(200):
        message[8:12] = struct.pack("<I", sent)
        message[16:24] = struct.pack("<q", time.time_ns() // 1000)
        try:
            send.sendto(message, ("127.0.0.1", port))
        except OSError:
            pass
        sent += 1
    time.sleep(0.0005)
print(sent)
"""


def test_flood_keeps_the_queue_and_memory_bounded_and_solves_the_newest():
    """A sender far faster than the solver (another process sending as fast as it can against a
    20 ms solve): the queue stays bounded, frames are dropped rather than queued, memory stays
    flat, and once the flood stops the solver's newest pose is the last frame that arrived: it
    works on what just came in, not on a backlog of its own. What the flood costs in time
    (latency, rates) depends on the machine and its load: benchmarks/live.py measures it, the
    test only prints it."""
    import subprocess
    import sys
    from pathlib import Path

    queue_size = 16
    recorder = StreamRecorder(max_bytes=2_000_000)
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=FakeTracker(cost_s=0.02),
                        options=LiveOptions(queue_size=queue_size), recorder=recorder)
    solver.receiver.source.open()
    port = solver.receiver.source.port
    solver.start()
    tests = Path(__file__).resolve().parent
    tracemalloc.start()
    flooder = subprocess.Popen([sys.executable, "-c", _FLOODER, str(port), "2.0", str(tests)], cwd=tests.parent,
                               stdout=subprocess.PIPE, text=True)
    peak_queue = 0
    while flooder.poll() is None:
        peak_queue = max(peak_queue, len(solver.queue))
        time.sleep(0.002)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    sent = int(flooder.stdout.read().strip() or 0)
    assert solver.running and solver.receiver.running  # the loop kept running through it

    def caught_up():  # the newest pose is the last frame handed on (at most a queue's worth of solves)
        latest = solver.latest
        return latest is not None and latest.sequence == solver.receiver._last_sequence

    assert wait_for(caught_up), (solver.latest and solver.latest.sequence, solver.receiver._last_sequence)
    stats = solver.stats()
    solver.stop()
    arrived = stats["received"] + stats["superseded"]
    solved = solver.counts["solved"]
    print(f"flood: {sent} sent, {arrived} arrived ({stats['superseded']} superseded in their read), "
          f"{solved} solved, peak queue {peak_queue}, traced peak {peak / 1e6:.1f} MB, "
          f"latency p99 {stats['latency_ms']['p99']} ms")
    # A flood (a 20 ms solve against ~10^5 datagrams a second): more frames arrived than were
    # solved or could wait in the queue. Every one of them is counted as dropped (pushed out,
    # skipped by newest-wins, superseded in its read), none waited: the queue held at most its size.
    assert 0 < solved and arrived > solved + queue_size
    assert peak_queue <= queue_size and stats["dropped"] >= arrived - solved - queue_size
    assert recorder.truncated and peak < 40_000_000, peak


def test_silent_sender_shows_and_recovers():
    solver = LiveSolver("noisetail:127.0.0.1:0", tracker=FakeTracker(), options=LiveOptions(silent_after_s=0.3))
    solver.receiver.source.open()
    port = solver.receiver.source.port
    solver.start()
    assert wait_for(lambda: solver.ready)
    assert solver.stats()["state"] == "waiting" and "Waiting for" in status_line(solver.stats())
    send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def burst(first, count):
        for seq in range(first, first + count):
            send.sendto(ntlc.encode_frame(np.ones((5, 3)) * seq * 1e-3, seq), ("127.0.0.1", port))
            time.sleep(1 / 120)

    burst(0, 30)
    assert wait_for(lambda: solver.stats()["solved"] > 0)
    assert solver.stats()["state"] in ("seed", "forward")
    assert wait_for(lambda: solver.stats()["state"] == "silent")
    line = status_line(solver.stats())
    assert "silent" in line and solver.running and solver.receiver.running
    time.sleep(0.8)  # a gap longer than reacquire_after_gap_s: the tracker is reset on resume
    solved = solver.stats()["solved"]
    burst(30, 30)
    assert wait_for(lambda: solver.stats()["solved"] > solved and solver.stats()["state"] != "silent")
    assert solver.counts["resets"] >= 1
    solver.stop()
    send.close()


def test_waiting_for_a_server_that_is_not_there():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    solver = LiveSolver(f"qtm:127.0.0.1:{port}", tracker=FakeTracker())
    solver.receiver.retry_s = 0.05
    solver.start()
    # The receiver's error can come before the solver thread is ready ("starting"): wait for both.
    assert wait_for(lambda: solver.receiver.stats.error != "" and solver.stats()["state"] == "waiting")
    stats = solver.stats()
    assert stats["state"] == "waiting" and "refused" in stats["error"].lower()
    take = _take(30)
    replay = Replay(take, rate=120, fmt="qtm", port=port, loop=True).start()  # the server comes up
    assert wait_for(lambda: solver.stats()["solved"] > 5)
    replay.stop()
    solver.stop()
