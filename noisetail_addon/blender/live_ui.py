"""The Live section of the NoiseTail tab: source, Start/Stop (Esc stops), Record, status.

Settings live in their own group, ``scene.noisetail_live``. Start runs a modal operator whose
window timer calls ``live.tick`` (the per-frame function headless code calls in a loop); in
the bpy module (no window) Start only starts the session and the caller ticks it.
"""

from __future__ import annotations

import bpy

from . import live

TIMER_INTERVAL = 1.0 / 60.0
PROTOCOLS = (
    ("noisetail", "NoiseTail (UDP)", "NoiseTail's own stream: one cloud per datagram; listens on Host:Port"),
    ("noisetail-tcp", "NoiseTail (TCP)", "NoiseTail's own stream over TCP (large clouds); connects to Host:Port"),
    ("qtm", "Qualisys QTM", "QTM's real-time protocol; connects to QTM at Host:Port (22223)"),
    ("natnet", "OptiTrack NatNet", "Motive's NatNet stream; connects to Motive's command port (1510)"),
)
DEFAULT_PORTS = {"noisetail": 9763, "noisetail-tcp": 9763, "qtm": 22223, "natnet": 1510}


class NoiseTailLiveSettings(bpy.types.PropertyGroup):
    protocol: bpy.props.EnumProperty(name="Protocol", items=PROTOCOLS, default="noisetail")
    host: bpy.props.StringProperty(
        name="Host", default="127.0.0.1",
        description="NoiseTail UDP: the local interface to listen on (loopback unless you pick one); "
                    "the others: the address of the capture computer")
    port: bpy.props.IntProperty(name="Port", default=0, min=0, max=65535,
                                description="0: the protocol's default (NoiseTail 9763, QTM 22223, NatNet 1510)")
    qtm_component: bpy.props.EnumProperty(
        name="QTM data", default="3dnolabels",
        items=(("3dnolabels", "Raw cloud (3D no labels)", "Every reconstructed point, unlabeled"),
               ("3d", "Labeled trajectories (3D)", "QTM's labeled markers")))
    natnet_multicast: bpy.props.StringProperty(
        name="Multicast group", default="",
        description="NatNet: receive frames from this multicast group (Motive's default 239.255.42.99); "
                    "empty: unicast")
    smoothing: bpy.props.BoolProperty(name="Smooth (One-Euro)", default=False,
                                      description="One-Euro filter on the solved pose")
    show_points: bpy.props.BoolProperty(name="Show raw points", default=True)
    record: bpy.props.BoolProperty(
        name="Record", default=False,
        description="Bake the solved motion into an action when you stop (the raw stream is always saved as C3D)")
    record_dir: bpy.props.StringProperty(
        name="Takes folder", subtype="DIR_PATH", default="",
        description="Where the raw stream is saved as C3D (empty: 'live_takes' beside the .blend, or the temp folder)")
    running: bpy.props.BoolProperty(name="Running", default=False)
    status: bpy.props.StringProperty(name="Status", default="")
    last_take: bpy.props.StringProperty(name="Last raw take", subtype="FILE_PATH", default="")


def source_spec(settings) -> tuple[str, dict]:
    port = settings.port or DEFAULT_PORTS[settings.protocol]
    host = settings.host.strip() or "127.0.0.1"
    options = {}
    if settings.protocol == "qtm":
        options["component"] = settings.qtm_component
    if settings.protocol == "natnet" and settings.natnet_multicast.strip():
        options["multicast"] = settings.natnet_multicast.strip()
    return f"{settings.protocol}:{host}:{port}", options


def _session_options(context) -> dict:
    from .preferences import get_preferences

    scene = context.scene
    live_settings = scene.noisetail_live
    spec, source_options = source_spec(live_settings)
    solve = getattr(scene, "noisetail", None)
    model = body = None
    if solve is not None:
        model = bpy.path.abspath(solve.model_path) if solve.model_path else None
        if solve.body_source == "PREFERENCES":
            prefs = get_preferences(context)
            body = bpy.path.abspath(prefs.body_path) if prefs and prefs.body_path else None
    return {"source": spec, "source_options": source_options, "model_path": model, "body": body,
            "record": live_settings.record, "record_dir": live_settings.record_dir,
            "smoothing": live_settings.smoothing, "show_points": live_settings.show_points}


def _redraw(context) -> None:
    screen = getattr(context, "screen", None)
    for area in screen.areas if screen else ():
        if area.type == "VIEW_3D":
            area.tag_redraw()


def finish(context, report: dict) -> str:
    settings = context.scene.noisetail_live
    settings.running = False
    settings.last_take = report.get("raw_path", "")
    stats = report.get("stats", {})
    parts = [f"stopped: {stats.get('solved', 0)} poses"]
    if report.get("action"):
        parts.append(f"action '{report['action']}'")
    if report.get("raw_path"):
        parts.append(f"raw take {bpy.path.basename(report['raw_path'])}")
    elif stats.get("received", 0) == 0:
        parts.append("nothing arrived")
    settings.status = ", ".join(parts)
    return settings.status


class NOISETAIL_OT_live_start(bpy.types.Operator):
    """Connect to the live source and solve it onto the armature in real time (Esc or Stop ends it)"""

    bl_idname = "noisetail.live_start"
    bl_label = "Start Live"

    _timer = None

    @classmethod
    def poll(cls, context):
        return live.active_session() is None

    def _start(self, context) -> bool:
        options = _session_options(context)
        source = options.pop("source")
        try:
            live.start_session(context.scene, source, **options)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, f"NoiseTail Live: {exc}")
            return False
        context.scene.noisetail_live.running = True
        context.scene.noisetail_live.status = f"Starting {source}…"
        return True

    def execute(self, context):  # no window (bpy module, scripts): the caller ticks the session
        return {"FINISHED"} if self._start(context) else {"CANCELLED"}

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        session = live.active_session()
        if session is None:  # stopped by the Stop button
            return self._end(context, None)
        if event.type == "ESC" and event.value == "PRESS":
            return self._end(context, session)
        if event.type == "TIMER":
            try:
                live.tick(session)
            except Exception as exc:  # noqa: BLE001 - never raise into Blender's event loop
                self.report({"ERROR"}, f"NoiseTail Live: {exc}")
                return self._end(context, session)
            _redraw(context)
        return {"PASS_THROUGH"}

    def cancel(self, context):  # Blender ends the modal (file load, quit)
        self._end(context, live.active_session())

    def _end(self, context, session):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if session is not None:
            finish(context, live.stop_session(session))
        elif context.scene is not None:
            context.scene.noisetail_live.running = False
        _redraw(context)
        return {"FINISHED"}


class NOISETAIL_OT_live_stop(bpy.types.Operator):
    """Stop the live session: release the socket, bake the recording, save the raw take"""

    bl_idname = "noisetail.live_stop"
    bl_label = "Stop Live"

    @classmethod
    def poll(cls, context):
        return live.active_session() is not None

    def execute(self, context):
        status = finish(context, live.stop_session())
        self.report({"INFO"}, f"NoiseTail Live {status}")
        return {"FINISHED"}


class NOISETAIL_PT_live(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NoiseTail"
    bl_label = "Live"
    bl_idname = "NOISETAIL_PT_live"
    bl_parent_id = "NOISETAIL_PT_main"
    bl_order = 40

    def draw(self, context):
        layout = self.layout
        settings = context.scene.noisetail_live
        running = live.active_session() is not None
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.enabled = not running
        col.prop(settings, "protocol")
        col.prop(settings, "host")
        col.prop(settings, "port")
        if settings.protocol == "qtm":
            col.prop(settings, "qtm_component")
        if settings.protocol == "natnet":
            col.prop(settings, "natnet_multicast")
        col.prop(settings, "smoothing")
        col.prop(settings, "show_points")
        col.prop(settings, "record")
        col.prop(settings, "record_dir")
        row = layout.row()
        row.scale_y = 1.4
        if running:
            row.operator("noisetail.live_stop", text="Stop (Esc)", icon="PAUSE")
        else:
            row.operator("noisetail.live_start", text="Start", icon="PLAY")
        if settings.status:
            box = layout.box()
            box.label(text=settings.status, icon="INFO")
        if settings.last_take and not running:
            layout.label(text=f"Raw take: {bpy.path.basename(settings.last_take)}", icon="FILE")


CLASSES = (NoiseTailLiveSettings, NOISETAIL_OT_live_start, NOISETAIL_OT_live_stop, NOISETAIL_PT_live)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.noisetail_live = bpy.props.PointerProperty(type=NoiseTailLiveSettings)


def unregister():
    live.stop_session(bake_action=False)
    del bpy.types.Scene.noisetail_live
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
