"""End to end: human pose frames (``exbody/human/<source>``, HumanPoseFrame) retargeted live by
the real server binary, and the dead-man's rules of live sources, over a real zenoh session on
loopback.

- a. the synthetic person of ``motion_sources/human_pose_source.py`` (``--motion wave``) drives
  the twin: source ``pose`` tracked, the right arm's reference moves, no fall, nothing refused
  (reference_pd; and the TWIST2 tracker with ``--wrists pd`` when its ONNX is there);
- b. the publisher exits: the twin stands within 0.5 s of its last frame;
- c. the publisher stalls (same capture stamp, connection alive): standing within 0.5 s;
- d. a frame on ``exbody/human/pose`` claiming source ``other`` is refused and creates nothing;
- e. five velocity commands to the holosoma locomotion policy, then silence: the twin stops.

The servers run headless (``--no-viewer``) in real time. Tests that need files outside the
repository (the TWIST2 ONNX, the holosoma-inference wheel's ONNX) skip with the reason, or fail
with EXBODY_REQUIRE_SHARED=1.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import REPO, M, Server, StateWatch, zenoh_session  # noqa: E402

import human_pose_source  # noqa: E402  (motion_sources/, on the path from test_e2e_serve)

PUBLISHER = REPO / "motion_sources" / "human_pose_source.py"
SOURCE = "pose"
STANDING = "standing (source silent)"
LIVE = ("tracking", "blending")  # following a live source
DEADLINE_SECS = 0.5  # the stale timeout is 0.25 s: half a second covers it and a loaded machine
TWIST2_ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
TWIST2_ARGS = ["--policy", "policies/twist2_g1_29dof_tracker.toml", "--controller", "twist2_g1_29dof_tracker",
               "--wrists", "pd"]
LOCO_MANIFEST = "policies/holosoma_g1_29dof_loco_ppo.toml"
LOCO_ARGS = ["--policy", LOCO_MANIFEST, "--controller", "holosoma_g1_29dof_loco_ppo"]
RIGHT_ARM = ("right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_elbow_joint")
RIGHT_ARM_IDX = tuple(M.EXBODY2_JOINTS.index(j) for j in RIGHT_ARM)


def missing_shared(msg: str) -> None:
    if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


class TimedStates(StateWatch):
    """StateWatch, plus the monotonic arrival time of every state: ``timed`` [(t, state)]."""

    def __init__(self, session, key: str):
        self.timed: list = []
        super().__init__(session, key)

    def _on(self, sample):
        t = time.monotonic()
        n = len(self.states)
        super()._on(sample)
        with self.lock:
            if len(self.states) > n:
                self.timed.append((t, self.states[-1]))

    def since(self, t0: float) -> list:
        with self.lock:
            return [(t, s) for t, s in self.timed if t >= t0]


class HumanFrames:
    """Every HumanPoseFrame on a key as it arrives here: [(monotonic t, frame)]."""

    def __init__(self, session, key: str):
        self.frames: list = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        t = time.monotonic()
        f = M.decode(bytes(sample.payload.to_bytes()), M.HumanPoseFrame)
        with self.lock:
            self.frames.append((t, f))

    def snapshot(self) -> list:
        with self.lock:
            return list(self.frames)


class Bus:
    """A test's zenoh session on one server: twin states and the human frames of ``pose``."""

    def __init__(self, server: Server):
        self.server = server
        self.session = zenoh_session(server.zport)
        self.states = TimedStates(self.session, server.keys.twin_state())
        self.human = HumanFrames(self.session, server.keys.human(SOURCE))

    def close(self):
        self.states.sub.undeclare()
        self.human.sub.undeclare()
        self.session.close()

    def session_info(self) -> M.SessionInfo:
        replies = list(self.session.get(self.server.keys.session_info(), timeout=10.0))
        assert replies, "no reply to the session info query"
        return M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)


def start_server(tmp: Path, extra: list[str]) -> Server:
    return Server(tmp, extra_args=["--no-viewer", *extra])


def stop_server(srv: Server) -> None:
    srv.stop()


def run_publisher(server: Server, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(PUBLISHER), "--connect", f"tcp/127.0.0.1:{server.zport}", "--prefix", server.prefix,
         "--source", SOURCE, "--rate", "30", *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def finish(proc: subprocess.Popen, timeout: float) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, f"publisher exited {proc.returncode}:\n{out}"
    return out


def server_trouble(server: Server) -> list[str]:
    """Server log lines about refused or unretargetable human frames."""
    return [l for l in server.lines if "retarget" in l and ("fail" in l or "cannot" in l) or "refused payload" in l]


def state_before(timed: list, t: float):
    """The last (arrival, state) that arrived at or before monotonic ``t``."""
    before = [(a, s) for a, s in timed if a <= t]
    assert before, "no twin state before the moment measured"
    return before[-1]


def pitch_rad(q) -> float:
    """Base pitch from a wxyz quaternion (positive: nose down, leaning forward)."""
    w, x, y, z = q
    return math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))


def fall_report(seen: list, server: Server) -> str:
    """Where and how the twin fell: the first fallen tick, the reference's hip pitch and the
    base's pitch over the second before it, and the server's fall lines."""
    i = next(k for k, s in enumerate(seen) if s.fallen)
    hips = [M.EXBODY2_JOINTS.index(j) for j in ("left_hip_pitch_joint", "right_hip_pitch_joint")]
    lines = [f"the twin fell at tick {seen[i].tick} (sim {seen[i].sim_time_secs:.2f} s, "
             f"mode {seen[i].reference_mode}, source {seen[i].source}); before it:"]
    for s in seen[max(0, i - 50):i + 1:10]:
        lines.append(f"  tick {s.tick} {s.reference_mode}: ref hip pitch {[round(s.ref_joint_pos_rad[h], 3) for h in hips]} "
                     f"base pitch {pitch_rad(s.base_quat_wxyz):+.3f} rad, z {s.base_pos_m[2]:.2f} m, x {s.base_pos_m[0]:+.2f} m")
    lines += [l for l in server.lines if "fell" in l][-3:]
    return "\n".join(lines)


def first_standing_after(timed: list, t: float):
    for a, s in timed:
        if a > t and s.reference_mode == STANDING:
            return a, s
    return None


# --------------------------------------------------------------------------------------------
# One reference_pd server for a-d (TestLivePose, in file order), serving `pose` from its
# start; it stops before the tests with servers of their own.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="class")
def pd_server(tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("human_pd"), ["--source", SOURCE])
    yield srv
    stop_server(srv)


@pytest.fixture(scope="class")
def pd_bus(pd_server):
    bus = Bus(pd_server)
    yield bus
    bus.close()


def _rounded(d: dict) -> dict:
    return {k.removesuffix("_joint"): round(v, 3) for k, v in d.items()}


def check_wave_drives_the_twin(server: Server, bus: Bus, controller: str) -> None:
    states = bus.states
    first = states.wait_for(lambda st: True, 30, "any twin state")
    assert first.source == SOURCE and first.controller == controller, first
    t0 = time.monotonic()
    pub = run_publisher(server, "--motion", "wave", "--seconds", "4")
    out = finish(pub, 30)
    time.sleep(0.2)
    seen = [s for _, s in states.since(t0)]
    frames = [f for t, f in bus.human.snapshot() if t >= t0]
    log = "\n".join(server.lines[-40:])
    assert len(frames) >= 90, f"only {len(frames)} human frames seen on the bus in 4 s\npublisher:\n{out}"
    assert seen and all(s.source == SOURCE for s in seen), {s.source for s in seen}
    modes = [s.reference_mode for s in seen]
    tracking = [s for s in seen if s.reference_mode == "tracking"]
    assert tracking, f"reference_mode never reached tracking: {sorted(set(map(str, modes)))}\nserver log:\n{log}"
    spans = {}
    for name, i in zip(RIGHT_ARM, RIGHT_ARM_IDX):
        vals = [s.ref_joint_pos_rad[i] for s in tracking]
        spans[name] = max(vals) - min(vals)
    assert max(spans.values()) > 0.3, (
        f"the wave did not reach the robot's reference: right-arm ref spans (rad) "
        f"{_rounded(spans)} over {len(tracking)} tracking states\nserver log:\n{log}")
    # The twin follows the reference (it is not only the reference that waves).
    moved = {}
    for name, i in zip(RIGHT_ARM, RIGHT_ARM_IDX):
        vals = [s.joint_pos_rad[i] for s in tracking]
        moved[name] = max(vals) - min(vals)
    assert max(moved.values()) > 0.15, f"the twin's right arm barely moved: {_rounded(moved)} rad"
    print(f"{controller}: right-arm ref spans {_rounded(spans)}, joint spans {_rounded(moved)} (rad) "
          f"over {len(tracking)} tracking states of {len(seen)}")
    assert not any(s.fallen for s in seen), fall_report(seen, server)
    rejected = max(s.rejected_msgs for s in seen)
    assert rejected == 0, f"{rejected} messages refused\nserver log:\n{log}"
    assert not server_trouble(server), "\n".join(server_trouble(server))
    info = bus.session_info()
    assert SOURCE in info.sources and info.active_source == SOURCE, info


class TestLivePose:
    """a-d on one reference_pd server."""

    def test_a_human_pose_frames_drive_the_twin(self, pd_server, pd_bus):
        check_wave_drives_the_twin(pd_server, pd_bus, "reference_pd")

    def test_b_dead_man_the_twin_stands_when_the_publisher_exits(self, pd_server, pd_bus):
        states = pd_bus.states
        t0 = time.monotonic()
        pub = run_publisher(pd_server, "--motion", "wave", "--seconds", "2")
        states.wait_for(lambda st: st.reference_mode == "tracking" and st.source == SOURCE, 20, "tracking the publisher")
        out = finish(pub, 30)
        time.sleep(1.0)
        frames = [(t, f) for t, f in pd_bus.human.snapshot() if t >= t0]
        assert frames, "no human frame seen"
        t_last, last = frames[-1]
        timed = states.since(t0)
        _, at_last = state_before(timed, t_last)
        # Live at the last frame (blending too: a twin that fell is reset and blends back in).
        assert at_last.reference_mode in LIVE, f"not following the source at the last frame: {at_last.reference_mode}"
        hit = first_standing_after(timed, t_last)
        assert hit is not None, (f"never standing after the last frame (seq {last.seq}); modes since: "
                                 f"{sorted({str(s.reference_mode) for a, s in timed if a > t_last})}\npublisher:\n{out}")
        t_stand, stand = hit
        real = t_stand - t_last
        sim = stand.sim_time_secs - at_last.sim_time_secs
        assert real <= DEADLINE_SECS and sim <= DEADLINE_SECS, (
            f"standing {real:.3f} s (real, arrival) / {sim:.3f} s (sim time) after the last frame")
        # And it stays standing, on the same source.
        after = [s for a, s in timed if a > t_stand]
        assert after and all(s.reference_mode == STANDING and s.source == SOURCE for s in after), \
            sorted({(s.source, s.reference_mode) for s in after})
        # (Falls are test a's subject; here they are only reported.)
        print(f"dead-man: standing {real * 1e3:.0f} ms (arrival) / {sim * 1e3:.0f} ms (sim) after the last frame; "
              f"fallen states {sum(s.fallen for _, s in timed)}")

    def test_c_a_stalled_source_stands(self, pd_server, pd_bus):
        states = pd_bus.states
        t0 = time.monotonic()
        pub = run_publisher(pd_server, "--motion", "wave", "--seconds", "3.5", "--stall-after", "1.5")
        out = finish(pub, 30)
        time.sleep(0.2)
        frames = [(t, f) for t, f in pd_bus.human.snapshot() if t >= t0]
        stamps = [f.capture_stamp_secs for _, f in frames]
        # The last frame with a new capture stamp; every later one repeats it.
        k = max(i for i in range(1, len(stamps)) if stamps[i] > stamps[i - 1])
        t_stall = frames[k][0]
        repeats = len(frames) - 1 - k
        assert repeats >= 40, f"only {repeats} repeated frames after the stall (the connection stays alive)\n{out}"
        timed = states.since(t0)
        _, at_stall = state_before(timed, t_stall)
        assert at_stall.reference_mode in LIVE, f"not following the source before the stall: {at_stall.reference_mode}"
        hit = first_standing_after(timed, t_stall)
        assert hit is not None, (f"never standing after the stall; modes since: "
                                 f"{sorted({str(s.reference_mode) for a, s in timed if a > t_stall})}")
        t_stand, stand = hit
        real = t_stand - t_stall
        sim = stand.sim_time_secs - at_stall.sim_time_secs
        assert real <= DEADLINE_SECS and sim <= DEADLINE_SECS, (
            f"standing {real:.3f} s (real, arrival) / {sim:.3f} s (sim time) after the stall")
        # Frames kept arriving, the twin kept standing while they did.
        t_end = frames[-1][0]
        during = [s for a, s in timed if t_stand < a <= t_end]
        assert during and all(s.reference_mode == STANDING for s in during), \
            sorted({str(s.reference_mode) for s in during})
        print(f"stall: standing {real * 1e3:.0f} ms (arrival) / {sim * 1e3:.0f} ms (sim) after the stall, "
              f"{repeats} repeated frames; fallen states {sum(s.fallen for _, s in timed)}")

    def test_d_a_spoofed_source_is_refused(self, pd_server, pd_bus):
        states = pd_bus.states
        before = states.wait_for(lambda st: True, 10, "a state")
        # `pose` is silent (since c; "waiting" when d runs alone): the spoofed frames must not
        # revive it either.
        assert before.reference_mode in (STANDING, "waiting"), before.reference_mode
        key = pd_server.keys.human(SOURCE)
        n = 5
        for i in range(n):
            # A plausible body (it would retarget), claiming another source than its key's.
            spoof = human_pose_source.make_frame("wave", "other", i, i / 30, time.time())
            M.validate(spoof)
            pd_bus.session.put(key, M.encode(spoof))
            time.sleep(0.05)
        st = states.wait_for(lambda x: x.rejected_msgs >= before.rejected_msgs + n, 10, f"{n} rejections counted")
        later = states.wait_for(lambda x: x.tick > st.tick + 25, 10, "ticks after the spoofed frames")
        assert later.rejected_msgs == before.rejected_msgs + n, (before.rejected_msgs, later.rejected_msgs)
        assert later.source == SOURCE and later.reference_mode == before.reference_mode, later.reference_mode
        assert not any(s.source == "other" for _, s in states.since(0.0))
        info = pd_bus.session_info()
        assert "other" not in info.sources, info.sources
        assert any("spoofed source" in l for l in pd_server.lines), "\n".join(pd_server.lines[-20:])


def test_a_human_pose_frames_drive_the_twin_twist2(tmp_path):
    if not TWIST2_ONNX.is_file():
        missing_shared(f"TWIST2 ONNX not found: {TWIST2_ONNX} (run ./dev setup)")
    server = start_server(tmp_path, ["--source", SOURCE, *TWIST2_ARGS])
    bus = Bus(server)
    try:
        check_wave_drives_the_twin(server, bus, "twist2_g1_29dof_tracker")
    finally:
        bus.close()
        stop_server(server)


# --------------------------------------------------------------------------------------------
# e. The velocity command's dead-man's rule under the holosoma locomotion policy.
# --------------------------------------------------------------------------------------------


def horizontal_speed(s) -> float:
    return math.hypot(s.base_lin_vel_mps[0], s.base_lin_vel_mps[1])


def test_e_velocity_commands_expire_and_the_twin_stops(tmp_path):
    try:
        server = start_server(tmp_path, LOCO_ARGS)
    except AssertionError as e:
        if f"{LOCO_MANIFEST}: install" in str(e) or "reading policy" in str(e):
            missing_shared(f"the model of {LOCO_MANIFEST} cannot load (holosoma-inference wheel): "
                           f"{[l for l in str(e).splitlines() if LOCO_MANIFEST in l or 'policy' in l][-1:]}")
        raise
    bus = Bus(server)
    try:
        states = bus.states
        states.wait_for(lambda st: st.controller == "holosoma_g1_29dof_loco_ppo", 30, "the loco policy in control")
        time.sleep(1.0)  # settle
        t0 = time.monotonic()
        key = server.keys.cmd_vel("joy")
        for i in range(5):
            bus.session.put(key, M.encode(M.VelocityCommand(source="joy", seq=i, vx_mps=0.5, vy_mps=0.0, wz_radps=0.0)))
            if i < 4:
                time.sleep(0.1)
        t_last = time.monotonic()
        time.sleep(1.5 + 2.0 + 0.3)
        timed = states.since(t0)
        _, at_last = state_before(timed, t_last)
        after = [(a, s) for a, s in timed if a > t_last]
        start = timed[0][1]
        peak_vx = max(s.base_lin_vel_mps[0] for _, s in timed)
        assert peak_vx > 0.1, f"the command did not move the twin: peak forward speed {peak_vx:.3f} m/s"
        slow = next(((a, s) for a, s in after if horizontal_speed(s) < 0.15), None)
        speeds = [round(horizontal_speed(s), 3) for _, s in after[::10]]
        assert slow is not None, f"never below 0.15 m/s after the last command; speed every 0.2 s: {speeds}"
        t_slow, slow_st = slow
        dt_real = t_slow - t_last
        dt_sim = slow_st.sim_time_secs - at_last.sim_time_secs
        assert dt_real <= 1.5 and dt_sim <= 1.5, (
            f"speed below 0.15 m/s only {dt_real:.2f} s (real) / {dt_sim:.2f} s (sim) after the last command; "
            f"speed every 0.2 s: {speeds}")
        window = [s for _, s in after if slow_st.sim_time_secs <= s.sim_time_secs <= slow_st.sim_time_secs + 2.0]
        assert window and window[-1].sim_time_secs - slow_st.sim_time_secs >= 1.9, "2 s of states after it"
        p0, p1 = window[0].base_pos_m, window[-1].base_pos_m
        drift = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
        travel = math.hypot(p0[0] - start.base_pos_m[0], p0[1] - start.base_pos_m[1])
        assert drift < 0.3, (f"the twin kept going: {drift:.3f} m in the 2 s after slowing down "
                             f"(below 0.15 m/s {dt_real:.2f} s after the last command; speed every 0.2 s: {speeds})")
        fallen = [s.tick for _, s in timed if s.fallen]
        assert not fallen, f"the twin fell at ticks {fallen[:5]}"
        assert any("velocity command expired" in l for l in server.lines), "\n".join(server.lines[-20:])
        print(f"cmd_vel: peak vx {peak_vx:.3f} m/s, {travel:.3f} m travelled, below 0.15 m/s "
              f"{dt_real:.2f} s (real) / {dt_sim:.2f} s (sim) after the last command, then {drift:.3f} m in 2 s")
    finally:
        bus.close()
        stop_server(server)
