"""End to end: faults of the server's surroundings, injected into a running ``exbody serve``
(the real binary, real zenoh, real files; needs root for tmpfs mounts and network namespaces,
skipped without it, failed instead with EXBODY_REQUIRE_SHARED=1 as in CI):

- a. the disk fills while recording (a tmpfs, then a ballast file leaving 400 kB): the loop
  keeps ticking and the part recorded before replays bit for bit; the log says at the time
  that the ``.exrec`` stopped because the disk is full, and a disk too small for the
  ``.rrd``'s meshes does not hang the start (the server ticks, or exits with the reason);
- b. the network between two hosts cut and restored: two network namespaces joined by a veth
  pair (10.213.0.1/30 the server, .2 the source and an operator's control sender), the link
  set down for 12 s (past zenoh's 10 s lease: the sessions close and reconnect), then for
  4 s (TCP holds the connections): the twin stands during each cut (dead-man's rule),
  frames drive it again after the reconnect, and each control is applied at most once
  (exactly once when the connection survives). After a 4 s cut the source drives the twin
  again (its backlog arrives, then frames seconds newer: a clock that jumped, taken once it
  holds);
- c. viewers that vanish mid-stream: a headless Chromium with the rerun web viewer and the
  viser page open, killed with SIGKILL, then the viser app (a zenoh twin-state subscriber)
  killed the same way: the loop keeps its rate, nothing panics, the recording is whole;
- d. a policy's ONNX file truncated, then overwritten with another model, while it runs: the
  loaded policy keeps driving the twin (a switch away and back reuses it), the recording's
  header holds the hash of the file as it was loaded, and the replay (the one path that
  reads the files again) refuses the damaged file with the reason, warns of the other model,
  and replays bit for bit once the file is back.

Times are wall-clock times of this process mapped to ticks through the recording's start
(tick k at ``started_unix_secs + k / 50``); the bounds allow for a loaded 2-core machine.
"""

from __future__ import annotations

import collections
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import REPO, M, Server, StateWatch, exbody_bin, free_port, require, zenoh_session  # noqa: E402
from training_support import missing_prerequisite  # noqa: E402
from web_harness import Proc, wait_until  # noqa: E402

import exrec  # noqa: E402

ANSI = re.compile(r"\x1b\[[0-9;]*m")
DRIVEN = ("tracking", "blending")  # reference modes in which the source drives the twin
STANDING = ("standing (source silent)", "e-stop (standing)")


def plain(lines: list[str]) -> list[str]:
    return [ANSI.sub("", line) for line in lines]


def run_bin(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(exbody_bin()), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


def need_root(what: str) -> None:
    if os.geteuid() != 0:
        missing_prerequisite(f"{what} needs root (tmpfs mounts, network namespaces)")


def sh(*argv: str) -> None:
    """Runs a setup command; its failure is a missing prerequisite (no tmpfs, no netns)."""
    r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        missing_prerequisite(f"`{' '.join(argv)}` failed: {r.stderr.strip() or r.stdout.strip()}")


class TimedWatch(StateWatch):
    """A StateWatch that also keeps when each state arrived (monotonic seconds)."""

    def __init__(self, session, key: str):
        self.arrivals: list[tuple[float, int]] = []
        super().__init__(session, key)

    def _on(self, sample):
        try:
            st = M.decode(bytes(sample.payload.to_bytes()), M.TwinState)
        except M.SchemaError as e:  # pragma: no cover
            self.errors.append(str(e))
            return
        with self.lock:
            self.states.append(st)
            self.arrivals.append((time.monotonic(), st.tick))

    def ticks_between(self, t0: float, t1: float) -> list[int]:
        with self.lock:
            return [k for t, k in self.arrivals if t0 <= t <= t1]

    def max_gap(self, t0: float, t1: float) -> float:
        with self.lock:
            ts = [t for t, _ in self.arrivals if t0 <= t <= t1]
        return max((b - a for a, b in zip(ts, ts[1:])), default=float("inf"))


def recording_states(rec: exrec.Exrec) -> list:
    return [M.from_body(M.TwinState, t["state"]) for t in rec.ticks]


def assert_contiguous(rec: exrec.Exrec) -> None:
    ticks = [t["tick"] for t in rec.ticks]
    assert ticks == list(range(len(ticks))), "the recording skips or repeats ticks"


def assert_replays(path: Path) -> str:
    rep = run_bin("replay", str(path), "--fast", timeout=300)
    assert rep.returncode == 0 and "bit-identical" in rep.stdout, rep.stdout[-3000:] + rep.stderr[-3000:]
    return rep.stdout


# --------------------------------------------------------------------------------------------
# a. The disk fills while recording
# --------------------------------------------------------------------------------------------

BALLAST_LEAVES_BYTES = 400_000  # ~2 s of .exrec (112 kB/s) and .rrd (~80 kB/s)


def mount_tmpfs(where: Path, size: str) -> None:
    need_root("a full disk (a tmpfs)")
    where.mkdir(parents=True, exist_ok=True)
    sh("mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where))


def umount(where: Path) -> None:
    subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def free_bytes(where: Path) -> int:
    st = os.statvfs(where)
    return st.f_bavail * st.f_frsize


@pytest.fixture(scope="module")
def full_disk(tmp_path_factory):
    """A session recording onto a 64 MB tmpfs that a ballast file fills 2 s in; stopped with
    Ctrl-C 5 s after the disk is full; its files copied out, the tmpfs unmounted."""
    base = tmp_path_factory.mktemp("full_disk")
    disk = base / "disk"
    mount_tmpfs(disk, "64m")
    srv = session = None
    try:
        srv = Server(disk, extra_args=["--no-viewer"])
        t_ready = time.time()
        session = zenoh_session(srv.zport)
        watch = TimedWatch(session, srv.keys.twin_state())
        watch.wait_for(lambda st: True, 30, "a first state")
        time.sleep(2.0)
        with open(disk / "ballast", "wb") as f:
            f.write(b"\0" * max(free_bytes(disk) - BALLAST_LEAVES_BYTES, 0))
        wait_until(lambda: free_bytes(disk) < 16384, 30, "the recorder to fill the disk",
                   detail=lambda: f"{free_bytes(disk)} bytes free")
        t_full, m_full = time.time(), time.monotonic()
        time.sleep(5.0)
        alive = srv.proc.poll() is None
        n_before_stop = len(srv.lines)
        srv.stop(timeout=60)
        srv.reader.join(timeout=5)
        out = base / "copied"
        out.mkdir()
        for p in srv.rec_dir.iterdir():
            shutil.copy(p, out / p.name)
        yield SimpleNamespace(srv=srv, watch=watch, t_ready=t_ready, t_full=t_full, m_full=m_full, alive=alive,
                              n_before_stop=n_before_stop, rec=next(out.glob("*.exrec")), rrd=next(out.glob("*.rrd")))
    finally:
        if session is not None:
            session.close()
        if srv is not None:
            srv.stop()
        umount(disk)


def test_a_the_loop_keeps_ticking_when_the_disk_fills(full_disk):
    d = full_disk
    ticks = d.watch.ticks_between(d.m_full + 0.5, d.m_full + 4.5)
    said = [l for l in plain(d.srv.lines) if re.search(r"no space left|recorder|session .* ended|recording written", l, re.I)]
    print(f"disk full: {len(ticks)} twin states in the 4 s after; server rc {d.srv.proc.returncode}; it said:\n"
          + "\n".join(said))
    assert d.alive, "\n".join(plain(d.srv.lines[-40:]))
    assert len(ticks) >= 0.6 * 4 * 50, f"only {len(ticks)} twin states in the 4 s after the disk filled"
    assert ticks == sorted(ticks) and ticks[-1] - ticks[0] >= 0.6 * 4 * 50
    late = [st for st in d.watch.states if st.tick >= ticks[0]]
    assert not any(st.fallen for st in late)
    assert d.srv.proc.returncode == 0, "\n".join(plain(d.srv.lines[-40:]))
    assert not any("panick" in line for line in d.srv.lines), "\n".join(plain(d.srv.lines[-40:]))


def test_a_what_was_recorded_before_the_disk_filled_reads_and_replays(full_disk):
    d = full_disk
    rec = exrec.read(d.rec)
    assert_contiguous(rec)
    # Tick 0 runs just after the ready line; the block being written when the disk filled is lost.
    covered = len(rec.ticks) / 50.0
    expected = d.t_full - d.t_ready
    print(f"recorded {covered:.2f} s of the {expected:.2f} s before the disk filled ({rec.truncated or 'whole'})")
    assert covered >= expected - 1.5, f"only {covered:.2f} s recorded of {expected:.2f} s before the disk filled"
    info = run_bin("recordings", "inspect", str(d.rec))
    assert info.returncode == 0, info.stdout + info.stderr
    assert_replays(d.rec)


def test_a_the_log_says_at_once_that_the_recording_stopped_on_a_full_disk(full_disk):
    d = full_disk
    while_running = plain(d.srv.lines[:d.n_before_stop])
    said = [l for l in while_running if d.rec.name in l and re.search(r"no space left|disk is full|disk full", l, re.I)]
    assert said, "no line about the .exrec and the full disk while the server ran:\n" + "\n".join(while_running[-15:])


def test_a_a_disk_too_small_for_the_viewer_file_does_not_hang_the_start(tmp_path):
    disk = tmp_path / "disk"
    mount_tmpfs(disk, "2m")
    port = free_port()
    proc = subprocess.Popen(
        [str(exbody_bin()), "serve", "--no-viewer", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", f"e2e{os.getpid()}",
         "--web-port", str(free_port()), "--grpc-port", str(free_port()), "--recordings-dir", str(disk / "recordings")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(ANSI.sub("", l.rstrip()) for l in proc.stdout), daemon=True)
    reader.start()
    session = zenoh_session(port)
    watch = StateWatch(session, M.Keys(f"e2e{os.getpid()}").twin_state())
    try:
        deadline = time.time() + 20
        while time.time() < deadline and proc.poll() is None and watch.latest() is None:
            time.sleep(0.2)
        ticking, rc = watch.latest() is not None, proc.poll()
        print(f"2 MB disk: ticking {ticking}, exit code {rc}; last lines:\n" + "\n".join(lines[-5:]))
        assert ticking or (rc not in (None, 0) and any(re.search(r"no space|disk", l, re.I) for l in lines)), \
            "after 20 s the server neither ticks nor has exited with the reason:\n" + "\n".join(lines[-10:])
    finally:
        watch.sub.undeclare()
        session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        umount(disk)


# --------------------------------------------------------------------------------------------
# b. The network between two hosts cut and restored
# --------------------------------------------------------------------------------------------

SERVER_ADDR, SOURCE_ADDR = "10.213.0.1", "10.213.0.2"
LONG_CUT_SECS = 12.0  # past zenoh's default 10 s lease: both sides close the session
SHORT_CUT_SECS = 4.0  # within it: the TCP connections survive and retransmit
SHORT_CUT_WAIT_SECS = 7.0  # TCP's retransmission backoff resumes ~6.2 s after the first loss
SENDER = "remote-op"


class TwoHosts:
    """Two network namespaces joined by a veth pair on a private /30."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 10**7}"
        self.server_ns, self.source_ns = f"exbsrv{tag}", f"exbsrc{tag}"
        self.server_if, self.source_if = f"exb{tag}s", f"exb{tag}c"
        self.made: list[str] = []

    def make(self) -> None:
        for ns in (self.server_ns, self.source_ns):
            sh("ip", "netns", "add", ns)
            self.made.append(ns)
        sh("ip", "link", "add", self.server_if, "netns", self.server_ns, "type", "veth",
           "peer", "name", self.source_if, "netns", self.source_ns)
        for ns, dev, addr in ((self.server_ns, self.server_if, SERVER_ADDR), (self.source_ns, self.source_if, SOURCE_ADDR)):
            sh("ip", "-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")

    def link(self, state: str) -> None:
        """The source host's end of the cable: ``down`` (cut) or ``up``."""
        subprocess.run(["ip", "-n", self.source_ns, "link", "set", self.source_if, state], check=True, timeout=10)

    def remove(self) -> None:
        for ns in self.made:  # deleting a namespace deletes its end of the veth pair, and so both
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def connections(pid: int, port: int) -> set[str]:
    """Established TCP peers (``addr:port`` in hex) of local ``port``, in ``pid``'s namespace."""
    out = set()
    for name in ("tcp", "tcp6"):
        try:
            rows = Path(f"/proc/{pid}/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if f[3] == "01" and int(f[1].rsplit(":", 1)[1], 16) == port:
                out.add(f[2])
    return out


class ControlPeer(Proc):
    """tests/python/control_peer.py in the source's namespace, fed commands on stdin."""

    def __init__(self, ns: str, endpoint: str, prefix: str) -> None:
        super().__init__("control peer", [
            "ip", "netns", "exec", ns, sys.executable, str(REPO / "tests" / "python" / "control_peer.py"),
            "--connect", endpoint, "--prefix", prefix, "--sender", SENDER,
        ], stdin=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.wait_line("ready", 30)

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


@pytest.fixture(scope="module")
def network_cut(tmp_path_factory):
    need_root("a network cut between two namespaces")
    hosts = TwoHosts()
    procs: list = []
    srv = None
    try:
        hosts.make()
        port = free_port()
        endpoint = f"tcp/{SERVER_ADDR}:{port}"
        srv = Server(tmp_path_factory.mktemp("network"), zport=port, listen=endpoint,
                     wrapper=["ip", "netns", "exec", hosts.server_ns], extra_args=["--no-viewer", "--source", "remote"])
        source = Proc("builtin source", ["ip", "netns", "exec", hosts.source_ns, sys.executable,
                                         str(REPO / "motion_sources" / "builtin_source.py"), "--connect", endpoint,
                                         "--prefix", srv.prefix, "--source", "remote"])
        procs.append(source)
        ctl = ControlPeer(hosts.source_ns, endpoint, srv.prefix)
        procs.append(ctl)

        def log_count(needle: str) -> int:
            return sum(needle in l for l in plain(srv.lines))

        wait_until(lambda: log_count("blending in (start)") >= 1, 30, "the remote source's first frames at the server",
                   detail=lambda: "\n".join(plain(srv.lines[-10:])))
        time.sleep(2.0)
        t = {}
        conns = {"before": connections(srv.proc.pid, port)}
        ctl.send("states")
        t["cut1"] = time.time()
        hosts.link("down")
        time.sleep(1.0)
        ctl.send("estop")  # seq 1, sent while the sessions are about to time out
        time.sleep(LONG_CUT_SECS - 1.0)
        back = log_count("source back")
        t["up1"] = time.time()
        hosts.link("up")
        try:
            wait_until(lambda: log_count("source back") > back, 12, "the source back after the long cut")
        except AssertionError:
            pass  # judged on the recording below
        time.sleep(2.0)
        conns["after long cut"] = connections(srv.proc.pid, port)
        ctl.send("states")
        ctl.send("release")  # seq 2
        time.sleep(2.0)
        t["cut2"] = time.time()
        hosts.link("down")
        time.sleep(1.0)
        ctl.send("estop")  # seq 3
        ctl.send("release")  # seq 4
        time.sleep(SHORT_CUT_SECS - 1.0)
        t["up2"] = time.time()
        hosts.link("up")
        time.sleep(SHORT_CUT_WAIT_SECS)
        conns["after short cut"] = connections(srv.proc.pid, port)
        t["end"] = time.time()
        ctl.close()
        source.stop()
        srv.stop(timeout=60)
        srv.reader.join(timeout=5)
        rec_path = next(srv.rec_dir.glob("*.exrec"))
        rec = exrec.read(rec_path)
        yield SimpleNamespace(srv=srv, ctl=ctl, source=source, t=t, conns=conns, rec=rec, rec_path=rec_path,
                              states=recording_states(rec), started=rec.header["started_unix_secs"])
    finally:
        for p in reversed(procs):
            p.stop()
        if srv is not None:
            srv.stop()
        hosts.remove()


def tick_at(n, wall: float) -> int:
    return max(0, min(len(n.states) - 1, int((wall - n.started) * 50)))


def modes(n, t0: float, t1: float) -> list[str | None]:
    return [st.reference_mode for st in n.states[tick_at(n, t0):tick_at(n, t1)]]


def test_b_the_twin_stands_while_the_network_is_cut(network_cut):
    n = network_cut
    assert_contiguous(n.rec)
    assert n.rec.footer is not None and n.rec.footer["dropped_records"] == 0
    wall = n.rec.footer["ended_unix_secs"] - n.started
    assert len(n.rec.ticks) >= 0.95 * wall * 50, f"{len(n.rec.ticks)} ticks in {wall:.1f} s"
    for cut, up in (("cut1", "up1"), ("cut2", "up2")):
        before = modes(n, n.t[cut] - 1.0, n.t[cut])
        assert before and all(m in DRIVEN for m in before), f"not tracking before {cut}: {collections.Counter(before)}"
        # Stale after 0.25 s of silence (tick times are mapped to the wall clock within ~0.1 s).
        first_stale = next(k for k in range(tick_at(n, n.t[cut]), len(n.states)) if n.states[k].reference_mode in STANDING)
        after_secs = (first_stale - tick_at(n, n.t[cut])) / 50
        during = n.states[tick_at(n, n.t[cut] + 0.75):tick_at(n, n.t[up])]
        print(f"{cut}: standing {after_secs:.2f} s after the cut, {len(during)} ticks standing, "
              f"modes {collections.Counter(st.reference_mode for st in during)}")
        assert after_secs <= 0.75, f"{cut}: the twin stood only {after_secs:.2f} s after the cut"
        assert during and all(st.reference_mode in STANDING for st in during), collections.Counter(st.reference_mode for st in during)
        assert not any(st.fallen for st in during) and min(st.base_pos_m[2] for st in during) > 0.6
    assert not any(st.fallen for st in n.states)
    assert_replays(n.rec_path)


def test_b_zenoh_reconnects_after_the_long_cut_and_the_source_drives_the_twin_again(network_cut):
    n = network_cut
    # New TCP connections: the sessions closed at their lease and were opened again.
    assert n.conns["before"] and n.conns["after long cut"], n.conns
    assert not (n.conns["before"] & n.conns["after long cut"]), f"the same connections survived 12 s: {n.conns}"
    back = next((k for k in range(tick_at(n, n.t["up1"]), len(n.states)) if n.states[k].reference_mode in DRIVEN), None)
    assert back is not None and back < tick_at(n, n.t["up1"] + 8.0), "the source did not drive the twin within 8 s of the restore"
    print(f"long cut: driven again {(back - tick_at(n, n.t['up1'])) / 50:.2f} s after the link came back; "
          f"connections {n.conns}")
    steady = modes(n, n.t["cut2"] - 1.5, n.t["cut2"])
    assert all(m in DRIVEN for m in steady), collections.Counter(steady)
    # The operator's peer hears the twin again too.
    heard = [int(l.split()[1]) for l in n.ctl.lines if l.startswith("states ")]
    assert len(heard) == 2 and 0 < heard[0] < heard[1], n.ctl.log()


def test_b_each_control_is_applied_at_most_once_and_exactly_once_when_the_connection_holds(network_cut):
    n = network_cut
    applied = [(t["tick"], c["seq"], c["command"]["op"]) for t in n.rec.ticks for c in t["controls"] if c["sender"] == SENDER]
    seqs = collections.Counter(seq for _, seq, _ in applied)
    print(f"controls applied (tick, seq, op): {applied}")
    assert all(v == 1 for v in seqs.values()), f"a control applied twice: {applied}"
    assert seqs[1] <= 1  # sent into the long cut: lost when the session closed, or late, never twice
    assert seqs[2] == 1 and seqs[3] == 1 and seqs[4] == 1, applied
    at = {seq: tick for tick, seq, _ in applied}
    # The short cut's two were held by TCP and applied after the link came back, in order.
    assert tick_at(n, n.t["up2"]) - 10 <= at[3] <= at[4], (applied, tick_at(n, n.t["up2"]))


def test_b_after_a_short_cut_the_source_drives_the_twin_again(network_cut):
    n = network_cut
    refused = [l for l in plain(n.srv.lines) if "a time stamp from the future" in l]
    print(f"{len(refused)} refusal lines, first: {refused[:1]}")
    # TCP resumes ~6.2 s after the cut began; the last 2 s of the 7 s after the restore.
    last = modes(n, n.t["end"] - 2.0, n.t["end"])
    print(f"the last 2 s: {collections.Counter(last)}")
    assert last and all(m in DRIVEN for m in last), f"not driven by the source after the short cut: {collections.Counter(last)}"


# --------------------------------------------------------------------------------------------
# c. Viewers that vanish mid-stream
# --------------------------------------------------------------------------------------------


def received(port: int, *, local: bool = False) -> tuple[int, int]:
    """(established TCP connections, bytes they received) whose remote port is ``port`` (the
    clients' side), or with ``local``, whose local port it is (the server's side)."""
    flt = f"( {'sport' if local else 'dport'} = :{port} )"
    out = subprocess.run(["ss", "-tinH", "state", "established", flt], capture_output=True, text=True, timeout=10).stdout
    got = [int(m) for m in re.findall(r"bytes_received:(\d+)", out)]
    conns = sum(1 for line in out.splitlines() if line and not line[0].isspace())
    return conns, sum(got)


def test_c_viewers_killed_mid_stream_leave_the_loop_and_the_recording_whole(tmp_path):
    import psutil
    from browser import open_browser
    from web_harness import Viewer

    if not shutil.which("ss"):
        missing_prerequisite("the `ss` command (iproute2) is needed to see the viewers' connections")
    srv = Server(tmp_path)  # with the rerun web viewer
    session = zenoh_session(srv.zport)
    watch = TimedWatch(session, srv.keys.twin_state())
    viser_port = free_port()
    viser = driver = None
    try:
        viser = Viewer(srv.zport, srv.prefix, viser_port)
        driver = open_browser(960, 700)
        driver.get(srv.url)
        driver.switch_to.new_window("window")
        driver.get(viser.url)
        # Mid-stream: both pages connected and receiving (bytes growing on their sockets).
        for port, what in ((srv.grpc, "the rerun viewer's gRPC stream"), (viser_port, "the viser page's websocket")):
            first = wait_until(lambda port=port: received(port)[0] > 0 and received(port), 90, what)
            wait_until(lambda port=port, first=first: received(port)[1] > first[1] + 10_000, 30, f"{what} flowing")
        server_side = received(srv.grpc, local=True)[0]
        browser = [psutil.Process(driver.service.process.pid)]
        browser += browser[0].children(recursive=True)
        m_kill = time.monotonic()
        for p in reversed(browser):  # SIGKILL: no tab closes its connections politely
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        psutil.wait_procs(browser, timeout=10)
        driver = None
        # The server notices: its end of the gRPC stream closes.
        wait_until(lambda: received(srv.grpc, local=True)[0] == 0, 20, "the server to close the dead viewer's stream")
        time.sleep(2.0)
        viser.proc.kill()  # the viser app: a zenoh twin-state subscriber gone without a goodbye
        viser.proc.wait(timeout=10)
        m_kill2 = time.monotonic()
        time.sleep(3.0)
        ticks = watch.ticks_between(m_kill - 1.0, m_kill2 + 3.0)
        span = m_kill2 + 4.0 - m_kill
        gap = watch.max_gap(m_kill - 1.0, m_kill2 + 3.0)
        print(f"viewers killed: {server_side} server-side gRPC connection(s) before, closed after; "
              f"{len(ticks)} states in {span:.1f} s, longest gap {gap * 1000:.0f} ms")
        assert srv.proc.poll() is None, "\n".join(plain(srv.lines[-40:]))
        assert len(ticks) >= 0.8 * span * 50 and gap < 1.0, (len(ticks), span, gap)
        import urllib.request
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.web}/", timeout=10) as r:
            assert r.status == 200  # the viewer's page is still served to the next browser
    finally:
        if driver is not None:
            try:
                driver.quit()
            except Exception:  # noqa: BLE001
                pass
        if viser is not None:
            viser.stop()
        watch.sub.undeclare()
        session.close()
        srv.stop(timeout=60)
    lines = plain(srv.lines)
    end = next(l for l in lines if " ended: " in l)
    print(end)
    assert srv.proc.returncode == 0 and not any("panick" in l for l in lines), "\n".join(lines[-40:])
    assert re.search(r"recorder \d+/\d+/0$", end), end  # the recorder dropped nothing
    rec_path = next(srv.rec_dir.glob("*.exrec"))
    rec = exrec.read(rec_path)
    assert_contiguous(rec)
    assert rec.footer is not None and rec.footer["ticks"] == len(rec.ticks) and rec.footer["dropped_records"] == 0
    assert_replays(rec_path)
    rrd = next(srv.rec_dir.glob("*.rrd"))
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0, verify.stdout + verify.stderr


# --------------------------------------------------------------------------------------------
# d. A policy's model file changed on disk while it runs
# --------------------------------------------------------------------------------------------

POLICY = "exbody2_generalist"
POLICY_ONNX = REPO / "policies" / "exbody2_generalist" / "exbody2_generalist.onnx"
OTHER_ONNX = REPO / "policies" / "exbody2_walk" / "exbody2_walk.onnx"  # same inputs and outputs


def fnv1a64(data: bytes) -> str:
    """exbody_policy's FNV-1a 64 (server/policy/src/policy.rs fnv1a) of a file's bytes."""
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def test_d_a_model_file_changed_under_a_running_policy(tmp_path):
    require([POLICY_ONNX, OTHER_ONNX], "the committed ExBody2 policies")
    onnx = tmp_path / "model.onnx"
    shutil.copy(POLICY_ONNX, onnx)
    original = onnx.read_bytes()
    manifest = tmp_path / f"{POLICY}.toml"
    text = (REPO / "policies" / f"{POLICY}.toml").read_text()
    text, n = re.subn(r'(?m)^path = ".*"$', f'path = "{onnx}"', text)
    assert n == 1, "the manifest's [model] path"
    manifest.write_text(text)
    srv = Server(tmp_path, extra_args=["--no-viewer", "--policy", str(manifest), "--controller", POLICY])
    session = zenoh_session(srv.zport)
    watch = TimedWatch(session, srv.keys.twin_state())
    try:
        watch.wait_for(lambda st: st.controller == POLICY, 30, "the policy driving the twin")
        time.sleep(2.0)
        with open(onnx, "r+b") as f:  # the same file, cut in half (a copy or download in progress)
            f.truncate(len(original) // 2)
        m_cut = time.monotonic()
        time.sleep(2.0)
        onnx.write_bytes(OTHER_ONNX.read_bytes())  # then another model in its place
        time.sleep(1.0)
        for seq, name in ((1, "reference_pd"), (2, POLICY)):  # away and back: the loaded one is reused
            session.put(srv.keys.control(), M.encode(M.Control(sender="e2e", seq=seq, command=M.ControlCommand.select_policy(name))))
            watch.wait_for(lambda st, name=name: st.controller == name and st.switch_blend is None, 10, f"{name} selected")
            time.sleep(1.0)
        time.sleep(1.0)
        m_end = time.monotonic()
        assert srv.proc.poll() is None, "\n".join(plain(srv.lines[-40:]))
        ticks = watch.ticks_between(m_cut, m_end)
        with watch.lock:
            after = [st for st in watch.states if st.tick >= ticks[0]]
        assert len(ticks) >= 0.6 * (m_end - m_cut) * 50, f"{len(ticks)} states in {m_end - m_cut:.1f} s"
        assert not any(st.fallen for st in after) and min(st.base_pos_m[2] for st in after) > 0.6
        assert watch.latest().controller == POLICY
    finally:
        watch.sub.undeclare()
        session.close()
        srv.stop()
    lines = plain(srv.lines)
    assert srv.proc.returncode == 0 and not any("panick" in l or "controller failed" in l for l in lines), \
        "\n".join(lines[-40:])
    rec_path = next(srv.rec_dir.glob("*.exrec"))
    rec = exrec.read(rec_path)
    assert_contiguous(rec)
    states = recording_states(rec)
    assert {st.controller for st in states} == {POLICY, "reference_pd"}
    info = next(c for c in rec.header["controllers"] if c["name"] == POLICY)
    assert info["manifest"] == str(manifest)
    assert info["hash"].startswith(f"onnx:{fnv1a64(original)} "), (info["hash"], fnv1a64(original))
    # The replay reads the files again: a damaged one is refused with the reason ...
    with open(onnx, "wb") as f:
        f.write(original[: len(original) // 2])
    rep = run_bin("replay", str(rec_path), "--fast")
    err = ANSI.sub("", rep.stdout + rep.stderr)
    assert rep.returncode != 0 and str(manifest) in err and "does not load" in err, err[-2000:]
    # ... another model is named as different and the replay reports where it diverges ...
    shutil.copy(OTHER_ONNX, onnx)
    rep = run_bin("replay", str(rec_path), "--fast")
    err = ANSI.sub("", rep.stdout + rep.stderr)
    assert rep.returncode != 0 and "controller differs from the recorded one" in err and "diverged" in err, err[-2000:]
    # ... and with the file as it was, the session replays bit for bit.
    onnx.write_bytes(original)
    assert_replays(rec_path)
    print(f"model changed under the running policy: {len(states)} ticks, header {info['hash']}; replays refused, "
          f"warned, then bit-identical")
