"""Qualisys' own client (qtm-rt, the vendor's Python SDK) against NoiseTail's QTM replay: it
connects, reads the parameters, streams 3D frames and gets the recording's points back as the
file holds them (millimetres, the file's axes, float32). And NoiseTail's QTM source reads the
same server into core metres, Y up."""

import asyncio
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.io import read_take
from noisetail_addon.core.io.axes import from_core
from noisetail_addon.core.stream import FrameQueue, Receiver, Replay, StreamRecorder, open_source

qtm_rt = pytest.importorskip("qtm_rt", reason="qtm-rt (Qualisys' Python SDK, a dev extra) is not installed")

EXAMPLE = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


@pytest.fixture(scope="module")
def take():
    return read_take(EXAMPLE).subset(slice(0, 240))


def _stream(replay, components, seconds=1.0, frames="allframes"):
    async def session():
        conn = await qtm_rt.connect("127.0.0.1", port=replay.port, version="1.25", timeout=5)
        assert conn is not None, "qtm-rt could not connect to the replay"
        info = {"version": await conn.qtm_version(), "byte_order": await conn.byte_order(),
                "xml": await conn.get_parameters(parameters=["general", "3d"])}
        packets = []
        await conn.stream_frames(frames=frames, components=components, on_packet=packets.append)
        await asyncio.sleep(seconds)
        await conn.stream_frames_stop()
        current = await conn.get_current_frame(components=components)
        conn.disconnect()
        return info, packets, current

    return asyncio.run(session())


def test_qtm_rt_streams_the_recording_unchanged(take):
    replay = Replay(take, rate=120, fmt="qtm", port=0, loop=True).start()
    try:
        info, packets, current = _stream(replay, ["3d", "3dnolabels"])
    finally:
        replay.stop()
    assert b"NoiseTail" in info["version"] and b"little endian" in info["byte_order"]
    root = ET.fromstring(info["xml"])
    assert float(root.findtext("./General/Frequency")) == 120.0
    assert root.findtext("./The_3D/AxisUpwards") == "+Z"
    assert [label.findtext("Name") for label in root.findall("./The_3D/Label")] == take.labels
    assert len(packets) >= 60
    expected = from_core(take.points, take.source_units, take.source_up_axis).astype(np.float32)  # as in the file
    for packet in packets:
        _, markers = packet.get_3d_markers()
        got = np.array([[m.x, m.y, m.z] for m in markers], dtype=np.float32)
        want = expected[(packet.framenumber - 1) % take.num_frames]
        np.testing.assert_array_equal(got, want)  # bit for bit, NaN where the file has a gap
        _, cloud = packet.get_3d_markers_no_label()
        seen = np.flatnonzero(np.isfinite(want).all(1))
        assert [m.id for m in cloud] == list(seen + 1)
        np.testing.assert_array_equal(np.array([[m.x, m.y, m.z] for m in cloud], dtype=np.float32), want[seen])
    # timestamps in microseconds on the take's clock, frame numbers consecutive
    numbers = np.array([p.framenumber for p in packets])
    assert (np.diff(numbers) == 1).all()
    stamps = np.array([p.timestamp for p in packets])
    np.testing.assert_allclose(np.diff(stamps), 1e6 / 120, atol=1)
    assert current.get_3d_markers() is not None


def test_qtm_rt_frequency_divisor_and_errors(take):
    replay = Replay(take, rate=120, fmt="qtm", port=0, loop=True).start()
    try:
        _, packets, _ = _stream(replay, ["3dres"], seconds=0.8, frames="frequencydivisor:4")

        async def bad():
            conn = await qtm_rt.connect("127.0.0.1", port=replay.port, version="1.25", timeout=5)
            try:
                with pytest.raises(qtm_rt.QRTCommandException):
                    await conn.take_control("password")
            finally:
                conn.disconnect()

        asyncio.run(bad())
    finally:
        replay.stop()
    numbers = np.array([p.framenumber for p in packets])
    assert len(numbers) >= 10 and (np.diff(numbers) == 4).all()
    _, markers = packets[0].get_3d_markers_residual()
    assert len(markers) == take.num_points


def test_noisetail_qtm_source_reads_core_convention(take):
    replay = Replay(take, rate=240, fmt="qtm", port=0, loop=True).start()
    recorder = StreamRecorder()
    source = open_source(f"qtm:127.0.0.1:{replay.port}", component="3d")  # labeled: one slot per label
    receiver = Receiver(source, FrameQueue(256), recorder=recorder).start()
    end = time.monotonic() + 5
    while receiver.stats.frames < 40 and time.monotonic() < end:
        time.sleep(0.02)
    replay.stop()
    receiver.stop()
    assert receiver.stats.frames >= 40 and not receiver.malformed
    assert receiver.source.info["labels"] == take.labels and receiver.source.axis_upwards == "+Z"
    first = recorder._last_sequence - recorder.num_frames  # QTM frame numbers count from 1
    for k in range(0, recorder.num_frames, 9):
        np.testing.assert_allclose(recorder._frames[k], take.points[(first + k) % take.num_frames], atol=1e-6,
                                   equal_nan=True)


def test_many_clients_and_one_that_never_reads(take):
    """Three qtm-rt clients stream at once beside a client that never reads: all three get every
    frame and the replay's clock keeps its schedule (no frame late)."""
    import socket

    replay = Replay(take, rate=240, fmt="qtm", port=0, loop=True).start()
    stalled = socket.create_connection(("127.0.0.1", replay.port))
    stalled.sendall(__import__("noisetail_addon.core.stream.qtm", fromlist=["x"]).text_packet(
        1, "StreamFrames AllFrames 3D"))
    results = []
    threads = [threading.Thread(target=lambda: results.append(_stream(replay, ["3d"], seconds=1.5)[1]))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    report = replay.stop()
    stalled.close()
    assert len(results) == 3 and all(len(r) > 200 for r in results), [len(r) for r in results]
    assert report is None or report["late"] == 0
