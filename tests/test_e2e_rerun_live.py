"""A browser that opens the rerun web viewer late in a session follows it live, not its start.

The real server (real time, the built-in program, the rerun viewer on), a headless Chromium on
its web viewer 60 s into the session. What the viewer shows is read from the viewer itself:
its page keeps the wasm app's `WebHandle` in a local variable, so the test serves the viewer's
own files through a small same-origin proxy that changes one line of its `index.html` to keep
that handle on `window` as well; the test then asks it, through its own API
(`get_time_for_timeline`, `get_timeline_time_range`), which tick its time cursor is on and
which ticks it holds, and compares them with the server's latest tick on the bus. Nothing
here needs ../shared.
"""

from __future__ import annotations

import json
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import ARTIFACTS, M, Server, free_port, zenoh_session  # noqa: E402

# The page's own line that makes the handle; the proxy keeps the handle on `window` too.
HANDLE_LINE = "let handle = new wasm_bindgen.WebHandle(options);"
JOIN_AFTER_SECS = 60.0
# The bounds this test holds the late viewer to, a minute after it opened: its cursor within
# this much of the server's latest tick, and moving at at least LIVE_SPEED_MIN of real time over
# the last 20 s (it follows live data, not history). Measured here (2 cores, the viewer
# rendering through SwiftShader), 2026-12-22: with the time panel left to rerun's default
# (playing from where it joined) 9.5 s behind at 1.0x and 13.1 s at 0.89x; with the live
# stream's blueprint set to follow the newest data, three runs 2.1 s, 9.2 s and 7.7 s behind at
# 1.04-1.15x (the cursor on the newest tick it holds; the rest is how fast the page ingests
# while it renders in software), and 41 s with two other servers busy on the same 2 cores;
# with the old 256 MB history it never left its join tick (0x). The printed line says how far.
BEHIND_MAX_SECS = 30.0
LIVE_SPEED_MIN = 0.5
CONTROL_HZ = 50.0

VIEWER_JS = """
const h = window.__exbodyRerun;
if (!h) return null;
const r = h.get_active_recording_id();
if (!r) return null;
const range = h.get_timeline_time_range(r, 'tick');
return {recording: r, timeline: h.get_active_timeline(r), cursor: h.get_time_for_timeline(r, 'tick') ?? null,
        min: range ? range.min : null, max: range ? range.max : null};
"""


class ViewerProxy:
    """Serves the server's rerun web viewer on another loopback port, same origin for the page,
    with `index.html`'s handle kept on `window.__exbodyRerun`."""

    def __init__(self, upstream: str) -> None:
        up = upstream

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802 - the http.server name
                try:
                    with urllib.request.urlopen(up + self.path, timeout=30) as r:
                        body, ctype = r.read(), r.headers.get("Content-Type", "application/octet-stream")
                except Exception as e:  # noqa: BLE001 - a 404 or a refused connection
                    self.send_error(502, str(e))
                    return
                if self.path.split("?")[0] in ("/", "/index.html"):
                    text = body.decode()
                    assert HANDLE_LINE in text, "the rerun web viewer's index.html changed: update HANDLE_LINE"
                    body = text.replace(HANDLE_LINE, HANDLE_LINE + " window.__exbodyRerun = handle;").encode()
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.port = free_port()
        self.http = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.http.shutdown()


def test_a_viewer_that_opens_a_minute_in_sees_now(tmp_path):
    from browser import open_browser

    srv = Server(tmp_path)
    proxy, driver, session = None, None, None
    try:
        session = zenoh_session(srv.zport)
        latest = [None]
        sub = session.declare_subscriber(srv.keys.twin_state(),
                                         lambda s: latest.__setitem__(0, M.decode(bytes(s.payload.to_bytes()), M.TwinState)))
        deadline = time.time() + JOIN_AFTER_SECS + 60
        while time.time() < deadline and (latest[0] is None or latest[0].sim_time_secs < JOIN_AFTER_SECS):
            time.sleep(0.5)
        assert latest[0] is not None and latest[0].sim_time_secs >= JOIN_AFTER_SECS, srv.log()
        proxy = ViewerProxy(f"http://127.0.0.1:{srv.web}")
        driver = open_browser(800, 500)  # SwiftShader renders on the CPU: fewer pixels leave it time to ingest
        driver.set_page_load_timeout(60)
        opened = time.time()
        driver.get(srv.url.replace(f":{srv.web}/", f":{proxy.port}/", 1))
        seen = []
        while time.time() - opened < 60:
            v = driver.execute_script(VIEWER_JS)
            if v and v["cursor"] is not None:
                seen.append((round(time.time() - opened, 1), latest[0].tick, v["cursor"], v["min"], v["max"]))
            time.sleep(1.0)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / "rerun_viewer_late.png"))
        ARTIFACTS.joinpath("rerun_viewer_late.json").write_text(json.dumps(seen))
        assert seen, "the viewer never showed a tick"
        first = next(r for r in seen if r[0] >= seen[-1][0] - 20.0)
        speed = (seen[-1][2] - first[2]) / CONTROL_HZ / max(seen[-1][0] - first[0], 1e-9)
        behind = (seen[-1][1] - seen[-1][2]) / CONTROL_HZ
        print(f"late viewer (opened at sim time {JOIN_AFTER_SECS:.0f} s): first tick shown {seen[0][0]} s after opening; "
              f"a minute after opening {behind:.1f} s behind the server, its cursor moving at {speed:.2f}x real time "
              f"over the last {seen[-1][0] - first[0]:.0f} s; it holds ticks {seen[-1][3]}-{seen[-1][4]}, "
              f"the history it got at first back to {min(r[3] for r in seen[:3])}")
        assert speed >= LIVE_SPEED_MIN, f"the viewer's cursor moves at {speed:.2f}x real time (stuck in history?): {seen[-5:]}"
        assert behind <= BEHIND_MAX_SECS, f"the viewer is {behind:.1f} s behind the server a minute after opening: {seen[-5:]}"
        sub.undeclare()
    finally:
        if driver is not None:
            driver.quit()
        if proxy is not None:
            proxy.close()
        if session is not None:
            session.close()
        srv.stop()
