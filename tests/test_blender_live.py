"""Live in real Blender (the bpy module, in a child process): a replayed take streamed over
loopback solves live, the armature follows it (bones = the solver's poses, exactly), the raw
points show, Record bakes an action and the raw stream lands in a C3D, Stop releases the
socket, a silent source shows as such, and the Live panel draws."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


class _Layout:
    """Records a panel's draw calls; every prop must name a real property, every operator a registered one."""

    def __init__(self, calls):
        self.calls = calls
        self.use_property_split = self.use_property_decorate = self.enabled = self.active = False
        self.scale_y = 1.0

    def _child(self, *args, **kwargs):
        return _Layout(self.calls)

    row = column = box = split = _child

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.calls.append(("prop", name))

    def operator(self, idname, **kwargs):
        import bpy

        category, name = idname.split(".")
        assert getattr(getattr(bpy.ops, category), name).idname()
        self.calls.append(("operator", idname))

    def label(self, **kwargs):
        self.calls.append(("label", kwargs.get("text", "")))

    def separator(self, **kwargs):
        pass


def child_live(tmp):
    import socket
    import time
    import types

    import bpy

    import noisetail_addon as nt
    from noisetail_addon.blender import live
    from noisetail_addon.blender.convert import bone_pose_quaternions, to_blender
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.stream import Replay, noisetail_format

    tmp = Path(tmp)
    nt.register()
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 120, 1.0
    take = read_take(EXAMPLE).subset(slice(0, 600))
    replay = Replay(take, rate=120, fmt="qtm", port=0, loop=True).start()
    settings = scene.noisetail_live
    settings.protocol, settings.host, settings.port = "qtm", "127.0.0.1", replay.port
    settings.record, settings.record_dir = True, str(tmp)
    out = {}
    started = time.perf_counter()
    assert bpy.ops.noisetail.live_start() == {"FINISHED"}  # no window: starts, the caller ticks
    out["start_s"] = time.perf_counter() - started
    session = live.active_session()
    # Start returns before the model is loaded (the solver thread builds the tracker): loading
    # an ONNX session and the body takes far longer than these two lines.
    out["model_ready_at_start"] = session.solver.ready or session.solver.tracker is not None
    assert session is not None and settings.running

    wrist, checked, max_joint_error, max_quat_error = [], 0, 0.0, 0.0
    # Run until enough was seen (at least 5 s: > 500 raw frames at 120 Hz), however busy the
    # machine is: the test counts what was solved, not how fast. The deadline only ends a hung run.
    loop_start = time.perf_counter()
    end = loop_start + 120.0
    tick_s = []
    while time.perf_counter() < end and (checked < 30 or session.applied < 150
                                         or time.perf_counter() < loop_start + 5.0):
        t0 = time.perf_counter()
        stats = live.tick()
        tick_s.append(time.perf_counter() - t0)
        arm = session.armature
        pose = session.solver.latest
        if arm is not None and pose is not None and session.applied and checked < 40 \
                and pose.index == session._applied_index:
            bpy.context.view_layer.update()
            names = session.joint_names
            # the bones hold exactly the solver's pose ...
            quats = np.array([np.array(arm.pose.bones[n].rotation_quaternion) for n in names])
            expected = bone_pose_quaternions(pose.poses[None], session.rest)[0]
            max_quat_error = max(max_quat_error, np.minimum(np.abs(quats - expected), np.abs(quats + expected)).max())
            # ... and the evaluated skeleton is the body's forward pass (world bone heads = joints)
            body = session.solver.tracker.tracker.fitter.body
            joints = body.forward(session.solver.tracker.betas, pose=pose.poses[None], trans=pose.trans[None]).joints[0]
            world = np.array(arm.matrix_world)
            heads = np.array([(world @ np.append(np.array(arm.pose.bones[n].head), 1.0))[:3] for n in names])
            max_joint_error = max(max_joint_error, np.abs(heads - to_blender(joints)).max())
            wrist.append(heads[names.index("left_wrist")])
            points_obj = session.points_object
            assert len(points_obj.data.vertices) == int(np.isfinite(pose.points).all(1).sum())
            checked += 1
        time.sleep(1 / 60)
    out["line"] = stats["line"]
    out["applied"], out["ticks"] = session.applied, session.ticks
    out["tick_ms_p99"] = float(np.percentile(np.array(tick_s) * 1e3, 99))
    out["checked"], out["max_joint_error"], out["max_quat_error"] = checked, float(max_joint_error), float(max_quat_error)
    wrist = np.array(wrist)
    out["wrist_travel_m"] = float(np.linalg.norm(np.diff(wrist, axis=0), axis=1).sum()) if len(wrist) > 1 else 0.0
    out["status_prop"] = settings.status

    receiver = session.solver.receiver
    assert bpy.ops.noisetail.live_stop() == {"FINISHED"}
    replay.stop()
    assert live.active_session() is None and not settings.running
    assert not receiver.running and receiver.source.sock is None  # socket released
    report = session.report
    out["raw_path"], out["raw_frames"], out["action"] = report["raw_path"], report["raw_frames"], report["action"]
    out["baked_frames"] = report.get("baked_frames")
    raw = read_take(report["raw_path"])
    out["raw_read_frames"] = raw.num_frames
    arm = bpy.data.objects[session.armature_name]
    out["action_on_rig"] = arm.animation_data.action.name if arm.animation_data and arm.animation_data.action else ""
    out["status_after"] = settings.status

    # a silent source: nothing arrives, then a few frames, then nothing again
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    settings.protocol, settings.port, settings.record = "noisetail", port, False
    assert bpy.ops.noisetail.live_start() == {"FINISHED"}
    session = live.active_session()
    session.solver.options.silent_after_s = 0.3
    for _ in range(30):
        live.tick()
        time.sleep(0.02)
    out["waiting_line"] = settings.status
    send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for k in range(30):
        pts = take.points[k][np.isfinite(take.points[k]).all(1)]
        send.sendto(noisetail_format.encode_frame(pts, k), ("127.0.0.1", port))
        live.tick()
        time.sleep(1 / 120)
    time.sleep(0.8)
    live.tick()
    out["silent_line"] = settings.status
    calls = []
    bpy.types.NOISETAIL_PT_live.draw(types.SimpleNamespace(layout=_Layout(calls)), bpy.context)
    out["panel_running"] = calls
    assert bpy.ops.noisetail.live_stop() == {"FINISHED"}
    send.close()
    rebind = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rebind.bind(("127.0.0.1", port))  # the port is free again
    rebind.close()
    calls = []
    bpy.types.NOISETAIL_PT_live.draw(types.SimpleNamespace(layout=_Layout(calls)), bpy.context)
    out["panel_stopped"] = calls
    nt.unregister()
    print("RESULT " + json.dumps(out, default=str))


def _run_child(name, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, __file__, name, str(tmp_path)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)  # the live loop's 120 s deadline, model load, bake
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    line = next(line for line in proc.stdout.splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def test_live_session_in_blender(tmp_path):
    out = _run_child("child_live", tmp_path)
    # No bound on times (start_s, tick_ms_p99: printed below, they depend on the machine's load);
    # Start not waiting for the model is checked by what it has done, not by how long it took.
    print(f"live in Blender: Start {out['start_s'] * 1e3:.1f} ms, tick p99 {out['tick_ms_p99']:.1f} ms")
    assert out["model_ready_at_start"] is False, out        # Start does not wait for the model
    assert out["checked"] >= 20 and out["applied"] > 100, out
    assert out["max_quat_error"] < 1e-5 and out["max_joint_error"] < 1e-4, out
    assert out["wrist_travel_m"] > 0.05, out                # the armature moves with the take
    assert "Hz" in out["line"] and "latency" in out["line"] and out["status_prop"] == out["line"]
    assert out["action"] and out["action_on_rig"] == out["action"] and out["baked_frames"] > 100
    assert Path(out["raw_path"]).exists() and out["raw_read_frames"] == out["raw_frames"] > 500
    assert "raw take" in out["status_after"]
    assert out["waiting_line"].startswith("Waiting for"), out["waiting_line"]
    assert "silent" in out["silent_line"], out["silent_line"]
    assert ("operator", "noisetail.live_stop") in [tuple(c) for c in out["panel_running"]]
    assert ("operator", "noisetail.live_start") in [tuple(c) for c in out["panel_stopped"]]


if __name__ == "__main__":
    globals()[sys.argv[1]](*sys.argv[2:])
