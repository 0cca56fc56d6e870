#!/usr/bin/env python3
"""Streams HybrIK's saved output as HumanPoseFrame messages (camera axes, ``camera_frame`` set:
the server turns them upright with ``rot::world_from_camera``).

    python motion_sources/rgb/hybrik_source.py FILE --connect tcp/127.0.0.1:7447 \\
        [--prefix exbody] [--source hybrik] [--fps 30] [--loop] [--scale 1] [--label L] [--dump N]

FILE: an ``.npz`` or a pickle (``.pk``/``.pkl``, as HybrIK's ``demo_video.py`` writes ``res.pk``;
only open pickles you trust) with, per frame,

- ``pred_xyz_24_struct`` (N x 24 x 3), or else ``pred_xyz_29`` (N x 29 x 3, the first 24 are
  SMPL-24): joints in HybrIK's camera axes (X right, Y down, Z forward), metres, made
  pelvis-relative here (HybrIK's demo stores them root-relative already; ``--scale`` multiplies
  them, for outputs still in HybrIK's normalised units);
- ``transl`` (N x 3): the pelvis in the camera frame, metres (sent as ``root_pos_m``).

Lists of per-frame arrays (a pickle's) are stacked; a leading batch axis of 1 is dropped. A
file that cannot be read, lacks those keys, has the wrong shapes or a different number of
joint and ``transl`` frames exits 2 with a message saying which. A frame with non-finite values
is not sent (counted and logged).

Frames go out at ``--fps`` on a steady clock as in ``human_pose_source.py``: frame k is due at
``start + k / fps`` (monotonic), its ``capture_stamp_secs`` is the Unix time at the start plus
``k / fps`` (with ``--loop`` the stamps keep rising across loops); the end of the file exits 0.
``--dump N`` prints the first N frames as JSON lines without opening zenoh.
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from exbody_msgs import DEFAULT_PREFIX, HUMAN_POSE_JOINTS, HumanPoseFrame, Keys, encode, validate  # noqa: E402

JOINT_KEYS = ("pred_xyz_24_struct", "pred_xyz_29")


class HybrikFileError(Exception):
    """A file that is not usable HybrIK output."""


def _frames_array(value, name: str, path: Path, width: int | None) -> np.ndarray:
    try:
        a = np.asarray(value if not isinstance(value, (list, tuple)) else np.stack([np.asarray(v) for v in value]),
                       dtype=float)
    except (ValueError, TypeError) as e:
        raise HybrikFileError(f"{path}: `{name}` is not a numeric array ({e})") from None
    if a.ndim >= 3 and a.shape[1] == 1:  # per-frame arrays with a batch axis of 1
        a = a[:, 0]
    want = f"N x {width} x 3" if width else "N x 3"
    if width is None:
        if a.ndim != 2 or a.shape[1] != 3:
            raise HybrikFileError(f"{path}: `{name}` has shape {a.shape}, expected {want}")
    elif a.ndim != 3 or a.shape[1] < width or a.shape[2] != 3:
        raise HybrikFileError(f"{path}: `{name}` has shape {a.shape}, expected {want}")
    if a.shape[0] == 0:
        raise HybrikFileError(f"{path}: `{name}` has no frames")
    return a


def load(path: Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, str]:
    """(joints N x 24 x 3 pelvis-relative, transl N x 3, the joint key used), camera axes."""
    if not path.is_file():
        raise HybrikFileError(f"{path}: no such file")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        else:
            with open(path, "rb") as f:
                data = pickle.load(f)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error to the user
        raise HybrikFileError(f"{path}: cannot be read as {'npz' if path.suffix == '.npz' else 'a pickle'} "
                              f"({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise HybrikFileError(f"{path}: holds a {type(data).__name__}, expected a dict of arrays")
    key = next((k for k in JOINT_KEYS if k in data), None)
    if key is None:
        raise HybrikFileError(f"{path}: neither {' nor '.join(JOINT_KEYS)} in it (keys: {sorted(map(str, data))})")
    if "transl" not in data:
        raise HybrikFileError(f"{path}: no `transl` in it (keys: {sorted(map(str, data))})")
    joints = _frames_array(data[key], key, path, HUMAN_POSE_JOINTS)[:, :HUMAN_POSE_JOINTS] * scale
    transl = _frames_array(data["transl"], "transl", path, None)
    if len(joints) != len(transl):
        raise HybrikFileError(f"{path}: {len(joints)} frames of `{key}` but {len(transl)} of `transl`")
    return joints - joints[:, :1], transl, key


def make_frame(joints: np.ndarray, transl: np.ndarray, *, source: str, seq: int, stamp: float,
               label: str | None) -> HumanPoseFrame:
    return HumanPoseFrame(source=source, seq=seq, capture_stamp_secs=stamp, label=label,
                          root_pos_m=[float(v) for v in transl], joints_m=[float(v) for v in joints.reshape(-1)],
                          joint_rot_wxyz=None, confidence=None, camera_frame=True)


def log(msg: str) -> None:
    print(f"hybrik_source: {msg}", file=sys.stderr, flush=True)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("file", type=Path, help="HybrIK output (.npz, or a .pk/.pkl pickle)")
    from builtin_source import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="hybrik")
    p.add_argument("--label", default=None)
    p.add_argument("--fps", type=float, default=30.0, help="frames per second of the file")
    p.add_argument("--loop", action="store_true", help="play the file again and again")
    p.add_argument("--scale", type=float, default=1.0, help="multiply the joints by this (default 1: metres)")
    p.add_argument("--dump", type=int, default=None, metavar="N", help="print N frames as JSON lines (no zenoh)")
    args = p.parse_args(argv)
    if not (args.fps > 0 and math.isfinite(args.fps)):
        p.error("--fps must be > 0")
    if not (args.scale > 0 and math.isfinite(args.scale)):
        p.error("--scale must be > 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    return args


def publish(args, joints: np.ndarray, transl: np.ndarray) -> int:
    import zenoh

    from builtin_source import zenoh_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    key = Keys(args.prefix).human(args.source)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    pub = session.declare_publisher(key)
    from source_health import HealthReporter

    health = HealthReporter(session, Keys(args.prefix).health(args.source), args.source)
    log(f"publishing `{key}`: {len(joints)} frames at {args.fps:g} fps{' (looping)' if args.loop else ''}")
    period = 1.0 / args.fps
    stamp0, start = time.time(), time.monotonic()
    seq = k = skipped = 0
    try:
        while not stop.is_set():
            i = k % len(joints)
            if k >= len(joints) and not args.loop:
                log(f"end of {args.file} after {k} frames")
                break
            due = start + k * period
            now = time.monotonic()
            if due > now and stop.wait(due - now):
                break
            if not (np.isfinite(joints[i]).all() and np.isfinite(transl[i]).all()):
                skipped += 1
                health.dropped()
                log(f"frame {i}: non-finite values: not sent ({skipped} so far)")
            else:
                msg = make_frame(joints[i], transl[i], source=args.source, seq=seq, stamp=stamp0 + k * period,
                                 label=args.label)
                validate(msg)
                pub.put(encode(msg))
                health.published(1e3 * (time.monotonic() - due))
                seq += 1
            health.maybe_report("running", f"{skipped} frames with non-finite values not sent" if skipped else None)
            k += 1
    finally:
        try:
            health.final()
            time.sleep(0.1)
            pub.undeclare()
        finally:
            session.close()
    log(f"stopped after {seq} frames sent, {skipped} not")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        joints, transl, key = load(args.file, args.scale)
    except HybrikFileError as e:
        log(f"error: {e}")
        return 2
    if args.dump is not None:
        for k in range(min(args.dump, len(joints))):
            m = make_frame(joints[k], transl[k], source=args.source, seq=k, stamp=k / args.fps, label=args.label)
            validate(m)
            print(json.dumps({"key": key, "root_pos_m": m.root_pos_m, "joints_m": m.joints_m,
                              "camera_frame": m.camera_frame, "stamp": m.capture_stamp_secs}), flush=True)
        return 0
    return publish(args, joints, transl)


if __name__ == "__main__":
    sys.exit(main())
