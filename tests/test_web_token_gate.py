"""Remote viewers need a token: the viser viewer behind its token gate (``web/token_gate.py``).

Real parts: the exbody server binary, the viewer app as a subprocess with ``--token-file``,
plain HTTP requests, and headless Chromium pages. The gate listens on loopback here (the
tests bind nothing else); what makes it a gate does not depend on the address: without the
token nothing but a 401 comes back, with it the viewer works as it does directly.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_harness import REPO, M, Server, Viewer, close_all, free_port, wait_hud, wait_until  # noqa: E402


def _get(url: str, headers: dict | None = None) -> tuple[int, str, dict]:
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *a, **k):
            return None

    opener = urllib.request.build_opener(NoRedirect)
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with opener.open(req, timeout=10) as r:
            return r.status, r.read().decode(errors="replace"), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode(errors="replace"), dict(e.headers)


def test_make_token_writes_a_private_file_and_short_tokens_are_refused(tmp_path):
    path = tmp_path / "conf" / "viewer-token"
    out = subprocess.run([sys.executable, "-m", "web.token_gate", "--make-token", str(path)], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    token = path.read_text().strip()
    assert len(token) >= 30
    again = tmp_path / "again"
    subprocess.run([sys.executable, "-m", "web.token_gate", "--make-token", str(again)], cwd=REPO, check=True,
                   capture_output=True, timeout=60)
    assert again.read_text().strip() != token, "two tokens alike"
    short = tmp_path / "short"
    short.write_text("abc\n")
    from web.token_gate import read_token

    with pytest.raises(SystemExit, match="at least 16"):
        read_token(short)


def test_a_non_loopback_viewer_without_a_token_does_not_start():
    out = subprocess.run([sys.executable, "-m", "web.exbody_viser", "--host", "0.0.0.0", "--port", str(free_port()),
                          "--duration-secs", "1"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "--token-file" in out.stderr and "SSH tunnel" in out.stderr, out.stderr[-2000:]
    # And the gate itself guards loopback endpoints only.
    out = subprocess.run([sys.executable, "-m", "web.token_gate", "--listen", "127.0.0.1:0",
                          "--upstream", "http://10.1.2.3:8080", "--token-file", "/nonexistent"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not on loopback" in out.stderr, out.stderr


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gate")
    token_file = tmp / "viewer-token"
    from web.token_gate import make_token

    token = make_token(token_file)
    zport = free_port()
    prefix = f"gate{os.getpid()}"
    procs, drivers = [], []
    try:
        server = Server(zport, prefix, tmp / "recordings")
        procs.append(server)
        viewer = Viewer(zport, prefix, free_port(), "--rate-hz", "5", "--token-file", str(token_file))
        procs.append(viewer)
        yield {"url": viewer.url, "token": token, "viewer": viewer, "drivers": drivers, "server": server,
               "prefix": prefix}
    finally:
        close_all(drivers, None, None, procs)


def test_without_the_token_only_401_comes_back(gated):
    url, token = gated["url"], gated["token"]
    for path in ("/", "/index.html", "/assets/x.js"):
        code, body, _ = _get(url + path)
        assert code == 401 and "token" in body, (path, code, body[:200])
    code, _, _ = _get(url + "/?token=" + token[:-1] + ("A" if token[-1] != "A" else "B"))
    assert code == 401, "a wrong token let in"
    code, _, _ = _get(url + "/", {"Authorization": "Bearer " + token + "x"})
    assert code == 401
    code, _, _ = _get(url + "/", {"Cookie": "exbody_token=" + token[:20]})
    assert code == 401
    # The viewer's WebSocket is refused too.
    import websockets.sync.client as wsc
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as e:
        wsc.connect("ws" + url[len("http"):] + "/", open_timeout=10)
    assert e.value.response.status_code == 401
    assert "refused" in gated["viewer"].log(2000), "the refusals are not logged"
    assert token not in gated["viewer"].log(2000), "the token is in the log"


def test_with_the_token_the_page_is_the_viewers_and_the_url_loses_the_token(gated):
    url, token = gated["url"], gated["token"]
    code, _, headers = _get(url + "/?token=" + token + "&x=1")
    assert code == 302, code
    assert headers["Location"] == "/?x=1", headers["Location"]
    cookie = headers["Set-Cookie"]
    assert "exbody_token=" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie, cookie
    code, body, _ = _get(url + "/", {"Authorization": "Bearer " + token})
    assert code == 200, code
    inner = gated["viewer"].log(2000).split("the viewer on 127.0.0.1:", 1)[1].split(";", 1)[0]
    code_direct, body_direct, _ = _get(f"http://127.0.0.1:{inner}/")
    assert code_direct == 200 and body == body_direct, "the gate's page is not the viewer's"


def test_a_browser_with_the_token_sees_the_twin_and_one_without_sees_401(gated):
    from browser import open_browser

    url, token = gated["url"], gated["token"]
    d = open_browser(960, 700)
    gated["drivers"].append(d)
    d.set_page_load_timeout(60)
    d.get(url + "/?token=" + token)
    assert "token" not in d.current_url, d.current_url
    wait_hud(d, "server", lambda v: v == "connected", 90, "the gated page connected to the server")
    wait_hud(d, "source", lambda v: v == "builtin", 30, "the built-in source on the gated page")
    # A reload keeps it in (the cookie), the token no longer in the address.
    d.refresh()
    wait_hud(d, "server", lambda v: v == "connected", 90, "the gated page after a reload")
    other = open_browser(640, 480)
    gated["drivers"].append(other)
    other.get(url + "/")
    body = other.find_element("tag name", "body").text
    assert "needs the viewer token" in body, body[:300]
    wait_until(lambda: "refused GET /" in gated["viewer"].log(2000), 10, "the refusal logged")
