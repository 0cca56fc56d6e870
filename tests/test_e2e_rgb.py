"""End to end: live RGB mimicry. ``motion_sources/rgb/rgb_source.py`` (mediapipe, in the pose
venv of ``motion_sources/rgb/setup_venv.sh``) turns real photos of people into HumanPoseFrames;
the real server binary retargets them onto the twin (reference_pd) over zenoh on loopback.

The test videos are made here from two photos of ``../shared/data/images/people/`` (COCO):
``000000581357`` (a skateboarder facing the camera, his left arm raised high and out to his
left, the right arm low) and ``000000581667`` (a skateboarder, both arms down by his sides), plus
the first one mirrored (the right arm raised). Each frame gets a little sensor-like noise (a
real camera never repeats an image byte for byte; a repeated one is a frozen camera).

1. ``--video``: the twin tracks source ``rgb``; its left shoulder roll is clearly higher (raised
   sideways: positive on the left arm) in the left-arm-up segment than in the arms-down one, and
   its right shoulder roll clearly lower (negative on the right arm) in the mirrored segment.
2. The webcam page in headless Chromium (a fake camera playing the same photos) streaming into
   ``rgb_source.py --webcam-port``: the same on the twin, and the page draws 33 landmarks.
3. Bad input: blank frames publish nothing and the source keeps going (a person after them is
   published); a missing video and a camera that cannot be opened exit 2 with a message; a
   frozen camera gives no new capture stamps.

No timing assertions (speed is in BENCHMARKS.md). The server runs with
``--source-timeout-secs 1`` so a slow estimator on a loaded 2-core machine still counts as live.
Without ``../shared`` or without the pose venv (offline) the tests skip with the reason, or fail
with EXBODY_REQUIRE_SHARED=1.
"""

from __future__ import annotations

import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import ARTIFACTS, REPO, M, Server, StateWatch, zenoh_session  # noqa: E402
from y4m import fit, with_noise, write_y4m  # noqa: E402

PHOTOS = REPO.parent / "shared" / "data" / "images" / "people"
LEFT_ARM_UP = PHOTOS / "000000581357.jpg"
ARMS_DOWN = PHOTOS / "000000581667.jpg"
RGB_SOURCE = REPO / "motion_sources" / "rgb" / "rgb_source.py"
SETUP_VENV = REPO / "motion_sources" / "rgb" / "setup_venv.sh"
SOURCE = "rgb"
FPS = 10
SEGMENT_SECS = 3.0
# (name, photo, mirrored) in video order.
SEGMENTS = (("left_up", LEFT_ARM_UP, False), ("down", ARMS_DOWN, False), ("right_up", LEFT_ARM_UP, True),
            ("down_again", ARMS_DOWN, False))
L_ROLL = M.EXBODY2_JOINTS.index("left_shoulder_roll_joint")
R_ROLL = M.EXBODY2_JOINTS.index("right_shoulder_roll_joint")
L_PITCH = M.EXBODY2_JOINTS.index("left_shoulder_pitch_joint")
R_PITCH = M.EXBODY2_JOINTS.index("right_shoulder_pitch_joint")
ROLL_MARGIN_RAD = 0.4
SETTLE_SECS = 1.2  # after a segment starts: the reference has left the previous pose


def missing(msg: str) -> None:
    if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


# --------------------------------------------------------------------------------------------
# Fixtures: the pose venv, the photos, the videos, one server
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pose_python() -> str:
    try:
        out = subprocess.run(["bash", str(SETUP_VENV)], capture_output=True, text=True, timeout=1800)
    except subprocess.TimeoutExpired:
        missing("motion_sources/rgb/setup_venv.sh took over 30 min (offline?)")
    if out.returncode != 0:
        missing(f"the pose venv could not be made (offline?): motion_sources/rgb/setup_venv.sh exited "
                f"{out.returncode}: {out.stderr.strip().splitlines()[-3:]}")
    return out.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def media(tmp_path_factory) -> dict[str, Path]:
    if not (LEFT_ARM_UP.is_file() and ARMS_DOWN.is_file()):
        missing(f"photos not found: {LEFT_ARM_UP}, {ARMS_DOWN} (../shared)")
    d = tmp_path_factory.mktemp("rgb_media")
    rng = np.random.default_rng(13)
    n = int(SEGMENT_SECS * FPS)
    stills = {name: fit(photo, mirror=mirror) for name, photo, mirror in SEGMENTS}
    out = {"segments": d / "segments.y4m", "left_up": d / "left_up.y4m", "down": d / "down.y4m",
           "blank_then_person": d / "blank_then_person.y4m", "frozen": d / "frozen.y4m"}
    write_y4m(out["segments"], (with_noise(stills[name], rng) for name, _, _ in SEGMENTS for _ in range(n)), FPS)
    # The browser's fake camera loops its file: one pose per file, 2 s at 15 fps.
    for name in ("left_up", "down"):
        write_y4m(out[name], (with_noise(stills[name], rng) for _ in range(30)), 15)
    blank = np.full_like(stills["down"], 128)
    write_y4m(out["blank_then_person"],
              [with_noise(blank, rng) for _ in range(20)] + [with_noise(stills["left_up"], rng) for _ in range(20)], FPS)
    frozen = with_noise(stills["left_up"], rng)
    write_y4m(out["frozen"], [with_noise(stills["left_up"], rng) for _ in range(10)] + [frozen] * 30, FPS)
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("rgb"), extra_args=["--no-viewer", "--source", SOURCE,
                                                              "--source-timeout-secs", "1.0"])
    yield srv
    srv.stop()


class Frames:
    """HumanPoseFrames of source ``rgb`` as they arrive: [(monotonic t, frame)]."""

    def __init__(self, session, key: str):
        self.frames: list = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        f = M.decode(bytes(sample.payload.to_bytes()), M.HumanPoseFrame)
        with self.lock:
            self.frames.append((time.monotonic(), f))

    def since(self, t0: float) -> list:
        with self.lock:
            return [(t, f) for t, f in self.frames if t >= t0]


class TimedStates(StateWatch):
    def __init__(self, session, key: str):
        self.timed: list = []
        super().__init__(session, key)

    def _on(self, sample):
        n = len(self.states)
        super()._on(sample)
        with self.lock:
            if len(self.states) > n:
                self.timed.append((time.monotonic(), self.states[-1]))

    def between(self, t0: float, t1: float) -> list:
        with self.lock:
            return [s for t, s in self.timed if t0 <= t <= t1]


@pytest.fixture(scope="module")
def bus(server):
    session = zenoh_session(server.zport)
    frames = Frames(session, server.keys.human(SOURCE))
    states = TimedStates(session, server.keys.twin_state())
    yield frames, states
    frames.sub.undeclare()
    states.sub.undeclare()
    session.close()


class RgbSource:
    """rgb_source.py in the pose venv, its output collected by a thread."""

    def __init__(self, python: str, server: Server, *args: str):
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [python, str(RGB_SOURCE), "--connect", f"tcp/127.0.0.1:{server.zport}", "--prefix", server.prefix,
             "--source", SOURCE, "--health-every", "2", *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def log(self) -> str:
        return "\n".join(l for l in self.lines if l.startswith("rgb_source:"))

    def wait_line(self, pattern: str, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for l in list(self.lines):
                if m := re.search(pattern, l):
                    return m
            assert self.proc.poll() is None, f"rgb_source exited {self.proc.returncode}:\n{self.log()}"
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r} in {timeout} s:\n{self.log()}")

    def finish(self, timeout: float) -> int:
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
        self.reader.join(timeout=10)
        return self.proc.returncode

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.reader.join(timeout=10)
        return self.proc.returncode

    def stamp0(self) -> float:
        return float(self.wait_line(r"capture stamps from (\d+\.\d+)", 1).group(1))


def medians(states: list) -> dict[str, float]:
    return {name: statistics.median(s.ref_joint_pos_rad[i] for s in states)
            for name, i in (("l_roll", L_ROLL), ("r_roll", R_ROLL), ("l_pitch", L_PITCH), ("r_pitch", R_PITCH))}


def _fmt(d: dict) -> str:
    return ", ".join(f"{k} {v:+.2f}" for k, v in d.items())


# --------------------------------------------------------------------------------------------
# 1. A video drives the twin
# --------------------------------------------------------------------------------------------


def test_1_video_drives_the_twin(pose_python, media, server, bus):
    frames, states = bus
    states.wait_for(lambda st: True, 60, "any twin state")
    t0 = time.monotonic()
    src = RgbSource(pose_python, server, "--video", str(media["segments"]), "--label", "rgb_test")
    code = src.finish(240)
    time.sleep(0.3)
    assert code == 0, f"rgb_source exited {code}:\n{src.log()}"
    assert "end of video" in src.log(), src.log()
    got = frames.since(t0)
    stamp0 = src.stamp0()
    n_total = int(len(SEGMENTS) * SEGMENT_SECS * FPS)
    assert len(got) >= n_total // 4, f"only {len(got)} of {n_total} frames published:\n{src.log()}"
    assert all(f.source == SOURCE and f.label == "rgb_test" and not f.camera_frame for _, f in got)
    seen = states.between(t0, time.monotonic())
    assert seen and all(s.source == SOURCE for s in seen), {s.source for s in seen}
    assert any(s.reference_mode == "tracking" for s in seen), sorted({str(s.reference_mode) for s in seen})
    assert max(s.rejected_msgs for s in seen) == 0, server.log()
    per_segment = {}
    for k, (name, _, _) in enumerate(SEGMENTS):
        lo, hi = k * SEGMENT_SECS + SETTLE_SECS, (k + 1) * SEGMENT_SECS - 0.1
        arrivals = [t for t, f in got if lo <= f.capture_stamp_secs - stamp0 <= hi]
        assert len(arrivals) >= 3, f"segment {name}: {len(arrivals)} frames published in its middle:\n{src.log()}"
        tracked = [s for s in states.between(min(arrivals), max(arrivals) + 0.1) if s.reference_mode == "tracking"]
        assert len(tracked) >= 5, f"segment {name}: {len(tracked)} tracking states"
        per_segment[name] = medians(tracked)
    report = "\n".join(f"  {name:10s} {_fmt(m)}" for name, m in per_segment.items())
    print(f"video: {len(got)} of {n_total} frames published; median shoulder references (rad):\n{report}")
    print(src.log().splitlines()[-1])
    down = per_segment["down"]
    assert per_segment["left_up"]["l_roll"] > down["l_roll"] + ROLL_MARGIN_RAD, report
    assert per_segment["right_up"]["r_roll"] < per_segment["down_again"]["r_roll"] - ROLL_MARGIN_RAD, report
    # The raised arm is the raised one: the other arm does not move as much.
    assert (per_segment["left_up"]["l_roll"] - down["l_roll"]) > abs(per_segment["left_up"]["r_roll"] - down["r_roll"]), report


# --------------------------------------------------------------------------------------------
# 2. The webcam page in headless Chromium
# --------------------------------------------------------------------------------------------


def _browser_segment(pose_python, server, states, video: Path, viewer_url: str) -> tuple[dict, dict]:
    from browser import open_browser
    from selenium.webdriver.common.by import By

    src = RgbSource(pose_python, server, "--webcam-port", "0", "--viewer-url", viewer_url, "--fps", "15")
    driver = None
    try:
        url = src.wait_line(r"webcam page: (http://127\.0\.0\.1:\d+/)", 120).group(1)
        driver = open_browser(800, 700, extra_flags=[
            "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
            f"--use-file-for-fake-video-capture={video}", "--autoplay-policy=no-user-gesture-required"])
        driver.get(url)
        deadline = time.monotonic() + 120
        count, state = "0", ""
        while time.monotonic() < deadline:
            count = driver.find_element(By.ID, "landmarks").get_attribute("data-count")
            state = driver.find_element(By.ID, "state").text
            if count == "33" and state == "tracking":
                break
            time.sleep(0.2)
        assert (count, state) == ("33", "tracking"), f"page shows {count} landmarks, state {state!r}:\n{src.log()}"
        page = {"viewer_href": driver.find_element(By.ID, "viewer").get_attribute("href"),
                "published": int(driver.find_element(By.ID, "published").text)}
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / f"rgb_webcam_{video.stem}.png"))
        time.sleep(SETTLE_SECS)
        t0 = time.monotonic()
        time.sleep(4.0)
        tracked = [s for s in states.between(t0, time.monotonic()) if s.reference_mode == "tracking"]
        assert len(tracked) >= 5, f"{len(tracked)} tracking states while the page streamed {video.name}:\n{src.log()}"
        assert all(s.source == SOURCE for s in tracked)
        return medians(tracked), page
    finally:
        if driver is not None:
            driver.quit()
        code = src.stop()
        assert code == 0, f"rgb_source exited {code}:\n{src.log()}"


def test_2_webcam_page_drives_the_twin(pose_python, media, server, bus):
    _, states = bus
    viewer_url = "http://127.0.0.1:9/viewer-for-the-test"
    up, page = _browser_segment(pose_python, server, states, media["left_up"], viewer_url)
    down, _ = _browser_segment(pose_python, server, states, media["down"], viewer_url)
    print(f"webcam: left arm up {_fmt(up)}; arms down {_fmt(down)} (median references, rad)")
    assert page["viewer_href"] == viewer_url, page
    assert page["published"] > 0, page
    assert up["l_roll"] > down["l_roll"] + ROLL_MARGIN_RAD, (up, down)


# --------------------------------------------------------------------------------------------
# 3. Bad input
# --------------------------------------------------------------------------------------------


def test_3a_blank_frames_publish_nothing_and_the_source_goes_on(pose_python, media, server, bus):
    frames, _ = bus
    t0 = time.monotonic()
    src = RgbSource(pose_python, server, "--video", str(media["blank_then_person"]))
    code = src.finish(240)
    time.sleep(0.3)
    assert code == 0, src.log()
    stamp0 = src.stamp0()
    got = frames.since(t0)
    video_t = [f.capture_stamp_secs - stamp0 for _, f in got]
    assert video_t, f"the person after the blank frames was never published:\n{src.log()}"
    assert min(video_t) >= 2.0 - 1e-6, f"frames published from blank images: {sorted(video_t)[:5]}"
    assert "-> no_person" in src.log() and "-> tracking" in src.log(), src.log()
    m = re.findall(r"no_person=(\d+)", src.log())
    assert m and int(m[-1]) >= 5, src.log()


def test_3b_a_missing_video_exits_2_with_a_message(pose_python, server, tmp_path):
    src = RgbSource(pose_python, server, "--video", str(tmp_path / "nope.mp4"))
    code = src.finish(120)
    assert code == 2, src.log()
    assert f"video not found: {tmp_path / 'nope.mp4'}" in src.log(), src.log()


def test_3c_a_camera_that_cannot_be_opened_exits_2(pose_python, server):
    src = RgbSource(pose_python, server, "--camera", "97")
    code = src.finish(120)
    assert code == 2, src.log()
    assert "cannot open camera 97" in src.log(), src.log()


def test_3d_a_frozen_camera_stops_new_capture_stamps(pose_python, media, server, bus):
    frames, _ = bus
    t0 = time.monotonic()
    src = RgbSource(pose_python, server, "--video", str(media["frozen"]))
    code = src.finish(240)
    time.sleep(0.3)
    assert code == 0, src.log()
    stamp0 = src.stamp0()
    video_t = [f.capture_stamp_secs - stamp0 for _, f in frames.since(t0)]
    assert video_t, src.log()
    # Frames 0-9 differ, frame 10 is new once, 11-39 repeat it.
    assert max(video_t) <= 1.0 + 1e-6, f"capture stamps after the camera froze: {sorted(video_t)[-5:]}\n{src.log()}"
    assert "-> frozen" in src.log(), src.log()
    m = re.findall(r"frozen=(\d+)", src.log())
    assert m and int(m[-1]) >= 5, src.log()


# --------------------------------------------------------------------------------------------
# 4. HybrIK's saved output (camera frame) drives the twin
# --------------------------------------------------------------------------------------------


def test_4_hybrik_output_drives_the_twin(server, bus, tmp_path):
    """A synthetic HybrIK result (the wave of human_pose_source, camera axes, 3 s at 30 fps) sent
    by hybrik_source.py (project venv: it needs no estimator) moves the twin's right arm."""
    from human_pose_source import camera_from_world, pose_at

    n = 90
    xyz = np.zeros((n, 29, 3))
    for k in range(n):
        _, p = pose_at("wave", k / 30)
        xyz[k, :24] = camera_from_world(p)
    f = tmp_path / "res.npz"
    np.savez(f, pred_xyz_29=xyz, transl=np.tile([0.0, 0.2, 3.0], (n, 1)))
    frames, states = bus
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, str(REPO / "motion_sources" / "rgb" / "hybrik_source.py"), str(f),
                          "--connect", f"tcp/127.0.0.1:{server.zport}", "--prefix", server.prefix, "--source", SOURCE],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    time.sleep(0.3)
    got = frames.since(t0)
    assert len(got) >= n // 2 and all(f.camera_frame for _, f in got), (len(got), out.stderr)
    tracked = [s for s in states.between(t0, time.monotonic()) if s.reference_mode == "tracking"]
    assert len(tracked) >= 20, out.stderr
    i = M.EXBODY2_JOINTS.index("right_elbow_joint")
    span = max(s.ref_joint_pos_rad[i] for s in tracked) - min(s.ref_joint_pos_rad[i] for s in tracked)
    assert span > 0.3, f"the right elbow's reference spans only {span:.2f} rad"
    assert max(s.rejected_msgs for s in tracked) == 0
