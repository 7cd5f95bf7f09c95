"""Live in Blender: a streamed marker cloud solved in real time onto the SMPL armature.

The work happens off Blender's main thread (``core.stream.LiveSolver``: a receiver thread and
a solver thread, which also loads the model and body); this module is the main-thread side:

    session = start_session(scene, "qtm:192.168.1.20", record=True)
    while ...:                      # the modal operator's timer, or a headless loop
        tick(session)               # newest pose -> bones (foreach_set), raw points, status
    report = stop_session(session)  # threads joined, socket released, action baked, C3D written

``tick`` is a plain function (``bpy.app.timers`` never fire in the bpy module): the Live
operator's modal timer calls it, and so do headless tests. It never waits: it reads the
solver's newest pose (one attribute) and returns. The rig and the raw-points object are built
on the first tick after the solver is ready (the body comes from the solver's tracker, so it is
loaded once, on the solver thread). Poses go to the bones with one ``foreach_set`` per
channel, as Rokoko's live plug-in does; the recorded take is baked at stop with the add-on's
fast baker, and the raw stream is written as C3D in any case (at stop, or at exit if Blender
quits first), so a take is never lost.
"""

from __future__ import annotations

import atexit
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

from ..core.stream import LiveOptions, LiveSolver, StreamRecorder, default_tracker_factory, status_line
from . import armature, bake, scene_build
from .convert import bone_pose_quaternions, root_bone_locations, to_blender
from .motion import SolvedMotion

POINTS_GROUP = "NoiseTail Live Points"
POINT_RADIUS = 0.012
_ACTIVE = {"session": None}


def active_session() -> "LiveSession | None":
    session = _ACTIVE["session"]
    return session if session is not None and not session.stopped else None


def _points_node_group():
    group = bpy.data.node_groups.get(POINTS_GROUP)
    if group is not None and group.bl_idname == "GeometryNodeTree":
        return group
    from .clouds import cloud_material

    group = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, link = group.nodes, group.links.new
    group_in, group_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    to_points.inputs["Radius"].default_value = POINT_RADIUS
    material = nodes.new("GeometryNodeSetMaterial")
    material.inputs["Material"].default_value = cloud_material("MARKERS")
    link(group_in.outputs[0], to_points.inputs["Mesh"])
    link(to_points.outputs["Points"], material.inputs["Geometry"])
    link(material.outputs["Geometry"], group_out.inputs[0])
    return group


def _live_points_object(name: str, collection):
    mesh = bpy.data.meshes.new(name)
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    modifier = obj.modifiers.new(POINTS_GROUP, "NODES")
    modifier.node_group = _points_node_group()
    obj["noisetail_live"] = True  # not a take cloud (role stays NONE): it holds one frame, replaced each tick
    return obj


def set_points(obj, points_core: np.ndarray) -> int:
    """Show ``points_core`` (N, 3; NaN rows skipped) on the live points object."""
    points = np.asarray(points_core, dtype=np.float64)
    points = points[np.isfinite(points).all(axis=1)]
    mesh = obj.data
    if len(mesh.vertices) != len(points):
        mesh.clear_geometry()
        mesh.vertices.add(len(points))
    if len(points):
        mesh.vertices.foreach_set("co", to_blender(points).astype(np.float32).reshape(-1))
    mesh.update()
    return len(points)


class LiveSession:
    """One live connection: the solver's threads plus the Blender objects it drives."""

    def __init__(self, scene, source, *, model_path=None, body=None, layout=None, betas=None, record: bool = False,
                 record_dir: str = "", smoothing: bool = False, name: str = "Live", show_points: bool = True,
                 options: LiveOptions | None = None, source_options: dict | None = None, tracker=None):
        from ..core.stream.sources import open_source

        self.scene_name = scene.name
        self.name = name
        self.record = bool(record)
        self.record_dir = record_dir
        self.show_points = show_points
        options = options or LiveOptions()
        options.smoothing = smoothing or options.smoothing
        options.record_poses = self.record
        self.recorder = StreamRecorder()
        source = open_source(source, **(source_options or {}))
        factory = None if tracker is not None else default_tracker_factory(model_path, body=body, layout=layout,
                                                                            betas=betas)
        self.solver = LiveSolver(source, tracker=tracker, tracker_factory=factory, options=options,
                                 recorder=self.recorder)
        self.armature_name = ""
        self.points_name = ""
        self.collection_name = ""
        self.joint_names: list[str] = []
        self.rest = None
        self._bone_order = None
        self._applied_index = 0
        self.applied = 0          # poses put on the rig
        self.ticks = 0
        self.stopped = False
        self.started_at = time.perf_counter()
        self.start_frame = scene.frame_current
        self.report: dict = {}

    # ----------------------------------------------------------------- objects
    @property
    def scene(self):
        return bpy.data.scenes.get(self.scene_name)

    @property
    def armature(self):
        return bpy.data.objects.get(self.armature_name) if self.armature_name else None

    @property
    def points_object(self):
        return bpy.data.objects.get(self.points_name) if self.points_name else None

    def _build(self) -> None:
        tracker = self.solver.tracker
        body = tracker.tracker.fitter.body
        scene = self.scene
        collection = scene_build.take_collection(scene, self.name)
        self.collection_name = collection.name
        arm = armature.build_armature(body, tracker.betas, f"{self.name} armature", collection)
        arm["noisetail_live"] = True
        self.armature_name = arm.name
        self.joint_names = list(body.joint_names)
        self.rest = armature.bone_rest_rotations(arm, self.joint_names)
        index = {name: j for j, name in enumerate(self.joint_names)}
        self._bone_order = np.array([index[pb.name] for pb in arm.pose.bones], dtype=np.int64)
        self._root_slot = int(np.flatnonzero(self._bone_order == 0)[0])
        if self.show_points:
            points = _live_points_object(f"{self.name} points", collection)
            self.points_name = points.name

    # ----------------------------------------------------------------- per tick
    def apply_pose(self, pose) -> None:
        arm = self.armature
        quats = bone_pose_quaternions(pose.poses[None], self.rest)[0]             # (J, 4) joint order
        location = root_bone_locations(pose.trans[None], self.rest[0])[0]
        bones = arm.pose.bones
        bones.foreach_set("rotation_quaternion", quats[self._bone_order].astype(np.float32).reshape(-1))
        locations = np.zeros((len(self._bone_order), 3), dtype=np.float32)
        locations[self._root_slot] = location
        bones.foreach_set("location", locations.reshape(-1))
        arm.update_tag()

    def tick(self) -> dict:
        self.ticks += 1
        solver = self.solver
        if not self.armature_name and solver.ready and solver.tracker is not None:
            self._build()
        pose = solver.latest
        if pose is not None and pose.index != self._applied_index and self.armature is not None:
            self.apply_pose(pose)
            points = self.points_object
            if points is not None:
                set_points(points, pose.points)
            self._applied_index = pose.index
            self.applied += 1
        stats = solver.stats()
        stats["applied"] = self.applied
        stats["line"] = status_line(stats)
        settings = getattr(self.scene, "noisetail_live", None) if self.scene is not None else None
        if settings is not None:
            settings.status = stats["line"]
        return stats

    # ----------------------------------------------------------------- stop
    def _take_path(self) -> Path:
        folder = bpy.path.abspath(self.record_dir) if self.record_dir else ""
        if not folder or folder.startswith("//"):
            blend = bpy.data.filepath
            folder = str(Path(blend).parent / "live_takes") if blend else tempfile.gettempdir()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        return Path(folder) / f"noisetail_{self.name.replace(' ', '_')}_{stamp}.c3d"

    def save_raw(self) -> str:
        if self.recorder.num_frames == 0:
            return ""
        path = self._take_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.recorder.write(path, source=self.solver.receiver.source.describe())
        return str(path)

    def bake(self):
        """The recorded poses as an action on the rig, one key per solved frame at the scene's
        rate from the frame Start was pressed (frames placed by capture time)."""
        poses = self.solver.recorded_poses()
        arm = self.armature
        if not poses or arm is None:
            return None
        scene = self.scene
        fps = scene.render.fps / scene.render.fps_base
        times = np.array([p.capture_time for p in poses])
        frames = np.round((times - times[0]) * fps).astype(np.int64)
        keep = np.append(frames[1:] != frames[:-1], True)  # the last pose of each scene frame
        rows = np.flatnonzero(keep)
        motion = SolvedMotion(poses=np.stack([poses[i].poses for i in rows]), trans=np.stack([poses[i].trans for i in rows]),
                              betas=np.asarray(self.solver.tracker.betas, dtype=np.float64), fps=float(fps),
                              frames=frames[rows])
        action = bake.bake_motion(arm, motion, self.joint_names, self.rest, start_frame=self.start_frame,
                                  name=f"{self.name} live take")
        return action

    def stop(self, bake_action: bool = True) -> dict:
        if self.stopped:
            return self.report
        self.solver.stop()
        self.stopped = True
        report = {"stats": self.solver.stats(), "summary": self.solver.summary(), "applied": self.applied,
                  "raw_frames": self.recorder.num_frames, "raw_path": "", "action": ""}
        try:
            report["raw_path"] = self.save_raw()
        except Exception as exc:  # noqa: BLE001 - report, never raise into Blender
            report["raw_error"] = str(exc)
        if self.record and bake_action:
            action = self.bake()
            report["action"] = action.name if action is not None else ""
            curves = list(bake.action_fcurves(action, self.armature)) if action is not None else []
            report["baked_frames"] = len(curves[0].keyframe_points) if curves else 0
        self.report = report
        return report


def start_session(scene, source, **options) -> LiveSession:
    """Start a live session (returns at once; the model loads on the solver thread). Only one
    runs at a time: a running one is stopped first."""
    previous = active_session()
    if previous is not None:
        stop_session(previous)
    session = LiveSession(scene, source, **options)
    session.solver.start()
    _ACTIVE["session"] = session
    return session


def tick(session: LiveSession | None = None) -> dict | None:
    session = session or active_session()
    return session.tick() if session is not None else None


def stop_session(session: LiveSession | None = None, bake_action: bool = True) -> dict:
    session = session or active_session()
    if session is None:
        return {}
    report = session.stop(bake_action=bake_action)
    if _ACTIVE["session"] is session:
        _ACTIVE["session"] = None
    return report


def _stop_at_exit() -> None:
    """Blender quits with a session running: release the socket and keep the raw take."""
    session = active_session()
    if session is not None:
        session.solver.stop(1.0)
        session.stopped = True
        try:
            session.save_raw()
        except Exception:  # noqa: BLE001
            pass


atexit.register(_stop_at_exit)
