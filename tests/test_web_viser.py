"""The viser browser viewer (web/exbody_viser).

First its parts, without processes: the welded G1 model against MuJoCo's kinematics of the
same URDF, mesh thinning, the HUD, and the bus side (refused payloads, rates, controls).

Then end to end, with real parts only: the exbody server binary (--no-viewer) on free ports,
the viewer app as a subprocess, a Python motion source, and two headless Chromium pages. The
end-to-end tests share one setup and run in file order; the last one restarts the server.
"""

from __future__ import annotations

import math
import subprocess
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import (  # noqa: E402
    ARTIFACTS, REPO, M, BusWatch, Proc, Server, Viewer, button_enabled, choose, click_button, close_all, exbody_bin,
    free_port, hud, labelled_input, scene_crop, slider_drag, slider_key, slider_thumb_value, type_number, wait_hud,
    wait_until, zenoh_session,
)
import exrec  # noqa: E402

from web.exbody_viser import hud as hudmod  # noqa: E402
from web.exbody_viser.app import FOOT_MARKERS, GHOST_RGB, TWIN_RGB  # noqa: E402
from web.exbody_viser.bus import STATE_TIMEOUT_S, Snapshot, ViewerBus  # noqa: E402
from web.exbody_viser.model import build_model, cluster_decimate  # noqa: E402


@pytest.fixture(scope="module")
def model():
    return build_model(markers=FOOT_MARKERS)


# --------------------------------------------------------------------------------------------
# Parts
# --------------------------------------------------------------------------------------------


def test_the_model_draws_each_meshed_link_in_its_own_frame(model):
    """No kinematics in the viewer: one mesh per URDF link that has one, in that link's frame;
    markers on mesh-less links are carried up their fixed joints (a constant offset)."""
    import xml.etree.ElementTree as ET
    from web.exbody_viser.model import holosoma_urdf

    root = ET.parse(holosoma_urdf()).getroot()
    meshed = [link.get("name") for link in root.findall("link") if link.find("visual/geometry/mesh") is not None]
    assert [link.name for link in model.links] == meshed
    assert "left_rubber_hand" in meshed and "LL_FOOT" not in meshed and len(meshed) >= 30
    # LL_FOOT hangs 0.04 m forward and 0.037 m down from the ankle roll link (URDF LL_FOOT_frame).
    np.testing.assert_allclose(model.link("left_ankle_roll_link").markers["left_foot"], [0.04, 0.0, -0.037])
    with pytest.raises(ValueError, match="no fixed joint"):
        build_model(markers={"x": ("nowhere_link", (0.0, 0.0, 0.0))})


def mujoco_link_poses(mj, data, state_base_pos, state_base_quat, names, q) -> dict:
    """MuJoCo's forward kinematics of the URDF (fixed base: the pelvis at the origin) for the
    23 ExBody2 joints ``q`` (wrists at 0), moved to the state's base pose: link -> (pos, wxyz)."""
    import mujoco

    data.qpos[:] = 0.0
    for name, v in zip(M.EXBODY2_JOINTS, q):
        data.qpos[mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)]] = v
    mujoco.mj_kinematics(mj, data)
    base_r = np.zeros(9)
    mujoco.mju_quat2Mat(base_r, np.asarray(state_base_quat, dtype=np.float64))
    base_r = base_r.reshape(3, 3)
    out = {}
    for name in names:
        bid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            continue  # merged into its parent by MuJoCo's URDF import (a fixed joint)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, np.asarray(state_base_quat, dtype=np.float64), data.xquat[bid])
        out[name] = (np.asarray(state_base_pos) + base_r @ data.xpos[bid], quat)
    return out


def test_mesh_thinning_keeps_the_shape(model):
    v, f = model.link("torso_link").vertices, model.link("torso_link").faces
    tv, tf = cluster_decimate(v, f, 0.004)
    assert len(tf) < 0.5 * len(f) and tf.max() < len(tv)
    np.testing.assert_allclose(tv.min(axis=0), v.min(axis=0), atol=0.004)
    np.testing.assert_allclose(tv.max(axis=0), v.max(axis=0), atol=0.004)
    twin, ghost = model.meshes(0.004), model.meshes(0.008)
    n_twin, n_ghost = sum(len(x[1]) for x in twin), sum(len(x[1]) for x in ghost)
    assert n_ghost < n_twin < model.num_faces / 3, (n_ghost, n_twin, model.num_faces)
    assert all(m[0].dtype == np.float32 and m[1].dtype == np.uint32 for m in twin)
    # Foot markers sit under the ankles, on the ankle-roll links.
    assert "left_foot" in model.link("left_ankle_roll_link").markers
    assert model.link("right_ankle_roll_link").markers["right_foot"][2] < -0.03


def _snap(state=None, info=None, age=0.1, **kw) -> Snapshot:
    return Snapshot(now=0.0, state=state, state_seq=1, links=None, state_age_s=None if state is None else age,
                    info=info, info_age_s=0.5, tick_rate_hz=kw.get("tick", 50.0), recv_rate_hz=50.0,
                    stats=kw.get("stats", {}))


def test_hud_says_what_the_state_says():
    st = M.sample_twin_state()
    info = M.sample_session_info()
    rows = {r.key: r for r in hudmod.rows(_snap(st, info), "viser-x-c0")}
    assert rows["server"].value == "connected"
    assert rows["session"].value == info.session_id
    assert rows["source"].value == "builtin"
    # The sample is mid-switch (blend 0.25) with a recognised label.
    assert rows["policy"].value == "reference_pd (switching: blend 25%)" and rows["policy"].level == "warn"
    assert rows["recognised"].value == "walk (p 0.88)" and rows["recognised"].level == "ok"
    settled = {r.key: r for r in hudmod.rows(_snap(M.replace(st, switch_blend=None, recognised_label=None,
                                                              recognised_confidence=None), info))}
    assert settled["policy"].value == "reference_pd" and settled["recognised"].value == "-"
    mean, worst, _ = hudmod.tracking_error(st)
    expect = [abs(a - b) for a, b in zip(st.ref_joint_pos_rad, st.joint_pos_rad)]
    assert math.isclose(mean, sum(expect) / len(expect)) and math.isclose(worst, max(expect))
    assert rows["error"].value == f"{mean:.3f} rad mean, {worst:.3f} max"
    assert rows["worst"].value == M.EXBODY2_JOINTS[expect.index(max(expect))].removesuffix("_joint")
    assert rows["rejected"].value == "3" and rows["rejected"].level == "warn"
    assert rows["loop"].value.startswith("50.0 Hz")
    waiting = {r.key: r.value for r in hudmod.rows(_snap())}
    assert waiting["server"] == "waiting for server" and waiting["source"] == "-"
    lost = {r.key: r.value for r in hudmod.rows(_snap(st, info, age=STATE_TIMEOUT_S + 2))}
    assert lost["server"].startswith("server lost") and "waiting for server" in lost["server"]
    # What the loop does with the reference: ok while tracking, a warning otherwise.
    assert rows["reference"].value == "tracking" and rows["reference"].level == "ok"
    standing = {r.key: r for r in hudmod.rows(_snap(M.replace(st, reference_mode="standing (source silent)"), info))}
    assert standing["reference"].value == "standing (source silent)" and standing["reference"].level == "warn"
    unshaped = {r.key: r for r in hudmod.rows(_snap(M.replace(st, reference_mode=None), info))}
    assert unshaped["reference"].value == "as sent" and unshaped["reference"].level == "idle"
    # Automatic selection: the decision and its reason; without a registry it says so.
    assert rows["selection"].value == info.selection and rows["selection"].level == "ok"
    manual = {r.key: r for r in hudmod.rows(_snap(st, M.replace(info, selection=None)))}
    assert manual["selection"].value == "manual (no registry)" and manual["selection"].level == "idle"
    evil = M.replace(st, source="<img src=x onerror=alert(1)>")
    html = hudmod.to_html(hudmod.rows(_snap(evil, info)))
    assert "<img" not in html and "&lt;img" in html


def test_hud_shows_clip_recording_live_and_the_position_in_a_replay():
    st = M.sample_twin_state()
    live_info = M.replace(M.sample_session_info(), replay=None, clip_from_tick=None, clips=[])
    rows = {r.key: r for r in hudmod.rows(_snap(st, live_info))}
    assert rows["rec"].value == "off" and "replay" not in rows
    rec = M.replace(live_info, clip_from_tick=150, clips=["/x/recordings/s-clip1.exrec"])
    rows = {r.key: r for r in hudmod.rows(_snap(st, rec))}
    assert rows["rec"].value == "REC since tick 150 (3.0 s); last clip s-clip1.exrec" and rows["rec"].level == "bad"
    done = M.replace(rec, clip_from_tick=None)
    assert {r.key: r.value for r in hudmod.rows(_snap(st, done))}["rec"] == "off; last clip s-clip1.exrec (1 written)"
    seeking = M.sample_session_info()  # replay: tick 450 of 100..599 at 0.5x, paused, seeking to 520
    rows = {r.key: r for r in hudmod.rows(_snap(st, seeking))}
    assert "rec" not in rows
    # The position is the newest state's tick (1234 in the sample state), not the 1 Hz info's.
    assert rows["replay"].value == "tick 1234 of 100-599, seeking to tick 520 (10.40 s)..."
    assert rows["replay"].level == "warn"
    replay = M.replace(seeking, replay=M.replace(seeking.replay, seeking_to=None))
    rows = {r.key: r for r in hudmod.rows(_snap(st, replay))}
    assert rows["replay"].value == "tick 1234 of 100-599 (24.68 s / 11.98 s), 0.5x, paused"


class _FakeSession:
    def __init__(self):
        self.subs, self.puts = {}, []

    def declare_subscriber(self, key, cb):
        self.subs[key] = cb
        return SimpleNamespace(undeclare=lambda: None)

    def get(self, key, timeout):
        return []

    def put(self, key, payload):
        self.puts.append((key, bytes(payload)))


def _sample(payload: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def test_bus_keeps_the_latest_state_counts_refusals_and_sends_controls():
    t = [100.0]
    fake = _FakeSession()
    bus = ViewerBus(fake, "pfx", clock=lambda: t[0])
    try:
        keys = M.Keys("pfx")
        on_state = fake.subs[keys.twin_state()]
        base = M.sample_twin_state()
        for k in range(101):  # 2 s of states at 50 Hz
            t[0] = 100.0 + k * 0.02
            on_state(_sample(M.encode(M.replace(base, tick=1000 + k))))
        for junk in (b"\x00garbage", b"", M.encode(M.sample_session_info()),
                     M.encode(base)[:-3]):
            on_state(_sample(junk))
        fake.subs[keys.session_info()](_sample(b"\xff"))
        s = bus.snapshot()
        assert s.state.tick == 1100 and s.state_seq == 101 and s.connected
        assert s.tick_rate_hz == pytest.approx(50.0, rel=0.02)
        assert s.stats[keys.twin_state()].refused == 4 and s.stats[keys.session_info()].refused == 1
        assert s.refused_total == 5 and s.last_error
        # A new server: ticks restart.
        t[0] += 0.02
        on_state(_sample(M.encode(M.replace(base, tick=0))))
        assert bus.snapshot().restarts_seen == 1 and bus.snapshot().state.tick == 0
        t[0] += 5.0
        assert not bus.snapshot().connected
        bus.send_control("viser-a-c1", M.ControlCommand.select_policy(""))
        bus.send_control("viser-a-c1", M.ControlCommand.pause())
        sent = [M.decode(p, M.Control) for k, p in fake.puts if k == keys.control()]
        assert [(c.sender, c.seq, c.command.op, c.command.name) for c in sent] == [
            ("viser-a-c1", 0, "select_policy", ""), ("viser-a-c1", 1, "pause", None)]
    finally:
        bus.close()


# --------------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------------

class Setup:
    pass


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from browser import open_browser

    s = Setup()
    s.tmp = tmp_path_factory.mktemp("viser")
    s.zport = free_port()
    s.prefix = f"webv{os.getpid()}"
    s.keys = M.Keys(s.prefix)
    procs: list[Proc] = []
    drivers = []
    session = None
    watch = None
    try:
        # The viewer and both pages start before the server: they wait for it.
        # 5 Hz scene updates: two software-rendered (SwiftShader) pages on a shared machine.
        s.viewer = Viewer(s.zport, s.prefix, free_port(), "--rate-hz", "5", listen=free_port())
        procs.append(s.viewer)
        session = zenoh_session(s.zport, s.viewer.listen)
        watch = BusWatch(session, s.keys)
        s.session, s.watch, s.procs = session, watch, procs
        s.pages = []
        for _ in range(2):
            d = open_browser(960, 700)
            drivers.append(d)
            d.set_page_load_timeout(60)
            d.set_script_timeout(30)
            d.get(s.viewer.url)
            s.pages.append(d)
        yield s
    finally:
        close_all(drivers, watch, session, procs)


def _logs(live) -> str:
    return "\n".join(p.log(30) for p in live.procs)


def test_pages_wait_for_the_server_then_connect(live):
    for d in live.pages:
        wait_hud(d, "server", lambda v: v == "waiting for server", 90, "the page says it waits for the server")
        assert labelled_input(d, "Source").get_attribute("disabled") is not None
        assert not button_enabled(d, "Pause")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    live.pages[0].save_screenshot(str(ARTIFACTS / "viser_waiting.png"))
    live.server = Server(live.zport, live.prefix, live.tmp / "recordings")
    live.procs.append(live.server)
    live.source = Proc("builtin_source", [sys.executable, str(REPO / "motion_sources" / "builtin_source.py"),
                                          "--connect", f"tcp/127.0.0.1:{live.zport}", "--prefix", live.prefix,
                                          "--source", "builtin_py"])
    live.procs.append(live.source)
    for d in live.pages:
        wait_hud(d, "server", lambda v: v == "connected", 30, "the viewer connected to the server")
        wait_hud(d, "source", lambda v: v == "builtin", 10, "the built-in source")
        wait_hud(d, "session", lambda v: v != "-", 10, "the session id")
    live.watch.wait_state(lambda s: s.tick > 0, 10, "the server's states in the test")


def test_the_server_places_the_links_where_mujoco_does(live):
    """The link poses the viewer draws (the server's LinkPoses) against MuJoCo's forward
    kinematics of the same URDF at the same state's joints and base: the twin, and the ghost
    (the reference joints at the twin's base)."""
    mujoco = pytest.importorskip("mujoco")
    from web.exbody_viser.model import holosoma_urdf

    mj = mujoco.MjModel.from_xml_path(str(holosoma_urdf()))
    data = mujoco.MjData(mj)

    def pair():
        with live.watch.lock:
            for st in reversed(live.watch.states):
                lp = live.watch.links.get(st.tick)
                if lp is not None and st.tick > 100:
                    return st, lp
        return None

    st, lp = wait_until(pair, 20, "a twin state and its link poses")
    assert st.wrist_pos_rad is None, "the default twin welds the wrists (at 0, as MuJoCo's q here)"
    compared = 0
    for which, q in (("twin", st.joint_pos_rad), ("reference", st.ref_joint_pos_rad)):
        ref = mujoco_link_poses(mj, data, st.base_pos_m, st.base_quat_wxyz, lp.links, q)
        for i, name in enumerate(lp.links):
            if name not in ref:
                continue
            pos, quat = lp.pose(which, i)
            np.testing.assert_allclose(pos, ref[name][0], atol=1e-6, err_msg=f"{which} {name}")
            assert abs(abs(float(np.dot(quat, ref[name][1]))) - 1.0) < 1e-6, f"{which} {name}"
            compared += 1
    assert compared >= 2 * 24, compared
    # The state is not a standing still one: the two poses differ somewhere.
    assert max(abs(a - b) for a, b in zip(lp.twin, lp.reference)) > 1e-3


def test_two_pages_show_the_twin_and_the_reference(live):
    senders = [hud(d, "sender") for d in live.pages]
    assert senders[0] != senders[1] and all(s.startswith("viser-") for s in senders), senders
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for name, d in zip("ab", live.pages):
        png = ARTIFACTS / f"viser_page_{name}.png"

        def robot_drawn():
            d.save_screenshot(str(png))
            crop = scene_crop(png, ARTIFACTS / f"viser_page_{name}_scene.png")
            from browser import count_colour
            twin, ghost = count_colour(crop, TWIN_RGB), count_colour(crop, GHOST_RGB, tol=60)
            return (twin, ghost) if twin > 1500 and ghost > 800 else None

        twin, ghost = wait_until(robot_drawn, 150, f"the twin and ghost drawn on page {name}", period=1.0)
        print(f"page {name}: twin {twin} px, ghost {ghost} px")


def test_source_chosen_on_one_page_reaches_the_server_and_the_other_page(live):
    a, b = live.pages
    sender_a = hud(a, "sender")
    # The Python source is on the bus: the server lists it, the dropdown offers it.
    choose(a, "Source", "builtin_py", timeout=30)
    ctl = live.watch.wait_control(lambda c: c.command.op == "select_source" and c.command.name == "builtin_py",
                                  10, "select_source from page A")
    assert ctl.sender == sender_a
    live.watch.wait_state(lambda s: s.source == "builtin_py", 10, "the server on builtin_py")
    wait_hud(b, "source", lambda v: v == "builtin_py", 15, "page B shows the new source")
    wait_hud(b, "label", lambda v: v != "-", 15, "page B shows the source's action label")
    wait_until(lambda: labelled_input(b, "Source").get_attribute("value") == "builtin_py", 10,
               "page B's source dropdown follows the server")


def test_pause_resume_and_policy_override_across_pages(live):
    a, b = live.pages
    sender_a, sender_b = hud(a, "sender"), hud(b, "sender")
    click_button(a, "Pause")
    live.watch.wait_state(lambda s: s.paused, 10, "the server paused")
    wait_hud(b, "run", lambda v: v == "paused", 15, "page B shows paused")
    wait_until(lambda: button_enabled(b, "Resume") and not button_enabled(b, "Pause"), 10,
               "page B offers Resume, not Pause")
    # Paused: the twin holds still.
    held = live.watch.wait_state(lambda s: s.paused, 5, "a paused state")
    later = live.watch.wait_state(lambda s: s.paused and s.tick > held.tick + 10, 5, "10 ticks later")
    assert max(abs(x - y) for x, y in zip(held.joint_pos_rad, later.joint_pos_rad)) < 1e-9
    click_button(b, "Resume")
    live.watch.wait_control(lambda c: c.command.op == "resume" and c.sender == sender_b, 10, "resume from page B")
    live.watch.wait_state(lambda s: not s.paused, 10, "the server running again")
    wait_hud(a, "run", lambda v: v == "running", 15, "page A shows running")
    # Policy override from page B: another controller when the server has one, then "auto"
    # (empty name: the server's default, its first controller).
    replies = list(live.session.get(live.keys.session_info(), timeout=5.0))
    info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
    default = info.controllers[0]
    if len(info.controllers) > 1:
        other = info.controllers[1]
        choose(b, "Policy", other)
        live.watch.wait_control(lambda c: c.command.op == "select_policy" and c.command.name == other
                                and c.sender == sender_b, 10, f"select_policy {other} from page B")
        live.watch.wait_state(lambda s: s.controller == other, 10, f"the server running {other}")
        wait_hud(a, "policy", lambda v: v == other, 10, "page A shows the override")
    # The dropdown is refreshed from the server's state too; a pick that lands in the same
    # instant as a refresh can be swallowed (seen once in a full run on 2 loaded cores), and a
    # user picks again: so does the test, up to three times, each pick judged on its own.
    for attempt in range(3):
        choose(b, "Policy", "auto")
        try:
            live.watch.wait_control(lambda c: c.command.op == "select_policy" and c.command.name == ""
                                    and c.sender == sender_b, 10, "select_policy auto from page B")
            break
        except AssertionError:
            if attempt == 2:
                raise
    live.watch.wait_state(lambda s: s.controller == default, 10, "the server's default controller")
    for d in (a, b):
        wait_hud(d, "policy", lambda v: v == default, 10, "the policy the server runs")
        wait_until(lambda: labelled_input(d, "Policy").get_attribute("value") == default, 10,
                   "the policy dropdown shows the server's choice")


def test_clip_recorded_from_one_page_is_shown_on_the_other_and_replays(live):
    a, b = live.pages
    sender_a = hud(a, "sender")
    for d in (a, b):
        wait_hud(d, "rec", lambda v: v == "off", 15, "no clip recording yet")
    assert not button_enabled(b, "Stop recording")
    click_button(a, "Start recording")
    ctl = live.watch.wait_control(lambda c: c.command.op == "start_recording", 10, "start_recording from page A")
    assert ctl.sender == sender_a
    since = wait_hud(b, "rec", lambda v: v.startswith("REC since tick"), 15, "page B shows the clip recording")
    start_tick = int(since.split()[3])
    wait_until(lambda: button_enabled(b, "Stop recording") and not button_enabled(b, "Start recording"), 10,
               "page B offers Stop recording, not Start")
    live.watch.wait_state(lambda s: s.tick > start_tick + 100, 15, "2 s of clip")
    click_button(a, "Stop recording")
    live.watch.wait_control(lambda c: c.command.op == "stop_recording" and c.sender == sender_a, 10,
                            "stop_recording from page A")
    after_stop = live.watch.latest().tick
    for d in (a, b):
        wait_hud(d, "rec", lambda v: v.startswith("off; last clip") and v.endswith("-clip1.exrec (1 written)"), 20,
                 "the clip written, on both pages")
    clips = list((live.tmp / "recordings").glob("*-clip1.exrec"))
    assert len(clips) == 1, clips
    info = subprocess.run([str(exbody_bin()), "recordings", "inspect", str(clips[0])], capture_output=True,
                          text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    line = next(l for l in info.stdout.splitlines() if l.startswith("clip        :"))
    frm, to = (int(x) for x in line.split("[", 1)[1].split(")", 1)[0].split(","))
    assert frm == start_tick and start_tick + 100 < to <= after_stop + 50, (line, start_tick, after_stop)
    recorded = exrec.read(clips[0])
    assert recorded.header["clip_from_tick"] == start_tick and len(recorded.ticks) == to
    # The clip replays exactly: ticks before its start unseen, then the clip.
    out = subprocess.run([str(exbody_bin()), "replay", "--fast", str(clips[0])], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and "bit-identical" in out.stdout, out.stdout + out.stderr


def test_refused_payloads_are_counted_and_shown(live):
    a, b = live.pages
    before = int(hud(b, "refused").split()[0])
    for junk in (b"\x00\x01junk", M.encode(M.sample_session_info()), b""):
        live.session.put(live.keys.twin_state(), junk)
    live.session.put(live.keys.session_info(), b"not cbor at all \xff")
    for d in (a, b):
        wait_hud(d, "refused", lambda v: int(v.split()[0]) >= before + 4, 15, "4 more refused payloads")
        wait_hud(d, "server", lambda v: v == "connected", 5, "still connected")
    assert "(last:" in hud(b, "refused")
    assert live.viewer.proc.poll() is None


def test_viewer_waits_for_a_restarted_server(live):
    a, b = live.pages
    old_session = hud(a, "session")
    senders = [hud(d, "sender") for d in (a, b)]
    live.server.stop()
    # Every control from both pages is in the stopped session's recording.
    rec = next(p for p in (live.tmp / "recordings").glob("*.exrec") if "-clip" not in p.name)
    info = subprocess.run([str(exbody_bin()), "recordings", "inspect", str(rec)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    recorded = next(l for l in info.stdout.splitlines() if l.startswith("senders")).split(":", 1)[1]
    assert all(s in recorded for s in senders), (senders, info.stdout)
    # The clip marked from page A is listed in the session's full recording.
    assert "clips marked: [" in info.stdout, info.stdout
    for d in (a, b):
        wait_hud(d, "server", lambda v: "waiting for server" in v, 15, "the viewer notices the server is gone")
        assert labelled_input(d, "Source").get_attribute("disabled") is not None
    live.server2 = Server(live.zport, live.prefix, live.tmp / "recordings2")
    live.procs.append(live.server2)
    for d in (a, b):
        wait_hud(d, "server", lambda v: v == "connected", 30, "the viewer reconnected")
        wait_hud(d, "session", lambda v: v not in (old_session, "-"), 15, "the new session's id")
    # The new session starts on the built-in source; both pages and the server agree.
    live.watch.wait_state(lambda s: s.source == "builtin" and s.tick > 0, 20, "the new server's states")
    for d in (a, b):
        wait_hud(d, "source", lambda v: v == "builtin", 10, "the new session's source")
    click_button(a, "Pause")
    live.watch.wait_state(lambda s: s.paused, 10, "the new server paused from page A")
    wait_hud(b, "run", lambda v: v == "paused", 10, "page B shows paused")
    assert live.viewer.proc.poll() is None, _logs(live)



def test_replay_is_scrubbed_from_a_page_and_shows_the_recorded_states(live):
    """The server becomes a replay of the committed sample (`exbody replay --publish --hold` on
    the same endpoint, started paused): the pages switch to the replay controls; seeks typed on page A (back,
    then forward) show the recorded state at each tick, bit for bit, on the bus and page B."""
    a, b = live.pages
    live.server2.stop()
    for d in (a, b):
        wait_hud(d, "server", lambda v: "waiting for server" in v, 15, "the live server gone")
    sample = REPO / "recordings" / "samples" / "demo.exrec"
    recorded = exrec.read(sample)
    live.watch.clear()  # from here on, only the replay's states and the controls sent to it
    live.replay = Proc("exbody replay", [str(exbody_bin()), "replay", str(sample), "--publish", "--hold", "--paused",
                                         "--listen", f"tcp/127.0.0.1:{live.zport}", "--prefix", live.prefix])
    live.procs.append(live.replay)
    for d in (a, b):
        wait_hud(d, "replay", lambda v: v.startswith("tick "), 30, "the page shows the replay")
        wait_until(lambda: not button_enabled(d, "Start recording") and labelled_input(d, "Source")
                   .get_attribute("disabled") is not None, 10, "no session controls in a replay")
    for d in (a, b):
        wait_hud(d, "replay", lambda v: v.startswith("tick 0 of 0-") and v.endswith("paused"), 15,
                 "the replay paused at its first tick (--paused)")
    click_button(b, "Play")
    live.watch.wait_control(lambda c: c.command.op == "resume", 10, "play (resume) from page B")
    live.watch.wait_state(lambda s: s.tick > 60, 15, "the replay playing")
    click_button(a, "Pause replay")
    live.watch.wait_control(lambda c: c.command.op == "pause", 10, "pause from page A")
    wait_hud(b, "replay", lambda v: v.endswith("paused"), 15, "page B shows the replay paused")
    paused_at = live.watch.wait_state(lambda s: True, 5, "a replay state").tick
    back = max(1, paused_at // 2)
    forward = min(len(recorded.ticks) - 1, back + 237)
    assert back < paused_at and forward > back
    for target in (back, forward):
        live.watch.clear()
        # Typing seeks (the box's last value reaches the server even when the click overtakes it).
        type_number(a, "Seek to tick", target)
        live.watch.wait_control(lambda c: c.command.op == "seek" and c.command.tick == target, 10,
                                f"seek {target} typed on page A")
        st = live.watch.wait_state(lambda s: s.tick == target, 30, f"the replay's state at tick {target}")
        assert M.encode(st) == M.encode(recorded.state(target)), f"state at tick {target} differs from the recording"
        for d in (a, b):
            wait_hud(d, "replay", lambda v: v.startswith(f"tick {target} of 0-") and v.endswith("paused"), 15,
                     f"the page at tick {target}")
        replies = list(live.session.get(live.keys.session_info(), timeout=5.0))
        info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
        assert info.replay.tick == target and info.replay.paused and info.replay.total_ticks == len(recorded.ticks)
        assert info.replay.first_tick == 0
    # The Seek button seeks the typed tick again: a seek back after a nudge of the slider.
    from selenium.webdriver.common.keys import Keys

    slider_key(a, "Tick", Keys.HOME)
    live.watch.wait_state(lambda s: s.tick == 0, 30, "the replay at tick 0 (slider Home)")
    live.watch.clear()
    click_button(a, "Seek")
    live.watch.wait_control(lambda c: c.command.op == "seek" and c.command.tick == forward, 10,
                            f"Seek (button) to {forward} from page A")
    st = live.watch.wait_state(lambda s: s.tick == forward, 30, f"the replay back at tick {forward}")
    assert M.encode(st) == M.encode(recorded.state(forward))
    # The slider, dragged with the mouse on page A to 40% of its track: the drag is sent as
    # (rate-limited) seeks, the last one where the mouse let go; the thumb stays there.
    last = len(recorded.ticks) - 1

    def seeks():
        with live.watch.lock:
            return [c.command.tick for c in live.watch.controls if c.command.op == "seek"]

    # A drag planned while the thumb is still catching up with the server's tick starts from a
    # stale position and lands elsewhere (the harness's race, not the viewer's): up to three
    # drags, each judged on where its own seeks end.
    tries = []
    for _ in range(3):
        live.watch.clear()
        slider_drag(a, "Tick", 0.4)
        wait_until(seeks, 10, "seeks from the slider drag")
        seen, quiet_since = len(seeks()), time.monotonic()
        while time.monotonic() - quiet_since < 2.0:  # settled: no new seek for 2 s
            time.sleep(0.1)
            if len(seeks()) != seen:
                seen, quiet_since = len(seeks()), time.monotonic()
        final = seeks()[-1]
        tries.append(seeks())
        if abs(final - 0.4 * last) <= 0.05 * last:
            break
        print(f"slider drag landed at {final} (seeks {seeks()}): dragging again")
    assert abs(final - 0.4 * last) <= 0.05 * last, f"drag to 40% of {last} ticks sought {tries}"
    st = live.watch.wait_state(lambda s: s.tick == final, 30, f"the replay at the dragged-to tick {final}")
    assert M.encode(st) == M.encode(recorded.state(final))
    wait_hud(b, "replay", lambda v: v.startswith(f"tick {final} of"), 15, f"page B at the dragged-to tick {final}")
    wait_until(lambda: slider_thumb_value(a, "Tick") == final, 10, f"page A's thumb at {final}")
    # The slider, from the keyboard on page B: End shows the last tick.
    live.watch.clear()
    slider_key(b, "Tick", Keys.END)
    live.watch.wait_control(lambda c: c.command.op == "seek" and c.command.tick == last, 10, "a slider seek to the end")
    st = live.watch.wait_state(lambda s: s.tick == last, 30, "the replay's last state")
    assert M.encode(st) == M.encode(recorded.state(last))
    # Speed and play from page B: at the end, play starts again from the first tick, 4x faster.
    choose(b, "Speed", "4x")
    live.watch.wait_control(lambda c: c.command.op == "set_speed" and c.command.factor == 4.0, 10, "4x from page B")
    with live.watch.lock:
        live.watch.states.clear()  # from here on, only states sent after Play
    click_button(b, "Play")
    live.watch.wait_state(lambda s: s.tick < 100, 15, "the replay playing again from the start")
    live.watch.wait_state(lambda s: s.tick > forward + 20, 15, "the replay playing on")
    wait_hud(a, "replay", lambda v: "4x, playing" in v, 15, "page A shows 4x, playing")
    st = live.watch.wait_state(lambda s: s.tick > forward + 20, 5, "a later state")
    assert M.encode(st) == M.encode(recorded.state(st.tick))
    assert live.viewer.proc.poll() is None, _logs(live)
