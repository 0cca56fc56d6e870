"""End to end: hostile traffic on the bus against a running server (real zenoh on loopback).

- a. a flood: 3 s of motion frames as fast as one Python peer can send (tens of thousands),
  interleaved with garbage payloads and frames stamped from the future, on the source the twin
  tracks: the loop keeps its rate (it reads latest-value slots; what the flood costs is the
  callbacks' time on other threads), the garbage and future frames are counted as refused,
  the twin does not fall, and the log is not flooded (refusals are logged at most once a
  second);
- b. a source that sends each frame twice and every pair out of order: the twin keeps
  tracking it (duplicates and older frames are dropped, newer ones kept).

States are counted, not timed: the rate check is "at least 60% of the ticks the wall clock
allows arrived", loose on purpose for a loaded 2-core machine.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import REPO, M, Server, StateWatch, zenoh_session  # noqa: E402

import builtin_motion  # noqa: E402  (motion_sources/, on the path from test_e2e_serve)

SOURCE = "flood"
# The twin's default pose: a frame the PD puppet stands in (the flood tests the loop, not balance).
STAND_Q, SPAWN_Z = builtin_motion.load_twin_defaults(REPO / "server" / "config" / "g1_twin.toml")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("faults"), extra_args=["--no-viewer", "--source", SOURCE])
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def bus(server):
    s = zenoh_session(server.zport)
    watch = StateWatch(s, server.keys.twin_state())
    watch.wait_for(lambda st: True, 30, "a first state")
    yield s, watch
    watch.sub.undeclare()
    s.close()


def frame(seq: int, stamp: float) -> bytes:
    f = M.replace(M.sample_motion_frame(), source=SOURCE, seq=seq, stamp_secs=stamp, lookahead=[],
                  joint_pos_rad=list(STAND_Q), root_pos_m=[0.0, 0.0, SPAWN_Z], root_quat_wxyz=[1.0, 0.0, 0.0, 0.0],
                  root_lin_vel_mps=[0.0, 0.0, 0.0], root_ang_vel_radps=[0.0, 0.0, 0.0], keypoints_m=None,
                  wrist_pos_rad=None)
    return M.encode(f)


def test_a_a_flood_with_garbage_and_future_stamps_does_not_stop_the_loop(server, bus):
    s, watch = bus
    key = server.keys.motion(SOURCE)
    before = watch.latest()
    lines_before = len(server.lines)
    t0 = time.monotonic()
    sent = garbage = future = 0
    base = time.time()
    while time.monotonic() - t0 < 3.0:
        now = time.monotonic() - t0
        s.put(key, frame(sent, base + now))
        sent += 1
        if sent % 50 == 0:
            s.put(key, b"\xff\x00garbage")
            garbage += 1
        if sent % 500 == 0:
            s.put(key, frame(sent, base + now + 1.0e6))
            future += 1
    elapsed = time.monotonic() - t0
    time.sleep(0.5)
    after = watch.latest()
    ticks = after.tick - before.tick
    expected = (elapsed + 0.5) * 50
    print(f"flood: {sent} frames ({sent / elapsed:.0f}/s), {garbage} garbage, {future} from the future; "
          f"{ticks} ticks of {expected:.0f}; rejected {after.rejected_msgs - before.rejected_msgs}")
    assert sent > 3000, f"the flood was only {sent} frames"
    assert ticks >= 0.6 * expected, f"the loop fell behind under the flood: {ticks} ticks in {elapsed + 0.5:.1f} s"
    assert after.rejected_msgs - before.rejected_msgs >= garbage + future, (after.rejected_msgs, before.rejected_msgs)
    recent = [st for st in watch.states if st.tick > before.tick]
    assert recent and not any(st.fallen for st in recent)
    assert any(st.source == SOURCE and st.reference_mode in ("tracking", "blending") for st in recent), \
        sorted({(st.source, st.reference_mode) for st in recent})
    refusals = [l for l in server.lines[lines_before:] if "refused payload" in l]
    assert 1 <= len(refusals) <= 10, f"{len(refusals)} refusal log lines for {garbage + future} refusals in ~4 s"
    assert server.proc.poll() is None


def test_b_duplicated_and_reordered_frames_keep_the_source_live(server, bus):
    s, watch = bus
    key = server.keys.motion(SOURCE)
    t0 = time.monotonic()
    base = time.time()  # past the flood's stamps (which started at its own, earlier, time.time())
    k = 0
    while time.monotonic() - t0 < 2.0:
        a, b = frame(2 * k, base + 0.04 * k), frame(2 * k + 1, base + 0.04 * k + 0.02)
        for p in (b, a, b, a):  # the newer first, then the older, each twice
            s.put(key, p)
        k += 1
        time.sleep(0.04)
    time.sleep(0.1)
    recent = [st for st in watch.states if st.sim_time_secs > watch.latest().sim_time_secs - 1.5]
    modes = {st.reference_mode for st in recent}
    assert recent and all(st.source == SOURCE for st in recent), {st.source for st in recent}
    assert "standing (source silent)" not in modes, f"duplicates/reordering made the source look stalled: {modes}"
