"""The frame-source interface a device fills (``SensorFrames``), with the simulator standing in for
a device: the live source, recording to a capture folder, the checks."""

import socket

import numpy as np
import pytest

from noisetail_addon.core.sensors import SensorCalibration, SensorDataError, open_capture
from noisetail_addon.core.sensors.source import CaptureFrames, SensorFrames, ToFSource, record_frames, send_frames
from noisetail_addon.core.sensors.simulate import SimConfig, Simulator
from noisetail_addon.core.stream import noisetail_format


class FakeDevice(SensorFrames):
    """What a driver looks like: sensors, intrinsics, and ``read`` blocking for the next capture."""

    live = True

    def __init__(self, sequence="take", frames=6, seed=1):
        self.sim = Simulator(SimConfig(sensors=2, mode="nfov_binned", seconds=frames / 30.0, wand_seconds=frames / 10.0),
                             seed=seed)
        self.names = [s.name for s in self.sim.rig]
        self.intrinsics = self.sim.intrinsics
        self.fps = 30.0
        self.sequence = sequence
        self.frames = frames
        self.opened = self.closed = 0
        self.read_count = 0

    def open(self):
        super().open()
        self.opened += 1
        self._gen = getattr(self.sim, self.sequence)()
        self._index = 0

    def close(self):
        self.closed += 1

    def read(self, timeout=None):
        try:
            ir, depth, _ = next(self._gen)
        except StopIteration:
            self.ended = True
            return None
        stamp = np.int64(self._index * 1e6 / self.fps) + 160 * np.arange(2, dtype=np.int64)
        self._index += 1
        self.read_count += 1
        return ir, depth, stamp


def _calibration(device):
    poses = [s.world_from_sensor for s in device.sim.rig]
    return SensorCalibration(device.names, device.intrinsics, poses, gravity={"source": "truth"})


def test_device_feeds_the_live_source():
    device = FakeDevice(frames=4)
    source = ToFSource(device, _calibration(device))
    source.open()
    got = []
    for _ in range(10):
        got.extend(source.poll(0.05))
    source.close()
    assert device.opened == 1 and device.closed == 1 and device.read_count == 4
    assert [f.sequence for f in got] == [0, 1, 2, 3] and source.status == "closed"
    assert all(len(f.points) > 10 and f.confidence.shape == (len(f.points),) for f in got)
    # With the true poses, the fused cloud lies on the simulated body's markers.
    truth = device.sim.trajectory.markers[0]
    nearest = np.linalg.norm(got[0].points[:, None] - truth[None], axis=-1).min(axis=1)
    assert np.median(nearest) < 0.01


def test_record_frames_makes_a_capture_folder(tmp_path):
    out = tmp_path / "rec"
    device = FakeDevice("wand", frames=5)
    assert record_frames(device, out, "wand") == 5
    take = FakeDevice("take", frames=3)
    assert record_frames(take, out, "take", max_frames=2) == 2
    cap = open_capture(out)
    assert cap.names == device.names and cap.num_frames("wand") == 5 and cap.num_frames("take") == 2
    assert cap.fps("take") == 30.0 and cap.intrinsics == list(device.intrinsics)
    replay = CaptureFrames(cap, "take")
    replay.open()
    ir, depth, stamps = replay.read()
    assert ir.shape == (2, 288, 320) and depth.dtype == np.uint16 and stamps[1] - stamps[0] == 160
    assert replay.read() is not None and replay.read() is None and replay.ended
    with pytest.raises(SensorDataError) as err:
        record_frames(FakeDevice("take", frames=1), out, "take")
    assert "already holds a 'take'" in str(err.value)
    other = FakeDevice("take", frames=1)
    other.names = ["a", "b"]
    with pytest.raises(SensorDataError) as err:
        record_frames(other, out, "floor")
    assert err.value.field == "capture.json" and "other sensors" in str(err.value)


def test_frames_are_checked_against_the_sensors():
    device = FakeDevice(frames=1)
    good = (np.zeros((2, 288, 320), np.uint16), np.zeros((2, 288, 320), np.uint16))
    assert device.check(*good)[2].shape == (2,)
    with pytest.raises(SensorDataError) as err:
        device.check(np.zeros((3, 288, 320)), good[1])
    assert err.value.field == "frames: ir"
    with pytest.raises(SensorDataError) as err:
        device.check(good[0], np.zeros((2, 10, 10)))
    assert err.value.field == "frames: depth" and "intrinsics say" in str(err.value)
    with pytest.raises(SensorDataError) as err:
        device.check(*good, time_us=[1, 2, 3])
    assert err.value.field == "frames: time_us"
    wrong = _calibration(device)
    wrong.intrinsics = [wrong.intrinsics[0]] * 2
    from noisetail_addon.core.sensors.camera import Intrinsics

    wrong.intrinsics[1] = Intrinsics.azure("nfov_unbinned")
    with pytest.raises(SensorDataError) as err:
        ToFSource(device, wrong)
    assert err.value.field == "calib: sensors[1].intrinsics"


def test_send_frames_from_a_device():
    device = FakeDevice(frames=3)
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    try:
        stats = send_frames(device, _calibration(device), "127.0.0.1", receiver.getsockname()[1])
        frames = [noisetail_format.decode_frame(receiver.recv(65536)) for _ in range(3)]
    finally:
        receiver.close()
    assert stats["sent"] == 3 and device.ended and device.closed == 1
    assert [f.sequence for f in frames] == [0, 1, 2]
