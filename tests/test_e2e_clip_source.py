"""End to end: motion files as sources of the real server (`clip:<file>`).

- a file selected at run time (`select_source clip:<file>`) loads on a background thread,
  retargeted through a fresh cache (a temporary XDG_CACHE_HOME): the twin stands meanwhile,
  then blends into the clip and tracks it;
- files that cannot load (missing, truncated, a skeleton without arms) are logged, the server
  keeps running, the twin stands without falling, and `builtin` resumes tracking;
- `--source clip:<file> --clip-once --clip-speed 2`: the clip plays once, at twice its speed,
  then the twin stands;
- both servers exit 0 on SIGINT and their recordings replay bit for bit.

One real-time server (`--no-viewer`, the default reference_pd controller) runs for the module;
its tests run in file order and the last one stops it. The walk clip is
../shared/data/mocap/cmu/amc/02/02_01.amc (its 02.asf beside it): the tests that need it skip
without it (and fail instead with EXBODY_REQUIRE_SHARED=1). The committed BVH fixture
(server/motion/tests/data/two_legs.bvh) imports but has no arms, so it cannot be retargeted:
it is one of the bad files here.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from web_harness import M, BusWatch, Server, exbody_bin, free_port, wait_until, zenoh_session  # noqa: E402
import exrec  # noqa: E402

CLIP_ARG = "../shared/data/mocap/cmu/amc/02/02_01.amc"  # as a command line names it (cwd: the repo)
CLIP = (REPO / CLIP_ARG).resolve()
TWO_LEGS = REPO / "server" / "motion" / "tests" / "data" / "two_legs.bvh"

STANDING = "standing (source silent)"
STANDING_MODES = {STANDING, "waiting"}
MIN_HEIGHT_M = 0.6


def require_clip() -> None:
    if not (CLIP.is_file() and (CLIP.parent / "02.asf").is_file()):
        msg = f"the ../shared walk clip (and its 02.asf) not found: {CLIP} (run ./dev setup)"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)


def start_server(rec_dir: Path, cache: Path, *extra: str) -> tuple[Server, int, M.Keys]:
    """web_harness.Server with XDG_CACHE_HOME=<cache> (the library cache is <cache>/exbody/library)."""
    zport, prefix = free_port(), f"clip{os.getpid()}x{free_port()}"
    with mock.patch.dict(os.environ, {"XDG_CACHE_HOME": str(cache)}):
        srv = Server(zport, prefix, rec_dir, *extra)  # the child inherits the environment at start
    return srv, zport, M.Keys(prefix)


def stop_server(srv: Server, timeout: float = 60.0) -> int:
    """SIGINT, and the exit status (the recorder writes its footer first)."""
    if srv.proc.poll() is None:
        srv.proc.send_signal(signal.SIGINT)
    try:
        return srv.proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        srv.proc.kill()
        srv.proc.wait(timeout=5)
        raise AssertionError(f"the server did not stop within {timeout:.0f} s of SIGINT\n{srv.log(60)}")


def replay_fast(rec: Path, cache: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(exbody_bin()), "replay", str(rec), "--fast"], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env={**os.environ, "XDG_CACHE_HOME": str(cache)})


def cache_files(cache: Path) -> list[Path]:
    return sorted(p for p in (cache / "exbody" / "library").rglob("*") if p.is_file())


def modes(states) -> list[str | None]:
    """The reference modes of ``states`` in order, consecutive repeats folded."""
    out: list[str | None] = []
    for st in states:
        if not out or out[-1] != st.reference_mode:
            out.append(st.reference_mode)
    return out


class AllStates(BusWatch):
    """BusWatch, plus every state that arrives (BusWatch keeps only its newest 500)."""

    def __init__(self, session, keys: M.Keys) -> None:
        self.all: list = []
        super().__init__(session, keys)

    def _on_state(self, sample) -> None:
        super()._on_state(sample)
        with self.lock:
            if self.states and (not self.all or self.states[-1].tick > self.all[-1].tick):
                self.all.append(self.states[-1])

    def since(self, tick: int, source: str | None = None) -> list:
        with self.lock:
            return [s for s in self.all if s.tick > tick and (source is None or s.source == source)]

    def trace(self, tick: int) -> str:
        rows = [(s.tick, round(s.sim_time_secs, 2), s.source, s.reference_mode, s.fallen, round(s.base_pos_m[2], 3))
                for s in self.since(tick)]
        return "states (tick, sim s, source, reference_mode, fallen, z) every 10 ticks:\n" + "\n".join(
            str(r) for r in rows[::10] + rows[-1:])


class Live:
    def __init__(self, srv: Server, zport: int, keys: M.Keys, rec_dir: Path, cache: Path) -> None:
        self.srv, self.keys, self.rec_dir, self.cache = srv, keys, rec_dir, cache
        self.session = zenoh_session(zport)
        self.watch = AllStates(self.session, keys)
        self.seq = 0
        self.closed = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.watch.close()
            self.session.close()

    def select(self, name: str) -> int:
        """Publishes `select_source name`; the tick the twin was at just before."""
        before = self.watch.wait_state(lambda s: True, 20, "any twin state")
        self.seq += 1
        self.session.put(self.keys.control(), M.encode(
            M.Control(sender="e2e-clip", seq=self.seq, command=M.ControlCommand.select_source(name))))
        return before.tick

    def lines_since(self, n: int, needle: str) -> list[str]:
        return [line for line in self.srv.lines[n:] if needle in line]

    def detail(self, tick: int) -> str:
        return self.watch.trace(tick) + "\n" + self.srv.log(40)

    def wait_ticks(self, tick: int, n: int, what: str):
        return self.watch.wait_state(lambda s: s.tick >= tick + n, 20, what)

    def assert_upright(self, states, what: str, tick: int) -> None:
        bad = [s for s in states if s.fallen or s.base_pos_m[2] < MIN_HEIGHT_M]
        assert not bad, f"{what}: the twin fell (tick {bad[0].tick}, z {bad[0].base_pos_m[2]:.3f})\n{self.detail(tick)}"

    def resume_builtin(self) -> None:
        """`select_source builtin`: the reference blends from the twin's pose, then tracks."""
        tick = self.select("builtin")
        self.watch.wait_state(lambda s: s.source == "builtin" and s.reference_mode == "tracking" and s.tick > tick,
                              20, "the built-in source tracked again")
        after = self.watch.since(tick, "builtin")
        m = modes(after)
        assert m[:2] == ["blending", "tracking"], f"back to builtin: modes {m}\n{self.detail(tick)}"
        self.assert_upright(after, "back to builtin", tick)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clip_live")
    rec_dir, cache = tmp / "recordings", tmp / "xdg_cache"
    cache.mkdir()
    srv, zport, keys = start_server(rec_dir, cache)
    lv = Live(srv, zport, keys, rec_dir, cache)
    yield lv
    lv.close()
    if srv.proc.poll() is None:
        stop_server(srv)


def test_the_committed_bvh_fixture_imports():
    out = subprocess.run([str(exbody_bin()), "motion", "import", str(TWO_LEGS)], capture_output=True, text=True,
                         timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "format bvh" in out.stdout and "2 frames" in out.stdout, out.stdout


@pytest.mark.parametrize("case", ["missing", "truncated", "no_arms"])
def test_a_file_that_cannot_load_is_logged_and_the_twin_stands(live, tmp_path, case):
    if case == "missing":
        path = tmp_path / "no_such_clip.bvh"
    elif case == "truncated":
        path = tmp_path / "truncated.bvh"
        path.write_text("HIERARCHY\nROOT Hips {")
    else:
        path = TWO_LEGS  # parses, but has no shoulders to retarget from
    name = f"clip:{path}"
    n_lines = len(live.srv.lines)
    tick = live.select(name)
    line = wait_until(lambda: next(iter(live.lines_since(n_lines, "file source failed to load")), None), 20,
                      f"the failure of {name} logged", detail=lambda: live.detail(tick))
    assert path.name in line, line
    assert live.lines_since(n_lines, "loading file source"), live.srv.log(40)
    assert not live.lines_since(n_lines, "file source loaded"), live.srv.log(40)
    # A second on: the server runs, the twin stands on the source it was asked for.
    failed_at = live.watch.latest().tick
    live.wait_ticks(failed_at, 50, "ticks after the failure")
    assert live.srv.proc.poll() is None, live.srv.log(60)
    states = live.watch.since(tick, name)
    assert len(states) >= 50, live.detail(tick)
    off = sorted({s.reference_mode for s in states} - STANDING_MODES)
    assert not off, f"{name}: reference modes {off} while nothing loaded\n{live.detail(tick)}"
    assert states[-1].reference_mode == STANDING, live.detail(tick)
    live.assert_upright(states, name, tick)
    live.resume_builtin()


def test_a_file_selected_at_run_time_is_retargeted_while_the_twin_stands(live):
    require_clip()
    assert not cache_files(live.cache), "the library cache starts empty"
    name = f"clip:{CLIP}"
    n_lines = len(live.srv.lines)
    tick = live.select(name)
    live.watch.wait_state(lambda s: s.source == name and s.reference_mode == "tracking" and s.tick > tick, 30,
                          f"{name} tracked")
    loading = live.lines_since(n_lines, "loading file source")
    loaded = live.lines_since(n_lines, "file source loaded")
    assert loading and loaded, live.srv.log(40)
    assert live.srv.lines.index(loading[0], n_lines) < live.srv.lines.index(loaded[0], n_lines)
    assert not live.lines_since(n_lines, "file source failed"), live.srv.log(40)
    assert cache_files(live.cache), "the clip was retargeted into the (temporary) library cache"
    # Half a second of tracking, then the whole switch, in order.
    first = next(s for s in live.watch.since(tick, name) if s.reference_mode == "tracking")
    live.wait_ticks(first.tick, 25, "half a second of tracking")
    states = live.watch.since(tick, name)
    m = modes(states)
    i = m.index("blending")
    assert i >= 1 and set(m[:i]) <= STANDING_MODES and m[i + 1] == "tracking", (
        f"modes after the selection: {m} (expected standing/waiting, blending, tracking)\n{live.detail(tick)}")
    # Upright while the file loads (tracking a walk is up to the controller: reference_pd
    # does not balance, so it is not judged here).
    live.assert_upright([s for s in states if s.reference_mode in STANDING_MODES], f"{name} loading", tick)
    # The clip plays: its reference moves.
    tracked = [s for s in states if s.tick >= first.tick]
    spread = max(max(s.ref_joint_pos_rad[j] for s in tracked) - min(s.ref_joint_pos_rad[j] for s in tracked)
                 for j in range(len(tracked[0].ref_joint_pos_rad)))
    assert spread > 0.1, f"the clip's reference barely moves: {spread:.3f} rad"
    replies = list(live.session.get(live.keys.session_info(), timeout=10.0))
    assert replies, "no reply to the session info query"
    info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
    assert info.active_source == name, info.active_source


def test_ctrl_c_and_the_recording_replays_bit_for_bit(live):
    assert live.srv.proc.poll() is None, live.srv.log(60)
    live.close()
    rc = stop_server(live.srv)
    assert rc == 0, live.srv.log(60)
    recs = list(live.rec_dir.glob("*.exrec"))
    assert len(recs) == 1, recs
    rec = exrec.read(recs[0])
    assert rec.footer is not None and rec.truncated is None, rec.truncated
    sources = {rec.state(i).source for i in range(len(rec.ticks))}
    assert "builtin" in sources and any(s.startswith("clip:") for s in sources), sources
    out = replay_fast(recs[0], live.cache)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "bit-identical" in out.stdout, out.stdout + out.stderr


def test_a_clip_played_once_at_double_speed_ends_standing(tmp_path):
    require_clip()
    rec_dir, cache = tmp_path / "recordings", tmp_path / "xdg_cache"
    cache.mkdir()
    name = f"clip:{CLIP_ARG}"
    srv, zport, keys = start_server(rec_dir, cache, "--source", name, "--clip-once", "--clip-speed", "2")
    session = watch = None
    try:
        info_line = next(line for line in srv.lines if "file source" in line and "once" in line)
        duration = float(info_line.split("(", 1)[1].split(" s,", 1)[0])  # "... (2.9 s, once, speed 2)"
        assert "speed 2" in info_line, info_line
        assert cache_files(cache), "retargeted at start into the (temporary) library cache"
        session = zenoh_session(zport)
        watch = AllStates(session, keys)
        end = duration / 2 + 0.5
        st = watch.wait_state(lambda s: s.sim_time_secs >= end + 0.2, 30, f"sim time {end + 0.2:.1f} s")
        assert st.source == name and st.reference_mode == STANDING, f"{st.reference_mode} at {st.sim_time_secs:.2f} s"
        later = watch.wait_state(lambda s: s.tick >= st.tick + 75, 10, "1.5 s more")
        assert later.reference_mode == STANDING, later
        assert srv.proc.poll() is None, srv.log(60)
    finally:
        if watch is not None:
            watch.close()
        if session is not None:
            session.close()
        rc = stop_server(srv)
    assert rc == 0, srv.log(60)
    recs = list(rec_dir.glob("*.exrec"))
    assert len(recs) == 1, recs
    # From the recording, tick by tick from the start: the clip plays until about half its
    # duration (double speed), then the twin stands, and stays standing.
    out = replay_fast(recs[0], cache)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "bit-identical" in out.stdout, out.stdout + out.stderr
    rec = exrec.read(recs[0])
    states = [rec.state(i) for i in range(len(rec.ticks))]
    rows = [(s.tick, round(s.sim_time_secs, 2), s.reference_mode, s.fallen, round(s.base_pos_m[2], 3)) for s in states]
    assert all(s.source == name for s in states), {s.source for s in states}
    playing = [s for s in states if s.sim_time_secs < duration / 2 - 0.1]
    assert playing and all(s.reference_mode in ("blending", "tracking") for s in playing), rows[::10]
    assert "tracking" in {s.reference_mode for s in playing}, rows[::10]
    stand_at = next(s.sim_time_secs for s in states if s.reference_mode == STANDING)
    assert duration / 2 - 0.1 <= stand_at <= end, f"standing from {stand_at:.2f} s; clip {duration} s at speed 2"
    assert all(s.reference_mode == STANDING for s in states if s.sim_time_secs >= stand_at), rows[::10]
    # The twin stands: reference_pd does not balance, so the walk may throw it (the loop puts
    # a fallen twin back up after a second), but a twin upright on the standing reference
    # after such a reset stays up.
    standing = [s for s in states if s.sim_time_secs >= stand_at]
    resets = [b.tick for a, b in zip(standing, standing[1:]) if a.fallen and not b.fallen]
    for r in resets:
        fell = next((s for s in standing if s.tick > r and s.fallen), None)
        if fell is not None:
            pose = standing[-1].ref_joint_pos_rad  # the standing pose, the blend long over
            off = [(s.tick, round(max(abs(x - y) for x, y in zip(s.ref_joint_pos_rad, pose)), 3))
                   for s in states[r:r + 25:3]]
        assert fell is None, (f"the twin, put back up at tick {r} on the standing reference, fell again at tick "
                              f"{fell.tick}\nthe reference after the reset, max |ref - standing pose| (rad) by tick: "
                              f"{off}\n(tick, sim s, mode, fallen, z) every 5 ticks:\n"
                              + "\n".join(str(x) for x in rows[::5]))
    assert not standing[-1].fallen, rows[::10]
