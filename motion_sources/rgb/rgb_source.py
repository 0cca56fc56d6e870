#!/usr/bin/env python3
"""Live RGB mimicry: a monocular pose estimator (mediapipe 0.10.21 ``solutions.pose``, CPU)
turns camera images into HumanPoseFrame messages on ``<prefix>/human/<source>`` (the server
retargets them onto the G1: ``exbody serve --source rgb``).

    PY=$(motion_sources/rgb/setup_venv.sh)      # the estimator's own venv (numpy<2)
    $PY motion_sources/rgb/rgb_source.py --connect tcp/127.0.0.1:7447 [--prefix exbody] [--source rgb]
        (--camera INDEX | --video FILE | --images DIR [--fps F] | --url URL | --webcam-port PORT)
        [--viewer-url URL] [--label L] [--health-every SECS] [--model-complexity 0|1]

One pipeline, five inputs:

- ``--camera INDEX``: a local camera (cv2.VideoCapture); ``--url URL``: an RTSP/HTTP stream
  (the same). Capture stamp: the Unix time at the grab. A camera that cannot be opened exits 2
  with a message; one that stops delivering frames for 2 s exits 1.
- ``--video FILE``: a video file played in real time at its own rate (frames late by more than
  one period are skipped and counted as ``late`` drops, as a live camera would lose them).
  Capture stamp: the Unix time at the start plus the frame's time in the video. Its end exits 0.
- ``--images DIR``: the sorted image files of DIR (jpg, jpeg, png, bmp) played once at ``--fps``
  (stamps as for a video).
- ``--webcam-port PORT``: serves ``web/webcam/`` on http://127.0.0.1:PORT/ (0: any free port; the
  URL is logged): the page sends the browser's camera as JPEG (HTTP POST ``/frame``, one at a
  time, at most ``--fps``), each answered with the 2D landmarks it draws over the video, the
  state and the rate. Capture stamp: the Unix time the frame arrived.

Per frame: mediapipe's 33 ``pose_world_landmarks`` (metres, origin at the hip midpoint, axes of
the camera: X right in the image, Y down, Z away from the camera) are turned into the Z-up world
frame of ``human_pose_source.py`` (X forward: the person facing the camera faces +X; Y the
person's left; Z up), ``world = (-z, x, -y)`` (the server's ``rot::world_from_camera``), and
mapped to the SMPL-24 HybrIK order of ``exbody_msgs.HUMAN_POSE_JOINT_NAMES``; frames go out with
``camera_frame = False``. The joint map (mediapipe landmark numbers in brackets):

==================  =======================================================================
SMPL joint          from
==================  =======================================================================
pelvis, spine1,     the trunk joints of the neutral SMPL rest skeleton (``human_pose_source``
spine2, spine3,     ``REST_REL``), placed by the person's trunk: the rest trunk frame (hip
neck,               midpoint; up: towards the shoulder midpoint; left: the hip and shoulder
left/right_collar   lines) is rotated onto the measured one [11, 12, 23, 24] and scaled by the
                    hip-to-shoulder length. So the pelvis sits above the hip midpoint, the spine
                    joints lie between the hip and shoulder midpoints with SMPL's rest curve
                    (which the server's retargeter removes: a straight interpolation would make
                    an upright person lean), the neck above the shoulder line, the collars
                    between neck and shoulders.
head                the ear midpoint [7, 8]
left/right_hip      left/right hip [23 / 24]
left/right_knee     knee [25 / 26]
left/right_ankle    ankle [27 / 28]
left/right_foot     foot index (toe) [31 / 32]
left/right_shoulder shoulder [11 / 12]
left/right_elbow    elbow [13 / 14]
left/right_wrist    wrist [15 / 16]
left/right_hand     the midpoint of index and pinky knuckles [19, 17 / 20, 18]
==================  =======================================================================

Confidence: mediapipe's ``visibility`` of the landmarks a joint is made from (the least of them);
the server holds a joint under 0.3 at its last trusted position. The 24 joints and the root
height are smoothed by a One-Euro filter (``one_euro.py``; reset after the person was lost).

``root_pos_m``: monocular depth and position are unreliable, so the root stays over the origin
(x = y = 0) and only its height is estimated: with both feet seen (visibility >= 0.5) the pelvis
is as high above the floor as the lower foot joint is below it (a person standing on the floor:
squats and crouches come through); otherwise the standing pelvis height of the rest skeleton.
The camera is assumed level (a pitched camera tilts the person).

Never published: a frame with no person (the server's dead-man stop stands the twin after its
source timeout), a frame whose landmarks are not finite (``nan`` drop), a frame byte-identical to
the previous one (a frozen camera or a stuck stream: ``frozen`` drop, no new capture stamp), a
frame that fails the schema check (``invalid``). Log lines (stderr) on every state change
(starting, tracking, no_person, frozen, ended) and, every ``--health-every`` seconds, a health
line: publish rate, capture-to-publish latency p50/p95, estimator time, counts and drops.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from exbody_msgs import (  # noqa: E402
    DEFAULT_PREFIX, HUMAN_POSE_JOINT_NAMES, HUMAN_POSE_JOINTS, HumanPoseFrame, Keys, SchemaError, SourceHealth, encode,
    validate,
)
from human_pose_source import PELVIS_HEIGHT_M, REST_REL  # noqa: E402
from one_euro import OneEuroFilter  # noqa: E402

WEB_DIR = REPO / "web" / "webcam"
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp")
CAMERA_FAIL_SECS = 2.0
FEET_VISIBLE = 0.5
PERSON_LOST_RESET_SECS = 0.5

# mediapipe Pose landmark numbers.
LM = {name: i for i, name in enumerate((
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
))}
NUM_LANDMARKS = len(LM)
# The skeleton the webcam page draws (pairs of landmark numbers).
SKELETON_EDGES = ((11, 12), (11, 13), (13, 15), (12, 14), (14, 16), (11, 23), (12, 24), (23, 24),
                  (23, 25), (25, 27), (27, 31), (24, 26), (26, 28), (28, 32), (7, 8), (0, 7), (0, 8))

J = {name: i for i, name in enumerate(HUMAN_POSE_JOINT_NAMES)}
# SMPL joint <- the landmarks it is the mean of (the trunk joints are placed separately).
LIMB_MAP: dict[str, tuple[int, ...]] = {}
for _side in ("left", "right"):
    for _smpl, _lms in (("hip", ("hip",)), ("knee", ("knee",)), ("ankle", ("ankle",)), ("foot", ("foot_index",)),
                        ("shoulder", ("shoulder",)), ("elbow", ("elbow",)), ("wrist", ("wrist",)),
                        ("hand", ("index", "pinky"))):
        LIMB_MAP[f"{_side}_{_smpl}"] = tuple(LM[f"{_side}_{n}"] for n in _lms)
LIMB_MAP["head"] = (LM["left_ear"], LM["right_ear"])
TRUNK_JOINTS = ("pelvis", "spine1", "spine2", "spine3", "neck", "left_collar", "right_collar")
TRUNK_LANDMARKS = (LM["left_shoulder"], LM["right_shoulder"], LM["left_hip"], LM["right_hip"])
FEET_LANDMARKS = (LM["left_ankle"], LM["right_ankle"], LM["left_foot_index"], LM["right_foot_index"])
assert set(LIMB_MAP) | set(TRUNK_JOINTS) == set(HUMAN_POSE_JOINT_NAMES)


def log(msg: str) -> None:
    print(f"rgb_source: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# Landmarks -> SMPL-24
# --------------------------------------------------------------------------------------------


def world_from_mediapipe(v) -> np.ndarray:
    """mediapipe world landmarks (X right, Y down, Z away from the camera) -> world (X forward,
    Y left, Z up) of a person facing the camera: ``(x, y, z) -> (-z, x, -y)``."""
    v = np.asarray(v, dtype=float)
    return np.stack([-v[..., 2], v[..., 0], -v[..., 1]], axis=-1)


def trunk_frame(left_hip, right_hip, left_shoulder, right_shoulder) -> tuple[np.ndarray, np.ndarray, float]:
    """(rotation world_from_trunk with columns forward, left, up; hip midpoint; hip-to-shoulder
    length) of a trunk."""
    hip_mid = 0.5 * (left_hip + right_hip)
    up = 0.5 * (left_shoulder + right_shoulder) - hip_mid
    length = float(np.linalg.norm(up))
    z = up / length
    left = (left_hip - right_hip) + (left_shoulder - right_shoulder)
    y = left - z * float(left @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1), hip_mid, length


_REST_FRAME, _REST_HIP_MID, _REST_TRUNK_LEN = trunk_frame(
    REST_REL[J["left_hip"]], REST_REL[J["right_hip"]], REST_REL[J["left_shoulder"]], REST_REL[J["right_shoulder"]])
# The trunk joints in the rest trunk frame, in units of the rest hip-to-shoulder length.
_REST_TRUNK_LOCAL = {n: _REST_FRAME.T @ (REST_REL[J[n]] - _REST_HIP_MID) / _REST_TRUNK_LEN for n in TRUNK_JOINTS}


@dataclass
class Body:
    """One person in the world frame: 24 pelvis-relative joints, their confidence, the root."""

    joints_m: np.ndarray  # (24, 3)
    confidence: np.ndarray  # (24,)
    root_pos_m: np.ndarray  # (3,)


def smpl_from_landmarks(world_lm: np.ndarray, visibility: np.ndarray) -> Body | None:
    """The SMPL-24 body of 33 landmarks already in the world frame (:func:`world_from_mediapipe`)
    with their visibility; None when they are not finite or the trunk is degenerate."""
    world_lm = np.asarray(world_lm, dtype=float)
    visibility = np.clip(np.nan_to_num(np.asarray(visibility, dtype=float), nan=0.0), 0.0, 1.0)
    if world_lm.shape != (NUM_LANDMARKS, 3) or not np.isfinite(world_lm).all():
        return None
    lh, rh, ls, rs = (world_lm[LM[n]] for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder"))
    with np.errstate(invalid="ignore", divide="ignore"):
        rot, hip_mid, length = trunk_frame(lh, rh, ls, rs)
    if not (length > 1e-3 and np.isfinite(rot).all()):
        return None
    p = np.zeros((HUMAN_POSE_JOINTS, 3))
    conf = np.zeros(HUMAN_POSE_JOINTS)
    trunk_conf = float(visibility[list(TRUNK_LANDMARKS)].min())
    for n in TRUNK_JOINTS:
        p[J[n]] = hip_mid + length * (rot @ _REST_TRUNK_LOCAL[n])
        conf[J[n]] = trunk_conf
    for n, lms in LIMB_MAP.items():
        p[J[n]] = world_lm[list(lms)].mean(axis=0)
        conf[J[n]] = float(visibility[list(lms)].min())
    p -= p[J["pelvis"]]
    if float(visibility[list(FEET_LANDMARKS)].min()) >= FEET_VISIBLE:
        height = float(-p[[J["left_ankle"], J["right_ankle"], J["left_foot"], J["right_foot"]], 2].min())
    else:
        height = PELVIS_HEIGHT_M
    root = np.array([0.0, 0.0, height])
    if not (np.isfinite(p).all() and np.isfinite(root).all()):
        return None
    return Body(joints_m=p, confidence=conf, root_pos_m=root)


# --------------------------------------------------------------------------------------------
# The estimator (mediapipe) and the pipeline
# --------------------------------------------------------------------------------------------


@dataclass
class Landmarks:
    """One estimate: 33 world landmarks (mediapipe axes), visibility, image coordinates (0..1)."""

    world: np.ndarray  # (33, 3)
    visibility: np.ndarray  # (33,)
    image_xy: np.ndarray  # (33, 2)


class MediapipeEstimator:
    """``mediapipe.solutions.pose`` in video mode (tracking between frames)."""

    def __init__(self, model_complexity: int = 1):
        os.environ.setdefault("GLOG_minloglevel", "2")
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        import mediapipe as mp

        try:
            self._pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=model_complexity,
                                                smooth_landmarks=False, enable_segmentation=False,
                                                min_detection_confidence=0.5, min_tracking_confidence=0.5)
        except OSError as e:  # models 0 and 2 are downloaded on first use
            raise InputError(f"mediapipe pose model {model_complexity} unavailable ({e}); "
                             f"model 1 is bundled with the wheel") from None

    def __call__(self, rgb: np.ndarray) -> Landmarks | None:
        r = self._pose.process(rgb)
        if r.pose_world_landmarks is None or r.pose_landmarks is None:
            return None
        world = np.array([[l.x, l.y, l.z] for l in r.pose_world_landmarks.landmark], dtype=float)
        vis = np.array([l.visibility for l in r.pose_world_landmarks.landmark], dtype=float)
        img = np.array([[l.x, l.y] for l in r.pose_landmarks.landmark], dtype=float)
        return Landmarks(world=world, visibility=vis, image_xy=img)

    def close(self) -> None:
        self._pose.close()


def _percentile(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


@dataclass
class Stats:
    frames: int = 0
    published: int = 0
    drops: dict = field(default_factory=lambda: {"no_person": 0, "frozen": 0, "nan": 0, "invalid": 0, "late": 0})
    latency_ms: list = field(default_factory=list)  # since the last health line
    estimator_ms: list = field(default_factory=list)
    all_latency_ms: list = field(default_factory=list)  # the whole run
    all_estimator_ms: list = field(default_factory=list)
    published_at_last_health: int = 0
    last_health_mono: float = field(default_factory=time.monotonic)


class Pipeline:
    """Frames in (BGR image, capture stamp), HumanPoseFrames out through ``publish(bytes)``.

    Thread-safe (one frame at a time): the webcam server calls it from its request threads."""

    def __init__(self, *, source: str, label: str | None, estimator, publish, filter_joints: bool = True):
        self.source = source
        self.label = label
        self.estimator = estimator
        self.publish = publish
        self.filter = OneEuroFilter() if filter_joints else None
        self.root_filter = OneEuroFilter(min_cutoff_hz=1.0, beta=0.5) if filter_joints else None
        self.lock = threading.Lock()
        self.stats = Stats()
        self.state = "starting"
        self.seq = 0
        self.fps_hint = 0.0
        self._last_key: bytes | None = None
        self._last_person_mono: float | None = None
        self._repeats = 0
        #: The last health report (``health()`` makes it), published on ``<prefix>/health/<source>``.
        self.last_health: SourceHealth | None = None
        self.health_seq = 0

    def _set_state(self, state: str, why: str = "") -> None:
        if state != self.state:
            log(f"state {self.state} -> {state}{f' ({why})' if why else ''}")
            self.state = state

    def process(self, bgr: np.ndarray | None, stamp_secs: float, capture_mono: float, *,
                key: bytes | None = None, rgb: np.ndarray | None = None) -> dict:
        """One frame: ``bgr`` (or ``rgb``) image, its capture stamp (Unix s) and the monotonic
        time of the capture (for the latency). ``key``: bytes identifying the frame (default: its
        pixels) to find a frozen camera. Returns what the webcam page shows."""
        with self.lock:
            return self._process(bgr, stamp_secs, capture_mono, key, rgb)

    def _process(self, bgr, stamp_secs, capture_mono, key, rgb) -> dict:
        st = self.stats
        st.frames += 1
        image = rgb if rgb is not None else bgr
        digest = hashlib.blake2b(key if key is not None else image.tobytes(), digest_size=16).digest()
        if digest == self._last_key:
            self._repeats += 1
            st.drops["frozen"] += 1
            if self._repeats >= 2:
                self._set_state("frozen", "the same image again: no new capture stamps")
            return self._reply(None)
        self._last_key = digest
        self._repeats = 0
        if rgb is None:
            rgb = bgr[:, :, ::-1]
        rgb = np.ascontiguousarray(rgb)
        t0 = time.monotonic()
        lm = self.estimator(rgb)
        st.estimator_ms.append(1e3 * (time.monotonic() - t0))
        st.all_estimator_ms.append(st.estimator_ms[-1])
        now = time.monotonic()
        if lm is None:
            st.drops["no_person"] += 1
            self._set_state("no_person", "nothing published; the server stands the twin")
            return self._reply(None)
        if not (np.isfinite(lm.world).all() and np.isfinite(lm.visibility).all()):
            st.drops["nan"] += 1
            self._set_state("no_person", "non-finite landmarks")
            return self._reply(None)
        body = smpl_from_landmarks(world_from_mediapipe(lm.world), lm.visibility)
        if body is None:
            st.drops["nan"] += 1
            self._set_state("no_person", "degenerate landmarks")
            return self._reply(lm)
        if self.filter is not None:
            if self._last_person_mono is None or now - self._last_person_mono > PERSON_LOST_RESET_SECS:
                self.filter.reset()
                self.root_filter.reset()
            body.joints_m = self.filter(body.joints_m, stamp_secs)
            body.root_pos_m = self.root_filter(body.root_pos_m, stamp_secs)
        self._last_person_mono = now
        msg = HumanPoseFrame(
            source=self.source, seq=self.seq, capture_stamp_secs=float(stamp_secs), label=self.label,
            root_pos_m=[float(v) for v in body.root_pos_m],
            joints_m=[float(v) for v in body.joints_m.reshape(-1)],
            joint_rot_wxyz=None, confidence=[float(c) for c in body.confidence], camera_frame=False,
        )
        try:
            validate(msg)
            payload = encode(msg)
        except SchemaError as e:
            st.drops["invalid"] += 1
            log(f"frame refused by the schema check: {e}")
            return self._reply(lm)
        self.publish(payload)
        self.seq += 1
        st.published += 1
        st.latency_ms.append(1e3 * (time.monotonic() - capture_mono))
        st.all_latency_ms.append(st.latency_ms[-1])
        self._set_state("tracking")
        return self._reply(lm)

    def _reply(self, lm: Landmarks | None) -> dict:
        out = {"state": self.state, "published": self.stats.published, "fps": round(self.fps_hint, 1),
               "landmarks": []}
        if lm is not None and np.isfinite(lm.image_xy).all():
            out["landmarks"] = [[round(float(x), 4), round(float(y), 4), round(float(v), 3)]
                                for (x, y), v in zip(lm.image_xy, np.nan_to_num(lm.visibility))]
        return out

    def health(self) -> str:
        """The health line; resets the window's latency and estimator samples."""
        with self.lock:
            st = self.stats
            now = time.monotonic()
            dt = max(now - st.last_health_mono, 1e-9)
            fps = (st.published - st.published_at_last_health) / dt
            self.fps_hint = fps
            lat, est = st.latency_ms, st.estimator_ms
            line = (f"health state={self.state} fps={fps:.1f} "
                    f"latency_ms(p50={_percentile(lat, 50):.0f} p95={_percentile(lat, 95):.0f}) "
                    f"estimator_ms(p50={_percentile(est, 50):.0f}) frames={st.frames} published={st.published} "
                    f"drops({' '.join(f'{k}={v}' for k, v in st.drops.items())})")
            drops = sum(st.drops.values())
            detail = ", ".join(f"{k} {v}" for k, v in st.drops.items() if v) or None
            lat50 = _percentile(lat, 50) if lat else None
            self.last_health = SourceHealth(
                source=self.source, seq=self.health_seq, stamp_secs=time.time(), state=self.state,
                fps=min(max(fps, 0.0), 10_000.0),
                latency_ms=lat50 if lat50 is not None and 0.0 <= lat50 <= 3.6e6 else None, drops=drops,
                detail=None if detail is None else f"dropped: {detail}"[:200])
            self.health_seq += 1
            st.latency_ms, st.estimator_ms = [], []
            st.published_at_last_health, st.last_health_mono = st.published, now
            return line


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


class InputError(Exception):
    """An input that cannot be used (exit code 2)."""


def run_capture(pipeline: Pipeline, cap, stop: threading.Event, what: str) -> int:
    """A live capture (camera or URL): grab, stamp, process until stopped or failing."""
    last_ok = time.monotonic()
    while not stop.is_set():
        ok, frame = cap.read()
        now_mono, now = time.monotonic(), time.time()
        if not ok or frame is None:
            if now_mono - last_ok > CAMERA_FAIL_SECS:
                log(f"{what} delivered no frame for {CAMERA_FAIL_SECS:g} s: stopping")
                return 1
            stop.wait(0.02)
            continue
        last_ok = now_mono
        pipeline.process(frame, now, now_mono)
    return 0


def run_timed(pipeline: Pipeline, frames, fps: float, stop: threading.Event, what: str) -> int:
    """Frames of a file (``frames``: an iterator of (grab() -> bool, retrieve() -> image) pairs)
    in real time at ``fps``, skipping late frames."""
    period = 1.0 / fps
    stamp0, start = time.time(), time.monotonic()
    log(f"{what}: {fps:g} fps, capture stamps from {stamp0:.6f} (frame k: + k / fps)")
    k = 0
    it = iter(frames)
    while not stop.is_set():
        due = start + k * period
        now = time.monotonic()
        if due > now:
            if stop.wait(due - now):
                break
        elif now - due > period:
            k_now = int((now - start) / period)
            for _ in range(k_now - k):
                if next(it, None) is None:
                    log(f"end of {what} after {k} frames")
                    return 0
                pipeline.stats.drops["late"] += 1
            k = k_now
            continue
        item = next(it, None)
        if item is None:
            log(f"end of {what} after {k} frames")
            return 0
        image = item()
        if image is None:
            log(f"{what}: frame {k} cannot be read: skipped")
        else:
            pipeline.process(image, stamp0 + k * period, due)
        k += 1
    return 0


def video_frames(cap):
    """(lazy frame) items of an opened cv2.VideoCapture: a skipped item is only grabbed."""
    while cap.grab():
        yield lambda: (lambda ok_frame: ok_frame[1] if ok_frame[0] else None)(cap.retrieve())


def image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())


def open_capture(target, what: str):
    import cv2

    cap = cv2.VideoCapture(target)
    if not cap.isOpened():
        raise InputError(f"cannot open {what}")
    return cap


# --------------------------------------------------------------------------------------------
# The webcam page's server
# --------------------------------------------------------------------------------------------


def make_webcam_server(pipeline: Pipeline, port: int, config: dict):
    import cv2
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    files = {"/": ("index.html", "text/html; charset=utf-8"),
             "/index.html": ("index.html", "text/html; charset=utf-8"),
             "/webcam.js": ("webcam.js", "text/javascript; charset=utf-8")}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *a):  # quiet: the health line reports
            pass

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            path = self.path.split("?", 1)[0]
            if path == "/config.json":
                self._send(200, json.dumps(config).encode(), "application/json")
            elif path in files:
                name, ctype = files[path]
                self._send(200, (WEB_DIR / name).read_bytes(), ctype)
            else:
                self._send(404, b"not found", "text/plain")

        def do_POST(self):
            if self.path.split("?", 1)[0] != "/frame":
                self._send(404, b"not found", "text/plain")
                return
            now_mono, now = time.monotonic(), time.time()
            n = int(self.headers.get("Content-Length") or 0)
            if not 0 < n <= 8 << 20:
                self._send(400, b"a JPEG body of at most 8 MiB", "text/plain")
                return
            jpeg = self.rfile.read(n)
            bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                self._send(400, b"not an image", "text/plain")
                return
            reply = pipeline.process(bgr, now, now_mono, key=jpeg)
            reply["edges"] = SKELETON_EDGES
            self._send(200, json.dumps(reply).encode(), "application/json")

    server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
    server.daemon_threads = True
    return server


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from builtin_source import add_zenoh_arguments

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="rgb")
    p.add_argument("--label", default=None, help="label sent with every frame")
    inp = p.add_mutually_exclusive_group(required=True)
    inp.add_argument("--camera", type=int, metavar="INDEX", help="a local camera (cv2.VideoCapture index)")
    inp.add_argument("--video", metavar="FILE", help="a video file, played in real time")
    inp.add_argument("--images", metavar="DIR", help="the sorted image files of DIR, at --fps")
    inp.add_argument("--url", metavar="URL", help="an RTSP/HTTP stream (cv2.VideoCapture)")
    inp.add_argument("--webcam-port", type=int, metavar="PORT",
                     help="serve the browser webcam page on 127.0.0.1:PORT (0: any free port)")
    p.add_argument("--fps", type=float, default=None,
                   help="rate of --images (default 10), the most the webcam page sends (default 15), "
                        "a video's when its file has none (default 30)")
    p.add_argument("--viewer-url", default=None, help="the twin's viewer URL, linked from the webcam page")
    p.add_argument("--health-every", type=float, default=5.0, metavar="SECS",
                   help="seconds between health lines (0: none)")
    p.add_argument("--model-complexity", type=int, choices=[0, 1, 2], default=1,
                   help="mediapipe pose model: 1 full (bundled with the wheel); 0 lite and 2 heavy are "
                        "downloaded by mediapipe on first use (network)")
    p.add_argument("--no-filter", action="store_true", help="publish the joints unfiltered")
    args = p.parse_args(argv)
    if args.fps is not None and not (args.fps > 0 and math.isfinite(args.fps)):
        p.error("--fps must be > 0")
    if args.health_every < 0:
        p.error("--health-every must be >= 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    return args


def run(args: argparse.Namespace, *, estimator=None) -> int:
    # Inputs checked before the estimator and zenoh start: a bad path fails fast.
    if args.video is not None and not Path(args.video).is_file():
        raise InputError(f"video not found: {args.video}")
    if args.images is not None:
        folder = Path(args.images)
        if not folder.is_dir():
            raise InputError(f"image folder not found: {args.images}")
        images = image_files(folder)
        if not images:
            raise InputError(f"no image files ({', '.join(IMAGE_EXTS)}) in {args.images}")

    import zenoh

    from builtin_source import zenoh_config

    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    cap = None
    if args.camera is not None:
        cap = open_capture(args.camera, f"camera {args.camera}")
    elif args.url is not None:
        cap = open_capture(args.url, f"stream {args.url}")
    elif args.video is not None:
        cap = open_capture(args.video, f"video {args.video}")

    estimator = estimator or MediapipeEstimator(args.model_complexity)
    key = Keys(args.prefix).human(args.source)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    pub = session.declare_publisher(key)
    health_pub = session.declare_publisher(Keys(args.prefix).health(args.source))

    def publish_health(line: str) -> None:
        log(line)
        if pipeline.last_health is not None:
            try:
                health_pub.put(encode(pipeline.last_health, check=True))
            except (SchemaError, zenoh.ZError) as e:
                log(f"health report not sent: {e}")

    pipeline = Pipeline(source=args.source, label=args.label, estimator=estimator, publish=pub.put,
                        filter_joints=not args.no_filter)
    log(f"publishing `{key}` (mode {args.mode}, connect {args.connect or '-'}, listen {args.listen or '-'})")

    def health_loop():
        while not stop.wait(args.health_every):
            publish_health(pipeline.health())

    if args.health_every > 0:
        threading.Thread(target=health_loop, daemon=True).start()

    code = 0
    server = None
    try:
        if cap is not None and args.video is None:
            code = run_capture(pipeline, cap, stop, f"camera {args.camera}" if args.camera is not None else args.url)
        elif args.video is not None:
            fps = cap.get(5) or 0.0  # cv2.CAP_PROP_FPS
            if not (fps > 0 and math.isfinite(fps)):
                fps = args.fps or 30.0
            code = run_timed(pipeline, video_frames(cap), fps, stop, f"video {args.video}")
        elif args.images is not None:
            import cv2

            code = run_timed(pipeline, ((lambda p=p: cv2.imread(str(p))) for p in images), args.fps or 10.0, stop,
                             f"images {args.images}")
        else:
            config = {"source": args.source, "viewer_url": args.viewer_url, "max_fps": args.fps or 15.0,
                      "label": args.label}
            server = make_webcam_server(pipeline, args.webcam_port, config)
            log(f"webcam page: http://127.0.0.1:{server.server_address[1]}/")
            threading.Thread(target=server.serve_forever, daemon=True).start()
            stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        pipeline._set_state("ended")
        if server is not None:
            server.shutdown()
            server.server_close()
        if cap is not None:
            cap.release()
        try:
            publish_health(pipeline.health())  # the last report says `ended`
            time.sleep(0.1)  # let the last frames leave before the transport closes
            pub.undeclare()
        finally:
            session.close()
        if hasattr(estimator, "close"):
            estimator.close()
    st = pipeline.stats
    log(f"stopped after {st.frames} frames, {st.published} published; capture-to-publish latency "
        f"p50 {_percentile(st.all_latency_ms, 50):.0f} ms, p95 {_percentile(st.all_latency_ms, 95):.0f} ms; "
        f"estimator p50 {_percentile(st.all_estimator_ms, 50):.0f} ms")
    return code


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return run(args)
    except InputError as e:
        log(f"error: {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
