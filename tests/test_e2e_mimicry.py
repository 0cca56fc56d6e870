"""End to end: the TWIST2 tracker walks the twin along a CMU walk, shown in the viser viewer.

The real server, real time (not --fast), without the rerun viewer::

    exbody serve --policy policies/twist2_g1_29dof_tracker.toml --controller twist2_g1_29dof_tracker \\
        --wrists pd --source clip:../shared/data/mocap/cmu/amc/02/02_01.amc

with the viser app (``python -m web.exbody_viser``) and a headless Chromium page on it (its camera
set by URL parameters to a wide view of the walk). The page's HUD says the tracker is in control
(Policy) and tracks the clip (Reference); over 8 s of the twin's time (400 ticks after its first
state) the base travels more than a metre on the floor and never falls: every state on the bus,
the server's summary and the recording. Then the test pauses the session on the bus, so the
twin holds where it walked to: the screenshot tests/artifacts/mimicry_walk.png shows it there,
the HUD showing the tracker; Reset from the page puts it back at its start, and
mimicry_start.png shows it there, elsewhere in the view. Ctrl-C then ends the session cleanly,
with its .exrec.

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
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import (  # noqa: E402
    ARTIFACTS, REPO, M, BusWatch, Proc, Server, Viewer, click_button, close_all, exbody_bin, free_port, hud,
    scene_crop, wait_hud, wait_until, zenoh_session,
)
import exrec  # noqa: E402
from test_e2e_serve import require  # noqa: E402

POLICY = "policies/twist2_g1_29dof_tracker.toml"
CONTROLLER = "twist2_g1_29dof_tracker"
CLIP_ARG = "../shared/data/mocap/cmu/amc/02/02_01.amc"  # as the command line names it (cwd: the repo)
SOURCE = f"clip:{CLIP_ARG}"
ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
CLIP = REPO / CLIP_ARG

WALK_TICKS = 400  # 8 s of the twin's time at 50 Hz: real time, so about 8 s of the test's
MIN_TRAVEL_M = 1.0
MIN_TWIN_PX = 150  # orange twin pixels in the 3D view: the robot is drawn
MIN_STD = 3.0  # pixel spread of the 3D view: white (a blank canvas) is 0, the floor grid alone about 9
GIZMO_PX = 90  # the axes gizmo in the view's bottom-left corner
WINDOW = (1280, 900)
# The page's camera, set as a viser share link sets it (URL parameters, which win over the
# app's camera): from -y, far back and above, so the start and the first 10 s or so of the
# walk (about 1 m/s along +x from the origin, curving to +y) are in the view. The app's own
# camera looks at the origin from +x: a twin walking the clip passes it within 2 s.
WALK_VIEW = ("initialCameraPosition=8,-12,5&initialCameraLookAt=8,2,0.5&initialCameraUp=0,0,1"
             "&initialCameraFov=0.9")


def _require_shared() -> None:
    require([ONNX, CLIP], "the TWIST2 ONNX or the ../shared clip")


class WalkWatch(BusWatch):
    """BusWatch, plus a line for every state that arrives (BusWatch keeps only the newest
    500): (wall s, tick, x, y, z, reference_mode, controller, fallen, paused)."""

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
                                   st.fallen, st.paused))

    def report(self, every: int = 25) -> str:
        with self.lock:
            rows = self.trace[::every] + self.trace[-1:]
        return "states every 0.5 s (wall s, tick, x, y, z, reference_mode, controller, fallen, paused):\n" + "\n".join(
            str(r) for r in rows)


def _xy(st) -> np.ndarray:
    return np.asarray(st.base_pos_m[:2], dtype=np.float64)


def _shot(driver, name: str):
    """A screenshot into tests/artifacts/: the file, its 3D view (the GUI panel, the toast and
    the axes gizmo left out) as an array, and the twin's orange pixels there (count, centroid)."""
    from PIL import Image

    from browser import count_colour
    from web.exbody_viser.app import TWIN_RGB

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    png = ARTIFACTS / f"{name}.png"
    driver.save_screenshot(str(png))
    crop = scene_crop(png, ARTIFACTS / f"{name}_scene.png")
    img = Image.open(crop).convert("RGB")
    img.paste((255, 255, 255), (0, img.height - GIZMO_PX, GIZMO_PX, img.height))  # its x axis is orange-red
    img.save(crop)
    px = np.asarray(img, dtype=np.float64)
    # count_colour's test, kept as a mask for the centroid.
    norm = px / np.maximum(px.sum(axis=2, keepdims=True), 1.0)
    target = np.asarray(TWIN_RGB, dtype=np.float64)
    mask = (np.abs(norm - target / target.sum()).max(axis=2) < 40 / 255.0) & (px.sum(axis=2) > 120)
    ys, xs = np.nonzero(mask)
    centroid = (round(float(xs.mean())), round(float(ys.mean()))) if len(xs) else None
    return png, px, count_colour(crop, TWIN_RGB), centroid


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
        page = open_browser(*WINDOW)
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

        # After 8 s of the twin's time the test pauses the session (a Control on the bus, on
        # time whatever the page is doing): the twin holds where it walked to, for the page to
        # show. A software-rendered screenshot takes seconds on a busy machine (10 s seen); a
        # twin still walking at 1 m/s would be out of any one view by then.
        walk_end = first.tick + WALK_TICKS
        pause_sent: list = []

        def pause_when_walked() -> None:
            try:
                st = watch.wait_state(lambda s: s.tick >= walk_end, 60, f"tick {walk_end}")
                session.put(keys.control(), M.encode(M.Control(sender="e2e-mimicry", seq=0,
                                                               command=M.ControlCommand.pause())))
                pause_sent.append(st.tick)
            except Exception as e:  # noqa: BLE001 - reported by the main thread
                pause_sent.append(e)

        pauser = threading.Thread(target=pause_when_walked, daemon=True)
        pauser.start()

        # The page: connected, the tracker in control, the reference tracked.
        wait_hud(page, "server", lambda v: v == "connected", 60, "the viewer connected")
        wait_hud(page, "policy", lambda v: v == CONTROLLER, 30, "the tracker in control")
        wait_hud(page, "reference", lambda v: v == "tracking", 30, "the clip tracked")
        assert hud(page, "source") == SOURCE, hud(page, "source")

        # 8 s of walking: more than a metre on the floor, nothing fallen, the tracker throughout.
        pauser.join(timeout=70)
        assert pause_sent and isinstance(pause_sent[0], int), (pause_sent, report())
        at = watch.wait_state(lambda s: s.paused, 10, "the server paused")
        with watch.lock:
            walked = [t for t in watch.trace if t[1] <= walk_end]
            fallen_ticks = [t[1] for t in watch.trace if t[7]]
            controllers = {t[6] for t in watch.trace}
            modes = sorted({str(t[5]) for t in walked})
            missed = sum(b[1] - a[1] - 1 for a, b in zip(watch.trace, watch.trace[1:]))
            paused_from = next(t[1] for t in watch.trace if t[8])
        end = walked[-1]
        travel = math.dist(end[2:4], first.base_pos_m[:2])
        walk = (f"travel {travel:.2f} m from tick {first.tick} to {end[1]} (base at {end[2:5]}); reference modes "
                f"{modes}; pause sent at tick {pause_sent[0]}, paused from tick {paused_from} (base at "
                f"{[round(v, 2) for v in at.base_pos_m]}); "
                f"{missed} states missed on the bus")
        print(walk + "\n" + watch.report())
        assert walk_end - end[1] < 10, walk
        assert not fallen_ticks, f"fallen at ticks {fallen_ticks[:10]}...\n{report()}"
        assert controllers == {CONTROLLER}, report()
        assert travel > MIN_TRAVEL_M, f"{walk}\n{report()}"
        assert end[4] > 0.5 and at.base_pos_m[2] > 0.5, f"{walk}\n{report()}"
        assert not at.fallen and at.controller == CONTROLLER, report()

        # The page shows the twin where it walked to, the tracker in control.
        wait_hud(page, "run", lambda v: v == "paused", 30, "the page shows paused")
        png, walk_px, walk_n, walk_c = _shot(page, "mimicry_walk")
        shown = hud(page, "loop")
        assert walk_px.std() > MIN_STD, f"{png} is blank (std {walk_px.std():.1f} in its 3D view)"
        assert walk_n > MIN_TWIN_PX and walk_c is not None, (
            f"the twin is not in {png}'s view: {walk_n} px at {walk_c}; the page shows `{shown}`, the twin "
            f"is at {at.base_pos_m}")
        assert (hud(page, "policy"), hud(page, "reference")) == (CONTROLLER, "tracking"), report()

        # Reset from the page, still paused: the twin back at its start, held there, for the
        # comparison.
        click_button(page, "Reset")
        home = watch.wait_state(lambda s: s.paused and np.linalg.norm(_xy(s) - _xy(first)) < 0.3, 10,
                                "the twin back at its start (reset from the page)")

        def start_drawn():
            shot = _shot(page, "mimicry_start")
            return shot if shot[2] > MIN_TWIN_PX and math.dist(shot[3], walk_c) > 30 else None

        _, start_px, start_n, start_c = wait_until(
            start_drawn, 30, "the page drawing the twin at its start",
            detail=lambda: f"walk shot: {walk_n} px at {walk_c}")
        changed = float((np.abs(walk_px - start_px).max(axis=2) > 40).mean())
        shots = (f"walk shot (page `{shown}`; twin at {[round(v, 2) for v in at.base_pos_m]}): "
                 f"{walk_n} twin px at {walk_c}; "
                 f"start shot (twin at {[round(v, 2) for v in home.base_pos_m]}): {start_n} px at {start_c}; "
                 f"{changed:.2%} of the view differs")
        print(shots)
        assert changed > 0.001, shots

        # Ctrl-C: a clean end, no falls, the session's recording written.
        server.stop(timeout=30)
        assert server.proc.returncode == 0, server.log(60)
        wait_until(lambda: any("recording written" in line for line in server.lines), 5,
                   "`recording written` from the server", detail=lambda: server.log(60))
        ended = next((line for line in server.lines if re.search(r"session \S+ ended:", line)), None)
        assert ended is not None, server.log(60)
        assert int(re.search(r"(\d+) falls", ended).group(1)) == 0, ended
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
    walking = [s for s in states if not s.paused]
    assert len(walking) > WALK_TICKS and not any(s.fallen for s in states), [s.tick for s in states if s.fallen][:10]
    assert {s.controller for s in states} == {CONTROLLER}
    recorded = float(np.linalg.norm(_xy(walking[-1]) - _xy(walking[0])))
    assert recorded > MIN_TRAVEL_M, f"the recording's twin travelled {recorded:.2f} m"
