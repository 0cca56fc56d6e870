"""Automatic policy selection seen in a browser: the real server with the shipped registry
(`serve --registry policies/registry.toml`, the built-in program, real time), the viser viewer
and a headless Chromium page. The program dances at 10-16 s: the HUD's Policy row must show the
dance specialist after the dwell, its Selection row the decision with its reason, and the
generalist again after the squat starts (release); the twin states on the bus agree, and the
session info carries the same decision. Nothing here needs ../shared (the policies are
committed).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import (  # noqa: E402
    ARTIFACTS, M, BusWatch, Server, Viewer, close_all, free_port, wait_hud, zenoh_session,
)

REPO = Path(__file__).resolve().parents[1]


def test_the_hud_follows_automatic_selection(tmp_path):
    from browser import open_browser

    zport = free_port()
    prefix = f"sel{free_port()}"
    keys = M.Keys(prefix)
    procs, drivers, session, watch = [], [], None, None
    try:
        procs.append(Server(zport, prefix, tmp_path / "recordings", "--registry", str(REPO / "policies" / "registry.toml"),
                            "--builtin-walk"))
        viewer = Viewer(zport, prefix, free_port(), "--rate-hz", "5", listen=free_port())
        procs.append(viewer)
        session = zenoh_session(zport, viewer.listen)
        # Every state of the run (60 s): the HUD checks below may take long on a loaded machine,
        # and the first hand-back state must still be there when the test looks for it.
        watch = BusWatch(session, keys, keep=3000)
        page = open_browser(960, 700)
        drivers.append(page)
        page.set_page_load_timeout(60)
        page.get(viewer.url)
        wait_hud(page, "server", lambda v: v == "connected", 60, "the viewer connected")
        wait_hud(page, "policy", lambda v: v == "exbody2_generalist", 20, "the session starts on the generalist")
        # The built-in program dances from 10 s; the dance specialist after the 0.5 s dwell.
        # The first such state: on a loaded machine the test may look after the squat began.
        st = watch.wait_first_state(lambda s: s.controller == "exbody2_dance", 40,
                                    "the server hands over to the dance specialist")
        assert st.label == "dance", st.label
        assert st.sim_time_secs >= 10.5 - 0.05, st.sim_time_secs
        wait_hud(page, "policy", lambda v: v == "exbody2_dance", 15, "the HUD shows the dance specialist")
        reason = wait_hud(page, "selection", lambda v: v.startswith("exbody2_dance:") and "dance" in v, 15,
                          "the HUD shows the decision and its reason")
        replies = list(session.get(keys.session_info(), timeout=5.0))
        info = M.decode(bytes(replies[0].ok.payload.to_bytes()), M.SessionInfo)
        assert info.selection and info.selection.startswith("exbody2_dance:"), info.selection
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.save_screenshot(str(ARTIFACTS / "viser_selection_dance.png"))
        # The squat (16 s) has no specialist: back to the generalist after the 1 s release.
        back = lambda s: s.controller == "exbody2_generalist" and s.sim_time_secs > 16.0  # noqa: E731
        st = watch.wait_first_state(back, 30, "the generalist again after the dance")
        assert st.label == "squat", (st.label, st.sim_time_secs)
        wait_hud(page, "policy", lambda v: v == "exbody2_generalist", 15, "the HUD shows the generalist again")
        wait_hud(page, "selection", lambda v: v.startswith("exbody2_generalist:") and v != reason, 15,
                 "the HUD shows the hand-back and its reason")
        with watch.lock:
            assert not any(s.fallen for s in watch.states), "the twin fell (in the states kept, the last 500)"
    finally:
        close_all(drivers, watch, session, procs)
