"""The viser app: one shared 3D scene driven by the server's state, one GUI per browser tab.

Scene (shared by every browser, since the session is): the G1 twin (opaque, orange) and the
reference as a translucent ghost G1 (the reference joints at the twin's base pose, shifted by
``ghost_offset``: the state carries no reference root), each link placed where the server's
``LinkPoses`` put it (the server's forward kinematics: the viewer has none), foot contact
discs (green in contact), the base velocity arrow, a floor grid, and a "waiting for server"
label while no state arrives.

GUI (per browser tab, built in ``on_client_connect``): the HUD, the source and policy
dropdowns, pause / resume / reset, and a camera reset. A live session also gets start / stop
recording (a clip of the session, written by the server); a replay (``exbody replay
--publish``) gets a tick slider, seek-to-tick, play / pause and speed instead. Every control
is a ``Control`` message to the server, sent with this tab's own sender id; what the GUI
shows always comes back from the server's state, so all tabs agree.

The draw loop runs at ``rate_hz`` and draws only the newest state (older ones were already
replaced in the bus slot): a slow browser or a burst never builds a queue.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass

import numpy as np

from . import hud
from .bus import Snapshot, ViewerBus
from .model import RobotModel
from .msgs import M

log = logging.getLogger("exbody_viser.app")

TWIN_RGB = (235, 125, 40)  # the rerun viewer's twin colour (server/exbody/src/viewer.rs)
GHOST_RGB = (40, 150, 255)
GHOST_OPACITY = 0.35
CONTACT_ON_RGB = (40, 200, 70)
CONTACT_OFF_RGB = (90, 90, 90)
VELOCITY_RGB = (240, 200, 0)
VELOCITY_MIN_MPS = 0.02  # slower than this: no arrow
FOOT_MARKERS = {"left_foot": ("LL_FOOT", (0.0, 0.0, 0.0)), "right_foot": ("LR_FOOT", (0.0, 0.0, 0.0))}
HUD_PERIOD_S = 0.2
# A requested source/policy is shown as chosen for this long while the server applies it;
# then the dropdown shows the server's choice again, whatever it is.
PENDING_S = 2.0
NO_OPTION = "(no server)"
AUTO_POLICY = "auto"
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "8x", "16x")
# Slider drags are sent as seeks at most this often (the newest position wins).
SEEK_PERIOD_S = 0.3


@dataclass
class RobotNodes:
    root: object  # the robot's group node (shown or hidden as a whole)
    links: dict  # URDF link name -> its frame handle (a flat child of the root, posed in the world)


def _build_robot(scene, prefix: str, model: RobotModel, cell_m: float, rgb, opacity: float | None,
                 shadows: bool) -> RobotNodes:
    root = scene.add_frame(f"/{prefix}", show_axes=False)
    links: dict[str, object] = {}
    for link, (vertices, faces) in zip(model.links, model.meshes(cell_m)):
        path = f"/{prefix}/{link.name}"
        links[link.name] = scene.add_frame(path, show_axes=False)
        if len(faces):
            scene.add_mesh_simple(f"{path}/mesh", vertices, faces, color=rgb, opacity=opacity,
                                  cast_shadow=shadows, receive_shadow=shadows)
    return RobotNodes(root=root, links=links)


def _place(nodes: RobotNodes, links, poses: list[float], offset: np.ndarray) -> None:
    """Puts each link of ``nodes`` named in ``links`` (LinkPoses order) at its pose in
    ``poses`` (7 per link), shifted by ``offset``."""
    for i, name in enumerate(links):
        h = nodes.links.get(name)
        if h is None:
            continue  # a link this viewer's URDF does not draw
        p = poses[7 * i: 7 * i + 7]
        h.position = np.asarray(p[:3], dtype=np.float64) + offset
        h.wxyz = np.asarray(p[3:], dtype=np.float64)


class ClientPanel:
    """The GUI of one browser tab."""

    def __init__(self, app: "ViewerApp", client) -> None:
        self.app = app
        self.client = client
        self.sender = f"viser-{app.instance}-c{client.client_id}"
        self._lock = threading.Lock()
        self._pending_source: tuple[str, float] | None = None
        self._pending_policy: tuple[str, float] | None = None
        self._pending_speed: tuple[str, float] | None = None
        # Slider: the position asked for, when it was asked, whether it was sent.
        self._slider_target: tuple[int, float, bool] | None = None
        self._last_seek_sent = 0.0
        self._replay_mode: bool | None = None
        self._last_html = ""
        gui = client.gui
        gui.set_panel_label("exbody")
        with gui.add_folder("Session"):
            self.hud = gui.add_html(hud.to_html(hud.rows(app.bus.snapshot(), self.sender)))
        with gui.add_folder("Control"):
            self.source = gui.add_dropdown("Source", (NO_OPTION,), disabled=True,
                                           hint="Motion source the server tracks (select_source)")
            self.policy = gui.add_dropdown("Policy", (NO_OPTION,), disabled=True,
                                           hint="Controller override; auto = the server's default (select_policy)")
            self.pause = gui.add_button("Pause", disabled=True, hint="Hold the twin (pause)")
            self.resume = gui.add_button("Resume", disabled=True, hint="Step the twin again (resume)")
            self.reset = gui.add_button("Reset", disabled=True, hint="Twin back to its default pose (reset)")
            self.estop = gui.add_button("E-stop", disabled=True, color="red",
                                        hint="The twin stands whatever the sources send, until Release (estop)")
            self.release = gui.add_button("Release", disabled=True, hint="End the e-stop: tracking resumes (release)")
        self.rec_folder = gui.add_folder("Recording")
        with self.rec_folder:
            self.rec_start = gui.add_button("Start recording", disabled=True,
                                            hint="Start a clip of the session (start_recording); every viewer sees it")
            self.rec_stop = gui.add_button("Stop recording", disabled=True,
                                           hint="End the clip: the server writes <session>-clipN.exrec (stop_recording)")
        self.replay_folder = gui.add_folder("Replay", visible=False)
        with self.replay_folder:
            self.slider = gui.add_slider("Tick", min=0, max=1, step=1, initial_value=0, disabled=True,
                                         hint="The replay's tick: drag to seek (seek)")
            self.seek_to = gui.add_number("Seek to tick", 0, min=0, step=1, hint="A tick to show: typing seeks there (seek)")
            self.seek_button = gui.add_button("Seek", disabled=True, hint="Show the state at the typed tick again (seek)")
            self.play = gui.add_button("Play", disabled=True, hint="Play the replay (resume)")
            self.pause_replay = gui.add_button("Pause replay", disabled=True, hint="Hold the replay (pause)")
            self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x", disabled=True,
                                          hint="Times real time (set_speed)")
        with gui.add_folder("View"):
            self.legend = gui.add_markdown(
                "Orange: twin. Blue ghost: reference. Discs: foot contact. Arrow: base velocity.")
            self.reset_camera = gui.add_button("Reset camera")

        self.source.on_update(self._on_source)
        self.policy.on_update(self._on_policy)
        self.pause.on_click(lambda e: self._send(e, M.ControlCommand.pause()))
        self.resume.on_click(lambda e: self._send(e, M.ControlCommand.resume()))
        self.reset.on_click(lambda e: self._send(e, M.ControlCommand.reset()))
        self.estop.on_click(lambda e: self._send(e, M.ControlCommand.estop()))
        self.release.on_click(lambda e: self._send(e, M.ControlCommand.release()))
        self.rec_start.on_click(lambda e: self._send(e, M.ControlCommand.start_recording()))
        self.rec_stop.on_click(lambda e: self._send(e, M.ControlCommand.stop_recording()))
        self.play.on_click(lambda e: self._send(e, M.ControlCommand.resume()))
        self.pause_replay.on_click(lambda e: self._send(e, M.ControlCommand.pause()))
        self.seek_button.on_click(self._on_seek_button)
        self.seek_to.on_update(self._on_seek_typed)
        self.slider.on_update(self._on_slider)
        self.speed.on_update(self._on_speed)
        self.reset_camera.on_click(lambda _e: self.app.place_camera(self.client))

    # -- user actions (viser's thread pool) -------------------------------------------------

    def _send(self, event, command) -> None:
        if event.client is None:  # a value set from here, not a user action
            return
        try:
            self.app.bus.send_control(self.sender, command)
        except Exception as e:  # noqa: BLE001 - e.g. the zenoh session is closing
            log.warning("control %s from %s not sent: %s", command.op, self.sender, e)

    def _on_source(self, event) -> None:
        name = self.source.value
        if event.client is None or name == NO_OPTION:
            return
        with self._lock:
            self._pending_source = (name, time.monotonic())
        self._send(event, M.ControlCommand.select_source(name))

    def _on_policy(self, event) -> None:
        name = self.policy.value
        if event.client is None or name == NO_OPTION:
            return
        with self._lock:
            self._pending_policy = (name, time.monotonic())
        self._send(event, M.ControlCommand.select_policy("" if name == AUTO_POLICY else name))

    def _typed_tick(self) -> int | None:
        try:
            return max(0, int(round(float(self.seek_to.value))))
        except (TypeError, ValueError):
            return None

    def _on_seek_button(self, event) -> None:
        tick = self._typed_tick()
        if tick is None:
            return
        with self._lock:
            self._slider_target = (tick, time.monotonic(), True)
        self._send(event, M.ControlCommand.seek(tick))

    def _on_seek_typed(self, event) -> None:
        # A typed tick is sought like a slider drag (newest wins, at most every SEEK_PERIOD_S).
        # The browser sends the box's value throttled, so a Seek click can overtake the last
        # keystrokes; the typed value still arrives here and wins.
        tick = self._typed_tick()
        if event.client is None or tick is None:
            return
        with self._lock:
            self._slider_target = (tick, time.monotonic(), False)

    def _on_slider(self, event) -> None:
        if event.client is None:
            return
        with self._lock:
            # Sent from refresh(), at most every SEEK_PERIOD_S: a drag is many updates.
            self._slider_target = (int(self.slider.value), time.monotonic(), False)

    def _on_speed(self, event) -> None:
        value = self.speed.value
        if event.client is None or value not in SPEEDS:
            return
        with self._lock:
            self._pending_speed = (value, time.monotonic())
        self._send(event, M.ControlCommand.set_speed(float(value[:-1])))

    def _refresh_replay(self, snap: Snapshot, live: bool, now: float) -> None:
        info, st = snap.info, snap.state
        r = info.replay
        tick = st.tick if st is not None else r.tick
        lo, hi = int(r.first_tick), max(int(r.total_ticks) - 1, int(r.first_tick) + 1)
        if (self.slider.min, self.slider.max) != (lo, hi):
            self.slider.min, self.slider.max = lo, hi
        target = self._slider_target
        if target is not None and not target[2] and now - self._last_seek_sent >= SEEK_PERIOD_S:
            self._last_seek_sent = now
            self._slider_target = target = (target[0], now, True)
            try:
                self.app.bus.send_control(self.sender, M.ControlCommand.seek(target[0]))
            except Exception as e:  # noqa: BLE001
                log.warning("seek from %s not sent: %s", self.sender, e)
        if target is not None and target[2] and (tick == target[0] or now - target[1] > PENDING_S):
            self._slider_target = target = None
        if target is None and self.slider.value != min(max(tick, lo), hi):
            self.slider.value = min(max(tick, lo), hi)
        self.slider.disabled = not live
        self.seek_button.disabled = not live
        self.play.disabled = not live or not r.paused
        self.pause_replay.disabled = not live or r.paused
        speed = f"{r.speed:g}x"
        ps = self._pending_speed
        if ps and (ps[0] == speed or now - ps[1] > PENDING_S):
            self._pending_speed = ps = None
        if ps is None and speed in SPEEDS and self.speed.value != speed:
            self.speed.value = speed
        self.speed.disabled = not live

    # -- refresh from the server's state (the app's loop) ----------------------------------

    def refresh(self, snap: Snapshot) -> None:
        text = hud.to_html(hud.rows(snap, self.sender))
        if text != self._last_html:
            self.hud.content = text
            self._last_html = text
        st, info = snap.state, snap.info
        live = snap.connected
        now = time.monotonic()
        with self._lock:
            if st is None:
                self._set_options(self.source, (NO_OPTION,), NO_OPTION)
                self._set_options(self.policy, (NO_OPTION,), NO_OPTION)
            else:
                sources = list(info.sources) if info else []
                if st.source not in sources:
                    sources.append(st.source)
                controllers = list(info.controllers) if info else []
                if st.controller not in controllers:
                    controllers.append(st.controller)
                ps = self._pending_source
                if ps and (st.source == ps[0] or now - ps[1] > PENDING_S):
                    self._pending_source = ps = None
                if ps is None:
                    self._set_options(self.source, tuple(sources), st.source)
                pp = self._pending_policy
                default = (info.controllers[0] if info and info.controllers else st.controller)
                if pp and ((pp[0] == AUTO_POLICY and st.controller == default) or st.controller == pp[0]
                           or now - pp[1] > PENDING_S):
                    self._pending_policy = pp = None
                if pp is None:
                    self._set_options(self.policy, (AUTO_POLICY, *controllers), st.controller)
            replay = hud.is_replay(snap)
            if replay != self._replay_mode:
                self._replay_mode = replay
                self.rec_folder.visible = not replay
                self.replay_folder.visible = replay
            # A replay plays recorded inputs: the session controls do not apply to it.
            session_live = live and not replay
            self.source.disabled = not session_live
            self.policy.disabled = not session_live
            self.pause.disabled = not session_live or bool(st and st.paused)
            self.resume.disabled = not session_live or not bool(st and st.paused)
            self.reset.disabled = not session_live
            stopped = bool(st and (st.reference_mode or "").startswith("e-stop"))
            self.estop.disabled = not session_live or stopped
            self.release.disabled = not session_live or not stopped
            recording = bool(info and info.clip_from_tick is not None)
            self.rec_start.disabled = not session_live or info is None or recording
            self.rec_stop.disabled = not session_live or not recording
            if replay:
                self._refresh_replay(snap, live, now)

    @staticmethod
    def _set_options(dropdown, options: tuple[str, ...], value: str) -> None:
        if tuple(dropdown.options) != options:
            dropdown.options = options
        if dropdown.value != value:
            dropdown.value = value


class ViewerApp:
    def __init__(
        self,
        bus: ViewerBus,
        model: RobotModel,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 25.0,
        ghost_offset: tuple[float, float, float] = (0.0, 0.9, 0.0),
        twin_cell_m: float = 0.004,
        ghost_cell_m: float = 0.008,
        shadows: bool = False,
    ) -> None:
        import viser

        self.bus = bus
        self.model = model
        self.rate_hz = rate_hz
        self.ghost_offset = np.asarray(ghost_offset, dtype=np.float64)
        self.twin_cell_m, self.ghost_cell_m, self.shadows = twin_cell_m, ghost_cell_m, shadows
        self.instance = f"{os.getpid():x}{secrets.token_hex(2)}"
        self.server = viser.ViserServer(host=host, port=port, label="exbody", verbose=False)
        self.port = self.server.get_port()
        self._panels: dict[int, ClientPanel] = {}
        self._panels_lock = threading.Lock()
        self._stop = threading.Event()
        self._drawn_seq = -1
        self._contact = [None, None]
        self._status_text: str | None = "waiting for server"
        self._robots_visible = True
        self._velocity_visible = False
        self.frames_drawn = 0
        self._build_scene()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._loop, name="exbody-viser-draw", daemon=True)

    # -- scene ------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.configure_default_lights(enabled=True, cast_shadow=self.shadows)
        scene.add_grid("/floor", width=8.0, height=8.0, cell_size=0.25, section_size=1.0,
                       plane="xy", shadow_opacity=0.2)
        self.twin = _build_robot(scene, "twin", self.model, self.twin_cell_m, TWIN_RGB, None, self.shadows)
        self.ghost = _build_robot(scene, "ghost", self.model, self.ghost_cell_m, GHOST_RGB, GHOST_OPACITY, False)
        self.contacts = []
        for name in FOOT_MARKERS:
            link = next(x for x in self.model.links if name in x.markers)
            point = link.markers[name]
            self.contacts.append(scene.add_cylinder(
                f"/twin/{link.name}/{name}_contact", radius=0.06, height=0.004,
                color=CONTACT_OFF_RGB, position=point + np.array([0.0, 0.0, 0.002]), scale=(1.8, 1.0, 1.0),
                cast_shadow=False, receive_shadow=False))
        self.velocity = scene.add_arrows("/base_velocity", np.zeros((1, 2, 3)), VELOCITY_RGB,
                                         shaft_radius=0.012, head_radius=0.03, head_length=0.06, visible=False)
        self.status = scene.add_label("/status", "waiting for server", position=(0.0, 0.0, 1.6))
        self._set_robots_visible(False)
        cam = self.server.initial_camera
        cam.position, cam.look_at = self._camera_pose()

    def _camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        centre = np.array([0.0, 0.0, 0.65]) + 0.5 * np.array([self.ghost_offset[0], self.ghost_offset[1], 0.0])
        centre[1] += 0.2  # the GUI panel covers the right of the view
        return centre + np.array([2.1, 0.8, 0.45]), centre

    def place_camera(self, client) -> None:
        position, look_at = self._camera_pose()
        with client.atomic():
            client.camera.position = position
            client.camera.look_at = look_at

    def _set_robots_visible(self, visible: bool) -> None:
        self._robots_visible = visible
        self.twin.root.visible = visible
        self.ghost.root.visible = visible

    def _set_status(self, text: str | None) -> None:
        if text == self._status_text:
            return
        self._status_text = text
        if text is not None:
            self.status.text = text
        self.status.visible = text is not None

    def draw(self, snap: Snapshot) -> None:
        """Puts the newest state into the scene; only what changed is sent."""
        st = snap.state
        with self.server.atomic():
            if st is None:
                self._set_status("waiting for server")
                if self._robots_visible:
                    self._set_robots_visible(False)
                return
            links = snap.links
            if links is None:
                # A server too old to publish link poses (or its first one not here yet).
                self._set_status("waiting for the server's link poses")
                return
            self._set_status(None if snap.connected else "server lost: waiting for server")
            drawn = (snap.state_seq, links.tick)
            if drawn == self._drawn_seq:
                return
            self._drawn_seq = drawn
            if not self._robots_visible:
                self._set_robots_visible(True)
            base = np.asarray(st.base_pos_m, dtype=np.float64)
            _place(self.twin, links.links, links.twin, np.zeros(3))
            _place(self.ghost, links.links, links.reference, self.ghost_offset)
            for i, handle in enumerate(self.contacts):
                on = bool(st.foot_contact[i])
                if self._contact[i] != on:
                    handle.color = CONTACT_ON_RGB if on else CONTACT_OFF_RGB
                    self._contact[i] = on
            v = np.asarray(st.base_lin_vel_mps, dtype=np.float64)
            moving = float(np.linalg.norm(v)) > VELOCITY_MIN_MPS
            if moving:
                self.velocity.points = np.array([[base, base + v]], dtype=np.float32)
            if moving != self._velocity_visible:
                self.velocity.visible = moving
                self._velocity_visible = moving
        self.frames_drawn += 1

    # -- clients ----------------------------------------------------------------------------

    def _on_connect(self, client) -> None:
        panel = ClientPanel(self, client)
        with self._panels_lock:
            self._panels[client.client_id] = panel
        log.info("browser client %d connected (sender %s)", client.client_id, panel.sender)

    def _on_disconnect(self, client) -> None:
        with self._panels_lock:
            self._panels.pop(client.client_id, None)
        log.info("browser client %d disconnected", client.client_id)

    def panels(self) -> list[ClientPanel]:
        with self._panels_lock:
            return list(self._panels.values())

    # -- loop -------------------------------------------------------------------------------

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_draw = time.monotonic()
        next_hud = next_draw
        while not self._stop.is_set():
            now = time.monotonic()
            snap = self.bus.snapshot()
            try:
                self.draw(snap)
                if now >= next_hud:
                    next_hud = now + HUD_PERIOD_S
                    for panel in self.panels():
                        try:
                            panel.refresh(snap)
                        except Exception as e:  # noqa: BLE001 - a tab closing under us
                            log.debug("refresh of %s failed: %s", panel.sender, e)
            except Exception:  # noqa: BLE001 - keep drawing whatever one frame did
                log.exception("draw failed")
            next_draw += period
            delay = next_draw - time.monotonic()
            if delay < 0:  # late (a slow frame): skip ahead instead of catching up
                next_draw = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()
