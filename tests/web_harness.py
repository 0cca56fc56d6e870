"""Processes and page helpers for the viser viewer tests (tests/test_web_viser.py).

Every wait here has a timeout; every process started here is stopped by its own handle.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "motion_sources", REPO / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import exbody_msgs as M  # noqa: E402

ARTIFACTS = REPO / "tests" / "artifacts"


from test_e2e_serve import exbody_bin, free_port  # noqa: E402  (one definition for all e2e tests)


def wait_until(pred: Callable[[], object], timeout: float, what: str, period: float = 0.1, detail=None):
    """Polls ``pred`` until it returns something truthy (returned), or fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    last_exc = None
    while True:
        try:
            value = pred()
            if value:
                return value
        except Exception as e:  # noqa: BLE001 - e.g. a page mid-update; retried
            last_exc = e
        if time.monotonic() > deadline:
            extra = detail() if detail else ""
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}"
                                 + (f" (last error: {last_exc})" if last_exc else "") + (f"\n{extra}" if extra else ""))
        time.sleep(period)


class Proc:
    """A child process whose output is kept (last lines) and can be waited on for a line."""

    def __init__(self, name: str, argv: list[str], **kw) -> None:
        self.name = name
        self.lines: list[str] = []
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=REPO, **kw)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if len(self.lines) > 2000:
                del self.lines[:1000]

    def log(self, n: int = 40) -> str:
        return f"--- {self.name} (last {n} lines) ---\n" + "\n".join(self.lines[-n:])

    def wait_line(self, needle: str, timeout: float) -> str:
        def find():
            assert self.proc.poll() is None, f"{self.name} exited with {self.proc.returncode}"
            return next((line for line in self.lines if needle in line), None)
        return wait_until(find, timeout, f"`{needle}` from {self.name}", detail=self.log)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


class Server(Proc):
    """The real exbody binary, without the rerun viewer, on the given zenoh port; ``extra``
    are more ``serve`` arguments (a policy, a file source ...)."""

    def __init__(self, zport: int, prefix: str, rec_dir: Path, *extra: str, ready_timeout: float = 60.0) -> None:
        binary = exbody_bin()
        assert binary.exists(), f"{binary} missing: build with ./dev setup"
        super().__init__("exbody serve", [
            str(binary), "serve", "--listen", f"tcp/127.0.0.1:{zport}", "--prefix", prefix,
            "--web-port", str(free_port()), "--grpc-port", str(free_port()),
            "--recordings-dir", str(rec_dir), "--no-viewer", *extra,
        ])
        self.wait_line("Ctrl-C to stop", ready_timeout)


class Viewer(Proc):
    """The viser app (python -m web.exbody_viser)."""

    def __init__(self, zport: int, prefix: str, port: int, *extra: str, listen: int | None = None) -> None:
        self.listen = listen
        listen_args = ["--listen", f"tcp/127.0.0.1:{listen}"] if listen else []
        super().__init__("viser viewer", [
            sys.executable, "-m", "web.exbody_viser", "--connect", f"tcp/127.0.0.1:{zport}",
            "--prefix", prefix, "--port", str(port), *listen_args, *extra,
        ], env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = self.wait_line("exbody viewer: http://", 60)
        self.url = line.split("exbody viewer:", 1)[1].split()[0]


def zenoh_session(*ports: int):
    """A peer connected to the given local ports. Peers that only share the server do not
    hear each other (the server does not forward between them), so a test that watches
    the viewer's controls or feeds it junk connects to the viewer's --listen port too."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in ports]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/exit_on_failure", "false")
    return zenoh.open(conf)


class BusWatch:
    """The server's TwinState and LinkPoses streams and the Control requests on the bus, as the
    test sees them."""

    def __init__(self, session, keys: M.Keys, keep: int = 500) -> None:
        """``keep``: states (and link poses) kept (the last ``keep`` ticks: 500 is 10 s at 50 Hz)."""
        self.lock = threading.Lock()
        self.keep = keep
        self.states: list = []
        self.links: dict[int, object] = {}  # tick -> LinkPoses
        self.controls: list = []
        self.subs = [
            session.declare_subscriber(keys.twin_state(), self._on_state),
            session.declare_subscriber(keys.twin_links(), self._on_links),
            session.declare_subscriber(keys.control(), self._on_control),
        ]

    def _on_links(self, sample) -> None:
        try:
            lp = M.decode(bytes(sample.payload.to_bytes()), M.LinkPoses)
        except M.SchemaError:
            return
        with self.lock:
            self.links[lp.tick] = lp
            while len(self.links) > self.keep:
                del self.links[next(iter(self.links))]

    def _on_state(self, sample) -> None:
        try:
            st = M.decode(bytes(sample.payload.to_bytes()), M.TwinState)
        except M.SchemaError:
            return  # the junk this test sends itself
        with self.lock:
            self.states.append(st)
            del self.states[:-self.keep]

    def _on_control(self, sample) -> None:
        try:
            c = M.decode(bytes(sample.payload.to_bytes()), M.Control)
        except M.SchemaError:
            return
        with self.lock:
            self.controls.append(c)

    def clear(self) -> None:
        """Forgets what was seen so far: later waits match only what arrives from now on."""
        with self.lock:
            self.states.clear()
            self.links.clear()
            self.controls.clear()

    def latest(self):
        with self.lock:
            return self.states[-1] if self.states else None

    def wait_state(self, pred, timeout: float, what: str):
        def find():
            with self.lock:
                return next((s for s in reversed(self.states[-50:]) if pred(s)), None)
        return wait_until(find, timeout, what, detail=lambda: f"last state: {self.latest()}")

    def wait_first_state(self, pred, timeout: float, what: str):
        """The earliest kept state that satisfies ``pred`` (``wait_state`` gives the latest of the
        last 50: a test thread slowed by a loaded machine may look seconds after the event, when
        the latest matching state no longer shows the moment it began)."""
        def find():
            with self.lock:
                return next((s for s in self.states if pred(s)), None)
        return wait_until(find, timeout, what, detail=lambda: f"last state: {self.latest()}")

    def wait_control(self, pred, timeout: float, what: str):
        def find():
            with self.lock:
                return next((c for c in self.controls if pred(c)), None)
        return wait_until(find, timeout, what, detail=lambda: f"controls seen: {self.controls}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


# --------------------------------------------------------------------------------------------
# Pages
# --------------------------------------------------------------------------------------------

_HUD_JS = "const e = document.getElementById(arguments[0]); return e ? e.textContent : null;"


def hud(driver, key: str) -> str | None:
    """A HUD value (``exbody-hud-<key>``) as the page shows it now."""
    return driver.execute_script(_HUD_JS, f"exbody-hud-{key}")


def wait_hud(driver, key: str, pred: Callable[[str], bool], timeout: float, what: str) -> str:
    def check():
        v = hud(driver, key)
        return v if v is not None and pred(v) else None
    return wait_until(check, timeout, f"{what} (HUD `{key}`)", period=0.25,
                      detail=lambda: f"HUD {key} = {hud(driver, key)!r}")


def labelled_input(driver, label: str):
    """The input of a viser GUI control by its label (``<label for=uuid>``)."""
    from selenium.webdriver.common.by import By

    el = driver.find_element(By.XPATH, f"//label[normalize-space()='{label}']")
    return driver.find_element(By.ID, el.get_attribute("for"))


def choose(driver, label: str, option: str, timeout: float = 20.0) -> None:
    """Picks ``option`` in the viser dropdown labelled ``label``, as a user does."""
    from selenium.webdriver.common.by import By

    def open_and_pick():
        inp = labelled_input(driver, label)
        if inp.get_attribute("disabled") is not None:
            return False
        inp.click()
        opts = driver.find_elements(By.XPATH, f"//*[@role='option'][normalize-space()='{option}']")
        if not opts:
            return False
        # A script click lands on the option itself, wherever the popup is drawn this instant.
        driver.execute_script("arguments[0].click();", opts[0])
        return True

    wait_until(open_and_pick, timeout, f"option `{option}` of `{label}`", period=0.5)


def click_button(driver, text: str, timeout: float = 20.0) -> None:
    from selenium.webdriver.common.by import By

    def click():
        for b in driver.find_elements(By.XPATH, f"//button[normalize-space()='{text}']"):
            if b.is_enabled() and b.get_attribute("data-disabled") is None:
                b.click()
                return True
        return False

    wait_until(click, timeout, f"an enabled `{text}` button", period=0.25)


def type_number(driver, label: str, value: int, timeout: float = 20.0) -> None:
    """Types ``value`` into the viser number input labelled ``label``, as a user does."""
    from selenium.webdriver.common.keys import Keys

    def put():
        inp = labelled_input(driver, label)
        if inp.get_attribute("disabled") is not None:
            return False
        inp.click()
        inp.send_keys(Keys.CONTROL, "a")
        inp.send_keys(Keys.BACKSPACE)
        inp.send_keys(str(value))
        inp.send_keys(Keys.TAB)
        return inp.get_attribute("value") == str(value)

    wait_until(put, timeout, f"`{value}` typed into `{label}`", period=0.5)


_THUMB_XPATH = "//label[normalize-space()='{label}']/following::*[@role='slider'][1]"


def _slider_thumb(driver, label: str):
    """The thumb of the viser slider labelled ``label``; None while it is disabled."""
    from selenium.webdriver.common.by import By

    thumb = driver.find_element(By.XPATH, _THUMB_XPATH.format(label=label))
    if thumb.get_attribute("aria-disabled") == "true" or thumb.get_attribute("data-disabled") is not None:
        return None
    return thumb


def slider_key(driver, label: str, key: str, timeout: float = 20.0) -> None:
    """Presses ``key`` (a selenium ``Keys`` value) on the thumb of the viser slider labelled
    ``label``, as a keyboard user does (Home/End/arrows move it)."""
    def press():
        thumb = _slider_thumb(driver, label)
        if thumb is None:
            return False
        thumb.send_keys(key)
        return True

    wait_until(press, timeout, f"the `{label}` slider", period=0.5)


def slider_thumb_value(driver, label: str) -> int | None:
    """The value the thumb of the viser slider labelled ``label`` shows (``aria-valuenow``)."""
    from selenium.webdriver.common.by import By

    v = driver.find_element(By.XPATH, _THUMB_XPATH.format(label=label)).get_attribute("aria-valuenow")
    return int(float(v)) if v is not None else None


def slider_drag(driver, label: str, fraction: float, timeout: float = 20.0) -> None:
    """Drags the thumb of the viser slider labelled ``label`` with the mouse, in small steps,
    to ``fraction`` (0..1) of its track's width, and lets go there."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    def drag():
        thumb = _slider_thumb(driver, label)
        if thumb is None:
            return False
        root = thumb.find_element(By.XPATH, "ancestor::*[contains(@class,'mantine-Slider-root')][1]")
        track = root.find_element(By.XPATH, ".//*[contains(@class,'mantine-Slider-track')]")
        # The thumb must be at rest (the app may still be moving it to the server's tick, or
        # the page reflowing): a drag planned from a stale position lands elsewhere.
        t = thumb.rect
        time.sleep(0.4)
        if thumb.rect != t:
            return False
        t, tr = thumb.rect, track.rect
        x0 = t["x"] + t["width"] / 2
        x1 = tr["x"] + fraction * tr["width"]
        dx, steps, moved = round(x1 - x0), 12, 0
        chain = ActionChains(driver, duration=50).move_to_element(thumb).click_and_hold()
        for i in range(1, steps + 1):  # offsets are whole pixels; they add up to dx
            step = round(dx * i / steps) - moved
            moved += step
            chain = chain.move_by_offset(step, 0)
        chain.release().perform()
        return True

    wait_until(drag, timeout, f"the `{label}` slider to drag", period=0.5)


def button_enabled(driver, text: str) -> bool:
    from selenium.webdriver.common.by import By

    bs = driver.find_elements(By.XPATH, f"//button[normalize-space()='{text}']")
    return bool(bs) and bs[0].is_enabled() and bs[0].get_attribute("data-disabled") is None


def scene_crop(png: Path, out: Path, panel_px: int = 350, top_px: int = 170) -> Path:
    """The 3D view of a screenshot without the GUI panel (right) and the toast (top left),
    whose Mantine blues and orange would count as robot pixels."""
    from PIL import Image

    img = Image.open(png).convert("RGB")
    w, h = img.size
    img.crop((0, top_px, max(1, w - panel_px), h)).save(out)
    return out


def close_all(drivers: list, watch, session, procs: list) -> None:
    """Tears a test setup down, newest first: browsers, the bus watch, the zenoh session, then
    the processes (SIGINT, so servers write their footers)."""
    for d in drivers:
        try:
            d.quit()
        except Exception:  # noqa: BLE001
            pass
    if watch is not None:
        watch.close()
    if session is not None:
        session.close()
    for p in reversed(procs):
        p.stop()
