"""End to end: the TWIST2 tracker walks the twin along a CMU walk, shown in the viser viewer.

The real server, real time (not --fast), without the rerun viewer::

    exbody serve --policy policies/twist2_g1_29dof_tracker.toml --controller twist2_g1_29dof_tracker \\
        --wrists pd --source clip:../shared/data/mocap/cmu/amc/02/02_01.amc

with the viser app (``python -m web.exbody_viser``) and a headless Chromium page on it. The page's
HUD says the tracker is in control (Policy) and tracks the clip (Reference); over 8 s of the
twin's time the base travels more than a metre on the floor and never falls (the states on the
bus, the server's summary, the recording); a screenshot shows the robot away from where the
first screenshot showed it. Ctrl-C then ends the session cleanly, with its .exrec.

Skipped without the TWIST2 ONNX or the ../shared clip (failed instead with
EXBODY_REQUIRE_SHARED=1). The first run retargets the clip into ~/.cache/exbody/library (some
seconds more before the server's banner).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import (  # noqa: E402
    ARTIFACTS, REPO, M, BusWatch, Proc, Server, Viewer, close_all, exbody_bin, free_port, hud, scene_crop,
    wait_hud, wait_until, zenoh_session,
)
import exrec  # noqa: E402

POLICY = "policies/twist2_g1_29dof_tracker.toml"
CONTROLLER = "twist2_g1_29dof_tracker"
CLIP_ARG = "../shared/data/mocap/cmu/amc/02/02_01.amc"  # as the command line names it (cwd: the repo)
SOURCE = f"clip:{CLIP_ARG}"
ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
CLIP = REPO / CLIP_ARG

WALK_TICKS = 400  # 8 s of the twin's time at 50 Hz: real time, so about 8 s of the test's
MIN_TRAVEL_M = 1.0
MIN_TWIN_PX = 300  # orange twin pixels in the 3D view: the robot is drawn
# The page's camera, set as a viser share link sets it (URL parameters, which win over the
# app's camera): side-on from -y and far back, so the whole walk (about 1 m/s along +x from the
# origin, drifting to +y) stays in the view. The app's own camera looks at the origin from
# +x: a twin walking the clip passes it within 2 s.
WALK_VIEW = ("initialCameraPosition=7.5,-13,3&initialCameraLookAt=7.5,1,0.6&initialCameraUp=0,0,1"
             "&initialCameraFov=0.8")


def _require_shared() -> None:
    missing = [str(p) for p in (ONNX, CLIP) if not p.is_file()]
    if missing:
        msg = f"TWIST2 ONNX or ../shared clip not found: {', '.join(missing)} (run ./dev setup)"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")


class WalkWatch(BusWatch):
    """BusWatch, plus a line for every state that arrives (BusWatch keeps only the newest
    500): (wall s, tick, x, y, z, reference_mode, controller, fallen)."""

    def __init__(self, session, keys: M.Keys, t0: float) -> None:
        self.t0, self.trace = t0, []
        super().__init__(session, keys)

    def _on_state(self, sample) -> None:
        super()._on_state(sample)
        with self.lock:
            st = self.states[-1] if self.states else None
            if st is not None and (not self.trace or st.tick != self.trace[-1][1]):
                self.trace.append((round(time.monotonic() - self.t0, 2), st.tick,
                                   *(round(v, 3) for v in st.base_pos_m), st.reference_mode, st.controller,
                                   st.fallen))

    def report(self, every: int = 25) -> str:
        with self.lock:
            rows = self.trace[::every] + self.trace[-1:]
        return "states every 0.5 s (wall s, tick, x, y, z, reference_mode, controller, fallen):\n" + "\n".join(
            str(r) for r in rows)


def _xy(st) -> np.ndarray:
    return np.asarray(st.base_pos_m[:2], dtype=np.float64)


def _shot(driver, name: str):
    """A screenshot into tests/artifacts/, its 3D view (panel and toast cropped off) as an
    array, and the twin's orange pixels there (count, centroid)."""
    from PIL import Image

    from browser import count_colour
    from web.exbody_viser.app import TWIN_RGB

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    png = ARTIFACTS / f"{name}.png"
    driver.save_screenshot(str(png))
    crop = scene_crop(png, ARTIFACTS / f"{name}_scene.png")
    px = np.asarray(Image.open(crop).convert("RGB"), dtype=np.float64)
    # The same test as count_colour, kept as a mask for the centroid.
    norm = px / np.maximum(px.sum(axis=2, keepdims=True), 1.0)
    target = np.asarray(TWIN_RGB, dtype=np.float64)
    mask = (np.abs(norm - target / target.sum()).max(axis=2) < 40 / 255.0) & (px.sum(axis=2) > 120)
    n = count_colour(crop, TWIN_RGB)
    ys, xs = np.nonzero(mask)
    centroid = (float(xs.mean()), float(ys.mean())) if len(xs) else None
    return png, px, n, centroid


def test_tracker_walks_the_twin_along_the_clip_in_the_browser(tmp_path):
    _require_shared()
    from browser import open_browser

    zport, prefix = free_port(), f"mimic{os.getpid()}"
    keys = M.Keys(prefix)
    rec_dir = tmp_path / "recordings"
    procs: list[Proc] = []
    drivers: list = []
    session = watch = None
    t_start = time.monotonic()

    def report() -> str:
        return (watch.report() if watch else "no states") + "\n" + "\n".join(p.log(25) for p in procs)

    try:
        # The viewer and its page first: they wait for the server, whose clip starts at once.
        viewer = Viewer(zport, prefix, free_port(), "--rate-hz", "5")
        procs.append(viewer)
        page = open_browser(960, 700)
        drivers.append(page)
        page.set_page_load_timeout(60)
        page.set_script_timeout(30)
        page.get(viewer.url + ("&" if "?" in viewer.url else "?") + WALK_VIEW)
        wait_hud(page, "server", lambda v: v == "waiting for server", 60, "the page waits for the server")

        server = Server(zport, prefix, rec_dir, "--policy", POLICY, "--controller", CONTROLLER,
                        "--wrists", "pd", "--source", SOURCE, ready_timeout=180)
        procs.append(server)
        assert any("file source" in line and "02_01.amc" in line for line in server.lines), server.log()
        session = zenoh_session(zport)
        watch = WalkWatch(session, keys, t_start)
        first = watch.wait_state(lambda s: True, 15, "the server's first state")
        assert first.controller == CONTROLLER and first.source == SOURCE, report()

        # The page: connected, the tracker in control, the reference tracked.
        wait_hud(page, "server", lambda v: v == "connected", 30, "the viewer connected")
        wait_hud(page, "policy", lambda v: v == CONTROLLER, 15, "the tracker in control")
        wait_hud(page, "reference", lambda v: v == "tracking", 15, "the clip tracked")
        assert hud(page, "source") == SOURCE, hud(page, "source")

        def robot_drawn():
            shot = _shot(page, "mimicry_start")
            return shot if shot[2] > MIN_TWIN_PX else None

        _, start_px, start_n, start_c = wait_until(robot_drawn, 60, "the twin drawn on the page", period=0.5)
        start_tick = watch.latest().tick

        # 8 s of the twin's time: the walk goes on, nothing falls.
        end = watch.wait_state(lambda s: s.tick >= first.tick + WALK_TICKS, 30,
                               f"{WALK_TICKS} ticks after the first state")
        travel = float(np.linalg.norm(_xy(end) - _xy(first)))
        print(f"travel {travel:.2f} m in {end.tick - first.tick} ticks\n" + report())
        with watch.lock:
            fallen_ticks = [t[1] for t in watch.trace if t[7]]
            controllers = {t[6] for t in watch.trace}
            gaps = [b[1] - a[1] for a, b in zip(watch.trace, watch.trace[1:]) if b[1] - a[1] != 1]
        assert not fallen_ticks, f"fallen at ticks {fallen_ticks[:10]}...\n{report()}"
        assert controllers == {CONTROLLER}, report()
        assert travel > MIN_TRAVEL_M, f"the twin travelled {travel:.2f} m in {end.tick - first.tick} ticks\n{report()}"
        assert end.base_pos_m[2] > 0.5, f"the base is at {end.base_pos_m[2]:.2f} m\n{report()}"
        wait_hud(page, "policy", lambda v: v == CONTROLLER, 5, "still the tracker")
        assert hud(page, "run") != "FALLEN"

        # The page shows the robot away from where the start screenshot showed it.
        png, px, n, c = _shot(page, "mimicry_walk")
        walk_tick = watch.latest().tick
        assert px.std() > 10.0, f"{png} is blank (std {px.std():.1f})"
        changed = float((np.abs(px - start_px).max(axis=2) > 40).mean())
        shots = (f"start shot (tick {start_tick}): {start_n} twin px at {start_c}; "
                 f"walk shot (tick {walk_tick}): {n} twin px at {c}; {changed:.1%} of the view changed")
        print(shots, f"; states missed on the bus: {sum(gaps) - len(gaps)}")
        assert changed > 0.005, shots
        assert n > MIN_TWIN_PX and c is not None, f"the twin is not in view: {shots}\n{report()}"
        assert math.dist(c, start_c) > 30.0, f"the twin is drawn where it started: {shots}"

        # Ctrl-C: a clean end, no falls, the session's recording written.
        watch.close()
        watch = None
        server.stop(timeout=30)
        assert server.proc.returncode == 0, server.log(60)
        wait_until(lambda: any("recording written" in line for line in server.lines), 5,
                   "`recording written` from the server", detail=lambda: server.log(60))
        ended = next((line for line in server.lines if re.search(r"session \S+ ended:", line)), None)
        assert ended is not None, server.log(60)
        falls = int(re.search(r"(\d+) falls", ended).group(1))
        assert falls == 0, ended
    finally:
        close_all(drivers, watch, session, procs)

    recs = [p for p in rec_dir.glob("*.exrec") if "-clip" not in p.name]
    assert len(recs) == 1, list(rec_dir.iterdir())
    info = subprocess.run([str(exbody_bin()), "recordings", "inspect", str(recs[0])], capture_output=True,
                          text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert re.search(r"^falls\s*: 0$", info.stdout, re.M), info.stdout
    assert re.search(r"^ended\s*: cleanly", info.stdout, re.M), info.stdout
    rec = exrec.read(recs[0])
    assert rec.footer is not None and rec.truncated is None
    states = [rec.state(k) for k in range(len(rec.ticks))]
    assert len(states) > WALK_TICKS
    assert not any(s.fallen for s in states), [s.tick for s in states if s.fallen][:10]
    assert {s.controller for s in states} == {CONTROLLER}
    recorded = float(np.linalg.norm(_xy(states[-1]) - _xy(states[0])))
    assert recorded > MIN_TRAVEL_M, f"the recording's twin travelled {recorded:.2f} m"
