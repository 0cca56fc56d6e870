"""zenoh on a loopback TCP port: two Python sessions, the echo peer, the builtin source."""

import json
import queue
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import exbody_msgs as M

zenoh = pytest.importorskip("zenoh")

REPO_ROOT = Path(__file__).resolve().parents[2]
ECHO_PEER = REPO_ROOT / "tests" / "python" / "echo_peer.py"
BUILTIN_SOURCE = REPO_ROOT / "motion_sources" / "builtin_source.py"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_session(listen=(), connect=()):
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(config)


@pytest.fixture
def listener():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = open_session(listen=[endpoint])
    try:
        yield session, endpoint
    finally:
        session.close()


def subscribe(session, key):
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    return sub, q


def test_two_sessions_exchange_a_motion_frame(listener):
    a, endpoint = listener
    b = open_session(connect=[endpoint])
    try:
        sub, q = subscribe(b, "test/motion/*")
        msg = M.sample_motion_frame()
        payload = M.encode(msg)
        # The subscription reaches `a` asynchronously: put until it arrives.
        deadline = time.monotonic() + 10.0
        got = None
        while got is None and time.monotonic() < deadline:
            a.put("test/motion/builtin", payload)
            try:
                got = q.get(timeout=0.1)
            except queue.Empty:
                pass
        assert got is not None, "no sample within 10 s"
        key, data = got
        assert key == "test/motion/builtin"
        assert data == payload
        assert M.decode(data, M.MotionFrame) == msg
        sub.undeclare()
    finally:
        b.close()


def _drain(q: queue.Queue, n: int, timeout: float) -> list:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            out.append(q.get(timeout=left))
        except queue.Empty:
            break
    return out


def test_echo_peer_round_trip(listener):
    session, endpoint = listener
    prefix = f"rt{free_port()}"
    _, ready = subscribe(session, f"{prefix}/rt/ready")
    _, back = subscribe(session, f"{prefix}/rt/back/*")
    _, err = subscribe(session, f"{prefix}/rt/err")
    messages = M.sample_messages()
    proc = subprocess.Popen(
        [sys.executable, str(ECHO_PEER), "--connect", endpoint, "--prefix", prefix,
         "--count", str(len(messages) + 1), "--timeout-secs", "15"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        assert _drain(ready, 1, 15.0), "echo peer never said ready"
        for i, m in enumerate(messages):
            session.put(f"{prefix}/rt/out/{i}", M.encode(m))
        session.put(f"{prefix}/rt/out/bad", M.encode(M.replace(M.sample_motion_frame(), source="")))
        replies = _drain(back, len(messages), 15.0)
        errors = _drain(err, 1, 15.0)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert [k for k, _ in replies] == [f"{prefix}/rt/back/{type(m).KIND}" for m in messages], out
    assert [M.decode(p) for _, p in replies] == messages
    assert [p for _, p in replies] == [M.encode(m) for m in messages]
    assert len(errors) == 1 and "source" in errors[0][1].decode()
    assert "done:" in out


def test_echo_peer_times_out(listener):
    _, endpoint = listener
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, str(ECHO_PEER), "--connect", endpoint, "--prefix", "nobody",
         "--count", "1", "--timeout-secs", "1"],
        capture_output=True, text=True, timeout=20,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "timeout" in proc.stdout
    assert time.monotonic() - t0 < 15


def test_builtin_source_publishes(listener):
    session, endpoint = listener
    prefix = f"src{free_port()}"
    _, q = subscribe(session, M.Keys(prefix).motion_all())
    proc = subprocess.Popen(
        [sys.executable, str(BUILTIN_SOURCE), "--connect", endpoint, "--prefix", prefix,
         "--source", "builtin_py", "--rate-hz", "50", "--duration-secs", "1.5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    frames = []
    while True:
        try:
            key, payload = q.get_nowait()
        except queue.Empty:
            break
        assert key == f"{prefix}/motion/builtin_py"
        frames.append(M.decode(payload, M.MotionFrame))
    # Frames sent before the route was up may be lost; the rest arrive in order.
    assert len(frames) >= 20, out
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    # Stamps are program time on the 50 Hz grid, 0 .. 1.5 s inclusive (a frame is only
    # skipped, never bunched, if the publisher falls behind on a loaded machine).
    stamps = [f.stamp_secs for f in frames]
    assert stamps == sorted(set(stamps))
    assert all(s == round(s * 50.0) / 50.0 for s in stamps)  # k / rate, exactly
    assert stamps[-1] == 75 / 50.0 == 1.5
    for f in frames:
        assert f.source == "builtin_py" and f.label == "idle"
        assert f.root_quat_wxyz == [1.0, 0.0, 0.0, 0.0]
        assert f.root_pos_m[:2] == [0.0, 0.0] and f.root_pos_m[2] == 0.8
        # The program stands in place (zero root velocity) and sends its own look-ahead.
        assert f.root_lin_vel_mps == [0.0, 0.0, 0.0] and f.keypoints_m is None
        assert [a.dt_secs for a in f.lookahead] == [0.02, 0.1]
    assert f"stopped after {seqs[-1] + 1} frames" in out


def test_builtin_source_stops_on_sigterm(listener):
    _, endpoint = listener
    proc = subprocess.Popen(
        [sys.executable, str(BUILTIN_SOURCE), "--connect", endpoint, "--prefix", "sig",
         "--rate-hz", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        # Wait for the first status line (one per second) then stop it.
        line = ""
        deadline = time.monotonic() + 15
        while "seq=" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "seq=" in line, line
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert "stopped after" in out


def test_builtin_source_reports_its_health(listener):
    """A SourceHealth about once a second while it runs (running, ~50 fps), and a last one
    that says it ended."""
    session, endpoint = listener
    prefix = f"hl{free_port()}"
    _, q = subscribe(session, M.Keys(prefix).health_all())
    proc = subprocess.run(
        [sys.executable, str(BUILTIN_SOURCE), "--connect", endpoint, "--prefix", prefix,
         "--source", "builtin_py", "--rate-hz", "50", "--duration-secs", "3.2"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    reports = []
    while True:
        try:
            key, payload = q.get_nowait()
        except queue.Empty:
            break
        assert key == f"{prefix}/health/builtin_py"
        reports.append(M.decode(payload, M.SourceHealth))
    assert len(reports) >= 3, reports
    running = [r for r in reports if r.state == "running"]
    # Frames published since the last report (50 Hz here; a loaded machine skips some, counted as drops).
    assert running and all(10.0 < r.fps < 60.0 for r in running[1:]), [(r.state, r.fps) for r in reports]
    assert all(r.latency_ms is not None and r.latency_ms >= 0.0 for r in running)
    assert reports[-1].state == "ended"
    assert [r.seq for r in reports] == list(range(reports[0].seq, reports[0].seq + len(reports)))
