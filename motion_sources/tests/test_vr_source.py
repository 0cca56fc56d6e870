"""Unit tests of the VR bridge (motion_sources/vr/vr_source.py): the page's JSON -> VrPoseFrame
(quaternion order, hands not tracked, bad input refused), the bridge's pages, drops, capture
stamps and health, and the process's HTTP side and exit codes. The browser end to end is
tests/test_e2e_vr.py."""

from __future__ import annotations

import json
import math
import re
import shutil
import socket
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "vr"))

import exbody_msgs as M  # noqa: E402
import vr_source as V  # noqa: E402

VR_SOURCE = Path(V.__file__)
POSE = {"pos": [0.1, 1.6, -0.2], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}


def frame(**kw) -> dict:
    msg = {"type": "frame", "seq": 1, "sent_ms": 10.0, "age_ms": 0.0, "head": POSE, "left": None, "right": None,
           "left_stick": [0.0, 0.0], "right_stick": [0.0, 0.0]}
    msg.update(kw)
    return msg


def convert(msg: dict) -> M.VrPoseFrame:
    return V.frame_from_json(msg, source="quest", seq=3, capture_stamp_secs=100.0)


# --------------------------------------------------------------------------------------------
# JSON -> VrPoseFrame
# --------------------------------------------------------------------------------------------


def test_quaternions_are_reordered_from_xyzw_to_wxyz():
    s = math.sin(0.3)
    f = convert(frame(head={"pos": [0.0, 1.7, 0.0], "quat_xyzw": [0.0, s, 0.0, math.cos(0.3)]},
                      right={"pos": [0.2, 1.0, -0.3], "quat_xyzw": [0.5, 0.5, 0.5, 0.5]}))
    assert f.head.quat_wxyz == pytest.approx([math.cos(0.3), 0.0, s, 0.0])
    assert f.right_hand.quat_wxyz == pytest.approx([0.5, 0.5, 0.5, 0.5])
    f = convert(frame(head={"pos": [0.0, 1.7, 0.0], "quat_xyzw": [0.1, 0.2, 0.3, math.sqrt(1 - 0.14)]}))
    assert f.head.quat_wxyz == pytest.approx([math.sqrt(1 - 0.14), 0.1, 0.2, 0.3])
    assert f.head.pos_m == [0.0, 1.7, 0.0]


def test_a_frame_converts_and_survives_the_schema_round_trip():
    f = convert(frame(left={"pos": [-0.2, 1.0, -0.3], "quat_xyzw": [0, 0, 0, 1]}, left_stick=[0.25, -0.75],
                      right_stick=[0.5, 0]))
    assert (f.source, f.seq, f.capture_stamp_secs, f.label) == ("quest", 3, 100.0, None)
    assert f.left_hand.pos_m == [-0.2, 1.0, -0.3] and f.right_hand is None
    assert f.left_stick == [0.25, -0.75] and f.right_stick == [0.5, 0.0]
    assert M.decode(M.encode(f, check=True), M.VrPoseFrame) == f


def test_hands_not_tracked_are_none_and_missing_sticks_are_zero():
    msg = {"type": "frame", "head": POSE}
    f = convert(msg)
    assert f.left_hand is None and f.right_hand is None
    assert f.left_stick == [0.0, 0.0] and f.right_stick == [0.0, 0.0]
    f = convert(frame(left=None, right=None, left_stick=None))
    assert f.left_hand is None and f.right_hand is None and f.left_stick == [0.0, 0.0]


def test_a_nearly_unit_quaternion_is_renormalised_and_a_stick_overshoot_clamped():
    f = convert(frame(head={"pos": [0, 1.6, 0], "quat_xyzw": [0.0, 0.0, 0.0, 1.005]}, left_stick=[1.02, -1.01]))
    assert f.head.quat_wxyz == [1.0, 0.0, 0.0, 0.0]
    assert f.left_stick == [1.0, -1.0]


@pytest.mark.parametrize("msg, why", [
    (frame(head=None), "head: expected an object"),
    (frame(head={"pos": [0, 1.6], "quat_xyzw": [0, 0, 0, 1]}), "head.pos: expected 3 numbers, got 2 values"),
    (frame(head={"pos": [0, 1.6, 0], "quat_xyzw": [0, 0, 1]}), "head.quat_xyzw: expected 4 numbers"),
    (frame(head={"pos": [0, float("nan"), 0], "quat_xyzw": [0, 0, 0, 1]}), "head.pos[1]: not finite"),
    (frame(head={"pos": [0, float("inf"), 0], "quat_xyzw": [0, 0, 0, 1]}), "head.pos[1]: not finite"),
    (frame(head={"pos": [0, "1.6", 0], "quat_xyzw": [0, 0, 0, 1]}), "head.pos[1]: not a number"),
    (frame(head={"pos": [0, True, 0], "quat_xyzw": [0, 0, 0, 1]}), "head.pos[1]: not a number"),
    (frame(head={"pos": [0, 1.6, 0], "quat_xyzw": [0, 0, 0, 2]}), "head.quat_xyzw: norm 2.0000 is not 1"),
    (frame(head={"pos": [0, 1.6, 0], "quat_xyzw": [0, 0, 0, 0]}), "norm 0.0000"),
    (frame(head={"pos": [0, 51.0, 0], "quat_xyzw": [0, 0, 0, 1]}), "farther than 50 m"),
    (frame(right={"pos": [0, 1, 0], "quat_xyzw": [0, 0, 0, float("nan")]}), "right.quat_xyzw[3]: not finite"),
    (frame(left=[0, 1, 0]), "left: expected an object"),
    (frame(left_stick=[2.0, 0.0]), "left_stick[0]: 2.0 is outside [-1, 1]"),
    (frame(right_stick=[0.0]), "right_stick: expected 2 numbers"),
    (frame(right_stick=[0.0, float("nan")]), "right_stick[1]: not finite"),
])
def test_bad_frames_are_refused_with_the_field(msg, why):
    with pytest.raises(V.FrameError, match=re.escape(why)):
        convert(msg)


@pytest.mark.parametrize("data, why", [
    ("not json", "not JSON"),
    ("[1, 2]", "not a JSON object with a `type`"),
    ('{"seq": 1}', "not a JSON object with a `type`"),
    (b"\x00binary", "binary message"),
])
def test_bad_messages_are_refused(data, why):
    with pytest.raises(V.FrameError, match=re.escape(why)):
        V.parse_message(data)


def test_json_nan_literals_parse_and_are_then_refused():
    msg = V.parse_message('{"type": "frame", "head": {"pos": [0, NaN, 0], "quat_xyzw": [0, 0, 0, 1]}}')
    with pytest.raises(V.FrameError, match="not finite"):
        convert(msg)


# --------------------------------------------------------------------------------------------
# The bridge
# --------------------------------------------------------------------------------------------


class Rig:
    def __init__(self):
        self.sent: list[tuple[str, bytes]] = []
        self.logs: list[str] = []
        self.bridge = V.Bridge(source="quest", label="vr", publish=lambda k, b: self.sent.append((k, b)),
                               now_mono=0.0, log=self.logs.append)

    def frames(self) -> list[M.VrPoseFrame]:
        return [M.decode(b, M.VrPoseFrame) for k, b in self.sent if k == "vr"]

    def health(self, mono: float) -> M.SourceHealth:
        self.bridge.publish_health(unix=1000.0 + mono, mono=mono)
        k, b = self.sent[-1]
        assert k == "health"
        return M.decode(b, M.SourceHealth)


def test_the_bridge_publishes_frames_and_reports_its_states():
    r = Rig()
    b = r.bridge
    assert r.health(1.0).state == "no_page"
    pid = b.connect("127.0.0.1:5000")
    assert b.on_message(pid, json.dumps({"type": "hello", "session": "ready"}), unix=1001.5, mono=1.5) == [
        {"type": "status", "source": "quest", "active": True}]
    assert r.health(2.0).state == "no_session"
    b.on_message(pid, json.dumps({"type": "session", "state": "started"}), unix=1002.0, mono=2.0)
    replies = []
    for k in range(90):
        t = 2.0 + k / 90
        replies += b.on_message(pid, json.dumps(frame(seq=k, sent_ms=1000 * t)), unix=1000.0 + t, mono=t)
    h = r.health(3.0)
    assert h.state == "running" and h.fps == pytest.approx(90.0) and h.drops == 0 and h.latency_ms is not None
    assert h.source == "quest" and h.seq == 2  # the third report
    frames = r.frames()
    assert [f.seq for f in frames] == list(range(90)) and all(f.label == "vr" for f in frames)
    # An ack every 0.5 s, echoing the page's send time (the page's round trip).
    assert [a["type"] for a in replies] == ["ack"] * 2 and replies[0]["sent_ms"] == 2000.0
    assert r.health(3.6).state == "stalled"  # a session, no frames for 0.5 s
    b.on_message(pid, json.dumps({"type": "session", "state": "ended", "detail": "the XR session ended"}),
                 unix=1003.7, mono=3.7)
    h = r.health(4.0)
    assert h.state == "session_ended" and h.fps == 0.0 and h.latency_ms is None
    assert "the XR session ended" in h.detail
    b.disconnect(pid)
    assert r.health(5.0).state == "no_page"
    b.stopping = True
    assert r.health(5.5).state == "stopped"
    assert any("state session_ended -> no_page" in line for line in r.logs), r.logs


def test_capture_stamps_take_off_the_page_age_and_half_the_round_trip_and_increase():
    r = Rig()
    b = r.bridge
    pid = b.connect("p")
    b.on_message(pid, json.dumps(frame(age_ms=4.0)), unix=500.0, mono=1.0, rtt_secs=0.010)
    b.on_message(pid, json.dumps(frame(age_ms=1e9)), unix=500.01, mono=1.01)  # clamped to 1 s
    b.on_message(pid, json.dumps(frame(age_ms=-5)), unix=500.02, mono=1.02, rtt_secs=-1.0)
    b.on_message(pid, json.dumps(frame(age_ms="x")), unix=500.03, mono=1.03)
    stamps = [f.capture_stamp_secs for f in r.frames()]
    assert stamps[0] == pytest.approx(500.0 - 0.004 - 0.005)
    assert stamps[1] == pytest.approx(stamps[0] + 1e-6)  # 499.01 would go back in time
    assert stamps[2] == pytest.approx(500.02) and stamps[3] == pytest.approx(500.03)


def test_bad_messages_are_drops_logged_at_most_every_5_s_and_the_bridge_goes_on():
    r = Rig()
    b = r.bridge
    pid = b.connect("p")
    for k in range(20):
        assert b.on_message(pid, "garbage", unix=100.0 + k / 10, mono=k / 10) == []
    b.on_message(pid, json.dumps(frame(head={"pos": [0, 1, 0], "quat_xyzw": [0, 0, 0, 3]})), unix=103.0, mono=3.0)
    b.on_message(pid, json.dumps({"type": "nope"}), unix=106.0, mono=6.0)
    b.on_message(pid, json.dumps(frame()), unix=106.1, mono=6.1)
    assert b.stats.drops == 22 and b.stats.published == 1
    drop_logs = [line for line in r.logs if line.startswith("dropped")]
    assert len(drop_logs) == 2, drop_logs
    assert "dropped 1 message(s)" in drop_logs[0]
    assert "dropped 21 message(s)" in drop_logs[1] and "unknown message type `nope`" in drop_logs[1]
    h = r.health(6.5)
    assert h.drops == 22 and "last drop: unknown message type" in h.detail
    assert len(h.detail.encode()) <= M.MAX_HEALTH_TEXT


def test_one_page_drives_a_second_is_ignored_until_the_first_goes_silent():
    r = Rig()
    b = r.bridge
    a, c = b.connect("a"), b.connect("c")
    b.on_message(a, json.dumps(frame(head={"pos": [1, 1, 1], "quat_xyzw": [0, 0, 0, 1]})), unix=10.0, mono=1.0)
    assert b.on_message(c, json.dumps(frame()), unix=10.1, mono=1.1) == [
        {"type": "status", "source": "quest", "active": False}]
    assert b.on_message(c, json.dumps(frame()), unix=10.2, mono=1.2) == []
    assert b.stats.ignored == 2 and len(r.frames()) == 1
    b.on_message(c, json.dumps(frame(head={"pos": [2, 2, 2], "quat_xyzw": [0, 0, 0, 1]})), unix=11.0, mono=2.0)
    assert [f.head.pos_m[0] for f in r.frames()] == [1.0, 2.0] and b.driver == c
    b.disconnect(c)
    b.on_message(a, json.dumps(frame()), unix=11.1, mono=2.1)  # the driver left: the other one drives
    assert len(r.frames()) == 3 and b.driver == a


def test_a_message_from_a_page_that_left_is_ignored():
    r = Rig()
    pid = r.bridge.connect("p")
    r.bridge.disconnect(pid)
    assert r.bridge.on_message(pid, json.dumps(frame()), unix=1.0, mono=1.0) == []
    assert r.frames() == [] and r.bridge.stats.drops == 0


# --------------------------------------------------------------------------------------------
# The process: static files, config, exit codes
# --------------------------------------------------------------------------------------------


def _run(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(VR_SOURCE), *args], capture_output=True, text=True, timeout=timeout)


def test_a_port_in_use_exits_2_with_a_message():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = _run("--port", str(port))
    assert out.returncode == 2, out.stderr
    assert f"port {port} on 127.0.0.1 is in use" in out.stderr, out.stderr


def test_a_missing_certificate_exits_2(tmp_path):
    out = _run("--cert", str(tmp_path / "c.pem"), "--key", str(tmp_path / "k.pem"))
    assert out.returncode == 2 and f"certificate not found: {tmp_path / 'c.pem'}" in out.stderr, out.stderr
    out = _run("--cert", str(tmp_path / "c.pem"))
    assert out.returncode == 2 and "--cert and --key go together" in out.stderr, out.stderr


def test_one_port_serves_the_page_its_config_and_the_websocket():
    from websockets.sync.client import connect

    proc, url = _start("--viewer-url", "http://v.example/x", "--health-every", "0.2")
    try:
        page = urllib.request.urlopen(url, timeout=5).read().decode()
        assert "Enter VR" in page and 'src="webxr.js"' in page
        js = urllib.request.urlopen(url + "webxr.js", timeout=5)
        assert js.headers["Content-Type"].startswith("text/javascript") and b"requestSession" in js.read()
        cfg = json.loads(urllib.request.urlopen(url + "config.json", timeout=5).read())
        assert cfg == {"source": "quest", "viewer_url": "http://v.example/x", "label": None, "ws_path": "/ws"}
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(url + "../../etc/passwd", timeout=5)
        assert e.value.code == 404
        with connect(url.replace("http://", "ws://") + "ws", open_timeout=5) as ws:
            ws.send(json.dumps({"type": "hello", "session": "ready"}))
            assert json.loads(ws.recv(timeout=5)) == {"type": "status", "source": "quest", "active": True}
    finally:
        proc.send_signal(2)
        rest = proc.communicate(timeout=20)[1]
    assert proc.returncode == 0, rest
    assert "stopped after 0 frames published, 0 drops" in rest, rest


def _start(*args: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, str(VR_SOURCE), "--port", "0", *args], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if m := re.search(r"VR page: (https?://127\.0\.0\.1:\d+/)", line):
            return proc, m.group(1)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"no page URL logged: {proc.communicate(timeout=10)[1]}")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl (to make a test certificate) is not installed")
def test_with_a_certificate_it_serves_https_and_wss(tmp_path):
    from websockets.sync.client import connect

    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-keyout", str(key),
                    "-out", str(cert), "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=60)
    proc, url = _start("--cert", str(cert), "--key", str(key))
    try:
        assert url.startswith("https://"), url
        ctx = ssl.create_default_context(cafile=str(cert))
        assert "Enter VR" in urllib.request.urlopen(url, timeout=5, context=ctx).read().decode()
        with connect(url.replace("https://", "wss://") + "ws", ssl=ctx, open_timeout=5) as ws:
            ws.send(json.dumps({"type": "hello", "session": "ready"}))
            assert json.loads(ws.recv(timeout=5))["type"] == "status"
    finally:
        proc.send_signal(2)
        rest = proc.communicate(timeout=20)[1]
    assert proc.returncode == 0, rest
