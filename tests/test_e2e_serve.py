"""End to end: the real server binary, a real zenoh session on loopback, the Python source,
the rerun web viewer in headless Chromium, and the .rrd it leaves behind.

One server runs for the whole module; the tests run in file order and the last one stops it
with Ctrl-C (SIGINT) and verifies the recording with the rerun CLI.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "motion_sources"))
sys.path.insert(0, str(REPO / "tests"))

import exbody_msgs as M  # noqa: E402
import zenoh  # noqa: E402
from exrec import exbody_bin  # noqa: E402,F401  (one definition; other tests import it from here)

ARTIFACTS = REPO / "tests" / "artifacts"
TWIN_RGB = (235, 125, 40)  # server/exbody/src/viewer.rs TWIN_RGBA




def require(paths: list[Path], what: str) -> None:
    """Skips (or, with EXBODY_REQUIRE_SHARED=1, fails) when a file the test needs is missing;
    fails when the server binary is (every e2e test needs it)."""
    missing = [str(p) for p in paths if not Path(p).exists()]
    if missing:
        msg = f"{what} not found: {', '.join(missing)} (run ./dev setup; ../shared for the data)"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")


_HANDED_OUT: set[int] = set()


def free_port() -> int:
    """A loopback port free now, below the kernel's ephemeral range (32768-60999 here): a port
    the kernel hands out (bind to 0) can be taken by any outgoing connection before the server
    under test binds it, which once failed a test with "Address already in use". Never the same
    port twice in one test process."""
    import random

    for _ in range(200):
        port = random.randint(20000, 32000)
        if port in _HANDED_OUT:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``exbody serve`` on free ports; ``listen``: its zenoh endpoint (default plain TCP on
    ``zport``; the security tests give a ``tls/`` one); ``wrapper``: a command it runs under
    (``["ip", "netns", "exec", NS]``: in a network namespace)."""

    def __init__(self, tmp: Path, extra_args: list[str] | None = None, zport: int | None = None,
                 listen: str | None = None, wrapper: list[str] | None = None):
        self.zport, self.web, self.grpc = zport or free_port(), free_port(), free_port()
        self.rec_dir = tmp / "recordings"
        self.prefix = f"e2e{os.getpid()}"
        self.keys = M.Keys(self.prefix)
        self.lines: list[str] = []
        self.url: str | None = None
        self.ready = False
        binary = exbody_bin()
        assert binary.exists(), f"{binary} missing: build with ./dev setup"
        self.proc = subprocess.Popen(
            [*(wrapper or []), str(binary), "serve", "--listen", listen or f"tcp/127.0.0.1:{self.zport}", "--prefix", self.prefix,
             "--web-port", str(self.web), "--grpc-port", str(self.grpc), "--recordings-dir", str(self.rec_dir),
             *(extra_args or [])],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        deadline = time.time() + 120
        while not self.ready:
            assert self.proc.poll() is None, "server exited:\n" + "\n".join(self.lines)
            assert time.time() < deadline, "the server did not start:\n" + "\n".join(self.lines)
            time.sleep(0.1)

    def _read(self):
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if "browser viewer:" in line:
                self.url = line.split("browser viewer:", 1)[1].strip()
            if "Ctrl-C to stop" in line:
                self.ready = True

    def log(self) -> str:
        return "\n".join(self.lines[-60:])

    def stop(self, timeout: float = 30.0) -> None:
        """SIGINT (the recorder writes its footer), then SIGKILL if it has not exited."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def zenoh_session(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    return zenoh.open(conf)


class StateWatch:
    """Latest decoded TwinState messages, collected by a subscriber."""

    def __init__(self, session: zenoh.Session, key: str):
        self.states: list = []
        self.errors: list[str] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        try:
            st = M.decode(bytes(sample.payload.to_bytes()), M.TwinState)
        except M.SchemaError as e:  # pragma: no cover - would fail the test below
            self.errors.append(str(e))
            return
        with self.lock:
            self.states.append(st)

    def wait_for(self, pred, timeout: float, what: str):
        deadline = time.time() + timeout
        while time.time() < deadline:
            with self.lock:
                for st in reversed(self.states):
                    if pred(st):
                        return st
            time.sleep(0.05)
        last = self.states[-1] if self.states else None
        raise AssertionError(f"timed out waiting for {what}; last state: {last}")

    def latest(self):
        with self.lock:
            return self.states[-1] if self.states else None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("serve"))
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def bus(server):
    s = zenoh_session(server.zport)
    watch = StateWatch(s, server.keys.twin_state())
    yield s, watch
    watch.sub.undeclare()
    s.close()


def test_twin_state_streams_and_moves(server, bus):
    _, watch = bus
    first = watch.wait_for(lambda st: True, 30, "any twin state")
    later = watch.wait_for(lambda st: st.tick >= first.tick + 100, 30, "100 more ticks")
    assert not watch.errors
    assert later.source == "builtin" and later.controller == "reference_pd"
    # The built-in program moves the arms within its first seconds; the twin follows.
    moved = max(abs(a - b) for a, b in zip(first.joint_pos_rad, later.joint_pos_rad))
    assert moved > 0.01, f"joints barely moved: {moved}"
    assert not later.fallen and later.base_pos_m[2] > 0.6
    # 50 Hz: ticks advance with wall time (loosely: the machine may be loaded).
    t0, k0 = time.time(), watch.latest().tick
    time.sleep(2.0)
    rate = (watch.latest().tick - k0) / (time.time() - t0)
    assert 35 < rate < 60, f"tick rate {rate:.1f} Hz"


def test_session_info_answers_queries(server, bus):
    s, _ = bus
    replies = list(s.get(server.keys.session_info(), timeout=10.0))
    assert replies, "no reply to the session info query"
    info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
    assert info.joint_names == list(M.EXBODY2_JOINTS)
    assert info.control_hz == 50.0 and info.physics_hz == 500.0
    assert info.viewer_url == server.url
    assert info.recording_path and info.recording_path.endswith(".exrec")


def test_bad_payloads_are_counted_and_the_loop_keeps_running(server, bus):
    s, watch = bus
    before = watch.wait_for(lambda st: True, 10, "a state")
    good = M.sample_motion_frame()
    nan = M.replace(good, joint_pos_rad=[math.nan] + good.joint_pos_rad[1:])
    short = M.replace(good, joint_pos_rad=good.joint_pos_rad[:22])
    key = server.keys.motion("junk")
    payloads = [b"\x00\x01garbage", M.encode(nan), M.encode(short), M.encode(good)[:15], b""]
    for p in payloads:
        s.put(key, p)
    s.put(server.keys.control(), b"not a control")
    st = watch.wait_for(lambda st: st.rejected_msgs >= before.rejected_msgs + 6, 10, "6 rejections counted")
    after = watch.wait_for(lambda x: x.tick > st.tick + 25, 10, "ticks after the bad input")
    assert after.source == "builtin" and not after.fallen
    assert server.proc.poll() is None
    assert any("refused payload" in line for line in server.lines), "rejection logged:\n" + server.log()


def test_python_source_drives_the_twin_and_its_silence_is_survived(server, bus):
    s, watch = bus
    src = subprocess.Popen(
        [sys.executable, str(REPO / "motion_sources" / "builtin_source.py"), "--connect",
         f"tcp/127.0.0.1:{server.zport}", "--prefix", server.prefix, "--source", "builtin_py"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        time.sleep(1.0)
        s.put(server.keys.control(), M.encode(M.Control(sender="e2e", seq=1, command=M.ControlCommand.select_source("builtin_py"))))
        st = watch.wait_for(lambda x: x.source == "builtin_py" and x.label is not None, 20, "the Python source active")
        # The reference the twin tracks is the Python program's frame.
        assert len(st.ref_joint_pos_rad) == 23
        replies = list(s.get(server.keys.session_info(), timeout=10.0))
        info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
        assert "builtin_py" in info.sources and info.active_source == "builtin_py"
    finally:
        src.send_signal(signal.SIGINT)
        src.wait(timeout=10)
    # The source stopped: the server holds its last frame and keeps ticking.
    k = watch.latest().tick
    watch.wait_for(lambda x: x.tick > k + 50, 10, "ticks after the source stopped")
    assert server.proc.poll() is None
    assert any("silent" in line for line in server.lines), server.log()
    s.put(server.keys.control(), M.encode(M.Control(sender="e2e", seq=2, command=M.ControlCommand.select_source("builtin"))))
    watch.wait_for(lambda x: x.source == "builtin", 10, "back to the built-in source")


def test_source_health_reaches_the_session_info_and_the_hud(server, bus):
    """A source's SourceHealth reports are kept by the server, with their age, in
    SessionInfo.source_health; the viser HUD's row says what the report says, and calls a
    source whose reports stopped silent. A report under another source's key is refused."""
    sys.path.insert(0, str(REPO))
    from web.exbody_viser import hud

    s, watch = bus

    def info():
        replies = list(s.get(server.keys.session_info(), timeout=10.0))
        return M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)

    def report(state: str, seq: int, source: str = "cam_h", key_source: str | None = None) -> None:
        h = M.SourceHealth(source=source, seq=seq, stamp_secs=time.time(), state=state, fps=24.5, latency_ms=31.0,
                           drops=3, detail="dropped: no_person 3")
        s.put(server.keys.health(key_source or source), M.encode(h, check=True))

    before = watch.wait_for(lambda st: True, 10, "a state")
    report("running", 0)
    deadline = time.monotonic() + 10
    seen = []
    while time.monotonic() < deadline and not seen:
        seen = [h for h in info().source_health if h.health.source == "cam_h"]
        time.sleep(0.2)
    assert seen, "the report is in SessionInfo.source_health"
    h = seen[0]
    assert (h.health.state, h.health.fps, h.health.drops) == ("running", 24.5, 3) and 0 <= h.age_secs < 5
    text, level = hud.source_health(M.replace(info(), source_health=seen), "cam_h")
    assert text.startswith("running, 24 fps, 31 ms, 3 dropped") and level == "ok", (text, level)
    report("no_person", 1)
    time.sleep(1.5)
    now = [x for x in info().source_health if x.health.source == "cam_h"][0]
    assert now.health.state == "no_person"
    assert hud.source_health(M.replace(info(), source_health=[now]), "cam_h")[1] == "warn"
    # Reports stop: the age grows, and the HUD says so.
    time.sleep(3.5)
    old = [x for x in info().source_health if x.health.source == "cam_h"][0]
    assert old.age_secs > 3.0
    text, level = hud.source_health(M.replace(info(), source_health=[old]), "cam_h")
    assert level == "bad" and "no report for" in text, text
    # Spoofed: cam_h's report on another source's key.
    report("running", 2, key_source="other")
    watch.wait_for(lambda st: st.rejected_msgs > before.rejected_msgs, 10, "the spoofed report refused")
    assert not [x for x in info().source_health if x.health.source == "other"]
    assert hud.source_health(info(), "builtin") == ("no reports", "idle")


def test_browser_viewer_shows_the_robot(server):
    from browser import count_colour, open_browser

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "rerun_viewer.png"
    driver = open_browser()
    try:
        driver.get(server.url)
        deadline, best = time.time() + 120, 0
        while time.time() < deadline:
            time.sleep(3)
            driver.save_screenshot(str(shot))
            best = count_colour(shot, TWIN_RGB)
            if best > 1500:
                break
    finally:
        driver.quit()
    assert best > 1500, f"the robot's colour covers only {best} px of {shot}"


def test_ctrl_c_leaves_a_valid_recording(server):
    assert server.proc.poll() is None, server.log()
    server.proc.send_signal(signal.SIGINT)
    rc = server.proc.wait(timeout=60)
    server.reader.join(timeout=5)
    assert rc == 0, server.log()
    assert len(list(server.rec_dir.glob("*.exrec"))) == 1, "the session recording is written too"
    rrds = list(server.rec_dir.glob("*.rrd"))
    assert len(rrds) == 1, rrds
    assert rrds[0].stat().st_size > 1_000_000, "meshes and ticks were written"
    rerun_cli = Path(sys.executable).parent / "rerun"
    # Streamed without rerun's footer (the chunk index rerun would keep in memory for the whole
    # session), which the server adds when the session ends: without it `rrd verify` fails
    # ("Missing RRD footer"), as it does for a killed session's file.
    out = subprocess.run([str(rerun_cli), "rrd", "verify", str(rrds[0])], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert any("recording written" in line for line in server.lines)
    # What the viewer draws is there, on the tick and sim_time timelines, in chunks of many rows
    # (rows batched per entity; a chunk per row made the file 0.8 MB/s of headers).
    stats = subprocess.run([str(rerun_cli), "rrd", "stats", str(rrds[0])], capture_output=True, text=True, timeout=300)
    assert stats.returncode == 0, stats.stdout + stats.stderr
    text = stats.stdout
    for entity in ("/world/g1/pelvis", "/plots/legs", "/plots/arms", "/plots/waist", "/plots/base/height_m",
                   "/plots/contacts", "/world/reference/skeleton", "/status",
                   # the sources' health (test_source_health_... reports as cam_h)
                   "/sources", "/plots/sources/cam_h"):
        assert any(line.startswith(entity + ":") for line in text.splitlines()), f"{entity} missing:\n{text}"
    index = text.split("Num chunks per index", 1)[1].split("Num chunks per component", 1)[0]
    assert "tick:" in index and "sim_time:" in index, index
    rows = {k.strip(): v.strip() for k, v in (l.split("=", 1) for l in text.splitlines() if "=" in l)}
    assert float(rows["num_rows_avg"].replace(" ", "")) > 5.0, f"rows per chunk: {rows['num_rows_avg']}\n{text}"
    assert any("rerun recording indexed" in line for line in server.lines), "the footer is added at the end"
