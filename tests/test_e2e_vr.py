"""End to end: VR teleoperation. The WebXR page (``web/webxr/``) in headless Chromium with an
emulated Meta Quest 3, streaming through ``motion_sources/vr/vr_source.py`` onto zenoh, and then
into the real server binary.

The headset is ``iwer`` 2.5.0 (Meta's WebXR emulation runtime, MIT; fetched by
``web/webxr/setup_iwer.sh`` into a cache outside the clone, never committed). The test injects
it with Chrome DevTools' ``Page.addScriptToEvaluateOnNewDocument`` before any of the page's
scripts run, makes an ``XRDevice`` of its ``metaQuest3`` config, installs the runtime over
Chromium's own ``navigator.xr`` and exposes the device as ``window.__exbodyTestXrDevice``, which
the test moves with ``driver.execute_script``; the product page knows nothing of it. iwer steps
its session on the window's animation frames; headless Chromium gives those at 60 Hz at best
(57 frames/s measured here), so the emulation drives them from a 90 Hz timer instead, a Quest's
display rate. iwer sizes the XR layer's canvas to the window, and SwiftShader clears it on the
CPU every frame: the browser window is 320x240 while a session runs (at 800x600, with a build
running on the same two cores, ~40 frames/s came through; at 320x240, 84-90).

1. Page -> bridge -> zenoh (no server; the test's zenoh peer listens, the bridge connects to
   it): every VrPoseFrame the page sends published (the rate printed: 75-90 Hz here), carrying
   the head and grip poses the test set (the grip from
   iwer's controller pose and its grip offset; quaternions w, x, y, z) and the sticks;
   SourceHealth ``running``. Bad WebSocket messages are drops and the bridge goes on; a second
   sender is ignored; the page reconnects after the bridge is killed and restarted; an XR
   session that ends gives ``session_ended``, and a new one runs again.
2. With the real server (TWIST2 tracker, wrists PD; skipped without the policy file): the VR
   source is listed and selected; the right controller moved 30 cm forward and 30 cm up moves
   the twin's right hand (forward kinematics of its TwinState, the viser app's model of the
   G1 URDF) >= 15 cm along that direction in the robot's heading frame within 2 s; a left stick
   pushed forward walks it >= 0.3 m; it follows again after the bridge is restarted and after
   the server is restarted; an XR session ended abruptly leaves it standing, not fallen.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import ARTIFACTS, REPO, M, Proc, Server, exbody_bin, free_port, wait_until  # noqa: E402

VR_SOURCE = REPO / "motion_sources" / "vr" / "vr_source.py"
SETUP_IWER = REPO / "web" / "webxr" / "setup_iwer.sh"
TWIST2 = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
TWIST2_ARGS = ["--policy", "policies/twist2_g1_29dof_tracker.toml", "--controller", "twist2_g1_29dof_tracker",
               "--wrists", "pd"]
SOURCE = "quest"
DEVICE = "window.__exbodyTestXrDevice"

# The emulated headset (test-only; runs before the page's scripts on every document).
EMULATION_JS = """
(function () {
  // iwer steps its XR frames on window.requestAnimationFrame: give it a 90 Hz display.
  const PERIOD_MS = 1000 / 90;
  const pending = new Map();
  let handle = 0, next = performance.now();
  function tick() {
    const now = performance.now();
    next = Math.max(next + PERIOD_MS, now - PERIOD_MS);
    const due = Array.from(pending.values());
    pending.clear();
    for (const cb of due) {
      try { cb(now); } catch (e) { console.error(e); }
    }
    setTimeout(tick, Math.max(0, next - performance.now()));
  }
  setTimeout(tick, 0);
  window.requestAnimationFrame = (cb) => { pending.set(++handle, cb); return handle; };
  window.cancelAnimationFrame = (h) => { pending.delete(h); };
  const device = new IWER.XRDevice(IWER.metaQuest3, { stereoEnabled: false });
  device.installRuntime({ forceInstall: true });
  window.__exbodyTestXrDevice = device;
})();
"""


def _skip_or_fail(msg: str) -> None:
    if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def iwer_js() -> str:
    out = subprocess.run(["bash", str(SETUP_IWER)], capture_output=True, text=True, timeout=300)
    if out.returncode != 0:  # not ../shared data: a skip even where that is required
        pytest.skip(f"the emulated headset (iwer 2.5.0) is not available: {out.stderr.strip()}")
    return Path(out.stdout.strip().splitlines()[-1]).read_text()


# --------------------------------------------------------------------------------------------
# Rotations (w, x, y, z)
# --------------------------------------------------------------------------------------------


def quat_axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * a])


def quat_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def same_rotation(a, b) -> float:
    """|<a, b>|: 1 for the same rotation (q and -q are one)."""
    return abs(float(np.dot(np.asarray(a), np.asarray(b))))


def heading_yaw(q) -> float:
    x_axis = quat_matrix(q)[:, 0]
    return math.atan2(x_axis[1], x_axis[0])


# --------------------------------------------------------------------------------------------
# The bus, the bridge, the headset
# --------------------------------------------------------------------------------------------


class VrBus:
    """The test's zenoh peer: listens on ``port`` (the bridge connects to it), connects to the
    server's port when given; keeps the VrPoseFrames and SourceHealth reports with their arrival
    times, and the TwinStates."""

    def __init__(self, port: int, keys: M.Keys, server_port: int | None = None) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{server_port}"] if server_port else []))
        conf.insert_json5("connect/exit_on_failure", "false")
        self.port, self.keys = port, keys
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.frames: list[tuple[float, M.VrPoseFrame]] = []
        self.healths: list[tuple[float, M.SourceHealth]] = []
        self.states: list = []
        self.links: dict[int, M.LinkPoses] = {}  # tick -> the server's link poses of that state
        self.refused: list[str] = []
        self.subs = [
            self.session.declare_subscriber(keys.vr(SOURCE), self._on_frame),
            self.session.declare_subscriber(keys.health(SOURCE), self._on_health),
            self.session.declare_subscriber(keys.twin_state(), self._on_state),
            self.session.declare_subscriber(keys.twin_links(), self._on_links),
        ]

    def _decode(self, sample, kind):
        try:
            return M.decode(bytes(sample.payload.to_bytes()), kind)
        except M.SchemaError as e:
            with self.lock:
                self.refused.append(f"{kind.__name__}: {e}")
            return None

    def _on_frame(self, sample) -> None:
        if (f := self._decode(sample, M.VrPoseFrame)) is not None:
            with self.lock:
                self.frames.append((time.monotonic(), f))
                del self.frames[:-3000]

    def _on_health(self, sample) -> None:
        if (h := self._decode(sample, M.SourceHealth)) is not None:
            with self.lock:
                self.healths.append((time.monotonic(), h))

    def _on_state(self, sample) -> None:
        if (s := self._decode(sample, M.TwinState)) is not None:
            with self.lock:
                if self.states and s.tick < self.states[-1].tick:
                    self.states.clear()  # a new server: its ticks start again
                    self.links.clear()  # the old server's poses; the new one's follow its states
                self.states.append(s)
                del self.states[:-3000]

    def _on_links(self, sample) -> None:
        if (lp := self._decode(sample, M.LinkPoses)) is not None:
            with self.lock:
                self.links[lp.tick] = lp
                while len(self.links) > 3000:
                    del self.links[next(iter(self.links))]

    def links_at(self, tick: int) -> M.LinkPoses:
        with self.lock:
            return self.links[tick]

    def frames_since(self, t0: float) -> list[tuple[float, M.VrPoseFrame]]:
        with self.lock:
            return [(t, f) for t, f in self.frames if t >= t0]

    def last_frame(self) -> M.VrPoseFrame | None:
        with self.lock:
            return self.frames[-1][1] if self.frames else None

    def wait_frame(self, pred, timeout: float, what: str) -> M.VrPoseFrame:
        def find():
            with self.lock:
                return next((f for _, f in reversed(self.frames[-200:]) if pred(f)), None)
        return wait_until(find, timeout, what, detail=lambda: f"last frame: {self.last_frame()}")

    def wait_health(self, pred, timeout: float, what: str, since: float = 0.0) -> M.SourceHealth:
        def find():
            with self.lock:
                return next((h for t, h in reversed(self.healths) if t >= since and pred(h)), None)
        return wait_until(find, timeout, what, detail=lambda: f"last health: {self.healths[-1][1] if self.healths else None}")

    def latest_state(self):
        with self.lock:
            return self.states[-1] if self.states else None

    def states_since_tick(self, tick: int) -> list:
        """The states after ``tick`` whose link poses have arrived too."""
        with self.lock:
            return [s for s in self.states if s.tick > tick and s.tick in self.links]

    def wait_state(self, pred, timeout: float, what: str):
        def find():
            with self.lock:
                return next((s for s in reversed(self.states[-50:]) if pred(s)), None)
        return wait_until(find, timeout, what, detail=lambda: f"last state: {_state_summary(self.latest_state())}")

    def session_info(self) -> M.SessionInfo | None:
        for reply in self.session.get(self.keys.session_info(), timeout=5.0):
            if reply.ok is not None:
                return M.decode(bytes(reply.ok.payload.to_bytes()), M.SessionInfo)
        return None

    def control(self, seq: int, command) -> None:
        self.session.put(self.keys.control(), M.encode(M.Control(sender="e2e-vr", seq=seq, command=command)))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _state_summary(s) -> str:
    if s is None:
        return "none"
    return (f"tick {s.tick}, source {s.source}, reference {s.reference_mode}, fallen {s.fallen}, "
            f"base {[round(v, 3) for v in s.base_pos_m]}")


class VrSource(Proc):
    """vr_source.py on ``port``, connected to the given zenoh ports."""

    def __init__(self, port: int, prefix: str, *zenoh_ports: int) -> None:
        argv = [sys.executable, str(VR_SOURCE), "--port", str(port), "--prefix", prefix, "--source", SOURCE,
                "--log-every", "2", "--viewer-url", "http://127.0.0.1:9/the-twin-viewer"]
        for p in zenoh_ports:
            argv += ["--connect", f"tcp/127.0.0.1:{p}"]
        super().__init__("vr_source", argv, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = self.wait_line("VR page: http://", 60)
        self.url = line.split("VR page:", 1)[1].split()[0]
        self.ws_url = self.url.replace("http://", "ws://") + "ws"

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


class Headset:
    """Headless Chromium on the VR page, with the emulated Quest 3 injected before the page."""

    def __init__(self, iwer_js: str, url: str) -> None:
        from browser import open_browser

        self.driver = open_browser(800, 600)
        self.driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": iwer_js + "\n" + EMULATION_JS})
        self.driver.get(url)

    def el(self, id_: str) -> dict:
        return self.driver.execute_script(
            "const e = document.getElementById(arguments[0]);"
            "return e ? {text: e.textContent, state: e.dataset.state || null, count: e.dataset.count || null,"
            " href: e.href || null, disabled: !!e.disabled} : null;", id_)

    def wait_el(self, id_: str, pred, timeout: float, what: str) -> dict:
        return wait_until(lambda: (lambda e: e if e and pred(e) else None)(self.el(id_)), timeout, what,
                          period=0.1, detail=lambda: f"#{id_}: {self.el(id_)}; #error: {self.el('error')}")

    def enter_vr(self) -> None:
        from selenium.webdriver.common.by import By

        self.wait_el("enter", lambda e: not e["disabled"], 30, "the Enter VR button enabled")
        self.driver.set_window_size(320, 240)  # the XR layer's canvas takes the window's size
        self.driver.find_element(By.ID, "enter").click()
        self.wait_el("session", lambda e: e["state"] == "running", 20, "the XR session running")

    def js(self, script: str, *args):
        return self.driver.execute_script(f"const d = {DEVICE}; {script}", *args)

    def set_head(self, pos, quat_wxyz) -> None:
        w, x, y, z = quat_wxyz
        self.js("d.position.set(arguments[0], arguments[1], arguments[2]);"
                "d.quaternion.set(arguments[3], arguments[4], arguments[5], arguments[6]);", *pos, x, y, z, w)

    def set_controller(self, hand: str, pos, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        w, x, y, z = quat_wxyz
        self.js("const c = d.controllers[arguments[0]];"
                "c.position.set(arguments[1], arguments[2], arguments[3]);"
                "c.quaternion.set(arguments[4], arguments[5], arguments[6], arguments[7]);", hand, *pos, x, y, z, w)

    def set_stick(self, hand: str, x: float, y: float) -> None:
        self.js("d.controllers[arguments[0]].updateAxes('thumbstick', arguments[1], arguments[2]);", hand, x, y)

    def grip_offset(self, hand: str) -> np.ndarray:
        """The emulated controller's grip space in its target-ray space (4x4)."""
        m = self.driver.execute_script(
            "return Array.from(IWER.metaQuest3.controllerConfig.layout[arguments[0]].gripOffsetMatrix);", hand)
        return np.array(m, dtype=np.float64).reshape(4, 4).T  # gl-matrix is column-major

    def end_session(self) -> None:
        self.js("d.activeSession.end();")

    def screenshot(self, name: str) -> None:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.driver.save_screenshot(str(ARTIFACTS / name))

    def quit(self) -> None:
        try:
            self.driver.quit()
        except Exception:  # noqa: BLE001
            pass


def expected_grip(offset: np.ndarray, pos, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
    """The grip pose WebXR reports for a controller whose target ray is at (pos, quat)."""
    t = np.eye(4)
    t[:3, :3] = quat_matrix(quat_wxyz)
    t[:3, 3] = pos
    g = t @ offset
    return g[:3, 3], matrix_quat(g[:3, :3])


def matrix_quat(m: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


# --------------------------------------------------------------------------------------------
# 1. Page -> bridge -> zenoh
# --------------------------------------------------------------------------------------------

HEAD_POS = (0.12, 1.55, -0.08)
HEAD_QUAT = tuple(quat_axis_angle((0.3, 1.0, 0.2), 0.7))  # yaw mostly, some pitch and roll
RIGHT_POS = (0.3, 1.2, -0.35)
RIGHT_QUAT = tuple(quat_axis_angle((1.0, 0.0, 0.0), -0.4))  # pointing down a little
LEFT_POS = (-0.28, 1.1, -0.25)


@pytest.fixture(scope="class")
def rig(iwer_js, tmp_path_factory):
    """The test's bus, the bridge and the headset on the page, its session running."""
    prefix = f"e2evr{os.getpid()}"
    bus = VrBus(free_port(), M.Keys(prefix))
    port = free_port()
    bridge = VrSource(port, prefix, bus.port)
    headset = Headset(iwer_js, bridge.url)
    state = {"bus": bus, "bridge": bridge, "headset": headset, "port": port, "prefix": prefix}
    try:
        yield state
    finally:
        headset.quit()
        state["bridge"].stop()
        bus.close()


class TestPageToBus:
    def test_1a_frames_carry_the_poses_at_headset_rate(self, rig):
        bus, bridge, headset = rig["bus"], rig["bridge"], rig["headset"]
        headset.wait_el("ws", lambda e: e["state"] == "connected", 20, "the page connected to the bridge")
        assert headset.el("viewer")["href"] == "http://127.0.0.1:9/the-twin-viewer"
        bus.wait_health(lambda h: h.state == "no_session", 10, "health no_session (a page, no XR session)")
        headset.screenshot("vr_page.png")
        headset.enter_vr()
        headset.set_head(HEAD_POS, HEAD_QUAT)
        headset.set_controller("right", RIGHT_POS, RIGHT_QUAT)
        headset.set_controller("left", LEFT_POS)
        headset.set_stick("left", 0.25, -0.75)
        headset.set_stick("right", 0.5, 0.0)
        f = bus.wait_frame(lambda f: f.left_stick == [0.25, -0.75] and f.right_stick == [0.5, 0.0]
                           and abs(f.head.pos_m[0] - HEAD_POS[0]) < 1e-4, 10, "a frame with the poses set")
        # The rate over 3 s of arrivals at the test's subscriber, and what the page sent meanwhile.
        sent0 = int(headset.el("sent")["count"])
        t0 = time.monotonic()
        time.sleep(3.0)
        got = bus.frames_since(t0)
        sent = int(headset.el("sent")["count"]) - sent0
        span = got[-1][0] - got[0][0]
        rate = (len(got) - 1) / span
        stamps = [f.capture_stamp_secs for _, f in got]
        stamp_rate = (len(got) - 1) / (stamps[-1] - stamps[0])
        page_fps = headset.el("fps")["text"]
        load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
        print(f"VR frames: {len(got)} in {span:.2f} s = {rate:.1f} Hz at the subscriber, "
              f"{stamp_rate:.1f} Hz by capture stamps; the page sent {sent} meanwhile and shows {page_fps} "
              f"frames/s (load average {load})")
        # Every frame the page sends is published (what the bridge controls, whatever the load;
        # the page's counter is refreshed every 0.25 s) ...
        assert len(got) >= 0.85 * sent, f"{len(got)} frames published of {sent} sent"
        # The rate itself (>= 60 Hz: 75-90 Hz on this 2-core machine, depending on its load) is
        # a speed figure, printed above and kept in BENCHMARKS.md, not asserted: a busy machine
        # gives the emulated headset fewer frames, not the bridge fewer of them.
        assert all(b > a for a, b in zip(stamps, stamps[1:])), "capture stamps not increasing"
        seqs = [f.seq for _, f in got]
        assert all(b > a for a, b in zip(seqs, seqs[1:])), "seq not increasing"
        assert abs(stamps[-1] - time.time()) < 1.0, f"capture stamp {stamps[-1]} is not now ({time.time()})"
        # The values, as WebXR gives them, in w, x, y, z.
        f = got[-1][1]
        assert f.source == SOURCE and f.label is None
        np.testing.assert_allclose(f.head.pos_m, HEAD_POS, atol=1e-5)
        assert same_rotation(f.head.quat_wxyz, HEAD_QUAT) > 1 - 1e-6, (f.head.quat_wxyz, HEAD_QUAT)
        for side, hand, pos, quat in (("right", f.right_hand, RIGHT_POS, RIGHT_QUAT),
                                      ("left", f.left_hand, LEFT_POS, (1.0, 0.0, 0.0, 0.0))):
            assert hand is not None, f"no {side} hand"
            want_p, want_q = expected_grip(headset.grip_offset(side), pos, quat)
            np.testing.assert_allclose(hand.pos_m, want_p, atol=1e-4, err_msg=side)
            assert same_rotation(hand.quat_wxyz, want_q) > 1 - 1e-5, (side, hand.quat_wxyz, want_q)
        # The reorder itself: the head's x, y, z, w read as w, x, y, z would be another rotation.
        assert same_rotation(f.head.quat_wxyz, HEAD_QUAT[1:] + HEAD_QUAT[:1]) < 0.99
        assert f.left_stick == [0.25, -0.75] and f.right_stick == [0.5, 0.0]
        h = bus.wait_health(lambda h: h.state == "running" and h.fps > 0, 5, "health running", since=t0)
        print(f"health: {h}")
        assert h.fps >= 50.0 and h.drops == 0 and h.latency_ms is not None and h.latency_ms < 100.0, h
        assert not bus.refused, bus.refused

    def test_1b_bad_messages_are_drops_and_a_second_sender_is_ignored(self, rig):
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        bus, bridge = rig["bus"], rig["bridge"]
        pose = {"pos": [0.0, 1.6, 0.0], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}
        bad = [
            "not json",
            "[1, 2]",
            '{"type": "bogus"}',
            '{"type": "frame", "head": {"pos": [0, NaN, 0], "quat_xyzw": [0, 0, 0, 1]}}',
            json.dumps({"type": "frame", "head": {"pos": [0.0, 1.6], "quat_xyzw": [0, 0, 0, 1]}}),
            json.dumps({"type": "frame", "head": {"pos": [0.0, 1.6, 0.0], "quat_xyzw": [0, 0, 0, 2]}}),
            json.dumps({"type": "frame", "head": pose, "left_stick": [3.0, 0.0]}),
            json.dumps({"type": "frame", "head": pose, "right": {"pos": [0, 1, "x"], "quat_xyzw": [0, 0, 0, 1]}}),
            json.dumps({"type": "frame", "head": {"pos": [0.0, 1e6, 0.0], "quat_xyzw": [0, 0, 0, 1]}}),
            json.dumps({"type": "frame"}),
            b"\x00\x01binary",
        ]
        h0 = bus.healths[-1][1].drops
        t0 = time.monotonic()
        with connect(bridge.ws_url, open_timeout=10) as ws:
            for m in bad:
                ws.send(m)
            # A valid frame from this second page while the page sends: ignored, not published.
            ws.send(json.dumps({"type": "frame", "head": {"pos": [9.0, 9.0, 9.0], "quat_xyzw": [0, 0, 0, 1]}}))
            reply = json.loads(ws.recv(timeout=5))
            assert reply == {"type": "status", "source": SOURCE, "active": False}, reply
            ws.send("x" * (70 * 1024))  # over the 64 KiB limit: the bridge closes this connection
            with pytest.raises(ConnectionClosed) as closed:
                for _ in range(10):
                    ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009, closed.value
        h = bus.wait_health(lambda h: h.drops >= h0 + len(bad) + 1, 5, "the drops counted", since=t0)
        print(f"after {len(bad) + 1} bad messages: {h}")
        assert h.state == "running", h
        time.sleep(0.5)
        assert bridge.proc.poll() is None, bridge.log()
        assert not any(f.head.pos_m[0] == 9.0 for _, f in bus.frames_since(t0)), "the second page's frame was published"
        assert len(bus.frames_since(time.monotonic() - 0.5)) > 20, "the page's frames stopped"
        assert any("dropped" in line for line in bridge.lines), bridge.log()
        assert not bus.refused, bus.refused

    def test_1c_the_page_reconnects_after_the_bridge_restarts(self, rig):
        bus, headset = rig["bus"], rig["headset"]
        rig["bridge"].kill()
        headset.wait_el("ws", lambda e: e["state"] == "disconnected", 10, "the page showing the bridge lost")
        time.sleep(1.0)
        t_gone = time.monotonic()
        time.sleep(0.5)
        assert not bus.frames_since(t_gone), "frames after the bridge was killed"
        assert headset.el("session")["state"] == "running", "the XR session should go on without the bridge"
        rig["bridge"] = VrSource(rig["port"], rig["prefix"], bus.port)
        t_up = time.monotonic()
        bus.wait_frame(lambda f: True, 15, "frames again after the bridge restarted")
        resumed = time.monotonic() - t_up
        headset.wait_el("ws", lambda e: e["state"] == "connected", 5, "the page connected again")
        time.sleep(1.0)
        got = bus.frames_since(time.monotonic() - 1.0)
        unsent = int(headset.el("unsent")["count"])
        print(f"frames resumed {resumed:.1f} s after the new bridge printed its URL; {len(got)} frames in the next "
              f"second; the page made {unsent} frames while the bridge was away")
        assert len(got) >= 30, len(got)  # flowing again (the rate itself is test_1a's)
        assert unsent > 0, "the page should have gone on making frames while disconnected"
        bus.wait_health(lambda h: h.state == "running", 5, "health running from the new bridge", since=t_up)

    def test_1d_a_session_that_ends_is_reported_and_a_new_one_runs(self, rig):
        bus, headset = rig["bus"], rig["headset"]
        t0 = time.monotonic()
        headset.end_session()
        h = bus.wait_health(lambda h: h.state == "session_ended", 5, "health session_ended", since=t0)
        print(f"after the session ended: {h}")
        headset.wait_el("session", lambda e: e["state"] == "ended", 5, "the page showing the session ended")
        time.sleep(1.0)
        assert rig["bridge"].proc.poll() is None, rig["bridge"].log()
        assert not bus.frames_since(time.monotonic() - 0.5), "frames after the session ended"
        headset.driver.set_window_size(800, 600)
        headset.screenshot("vr_page_session_ended.png")
        t1 = time.monotonic()
        headset.enter_vr()
        bus.wait_frame(lambda f: True, 10, "frames from the new session")
        bus.wait_health(lambda h: h.state == "running", 5, "health running again", since=t1)


# --------------------------------------------------------------------------------------------
# 2. With the real server
# --------------------------------------------------------------------------------------------

START_HEAD = ((0.0, 1.6, 0.0), (1.0, 0.0, 0.0, 0.0))  # standing, looking along -Z
START_RIGHT = (0.22, 1.05, -0.3)  # in front of the right hip, elbow bent
START_LEFT = (-0.22, 1.05, -0.3)
MOVE_XR = np.array([0.0, 0.3, -0.3])  # 30 cm forward (-Z) and 30 cm up (+Y)
# The same direction in the robot's heading frame (X forward, Y left, Z up).
MOVE_ROBOT_DIR = np.array([0.3, 0.0, 0.3]) / np.linalg.norm([0.3, 0.0, 0.3])
HAND_MIN_M = 0.15


@pytest.fixture(scope="class")
def hand_fk(live):
    return make_hand_fk(live["bus"])


def make_hand_fk(bus: VrBus):
    """TwinState -> the right hand's position relative to the base, in its heading frame: the
    server's own link pose of the rubber hand (``LinkPoses``, published with the state)."""

    def right_hand_in_heading_frame(st) -> np.ndarray:
        """The twin's right hand relative to its base, in the base's heading frame."""
        lp = bus.links_at(st.tick)
        pos, _ = lp.pose("twin", lp.links.index("right_rubber_hand"))
        world = np.asarray(pos) - np.asarray(st.base_pos_m)
        yaw = heading_yaw(st.base_quat_wxyz)
        c, s = math.cos(-yaw), math.sin(-yaw)
        return np.array([c * world[0] - s * world[1], s * world[0] + c * world[1], world[2]])

    return right_hand_in_heading_frame


@pytest.fixture(scope="class")
def live(iwer_js, tmp_path_factory):
    if not TWIST2.exists():
        _skip_or_fail(f"the TWIST2 tracker is not there ({TWIST2}): the VR tests with the server need it")
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    prefix = f"e2evrs{os.getpid()}"
    zport = free_port()
    rec = tmp_path_factory.mktemp("vr_rec")
    server = Server(zport, prefix, rec, *TWIST2_ARGS)
    bus = VrBus(free_port(), M.Keys(prefix), server_port=zport)
    port = free_port()
    bridge = VrSource(port, prefix, zport, bus.port)
    headset = Headset(iwer_js, bridge.url)
    state = {"bus": bus, "bridge": bridge, "headset": headset, "server": server, "port": port, "prefix": prefix,
             "zport": zport, "rec": rec, "seq": 0}
    try:
        yield state
    finally:
        headset.quit()
        state["bridge"].stop()
        bus.close()
        state["server"].stop()


def _select_vr(live) -> None:
    bus = live["bus"]

    def listed():
        info = bus.session_info()
        return info if info is not None and SOURCE in info.sources else None

    try:
        wait_until(listed, 15, f"`{SOURCE}` in SessionInfo.sources")
    except AssertionError:
        info = bus.session_info()
        pytest.fail(f"the server does not list the VR source `{SOURCE}` after 15 s of VrPoseFrames on "
                    f"{bus.keys.vr(SOURCE)} (SessionInfo.sources: {info.sources if info else 'no SessionInfo'})\n"
                    f"{live['server'].log()}")
    live["seq"] += 1
    bus.control(live["seq"], M.ControlCommand.select_source(SOURCE))
    bus.wait_state(lambda s: s.source == SOURCE and s.reference_mode == "tracking", 20,
                   f"the twin tracking `{SOURCE}`")


def _start_pose(headset) -> None:
    headset.set_head(*START_HEAD)
    headset.set_controller("right", START_RIGHT)
    headset.set_controller("left", START_LEFT)
    headset.set_stick("left", 0.0, 0.0)
    headset.set_stick("right", 0.0, 0.0)


def _arm_follows(live, hand_fk, what: str) -> float:
    """From the start pose, moves the right controller by MOVE_XR; returns (and checks) how far
    the twin's right hand went along that direction within 2 s."""
    bus, headset = live["bus"], live["headset"]
    _start_pose(headset)
    time.sleep(2.0)

    def steady():  # the hand still over the last 0.5 s (25 ticks)
        window = bus.states_since_tick(bus.latest_state().tick - 25)
        pts = np.array([hand_fk(s) for s in window])
        spread = float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
        return (window, pts.mean(axis=0), spread) if len(window) >= 20 and spread < 0.02 else None

    settled, before, spread = wait_until(steady, 10, "the twin's right hand still at the start pose", period=0.2,
                                         detail=lambda: _state_summary(bus.latest_state()))
    assert not any(s.fallen for s in settled), _state_summary(bus.latest_state())
    tick0 = bus.latest_state().tick
    headset.set_controller("right", tuple(np.asarray(START_RIGHT) + MOVE_XR))
    time.sleep(2.6)
    after = [s for s in bus.states_since_tick(tick0) if s.tick <= tick0 + 100]  # 2 s of 50 Hz ticks
    assert len(after) >= 80, f"only {len(after)} twin states in the 2 s after the move"
    along = [float(np.dot(hand_fk(s) - before, MOVE_ROBOT_DIR)) for s in after]
    best = max(along)
    moved = hand_fk(after[int(np.argmax(along))]) - before
    if best >= HAND_MIN_M:
        k = int(np.argmax(np.asarray(along) >= HAND_MIN_M))
        reached = f"reached {HAND_MIN_M:.2f} m {0.02 * (after[k].tick - tick0):.2f} s after the move"
    else:
        reached = f"never reached {HAND_MIN_M:.2f} m"
    print(f"{what}: the right hand moved {best:.3f} m along the controller's displacement within 2 s "
          f"(its largest displacement in the heading frame {np.round(moved, 3).tolist()} m; {reached}; "
          f"start {np.round(before, 3).tolist()} m from the base, still to {spread * 100:.1f} cm)")
    assert not any(s.fallen for s in after), "the twin fell"
    assert best >= HAND_MIN_M, f"{what}: the hand moved only {best:.3f} m toward the controller's move"
    return best


class TestWithServer:
    def test_2a_the_twin_follows_the_right_controller(self, live, hand_fk):
        live["headset"].enter_vr()
        _start_pose(live["headset"])
        _select_vr(live)
        _arm_follows(live, hand_fk, "VR right controller 30 cm forward and up")

    def test_2b_a_left_stick_push_walks_the_twin(self, live):
        bus, headset = live["bus"], live["headset"]
        _start_pose(headset)
        time.sleep(2.0)
        s0 = bus.latest_state()
        yaw0 = heading_yaw(s0.base_quat_wxyz)
        fwd = np.array([math.cos(yaw0), math.sin(yaw0)])
        headset.set_stick("left", 0.0, -1.0)  # pushed forward (xr-standard: forward is negative)
        t0 = time.monotonic()
        try:
            def walked():
                s = bus.latest_state()
                d = float(np.dot(np.asarray(s.base_pos_m[:2]) - s0.base_pos_m[:2], fwd))
                return d if d >= 0.3 else None
            d = wait_until(walked, 10, "the base 0.3 m forward",
                           detail=lambda: f"{_state_summary(bus.latest_state())}; start {_state_summary(s0)}; "
                                          f"last frame's left stick {bus.last_frame().left_stick}")
        finally:
            headset.set_stick("left", 0.0, 0.0)
        secs = time.monotonic() - t0
        end = bus.latest_state()
        dx, dy = np.asarray(end.base_pos_m[:2]) - s0.base_pos_m[:2]
        lateral = float(fwd[0] * dy - fwd[1] * dx)  # to the left of the start heading
        time.sleep(3.0)  # the stick released: it stops and stands
        states = bus.states_since_tick(s0.tick)
        fell = next((s for s in states if s.fallen), None)
        print(f"left stick forward: the base went {d:.2f} m forward in {secs:.1f} s (lateral {lateral:+.2f} m); "
              f"3 s after the stick was released: {_state_summary(states[-1])}"
              + (f"; FELL at tick {fell.tick} ({(fell.tick - s0.tick) * 0.02:.1f} s after the push)" if fell else ""))
        assert fell is None, "the twin fell while walking or stopping"

    def test_2c_it_follows_again_after_the_bridge_restarts(self, live, hand_fk):
        bus, headset = live["bus"], live["headset"]
        tick0 = bus.latest_state().tick
        live["bridge"].kill()
        time.sleep(1.5)
        print(f"1.5 s after the bridge was killed: {_state_summary(bus.latest_state())}")
        live["bridge"] = VrSource(live["port"], live["prefix"], live["zport"], bus.port)
        headset.wait_el("ws", lambda e: e["state"] == "connected", 15, "the page connected to the new bridge")
        bus.wait_state(lambda s: s.source == SOURCE and s.reference_mode == "tracking", 20,
                       "the twin tracking the VR source again")
        fell = next((s for s in bus.states_since_tick(tick0) if s.fallen), None)
        assert fell is None, f"the twin fell {(fell.tick - tick0) * 0.02:.1f} s after the bridge was killed"
        _arm_follows(live, hand_fk, "after the bridge restarted")

    def test_2d_it_follows_again_after_the_server_restarts(self, live, hand_fk):
        bus = live["bus"]
        live["server"].stop()
        live["server"] = Server(live["zport"], live["prefix"], live["rec"], *TWIST2_ARGS)
        bus.wait_state(lambda s: True, 30, "twin states from the new server")
        _select_vr(live)
        _arm_follows(live, hand_fk, "after the server restarted")

    def test_2e_an_abrupt_session_end_leaves_the_twin_standing(self, live):
        bus, headset = live["bus"], live["headset"]
        _start_pose(headset)
        time.sleep(1.0)
        tick0 = bus.latest_state().tick
        t0 = time.monotonic()
        headset.end_session()
        h = bus.wait_health(lambda h: h.state == "session_ended", 5, "health session_ended", since=t0)
        time.sleep(4.0)
        states = bus.states_since_tick(tick0)
        modes = sorted({str(s.reference_mode) for s in states})
        print(f"after the session ended: health {h.state}; reference modes {modes}; {_state_summary(states[-1])}")
        assert live["bridge"].proc.poll() is None, live["bridge"].log()
        assert live["server"].proc.poll() is None, live["server"].log()
        assert len(states) >= 150 and not any(s.fallen for s in states), "the twin fell after the session ended"
        assert states[-1].reference_mode == "standing (source silent)", _state_summary(states[-1])
