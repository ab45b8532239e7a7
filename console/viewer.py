"""The 3D view and its control panel (viser), in the simulator's world frame, metres.

Scene nodes are created once in :meth:`Viewer.start` and afterwards only updated through
their handles; the big arrays (scene pointcloud, camera image) are re-sent only when their
``version`` changes, downsampled for the view, because software WebGL saturates on big
clouds (FIELD-NOTES). Needle and insertion geometry use ``float32`` (viser's default
``float16`` quantises to ~0.5 mm at 1 m).

viser has no authentication and any client can fire any callback, including those of
disabled buttons. So the panel is built per client, every click is re-checked here against
that client's role and then again by the session against the run's phase, and only **Pause**
works for a client that has not typed the operator token into its panel (the token field is
masked). The buttons are only the display of that rule: each refresh enables a command
button when the status's ``allowed`` (the machine's own) has it and this client may use it,
with the reason as hint otherwise. Pause does not go through the queue: it calls the session's thread-safe hold at
once, on the press (viser's hold message, sent on pointer down) with the click on release as
a fallback, one hold per press; then the client gets an acknowledgement notification. The
browser's 50 ms panel throttle can drop a message that is followed quickly by another panel
message, so the dashboard's Pause (REST, acknowledged) is the primary path; the panel says so.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from core.control import machine as m
from core.events import ERROR_TYPES
from core.geometry import R_to_wxyz, circle_points

if TYPE_CHECKING:
    import viser

# Colours (RGB 0-255).
_SCENE_DEFAULT = (170, 140, 130)
_NEEDLE = (230, 230, 240)
_EKF = (255, 60, 200)
_TIP = (255, 40, 40)
_SWAGE = (40, 120, 255)
_PLAN_IN = (255, 170, 0)
_PLAN_OUT = (0, 200, 255)
_PLAN_NEXT = (255, 255, 0)
_CENTRE = (20, 20, 20)
_THREAD = (40, 200, 60)
_STITCH = (20, 120, 40)
_GRIPPER = {"g1": (230, 120, 30), "g2": (60, 160, 230)}

MAX_SUTURE_LABELS = 20  # the scenario allows at most 20 sutures
PAUSE_COALESCE_S = 1.0  # a press, its click and its repeats are one pause request


@dataclass(frozen=True)
class NeedleCircle:
    """The EKF estimate in the world frame: circle, endpoints and 1-sigma of the centre (m)."""

    center: np.ndarray
    normal: np.ndarray
    radius_m: float
    tip: np.ndarray
    swage: np.ndarray
    sigma_center_m: float
    quality: str = ""


@dataclass(frozen=True)
class ViewFrame:
    """Everything the 3D view shows at one moment (world frame, metres)."""

    grippers: tuple[tuple[str, np.ndarray, float], ...] = ()  # (name, T_world_tool, jaw rad)
    thread: np.ndarray | None = None  # (K, 3)
    stitches: tuple[np.ndarray, ...] = ()  # finished stitches, (K, 3) polylines
    needle_points: np.ndarray | None = None  # (M, 3) the needle as simulated (to compare with the estimate)
    needle: NeedleCircle | None = None
    plan_hash: str = ""  # the hash of the plan drawn
    suture_hash: str = ""  # the next suture's own plan hash (what an Approve click approves)
    insertion: np.ndarray | None = None  # (n, 3)
    extraction: np.ndarray | None = None  # (n, 3)
    next_index: int = 0  # 0-based suture to do next
    centreline: np.ndarray | None = None  # (2, 3)
    pins: np.ndarray | None = None  # (2n, 2, 3) from each bite up above the wound's top (insertions first)
    scene_points: np.ndarray | None = None  # (N, 3), already downsampled
    scene_colors: np.ndarray | None = None  # (N, 3) uint8
    scene_version: int = 0
    image: np.ndarray | None = None  # (H, W, 3) uint8, left camera
    image_version: int = 0
    T_world_left: np.ndarray | None = None
    fov_y_rad: float = 0.6
    aspect: float = 4 / 3


@dataclass(frozen=True)
class PanelStatus:
    """What every panel shows, from one read of the session's status: the text, the commands
    the run accepts now (``status()["allowed"]``, the machine's own rule) and the suture count."""

    text: str
    allowed: frozenset[str] = frozenset()
    n_sutures: int = 0


class ViewerHooks(Protocol):
    """What the panel needs from the session; all safe to call from any thread."""

    def check_token(self, token: str) -> bool: ...
    def pause_now(self, source: str, authenticated: bool) -> None: ...
    def held(self) -> bool: ...
    def submit(self, cmd: Any) -> concurrent.futures.Future: ...
    def approval(self, operator: str, suture_hash: str, suture: int) -> Any: ...
    def open_presence(self) -> Any: ...
    def panel_status(self) -> PanelStatus: ...


def _polyline_segments(p: np.ndarray) -> np.ndarray:
    """(K, 3) polyline -> (K-1, 2, 3) segments."""
    return np.stack([p[:-1], p[1:]], axis=1)


def _empty_segments() -> np.ndarray:
    return np.zeros((1, 2, 3), dtype=np.float32)


def _one_point() -> np.ndarray:
    return np.zeros((1, 3), dtype=np.float32)


def _mask(gui: Any, text: Any) -> None:
    """Show a text field's characters as discs (viser has no password field): a style rule
    for the input labelled by the field, in an HTML element of the same panel."""
    uuid = getattr(getattr(text, "_impl", None), "uuid", None)
    if uuid and all(c.isalnum() or c == "-" for c in uuid):
        gui.add_html(f'<style>div:has(> div label[for="{uuid}"]) input '
                     "{-webkit-text-security: disc; text-security: disc;}</style>")


@dataclass
class _Gripper:
    frame: "viser.FrameHandle"
    jaw: "viser.LineSegmentsHandle"
    label: "viser.LabelHandle"


@dataclass
class _Scene:
    """The 3D view's nodes, created once in :meth:`Viewer.start`, updated through these."""

    scene: "viser.PointCloudHandle"
    needle_cloud: "viser.PointCloudHandle"
    needle_circle: "viser.LineSegmentsHandle"
    needle_tip: "viser.IcosphereHandle"
    needle_swage: "viser.IcosphereHandle"
    needle_sigma: "viser.IcosphereHandle"
    plan_in: "viser.PointCloudHandle"
    plan_out: "viser.PointCloudHandle"
    plan_next: "viser.IcosphereHandle"
    plan_pins: "viser.LineSegmentsHandle"
    labels: list["viser.LabelHandle"]
    centreline: "viser.LineSegmentsHandle"
    thread: "viser.LineSegmentsHandle"
    stitches: "viser.LineSegmentsHandle"
    grippers: dict[str, _Gripper]
    camera: "viser.CameraFrustumHandle"
    image_panel: "viser.GuiImageHandle"


# The hand-back dropdowns start on a prompt, not on an answer: nothing is handed back until
# the surgeon has chosen what failed and what happens next (and they return to it after).
_CHOOSE_ERROR = "what failed?"
_CHOOSE_NEXT = "then?"


@dataclass
class _PanelHandles:
    """One client's panel: its nodes, created in :meth:`Viewer._on_connect`."""

    status: "viser.GuiMarkdownHandle"
    pause: "viser.GuiButtonHandle"
    token: "viser.GuiTextHandle"
    role: "viser.GuiMarkdownHandle"
    approve: "viser.GuiButtonHandle"
    remeasure: "viser.GuiButtonHandle"
    accept: "viser.GuiButtonHandle"
    resume: "viser.GuiButtonHandle"
    takeover: "viser.GuiButtonHandle"
    abort: "viser.GuiButtonHandle"
    error_type: "viser.GuiDropdownHandle"
    note: "viser.GuiTextHandle"
    choice: "viser.GuiDropdownHandle"
    handback: "viser.GuiButtonHandle"

    def commands(self) -> dict[str, "viser.GuiButtonHandle"]:
        """The command buttons by their machine command name (``Command.name``)."""
        return {m.Approve.name: self.approve, m.Remeasure.name: self.remeasure, m.Accept.name: self.accept,
                m.Resume.name: self.resume, m.TakeOver.name: self.takeover, m.Abort.name: self.abort,
                m.HandBack.name: self.handback}

    def hand_back_chosen(self) -> bool:
        return self.error_type.value in ERROR_TYPES and self.choice.value in m.HANDBACK_CHOICES

    def clear_hand_back(self) -> None:
        """The next hand-back starts blank (the last one's note and choice do not linger)."""
        self.error_type.value, self.note.value, self.choice.value = _CHOOSE_ERROR, "", _CHOOSE_NEXT


@dataclass
class _ClientPanel:
    presence: Any
    authorized: bool = False
    last_pause: float = -1e9  # time.monotonic() of this client's last pause press
    handles: _PanelHandles | None = None


def _set(handle: Any, **props: Any) -> None:
    """Assign only the properties that change (each assignment is a message to the client)."""
    for k, v in props.items():
        if getattr(handle, k, None) != v:
            setattr(handle, k, v)


def _why_not(cmd: str, status: PanelStatus, authorized: bool, shown: tuple[str, int], chosen: bool) -> str:
    """Why this client cannot use ``cmd`` now ("" when it can): it disables the button, as hint."""
    if not authorized:
        return "observer: type the operator token first (anyone may pause)"
    if cmd not in status.allowed:
        return "not possible now"
    if cmd == m.Approve.name and not shown[0]:
        return "no plan shown in the 3D view yet"
    if cmd == m.HandBack.name and not chosen:
        return "choose what failed and what happens next"
    return ""


class Viewer:
    """The viser server: 3D scene for everyone, a control panel per client."""

    def __init__(self, hooks: ViewerHooks, host: str = "127.0.0.1", port: int = 8080) -> None:
        self.hooks, self.host, self.port = hooks, host, port
        self._server: Any = None
        self._h: _Scene | None = None  # the scene's nodes, created once in start()
        self._panels: dict[int, _ClientPanel] = {}
        self._lock = threading.Lock()
        self._scene_version = -1
        self._image_version = -1
        self.shown_suture: tuple[str, int] = ("", 0)  # (suture hash, suture) in view: what Approve approves

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        import contextlib
        import io

        import viser
        from viser import _messages

        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; ours says more
            self._server = viser.ViserServer(host=self.host, port=self.port, label="stitch", verbose=False)
        self.port = self._server.get_port()
        # Any client could ask viser to open a public share tunnel: refuse that outright.
        with contextlib.suppress(AssertionError, AttributeError):
            self._server._websock_server.unregister_handler(_messages.ShareUrlRequest)
        sc = self._server.scene
        sc.set_up_direction("+z")
        cam = self._server.initial_camera  # the wound is ~7 cm long: look at it from the camera side
        cam.position, cam.look_at = (0.0, -0.10, 0.085), (0.0, 0.0, 0.005)
        cam.near, cam.far = 0.005, 5.0
        self._h = _Scene(
            scene=sc.add_point_cloud("/scene/cloud", _one_point(), _SCENE_DEFAULT, point_size=0.0005, visible=False),
            needle_cloud=sc.add_point_cloud("/needle/simulated", _one_point(), _NEEDLE, point_size=0.0005,
                                            precision="float32", visible=False),
            needle_circle=sc.add_line_segments("/needle/ekf_circle", _empty_segments(), _EKF, thickness=0.0004,
                                               visible=False),
            needle_tip=sc.add_icosphere("/needle/tip", radius=0.0009, color=_TIP, visible=False),
            needle_swage=sc.add_icosphere("/needle/swage", radius=0.0009, color=_SWAGE, visible=False),
            needle_sigma=sc.add_icosphere("/needle/uncertainty", radius=1.0, color=_EKF, opacity=0.25, visible=False),
            plan_in=sc.add_point_cloud("/plan/insertion", _one_point(), _PLAN_IN, point_size=0.0016,
                                       precision="float32", point_shape="circle", visible=False),
            plan_out=sc.add_point_cloud("/plan/extraction", _one_point(), _PLAN_OUT, point_size=0.0016,
                                        precision="float32", point_shape="circle", visible=False),
            plan_next=sc.add_icosphere("/plan/next", radius=0.0015, color=_PLAN_NEXT, opacity=0.7, visible=False),
            plan_pins=sc.add_line_segments("/plan/pins", _empty_segments(), _PLAN_IN, thickness=0.0003,
                                           visible=False),
            labels=[sc.add_label(f"/plan/label/{i + 1}", f"{i + 1}", visible=False, font_screen_scale=0.8)
                    for i in range(MAX_SUTURE_LABELS)],
            centreline=sc.add_line_segments("/wound/centreline", _empty_segments(), _CENTRE, thickness=0.0005,
                                            visible=False),
            thread=sc.add_line_segments("/thread", _empty_segments(), _THREAD, thickness=0.0005, visible=False),
            stitches=sc.add_line_segments("/stitches", _empty_segments(), _STITCH, thickness=0.0006, visible=False),
            grippers={name: _Gripper(
                frame=sc.add_frame(f"/grippers/{name}", axes_length=0.006, axes_radius=0.0004, visible=False),
                jaw=sc.add_line_segments(f"/grippers/{name}/jaw", _empty_segments(), colour, thickness=0.0012),
                label=sc.add_label(f"/grippers/{name}/label", name, position=(0.0, 0.0, -0.012)),
            ) for name, colour in _GRIPPER.items()},
            camera=sc.add_camera_frustum("/camera/left", fov=0.6, aspect=4 / 3, scale=0.03, thickness=0.0006,
                                         visible=False),
            # Shared and read-only: the left camera image, also drawn in its frustum.
            image_panel=self._server.gui.add_image(np.zeros((60, 80, 3), np.uint8), label="Left camera",
                                                   format="jpeg", order=1000.0, visible=False),
        )
        self._server.on_client_connect(self._on_connect)
        self._server.on_client_disconnect(self._on_disconnect)

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # -- panel, per client -----------------------------------------------------------------

    def _on_connect(self, client: Any) -> None:
        panel = _ClientPanel(presence=self.hooks.open_presence())
        g = client.gui
        status = g.add_markdown(self.hooks.panel_status().text)
        pause_button = g.add_button("PAUSE (robot holds)", color="red", icon=None,
                                    hint="anyone may pause; holds on press")
        g.add_markdown("_Pause from the dashboard is acknowledged over REST; use it when in doubt._")
        with g.add_folder("Operator"):
            token = g.add_text("Operator token", "", hint="shown by `stitch demo`")
            _mask(g, token)
            role = g.add_markdown("Role: **observer** (pause only)")
            approve = g.add_button("Approve plan", color="green")
            remeasure = g.add_button("Re-measure", hint="a doubtful needle estimate: estimate again")
            accept = g.add_button("Accept estimate", hint="a doubtful needle estimate: go ahead with it")
            resume = g.add_button("Resume")
            takeover = g.add_button("Take over", color="orange")
            abort = g.add_button("Abort trial", color="red")
        with g.add_folder("Hand back"):
            error_type = g.add_dropdown("Error type", (_CHOOSE_ERROR, *ERROR_TYPES), initial_value=_CHOOSE_ERROR)
            note = g.add_text("Note", "")
            choice = g.add_dropdown("Then", (_CHOOSE_NEXT, *m.HANDBACK_CHOICES), initial_value=_CHOOSE_NEXT)
            handback = g.add_button("Hand back")
        h = _PanelHandles(status=status, pause=pause_button, token=token, role=role, approve=approve,
                          remeasure=remeasure, accept=accept, resume=resume, takeover=takeover, abort=abort,
                          error_type=error_type, note=note, choice=choice, handback=handback)
        panel.handles = h
        with self._lock:
            self._panels[client.client_id] = panel
        self._show(panel, self.hooks.panel_status())

        @h.token.on_update
        def _(_event: Any) -> None:
            ok = self.hooks.check_token(str(h.token.value))
            panel.authorized = ok
            if ok and not panel.presence.authenticated:
                panel.presence.authenticate()
            elif not ok and panel.presence.authenticated:
                panel.presence.revoke()  # presence follows the role
            h.role.content = "Role: **operator**" if ok else "Role: **observer** (pause only; wrong token)"
            self._show(panel, self.hooks.panel_status())

        def pause(_event: Any) -> None:
            # The press (pointer down) holds at once; the click that follows on release, or the
            # hold message's repeats while the button stays down, are the same request: one
            # hold per press. (A second request on an already paused run used to linger and
            # pause again right after the next Resume.)
            now = time.monotonic()
            with self._lock:
                repeat = now - panel.last_pause < PAUSE_COALESCE_S
                panel.last_pause = now
            try:  # never drops a press once the run moves again, nor when in doubt
                skip = repeat and self.hooks.held()
            except Exception:  # noqa: BLE001 - a pause must not fail on a status read
                skip = False
            if skip:
                return
            self.hooks.pause_now(f"viser:{client.client_id}", panel.authorized)
            client.add_notification("Paused", "Robot holding (acknowledged).", color="red", auto_close_seconds=5.0)

        h.pause.on_hold(pause, callback_hz=2.0)
        h.pause.on_click(pause)

        def control(build: Callable[[str], m.Command | None], title: str) -> Callable[[Any], None]:
            def on_click(_event: Any) -> None:
                if not panel.authorized:  # re-checked here: disabled buttons still fire
                    client.add_notification("Not allowed", "Type the operator token first.", color="yellow")
                    return
                cmd = build(f"viser:{client.client_id}")
                if cmd is None:
                    client.add_notification(f"{title}: choose first", "Choose what failed and what happens next.",
                                            color="yellow")
                    return
                fut = self.hooks.submit(cmd)

                def done(f: concurrent.futures.Future) -> None:
                    exc = f.exception()
                    if exc is None:
                        if isinstance(cmd, m.HandBack):
                            h.clear_hand_back()
                        client.add_notification(title, "Done.", color="green", auto_close_seconds=3.0)
                    else:
                        client.add_notification(f"{title} refused", str(exc), color="yellow")

                fut.add_done_callback(done)

            return on_click

        def hand_back(who: str) -> m.HandBack | None:
            if not h.hand_back_chosen():
                return None
            return m.HandBack(who, str(h.error_type.value), str(h.note.value)[:500], str(h.choice.value))

        h.approve.on_click(control(lambda who: self.hooks.approval(who, *self.shown_suture), "Approve"))
        h.remeasure.on_click(control(m.Remeasure, "Re-measure"))
        h.accept.on_click(control(m.Accept, "Accept estimate"))
        h.resume.on_click(control(m.Resume, "Resume"))
        h.takeover.on_click(control(m.TakeOver, "Take over"))
        h.abort.on_click(control(m.Abort, "Abort"))
        h.handback.on_click(control(hand_back, "Hand back"))

    def _show(self, panel: _ClientPanel, status: PanelStatus) -> None:
        """One panel as the status says: its text, the Approve label naming the suture the 3D
        view shows, each command button enabled only when the run accepts it from this client."""
        h = panel.handles
        if h is None:
            return
        _set(h.status, content=status.text)
        shown = self.shown_suture
        _set(h.approve, label=f"Approve suture {shown[1]} of {status.n_sutures}" if shown[1] else "Approve plan")
        chosen = h.hand_back_chosen()
        for name, button in h.commands().items():
            why = _why_not(name, status, panel.authorized, shown, chosen)
            _set(button, disabled=bool(why), hint=why or None)

    def _on_disconnect(self, client: Any) -> None:
        with self._lock:
            panel = self._panels.pop(client.client_id, None)
        if panel is not None:
            panel.presence.close()

    # -- scene updates ---------------------------------------------------------------------

    def update(self, frame: ViewFrame) -> None:
        """Push one frame; cheap nodes every call, big arrays only when their version moved."""
        if self._server is None or self._h is None:
            return
        h = self._h
        with self._server.atomic():
            if frame.scene_points is not None and frame.scene_version != self._scene_version:
                self._scene_version = frame.scene_version
                h.scene.points = np.asarray(frame.scene_points, dtype=np.float32)
                h.scene.colors = (
                    frame.scene_colors if frame.scene_colors is not None else np.array(_SCENE_DEFAULT, np.uint8)
                )
                h.scene.visible = True
            if frame.image is not None and frame.image_version != self._image_version and frame.T_world_left is not None:
                self._image_version = frame.image_version
                cam = h.camera
                cam.image = frame.image
                cam.fov, cam.aspect = frame.fov_y_rad, frame.aspect
                cam.wxyz = R_to_wxyz(frame.T_world_left[:3, :3])
                cam.position = frame.T_world_left[:3, 3]
                cam.visible = True
                h.image_panel.image = frame.image
                h.image_panel.visible = True
            self._update_needle(frame)
            self._update_plan(frame)
            if frame.centreline is not None:
                h.centreline.points = _polyline_segments(np.asarray(frame.centreline, np.float32))
                h.centreline.visible = True
            if frame.thread is not None and len(frame.thread) >= 2:
                h.thread.points = _polyline_segments(np.asarray(frame.thread, np.float32))
                h.thread.visible = True
            else:
                h.thread.visible = False
            segs = [_polyline_segments(np.asarray(p, np.float32)) for p in frame.stitches if len(p) >= 2]
            if segs:
                h.stitches.points = np.concatenate(segs)
            h.stitches.visible = bool(segs)
            for name, T, jaw in frame.grippers:
                if name not in _GRIPPER:
                    continue
                h.grippers[name].frame.wxyz = R_to_wxyz(T[:3, :3])
                h.grippers[name].frame.position = T[:3, 3]
                h.grippers[name].frame.visible = True
                # two jaw fingers from the pivot (-z) to the tips, opened about the tool y axis
                L, s = 0.009, np.sin(jaw / 2.0) * 0.009
                jaws = np.array([[[0, 0, -L], [s, 0, 0.0012]], [[0, 0, -L], [-s, 0, 0.0012]], [[0, 0, -L], [0, 0, -L - 0.006]]], np.float32)
                h.grippers[name].jaw.points = jaws

    def _update_needle(self, frame: ViewFrame) -> None:
        h = self._h
        if frame.needle_points is not None and len(frame.needle_points):
            h.needle_cloud.points = np.asarray(frame.needle_points, np.float32)
            h.needle_cloud.visible = True
        n = frame.needle
        for node in (h.needle_circle, h.needle_tip, h.needle_swage, h.needle_sigma):
            node.visible = n is not None
        if n is None:
            return
        h.needle_circle.points = _polyline_segments(circle_points(n.center, n.normal, n.radius_m).astype(np.float32))
        h.needle_tip.position = n.tip
        h.needle_swage.position = n.swage
        h.needle_sigma.position = n.center
        h.needle_sigma.scale = max(3.0 * n.sigma_center_m, 1e-4)

    def _update_plan(self, frame: ViewFrame) -> None:
        h = self._h
        self.shown_suture = (frame.suture_hash, frame.next_index + 1) if frame.insertion is not None else ("", 0)
        if frame.insertion is None or frame.extraction is None:
            for node in (h.plan_in, h.plan_out, h.plan_next, h.plan_pins):
                node.visible = False
            for lab in h.labels:
                lab.visible = False
            return
        ins = np.asarray(frame.insertion, np.float32)
        h.plan_in.points, h.plan_in.visible = ins, True
        h.plan_out.points, h.plan_out.visible = np.asarray(frame.extraction, np.float32), True
        # The bites sit on the walls below the top: each gets a pin up above it, labelled at its head.
        pins = None if frame.pins is None else np.asarray(frame.pins, np.float32)
        h.plan_pins.visible = pins is not None
        if pins is not None:
            h.plan_pins.points = pins
            h.plan_pins.colors = np.array([_PLAN_IN] * len(ins) + [_PLAN_OUT] * (len(pins) - len(ins)),
                                          np.uint8)[:, None, :].repeat(2, axis=1)
        heads = ins if pins is None else pins[: len(ins), 1]
        for i, lab in enumerate(h.labels):
            lab.visible = i < len(ins)
            if i < len(ins):
                lab.position = heads[i] + np.array([-0.002, 0.0, 0.002], np.float32)
        nxt = frame.next_index
        h.plan_next.visible = 0 <= nxt < len(ins)
        if 0 <= nxt < len(ins):
            h.plan_next.position = ins[nxt]

    def refresh_panels(self) -> None:
        """Bring every client's panel up to date (a few Hz is plenty)."""
        status = self.hooks.panel_status()
        with self._lock:
            panels = list(self._panels.values())
        for p in panels:
            self._show(p, status)
