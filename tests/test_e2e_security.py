"""End to end: the server on TLS with user/password authentication and access control, made
by ``server/config/make_secure_config.py``, over real zenoh on loopback.

One server (``--config server.json5``, listening on ``tls/127.0.0.1:<port>`` only, source
``pose``), then, in file order:

- a. a viewer (role ``viewer``) receives the twin state over TLS;
- b. a source (role ``source``, ``human_pose_source.py --zenoh-config``) drives the twin;
- c. a peer without credentials (TLS, trusted CA, no user) gets nothing in: its human frames
  create no source and its ``shutdown`` does not stop the server; a plain TCP peer cannot even
  reach the server;
- d. a viewer's ``estop`` and ``shutdown``, and a source's ``shutdown``, are dropped by the
  access rules (the twin keeps tracking, the server keeps running);
- e. the operator's ``estop`` stands the twin, its ``release`` resumes tracking.

Needs the ``openssl`` command (certificates are made per test session, never committed).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import REPO, M, Server, StateWatch, free_port  # noqa: E402

import zenoh  # noqa: E402

sys.path.insert(0, str(REPO / "server" / "config"))
import make_secure_config  # noqa: E402

PUBLISHER = REPO / "motion_sources" / "human_pose_source.py"
SOURCE = "pose"


def open_as(cfg: Path) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(cfg)))


def control(session: zenoh.Session, srv: Server, sender: str, seq: int, cmd) -> None:
    session.put(srv.keys.control(), M.encode(M.Control(sender=sender, seq=seq, command=cmd)))


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    if not shutil.which("openssl"):
        msg = "the openssl command is needed for the TLS tests (apt-get install openssl)"
        if __import__("os").environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    # The Server helper's prefix, known before it starts (the ACL rules name it).
    prefix = f"e2e{__import__('os').getpid()}"
    out = tmp / "secure"
    make_secure_config.make(out, prefix, "localhost", "127.0.0.1", f"tls/127.0.0.1:{port}", 2)
    srv = Server(tmp, zport=port, listen=f"tls/127.0.0.1:{port}",
                 extra_args=["--config", str(out / "server.json5"), "--no-viewer", "--source", SOURCE])
    assert srv.prefix == prefix
    viewer = open_as(out / "client-viewer.json5")
    states = StateWatch(viewer, srv.keys.twin_state())
    yield srv, out, viewer, states
    states.sub.undeclare()
    viewer.close()
    srv.stop()


def publish_wave(srv: Server, cfg: Path, seconds: float, source: str = SOURCE) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(PUBLISHER), "--zenoh-config", str(cfg), "--prefix", srv.prefix, "--source", source,
         "--rate", "30", "--motion", "wave", "--seconds", str(seconds)],
        capture_output=True, text=True, timeout=60)


def test_a_a_viewer_reads_the_twin_over_tls(secure):
    srv, _, _, states = secure
    st = states.wait_for(lambda s: True, 30, "a twin state over TLS")
    assert st.source == SOURCE, st


def test_b_an_authorised_source_drives_the_twin(secure):
    srv, out, _, states = secure
    t0 = time.monotonic()
    r = publish_wave(srv, out / "client-source.json5", 3.0)
    assert r.returncode == 0, r.stdout + r.stderr
    tracking = [s for s in states.states[-200:] if s.reference_mode == "tracking" and s.source == SOURCE]
    assert tracking, f"the source's frames did not reach the twin (modes {sorted({s.reference_mode for s in states.states[-200:]})})\n{srv.log()}"
    assert time.monotonic() - t0 < 60


def test_c_peers_without_credentials_get_nothing_in(secure, tmp_path):
    srv, out, viewer, states = secure
    # TLS with the right CA, no user/password.
    anon_cfg = make_secure_config.client_config(out, f"tls/localhost:{srv.zport}", "", "")
    del anon_cfg["transport"]["auth"]
    anon_path = tmp_path / "anon.json5"
    make_secure_config.write_json(anon_path, anon_cfg)
    r = publish_wave(srv, anon_path, 2.0, source="intruder")
    # It may fail to connect or publish into the void; either way nothing arrives.
    try:
        anon = open_as(anon_path)
        control(anon, srv, "intruder", 1, M.ControlCommand.shutdown())
        time.sleep(1.0)
        anon.close()
    except Exception as e:  # noqa: BLE001 - refusing the session is a pass too
        print(f"anonymous session refused: {e}")
    # A plain TCP peer: the server listens on TLS only.
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{srv.zport}"]')
    conf.insert_json5("listen/endpoints", "[]")
    plain = zenoh.open(conf)
    control(plain, srv, "plain", 1, M.ControlCommand.shutdown())
    plain.put(srv.keys.human("plain"), M.encode(M.sample_human_pose_frame()))
    time.sleep(1.0)
    plain.close()
    assert srv.proc.poll() is None, f"an unauthenticated shutdown stopped the server\n{srv.log()}"
    info = M.decode(bytes(list(viewer.get(srv.keys.session_info(), timeout=10.0))[0].ok.payload.to_bytes()), M.SessionInfo)
    assert "intruder" not in info.sources and "plain" not in info.sources, info.sources
    print(f"anonymous publisher exit {r.returncode}; sources {info.sources}")


def test_d_viewers_and_sources_cannot_send_controls(secure):
    srv, out, viewer, states = secure
    control(viewer, srv, "viewer", 1, M.ControlCommand.estop())
    control(viewer, srv, "viewer", 2, M.ControlCommand.shutdown())
    src = open_as(out / "client-source.json5")
    control(src, srv, "source", 1, M.ControlCommand.estop())
    control(src, srv, "source", 2, M.ControlCommand.shutdown())
    time.sleep(1.5)
    src.close()
    assert srv.proc.poll() is None, f"a viewer's or source's shutdown stopped the server\n{srv.log()}"
    recent = states.states[-25:]
    assert recent and all("e-stop" not in (s.reference_mode or "") for s in recent), \
        sorted({s.reference_mode for s in recent})
    assert not any("e-stop" in l for l in srv.lines), "\n".join(l for l in srv.lines if "e-stop" in l)


def test_e_the_operator_estops_and_releases(secure):
    srv, out, _, states = secure
    op = open_as(out / "client-operator.json5")
    try:
        control(op, srv, "operator", 1, M.ControlCommand.estop())
        states.wait_for(lambda s: "e-stop" in (s.reference_mode or ""), 10, "the operator's e-stop")
        control(op, srv, "operator", 2, M.ControlCommand.release())
        states.wait_for(lambda s: "e-stop" not in (s.reference_mode or ""), 10, "the operator's release")
    finally:
        op.close()
    assert srv.proc.poll() is None
