"""The live protocols' codecs: round trips, validation of every field, and fuzzing (random and
mutated packets must decode to a sound frame or raise PacketError, nothing else)."""

import struct

import numpy as np
import pytest

from stream_helpers import mutations, synthetic_points
from noisetail_addon.core.stream import natnet, noisetail_format as ntlc, qtm
from noisetail_addon.core.stream.frames import MAX_POINTS, PacketError
from noisetail_addon.core.stream.one_euro import OneEuro, PoseSmoother
from noisetail_addon.core.stream.sources import parse_source


def _sound(points):
    assert points.ndim == 2 and points.shape[1] == 3
    nan = np.isnan(points)
    assert (nan.any(1) == nan.all(1)).all()
    assert np.isfinite(points[~nan.any(1)]).all()


# ------------------------------------------------------------------------------------------ NTLC
def test_ntlc_round_trip_and_layout():
    points = synthetic_points(1, 25)[0]
    conf = np.linspace(0, 1, 25)
    msg = ntlc.encode_frame(points, 7, timestamp_us=1_700_000_000_123_456, confidence=conf)
    assert len(msg) == 24 + 16 * 25
    magic, version, flags, seq, count, ts = struct.unpack_from("<4sHHIIq", msg)
    assert (magic, version, flags, seq, count, ts) == (b"NTLC", 1, 1, 7, 25, 1_700_000_000_123_456)
    frame = ntlc.decode_frame(msg)
    np.testing.assert_array_equal(frame.points, points.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(frame.confidence, conf, atol=1e-7)
    assert frame.sequence == 7 and frame.clock == "unix" and abs(frame.capture_time - 1_700_000_000.123456) < 1e-6
    assert ntlc.decode_frame(ntlc.encode_frame(points, 1, 5, source_clock=True)).clock == "source"
    assert ntlc.decode_frame(ntlc.encode_frame(np.zeros((0, 3)), 2, 5)).points.shape == (0, 3)


@pytest.mark.parametrize("edit, reason", [
    (lambda m: b"XTLC" + m[4:], "magic"),
    (lambda m: m[:4] + struct.pack("<H", 2) + m[6:], "version"),
    (lambda m: m[:6] + struct.pack("<H", 0x8) + m[8:], "flags"),
    (lambda m: m[:-1], "size"),
    (lambda m: m + b"\0", "size"),
    (lambda m: m[:12] + struct.pack("<I", 11) + m[16:], "size"),
    (lambda m: m[:12] + struct.pack("<I", MAX_POINTS + 1) + m[16:], "count"),
    (lambda m: m[:24] + struct.pack("<f", float("inf")) + m[28:], "non_finite"),
    (lambda m: m[:24] + struct.pack("<f", float("nan")) + m[28:], "non_finite"),
    (lambda m: m[:24] + struct.pack("<f", 5000.0) + m[28:], "range"),
    (lambda m: m[:10], "size"),
])
def test_ntlc_rejects(edit, reason):
    msg = ntlc.encode_frame(np.ones((10, 3)), 1, 1)
    with pytest.raises(PacketError) as info:
        ntlc.decode_frame(edit(msg))
    assert info.value.reason == reason


def test_ntlc_confidence_checked_and_missing_rows_kept():
    msg = bytearray(ntlc.encode_frame(np.ones((3, 3)), 1, 1, confidence=[0.5, 0.5, 0.5]))
    msg[-4:] = struct.pack("<f", 1.5)
    with pytest.raises(PacketError, match="confidence"):
        ntlc.decode_frame(bytes(msg))
    points = np.ones((3, 3))
    points[1] = np.nan  # a whole missing slot is fine
    assert np.isnan(ntlc.decode_frame(ntlc.encode_frame(points, 1, 1)).points[1]).all()
    with pytest.raises(ValueError):
        ntlc.encode_frame(np.ones((MAX_POINTS + 1, 3)), 1, 1)


def test_ntlc_tcp_deframer_reassembles_and_rejects_bad_lengths():
    msgs = [ntlc.encode_frame(synthetic_points(1, n)[0], i, i) for i, n in enumerate((3, 40, 0, 7))]
    stream = b"".join(ntlc.tcp_message(m) for m in msgs)
    deframer, out = ntlc.TcpDeframer(), []
    for i in range(0, len(stream), 5):  # arbitrary chunking
        out += deframer.feed(stream[i:i + 5])
    assert out == msgs
    with pytest.raises(PacketError, match="framing"):
        ntlc.TcpDeframer().feed(struct.pack("<I", ntlc.MAX_MESSAGE + 1) + b"x" * 30)
    with pytest.raises(PacketError, match="framing"):
        ntlc.TcpDeframer().feed(struct.pack("<I", 3) + b"abc")


# ------------------------------------------------------------------------------------------ QTM
def test_qtm_data_round_trip_all_3d_components():
    points_m = synthetic_points(1, 20)[0]
    for axis in ("+Z", "+Y", "-X"):
        mm = qtm.core_to_qtm(points_m, axis)
        comps = [qtm.marker_component(c, mm) for c in (qtm.COMPONENT_3D, qtm.COMPONENT_3D_RES)]
        seen = np.flatnonzero(np.isfinite(mm).all(1))
        comps += [qtm.marker_component(c, mm[seen], ids=seen + 1)
                  for c in (qtm.COMPONENT_3D_NO_LABELS, qtm.COMPONENT_3D_NO_LABELS_RES)]
        pkt = qtm.data_packet(123456, 42, comps)
        size, ptype = struct.unpack_from("<II", pkt)
        assert size == len(pkt) and ptype == qtm.TYPE_DATA
        frame = qtm.decode_data(pkt[8:])
        assert frame.timestamp_us == 123456 and frame.frame_number == 42
        labeled = frame.components[qtm.COMPONENT_3D].points_mm
        np.testing.assert_array_equal(labeled, mm.astype(np.float32))
        np.testing.assert_allclose(qtm.qtm_to_core(labeled, axis), points_m, atol=1e-6)
        nolabels = frame.components[qtm.COMPONENT_3D_NO_LABELS]
        assert list(nolabels.ids) == list(seen + 1)
        assert frame.components[qtm.COMPONENT_3D_NO_LABELS_RES].residuals.shape == (len(seen),)


def test_qtm_rejects_inconsistent_sizes_and_parses_parameters():
    mm = np.ones((4, 3), dtype=np.float32)
    comp = bytearray(qtm.marker_component(qtm.COMPONENT_3D, mm))
    comp[8:12] = struct.pack("<I", 5)  # count says 5, body holds 4
    with pytest.raises(PacketError, match="size"):
        qtm.decode_data(qtm.data_packet(0, 1, [bytes(comp)])[8:])
    with pytest.raises(PacketError, match="size"):
        qtm.decode_data(qtm.data_packet(0, 1, [qtm.marker_component(qtm.COMPONENT_3D, mm)])[8:-2])
    with pytest.raises(PacketError, match="framing"):
        qtm.Deframer().feed(struct.pack("<II", 4, 3))
    with pytest.raises(PacketError, match="framing"):
        qtm.Deframer().feed(struct.pack("<II", 100, 77))
    xml = qtm.parameters_xml(["general", "3d"], 120.0, ["A", "B"], "+Y")
    params = qtm.parse_parameters(xml)
    assert params == {"frequency": 120.0, "labels": ["A", "B"], "axis_upwards": "+Y"}
    with pytest.raises(PacketError):
        qtm.parse_parameters("<QTM_Parameters_Ver_1.25><The_3D><AxisUpwards>+W</AxisUpwards></The_3D>"
                             "</QTM_Parameters_Ver_1.25>")
    with pytest.raises(PacketError):
        qtm.parse_parameters("<not xml")


# ------------------------------------------------------------------------------------------ NatNet
def test_natnet_frame_layout_by_hand():
    """A frame packed field by field from the documented 3.x layout decodes; the packer agrees."""
    xyz = np.array([[0.1, 1.2, 0.3], [0.4, 1.5, -0.6]], dtype=np.float32)
    body = struct.pack("<i", 9)                                    # frame number
    body += struct.pack("<i", 1) + b"all\0" + struct.pack("<i", 1) + xyz[0].tobytes()  # one marker set
    body += struct.pack("<i", 0)                                   # legacy markers
    body += struct.pack("<i", 1) + struct.pack("<i3f4ffh", 1, 0, 0, 0, 0, 0, 0, 1, 0.0, 1)  # a rigid body
    body += struct.pack("<i", 0)                                   # skeletons
    body += struct.pack("<i", 3)
    for i, p in enumerate(xyz):
        body += struct.pack("<i3ffhf", i + 1, *p, 0.014, 0x10, 0.0)
    body += struct.pack("<i3ffhf", 7, 9, 9, 9, 0.014, 0x01, 0.0)   # occluded: dropped
    body += struct.pack("<i", 1) + struct.pack("<ii", 3, 1) + struct.pack("<i", 2) + struct.pack("<2f", 1, 2)  # plate
    body += struct.pack("<i", 0)                                   # devices
    body += struct.pack("<IIdQQQhi", 0, 0, 1.25, 10, 11, 12, 0, 0)
    out = natnet.decode_frame(body, (3, 1))
    assert out["frame"] == 9 and out["timestamp"] == 1.25 and list(out["ids"]) == [1, 2]
    np.testing.assert_array_equal(out["points"], xyz)
    packed = natnet.frame_of_data(9, xyz, timestamp_s=1.25)
    mid, payload = natnet.split_message(packed)
    assert mid == natnet.NAT_FRAMEOFDATA
    np.testing.assert_array_equal(natnet.decode_frame(payload, (3, 0))["points"], xyz)
    with pytest.raises(PacketError, match="version"):
        natnet.decode_frame(payload, (4, 1))
    with pytest.raises(PacketError, match="size"):
        natnet.decode_frame(bytes(payload) + b"\0", (3, 1))
    info = natnet.parse_server_info(natnet.split_message(natnet.server_info(data_port=1234))[1])
    assert info["natnet_version"] == (3, 1, 0, 0) and info["data_port"] == 1234 and info["app_name"]


# ------------------------------------------------------------------------------------------ fuzz
def _natnet_decode(data):
    mid, payload = natnet.split_message(data)
    if mid == natnet.NAT_FRAMEOFDATA:
        return natnet.decode_frame(payload, (3, 1))["points"]
    return None


def _qtm_decode(data):
    out = []
    for ptype, payload in qtm.Deframer().feed(data):
        if ptype == qtm.TYPE_DATA:
            for markers in qtm.decode_data(payload).components.values():
                out.append(markers.points_mm)
    return out


@pytest.mark.parametrize("protocol", ["ntlc", "qtm", "natnet"])
def test_fuzz_decoders(protocol):
    rng = np.random.default_rng({"ntlc": 1, "qtm": 2, "natnet": 3}[protocol])
    points = synthetic_points(1, 12)[0]
    if protocol == "ntlc":
        seeds = [ntlc.encode_frame(points, 5, 5, confidence=np.full(12, 0.5)), ntlc.encode_frame(points, 6, 6)]
        decode = lambda d: ntlc.decode_frame(d).points  # noqa: E731
    elif protocol == "qtm":
        mm = qtm.core_to_qtm(points)
        seen = np.isfinite(mm).all(1)
        seeds = [qtm.data_packet(1, 1, [qtm.marker_component(qtm.COMPONENT_3D, mm),
                                        qtm.marker_component(qtm.COMPONENT_3D_NO_LABELS_RES, mm[seen])])]
        decode = _qtm_decode
    else:
        seen = np.isfinite(points).all(1)
        seeds = [natnet.frame_of_data(3, points[seen], timestamp_s=0.5)]
        decode = _natnet_decode
    decoded = rejected = 0
    for seed in seeds:
        for data in mutations(seed, rng, 1500):
            try:
                result = decode(data)
            except PacketError:
                rejected += 1
                continue
            decoded += 1
            for pts in (result if isinstance(result, list) else [result]):
                if pts is not None:
                    _sound(np.asarray(pts, dtype=np.float64))
    assert rejected > 100 and decoded + rejected == 1500 * len(seeds)


# ------------------------------------------------------------------------------------------ misc
def test_parse_source():
    assert parse_source("qtm") == ("qtm", "127.0.0.1", 22223)
    assert parse_source("natnet:10.0.0.2") == ("natnet", "10.0.0.2", 1510)
    assert parse_source("noisetail::9000") == ("noisetail", "127.0.0.1", 9000)
    for bad in ("vicon:1.2.3.4", "qtm:h:99999", "qtm:h:x", "qtm:a:1:2"):
        with pytest.raises(ValueError):
            parse_source(bad)


def test_one_euro_smooths_slow_and_follows_fast():
    rng = np.random.default_rng(0)
    t = np.arange(240) / 120.0
    noisy = rng.normal(scale=0.01, size=240)
    f = OneEuro(min_cutoff=1.0, beta=0.0)
    out = np.array([f(x, ti) for x, ti in zip(noisy, t)])
    assert out[20:].std() < 0.3 * noisy[20:].std()           # still signal: strong smoothing
    ramp = 2.0 * t
    fast = OneEuro(min_cutoff=1.0, beta=5.0)
    lagged = np.array([fast(x, ti) for x, ti in zip(ramp, t)])
    slow = OneEuro(min_cutoff=1.0, beta=0.0)
    lagged_slow = np.array([slow(x, ti) for x, ti in zip(ramp, t)])
    assert abs(ramp[-1] - lagged[-1]) < 0.3 * abs(ramp[-1] - lagged_slow[-1])  # beta cuts the lag
    smoother = PoseSmoother()
    rot = np.broadcast_to(np.eye(3), (24, 3, 3))
    r, tr = smoother.smooth(rot, np.zeros(3), 0.0)
    r, tr = smoother.smooth(rot, np.ones(3), 1 / 120)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    assert 0 < tr[0] < 1
