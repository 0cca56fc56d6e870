"""Recording and replay end to end, with the real server binary and real processes:

- a 30 s session with a live Python source and control events replays bit for bit;
- (a server killed with SIGKILL: tests/test_e2e_crash.py);
- recordings management (list, inspect, trim, export to .rrd verified by the rerun CLI).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "motion_sources"))
sys.path.insert(0, str(REPO / "tests"))

import exbody_msgs as M  # noqa: E402
from test_e2e_serve import Server, exbody_bin, zenoh_session  # noqa: E402


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(exbody_bin()), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


def control(s, server, seq: int, command) -> None:
    s.put(server.keys.control(), M.encode(M.Control(sender="e2e-rec", seq=seq, command=command)))


def start_server(tmp: Path, extra: list[str] | None = None) -> Server:
    return Server(tmp, extra_args=["--no-viewer", *(extra or [])])


def wait_ticks(server: Server, n: int, timeout: float = 60) -> None:
    """Waits until the server has run `n` ticks (its recording grows once a second)."""
    deadline = time.time() + timeout
    s = zenoh_session(server.zport)
    got = []
    sub = s.declare_subscriber(server.keys.twin_state(), lambda smp: got.append(M.decode(bytes(smp.payload.to_bytes()), M.TwinState).tick))
    try:
        while not got or got[-1] < n:
            assert time.time() < deadline, f"server reached tick {got[-1] if got else None} of {n}"
            time.sleep(0.05)
    finally:
        sub.undeclare()
        s.close()


def test_thirty_second_session_with_live_source_and_controls_replays_bit_for_bit(tmp_path):
    server = start_server(tmp_path)
    src = None
    try:
        s = zenoh_session(server.zport)
        src = subprocess.Popen(
            [sys.executable, str(REPO / "motion_sources" / "builtin_source.py"), "--connect", f"tcp/127.0.0.1:{server.zport}",
             "--prefix", server.prefix, "--source", "live_py"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        t0 = time.time()
        schedule = [
            (3.0, M.ControlCommand.select_source("live_py")),
            (8.0, M.ControlCommand.pause()),
            (10.0, M.ControlCommand.resume()),
            (14.0, M.ControlCommand.reset()),
            (18.0, M.ControlCommand.select_policy("reference_pd")),
            (22.0, M.ControlCommand.select_source("builtin")),
            (25.0, M.ControlCommand.select_source("live_py")),
        ]
        for seq, (at, cmd) in enumerate(schedule):
            time.sleep(max(0.0, at - (time.time() - t0)))
            control(s, server, seq, cmd)
        time.sleep(max(0.0, 31.0 - (time.time() - t0)))
        s.close()
    finally:
        if src:
            src.send_signal(signal.SIGINT)
            src.wait(timeout=10)
        server.proc.send_signal(signal.SIGINT)
        assert server.proc.wait(timeout=60) == 0, server.log()
    recs = list(server.rec_dir.glob("*.exrec"))
    assert len(recs) == 1
    info = run("recordings", "inspect", str(recs[0]))
    assert info.returncode == 0, info.stderr
    assert "live_py" in info.stdout and "builtin" in info.stdout, info.stdout
    assert "ended       : cleanly, 0 records dropped" in info.stdout, info.stdout
    n_controls = int(next(l for l in info.stdout.splitlines() if l.startswith("controls")).split(":")[1])
    assert n_controls == 7, info.stdout
    duration = float(next(l for l in info.stdout.splitlines() if l.startswith("duration")).split(":")[1].split()[0])
    assert duration >= 30.0, info.stdout

    out = run("replay", "--fast", str(recs[0]), "--report", str(tmp_path / "replay.md"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "bit-identical" in out.stdout, out.stdout
    speed = float(out.stdout.split("(")[-1].split("×")[0])
    assert speed > 1.0, out.stdout

    # A counterfactual: the same inputs on a twin with 2 solver iterations gives a diff report.
    cfg = (REPO / "server" / "config" / "g1_twin.toml").read_text().replace("solver_iterations = 1", "solver_iterations = 2")
    (tmp_path / "twin2.toml").write_text(cfg)
    cf = run("replay", "--fast", str(recs[0]), "--twin-config", str(tmp_path / "twin2.toml"))
    assert cf.returncode == 0, cf.stdout + cf.stderr
    assert "counterfactual" in cf.stdout and "first difference" in cf.stdout, cf.stdout
    assert "| replayed |" in cf.stdout


# SIGKILL: tests/test_e2e_crash.py (at seeded moments, the .exrec and the .rrd).


def test_list_trim_and_export(tmp_path):
    server = start_server(tmp_path)
    wait_ticks(server, 150)
    server.proc.send_signal(signal.SIGINT)
    assert server.proc.wait(timeout=60) == 0
    rec = next(server.rec_dir.glob("*.exrec"))
    listing = run("recordings", "list", str(server.rec_dir))
    assert listing.returncode == 0 and rec.name in listing.stdout and "cleanly" in listing.stdout, listing.stdout

    cut = tmp_path / "cut.exrec"
    t = run("recordings", "trim", str(rec), "--to-secs", "2", "-o", str(cut))
    assert t.returncode == 0, t.stderr
    assert "(100 ticks)" in t.stdout
    # A cut from 0 still replays exactly.
    r = run("replay", "--fast", str(cut))
    assert r.returncode == 0 and "bit-identical" in r.stdout, r.stdout + r.stderr

    rrd = tmp_path / "export.rrd"
    e = run("recordings", "export", str(rec), "-o", str(rrd))
    assert e.returncode == 0, e.stderr
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_bad_recordings_get_clear_errors(tmp_path):
    bad = tmp_path / "junk.exrec"
    bad.write_bytes(b"not a recording")
    out = run("recordings", "inspect", str(bad))
    assert out.returncode != 0 and "not an exbody recording" in out.stderr, out.stderr
    empty = tmp_path / "empty.exrec"
    empty.write_bytes(b"EXREC\x00v1")
    out = run("replay", "--fast", str(empty))
    assert out.returncode != 0 and "no header" in out.stderr, out.stderr


def test_committed_sample_replays_bit_for_bit():
    """Golden file: the demo's sample recording (see recordings/README.md)."""
    sample = REPO / "recordings" / "samples" / "demo.exrec"
    out = run("replay", "--fast", str(sample))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "bit-identical" in out.stdout, out.stdout


def test_replay_publishes_to_viewers_in_real_time():
    """`exbody replay --publish` streams the replayed states on zenoh, as a live session does."""
    from test_e2e_serve import free_port

    port = free_port()
    prefix = f"replay{os.getpid()}"
    sample = REPO / "recordings" / "samples" / "demo.exrec"
    proc = subprocess.Popen(
        [str(exbody_bin()), "replay", str(sample), "--publish", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
    )
    try:
        s = zenoh_session(port)
        ticks: list[int] = []
        sub = s.declare_subscriber(M.Keys(prefix).twin_state(),
                                   lambda smp: ticks.append(M.decode(bytes(smp.payload.to_bytes()), M.TwinState).tick))
        t0 = time.time()
        while len(ticks) < 150:
            assert time.time() - t0 < 30, f"{len(ticks)} states received"
            assert proc.poll() is None or len(ticks) >= 150, "replay ended early"
            time.sleep(0.05)
        elapsed = time.time() - t0
        assert ticks == sorted(ticks), "states arrive in tick order"
        # Real time: 150 ticks take about 3 s at 50 Hz (well over 1 s even with start-up).
        assert elapsed > 1.5, f"150 ticks in {elapsed:.2f} s is faster than real time"
        sub.undeclare()
        s.close()
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "bit-identical" in out, out


def test_session_with_simulated_wrists_records_its_config_and_replays_bit_for_bit(tmp_path):
    """`serve --wrists pd` with a 29-DoF policy driving the wrists: the recording carries the
    config as used (wrists = "pd"), so the replay rebuilds the same twin and matches exactly."""
    from test_e2e_serve import free_port

    rec_dir = tmp_path / "rec"
    out = run("--listen", f"tcp/127.0.0.1:{free_port()}", "--prefix", f"wrists{os.getpid()}",
              "serve", "--no-viewer", "--fast", "--duration-secs", "4", "--wrists", "pd",
              "--policy", "policies/holosoma_g1_29dof_loco_ppo.toml", "--controller", "holosoma_g1_29dof_loco_ppo",
              "--recordings-dir", str(rec_dir))
    assert out.returncode == 0, out.stderr[-3000:]
    recs = sorted(rec_dir.glob("*.exrec"))
    assert len(recs) == 1, recs
    replay = run("replay", "--fast", str(recs[0]))
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "bit-identical" in replay.stdout, replay.stdout
    # Seeks restore checkpoints of this loop too (simulated wrists, a 29-DoF ONNX policy):
    # every state shown after a seek is checked against the recording.
    seeks = run("replay", str(recs[0]), "--bench-seeks", "4")
    assert seeks.returncode == 0, seeks.stdout + seeks.stderr[-3000:]
    row = next(line for line in seeks.stdout.splitlines() if line.startswith("| checkpoints |"))
    assert int(row.split("|")[-3]) > 0, row  # restores
    inspect = run("recordings", "inspect", str(recs[0]))
    assert "holosoma_g1_29dof_loco_ppo" in inspect.stdout and "falls       : 0" in inspect.stdout, inspect.stdout
    # The states carry the simulated wrists (the viewers draw them): they move with the policy.
    import exrec

    rec = exrec.read(recs[0])
    wrists = [rec.state(t).wrist_pos_rad for t in (0, 100, 199)]
    assert all(w is not None and len(w) == 6 for w in wrists), wrists
    assert any(abs(a - b) > 1e-3 for a, b in zip(wrists[0], wrists[2])), wrists


def test_serve_tunes_only_its_loop_thread_and_says_what_it_got(tmp_path):
    """`serve --rt-priority 1 --loop-cpu 0`: the session runs and records either way; the
    banner says whether the OS granted real-time priority (root here, refused elsewhere)."""
    from test_e2e_serve import free_port

    rec_dir = tmp_path / "rec"
    out = run("--listen", f"tcp/127.0.0.1:{free_port()}", "--prefix", f"rt{os.getpid()}",
              "serve", "--no-viewer", "--fast", "--duration-secs", "1", "--rt-priority", "1", "--loop-cpu", "0",
              "--recordings-dir", str(rec_dir))
    assert out.returncode == 0, out.stderr[-3000:]
    assert "control loop pinned to CPU 0" in out.stdout, out.stdout
    granted = "control loop at real-time priority SCHED_FIFO 1" in out.stdout
    refused = "real-time priority refused" in out.stdout
    assert granted != refused, out.stdout
    assert "50 ticks" in out.stdout and len(list(rec_dir.glob("*.exrec"))) == 1, out.stdout
    bad = run("serve", "--no-viewer", "--fast", "--duration-secs", "1", "--rt-priority", "100")
    assert bad.returncode != 0 and "--rt-priority" in bad.stderr, bad.stderr


def test_seek_benchmark_checks_every_state_and_uses_checkpoints():
    """`exbody replay <sample> --bench-seeks 6`: both modes seek to the same ticks, every shown
    state is checked against the recording, and only the checkpoint mode restores."""
    out = run("replay", str(REPO / "recordings" / "samples" / "demo.exrec"), "--bench-seeks", "6")
    assert out.returncode == 0, out.stdout + out.stderr[-3000:]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in out.stdout.splitlines() if line.startswith("| ") and not line.startswith("| mode")}
    assert set(rows) == {"replay from the start", "checkpoints"}, out.stdout
    # columns: first pass, RSS, mean, p50, max, checkpoints, restores, rebuilds
    assert rows["checkpoints"][5:] == ["3", rows["checkpoints"][6], "0"] and int(rows["checkpoints"][6]) > 0, rows
    assert rows["replay from the start"][5] == "0" and rows["replay from the start"][6] == "0", rows
    assert "Mean seek with checkpoints / without" in out.stdout, out.stdout


def test_a_long_seek_keeps_viewers_connected_and_says_where_it_is(tmp_path):
    """A 150 s session replayed with --publish, paused at tick 0; a seek to its last tick steps
    the whole first pass unseen (seconds). Meanwhile the replay keeps sending the states it
    reached (in order, never a gap a viewer would take for a lost server) and SessionInfo says
    `seeking_to`; at the end the state shown is the recorded last state, bit for bit."""
    import exrec
    from test_e2e_serve import free_port

    rec_dir = tmp_path / "rec"
    out = run("--listen", f"tcp/127.0.0.1:{free_port()}", "--prefix", f"long{os.getpid()}",
              "serve", "--no-viewer", "--fast", "--duration-secs", "150", "--recordings-dir", str(rec_dir))
    assert out.returncode == 0, out.stderr[-3000:]
    path = next(rec_dir.glob("*.exrec"))
    recorded = exrec.read(path)
    last = len(recorded.ticks) - 1
    port, prefix = free_port(), f"seek{os.getpid()}"
    keys = M.Keys(prefix)
    proc = subprocess.Popen(
        [str(exbody_bin()), "replay", str(path), "--publish", "--paused", "--hold",
         "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
    )
    try:
        s = zenoh_session(port)
        states: list[tuple[float, object]] = []
        infos: list = []
        subs = [
            s.declare_subscriber(keys.twin_state(), lambda smp: states.append(
                (time.monotonic(), M.decode(bytes(smp.payload.to_bytes()), M.TwinState)))),
            s.declare_subscriber(keys.session_info(), lambda smp: infos.append(
                M.decode(bytes(smp.payload.to_bytes()), M.SessionInfo))),
        ]
        t0 = time.monotonic()
        while not states:
            assert time.monotonic() - t0 < 30 and proc.poll() is None, "the replay's first state"
            time.sleep(0.05)
        states.clear()
        sent = time.monotonic()
        control(s, SimpleNamespace(keys=keys), 1, M.ControlCommand.seek(last))
        while not any(st.tick == last for _, st in states):
            assert time.monotonic() - sent < 120 and proc.poll() is None, f"the seek to {last}; got {len(states)} states"
            time.sleep(0.05)
        took = time.monotonic() - sent
        arrivals = [t for t, _ in states]
        gaps = [b - a for a, b in zip([sent] + arrivals, arrivals)]
        ticks = [st.tick for _, st in states]
        seeking = [i.replay.seeking_to for i in infos if i.replay is not None and i.replay.seeking_to is not None]
        for sub in subs:
            sub.undeclare()
        s.close()
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert took > 1.5, f"the first pass to tick {last} took only {took:.1f} s: not a long seek"
    assert max(gaps) < 1.0, f"a {max(gaps):.2f} s gap without a state during a {took:.1f} s seek"
    previews = [t for t in ticks if t != 0]  # tick 0: the paused replay's refresh before the seek began
    assert previews == sorted(previews) and previews[-1] == last, ticks
    assert len(set(previews)) >= 5, ticks
    assert seeking and set(seeking) == {last}, seeking
    final = next(st for _, st in states if st.tick == last)
    assert M.encode(final) == M.encode(recorded.state(last))


def test_branch_flags_are_checked_and_reported():
    """`replay --from-tick N` needs `--controller`; a branch to the recorded controller itself
    changes nothing (bit-identical), and the report has the rows after the branch; an unknown
    controller is refused by name."""
    sample = str(REPO / "recordings" / "samples" / "demo.exrec")
    alone = run("replay", sample, "--fast", "--from-tick", "100")
    assert alone.returncode != 0 and "--controller" in alone.stderr, alone.stderr
    same = run("replay", sample, "--fast", "--controller", "reference_pd", "--from-tick", "100")
    assert same.returncode == 0, same.stdout + same.stderr[-2000:]
    assert "controller reference_pd from tick 100" in same.stdout and "bit-identical" in same.stdout, same.stdout
    assert "| replayed, ticks ≥ 100 |" in same.stdout, same.stdout
    bad = run("replay", sample, "--fast", "--controller", "nope", "--from-tick", "100")
    assert bad.returncode != 0 and "unknown controller `nope`" in bad.stderr, bad.stderr
