#!/usr/bin/env python3
"""Publishes a synthetic person as HumanPoseFrame messages over zenoh (the server retargets
them live onto the G1, as it would an RGB pose estimator's or a VR rig's output).

    python motion_sources/human_pose_source.py --connect tcp/127.0.0.1:7447 \\
        --prefix exbody --source pose --rate 30 --motion wave [--seconds S] \\
        [--camera-frame] [--confidence C] [--stall-after S]

Frames go to ``<prefix>/human/<source>`` on a steady clock: frame k is due at
``start + k / rate`` on the monotonic clock; ``capture_stamp_secs`` is the Unix time at the
start plus ``k / rate`` (a capture clock that keeps rising across restarts of the publisher,
as a camera's does: the server drops frames no newer than a source's last). When the process
falls more than one period behind it skips ahead on the same grid instead of bursting.
``seq`` counts published frames from 0.

The body is a neutral SMPL skeleton (the rest joints of ``server/motion/src/import/smpl.rs``
``SMPL_NEUTRAL_REST_M``, turned into the world frame: Z up, X forward (the person faces +X),
Y left, metres), pelvis ``PELVIS_HEIGHT_M`` above the floor, arms hanging. Motions, by forward
kinematics of the limbs:

- ``stand``: still, arms down;
- ``wave``: the right upper arm raised sideways (20 degrees above horizontal), the forearm
  swinging in the frontal plane at 1 Hz (elbow flexion 20 to 100 degrees);
- ``squat``: the pelvis drops by up to 0.25 m at 0.4 Hz, the feet stay put, the knees go
  forward, the trunk leans a little, the arms reach forward.

``joints_m`` are pelvis-relative (the pelvis is 0, 0, 0), ``root_pos_m`` places the pelvis.
``--camera-frame`` sends the same body in HybrIK's camera frame (X right, Y down, Z forward):
the inverse of the server's ``rot::world_from_camera`` ``(x, y, z) -> (-z, x, -y)``, that is
world ``(x, y, z) -> camera (y, -z, -x)``, applied to ``root_pos_m`` and every joint.
``--confidence C`` sends a confidence of C for every joint (default: none sent).
``--stall-after S`` keeps publishing after S seconds but with the capture stamp (and pose)
frozen: a stalled estimator on a live connection.

``--dump N`` prints N frames as JSON lines (t = k / rate) without opening zenoh.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from builtin_source import add_zenoh_arguments, zenoh_config  # noqa: E402
from exbody_msgs import (  # noqa: E402
    DEFAULT_PREFIX, HUMAN_POSE_JOINT_NAMES, HUMAN_POSE_JOINTS, HumanPoseFrame, Keys, encode, validate,
)

MOTIONS = ("wave", "stand", "squat")
LABELS = {"wave": "gesture", "stand": "idle", "squat": "squat"}

# server/motion/src/import/smpl.rs SMPL_NEUTRAL_REST_M (SMPL body frame: X left, Y up, Z forward).
SMPL_NEUTRAL_REST_M = np.array([
    [0.0, -0.223, 0.028],     # pelvis
    [0.069, -0.314, 0.022],   # left_hip
    [-0.069, -0.314, 0.022],  # right_hip
    [0.0, -0.119, 0.0],       # spine1
    [0.103, -0.705, 0.014],   # left_knee
    [-0.103, -0.705, 0.014],  # right_knee
    [0.0, 0.018, 0.0],        # spine2
    [0.089, -1.110, -0.020],  # left_ankle
    [-0.089, -1.110, -0.020],  # right_ankle
    [0.0, 0.069, 0.027],      # spine3
    [0.120, -1.167, 0.103],   # left_foot
    [-0.120, -1.167, 0.103],  # right_foot
    [0.0, 0.281, -0.033],     # neck
    [0.077, 0.194, -0.018],   # left_collar
    [-0.077, 0.194, -0.018],  # right_collar
    [0.0, 0.347, 0.022],      # head
    [0.195, 0.240, -0.020],   # left_shoulder
    [-0.195, 0.240, -0.020],  # right_shoulder
    [0.457, 0.217, -0.043],   # left_elbow
    [-0.457, 0.217, -0.043],  # right_elbow
    [0.723, 0.232, -0.047],   # left_wrist
    [-0.723, 0.232, -0.047],  # right_wrist
    [0.808, 0.218, -0.065],   # left_hand
    [-0.808, 0.218, -0.065],  # right_hand
])
assert SMPL_NEUTRAL_REST_M.shape == (HUMAN_POSE_JOINTS, 3)

J = {name: i for i, name in enumerate(HUMAN_POSE_JOINT_NAMES)}

# SMPL body frame -> world: x_world = z_smpl, y_world = x_smpl, z_world = y_smpl.
REST_WORLD = SMPL_NEUTRAL_REST_M[:, [2, 0, 1]]
REST_REL = REST_WORLD - REST_WORLD[J["pelvis"]]  # pelvis-relative, world axes
# The foot joints (toe balls) on the floor.
PELVIS_HEIGHT_M = float(-REST_REL[[J["left_foot"], J["right_foot"]], 2].min())

ARM_CHAINS = {
    side: tuple(J[f"{side}_{part}"] for part in ("shoulder", "elbow", "wrist", "hand"))
    for side in ("left", "right")
}
LEG_CHAINS = {side: tuple(J[f"{side}_{part}"] for part in ("hip", "knee", "ankle", "foot")) for side in ("left", "right")}
UPPER_BODY = tuple(J[n] for n in ("spine2", "spine3", "neck", "left_collar", "right_collar", "head",
                                   "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                                   "left_wrist", "right_wrist", "left_hand", "right_hand"))


def _segment_lengths(chain: tuple[int, ...]) -> list[float]:
    return [float(np.linalg.norm(REST_REL[b] - REST_REL[a])) for a, b in zip(chain, chain[1:])]


ARM_LENGTHS = {side: _segment_lengths(c) for side, c in ARM_CHAINS.items()}


def frontal_dir(side: str, elevation_rad: float, forward: float = 0.0) -> np.ndarray:
    """A unit direction in the frontal plane, ``elevation_rad`` above the horizontal pointing
    out of the body on ``side`` (-pi/2: straight down), tilted forward by ``forward`` (a +X
    component before normalising)."""
    out = 1.0 if side == "left" else -1.0
    d = np.array([forward, out * math.cos(elevation_rad), math.sin(elevation_rad)])
    return d / np.linalg.norm(d)


def place_arm(p: np.ndarray, side: str, upper_dir: np.ndarray, fore_dir: np.ndarray) -> None:
    """Forward kinematics of one arm from its shoulder: upper arm along ``upper_dir``, forearm
    and hand along ``fore_dir`` (segment lengths of the rest skeleton)."""
    sh, el, wr, ha = ARM_CHAINS[side]
    l_up, l_fore, l_hand = ARM_LENGTHS[side]
    p[el] = p[sh] + l_up * upper_dir
    p[wr] = p[el] + l_fore * fore_dir
    p[ha] = p[wr] + l_hand * fore_dir


def _rot_y(angle: float) -> np.ndarray:
    """Rotation about world Y (left) by ``angle``: positive tips +Z towards +X (a forward lean)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def hanging_arms(p: np.ndarray, forward: float = 0.1) -> None:
    for side in ("left", "right"):
        d = frontal_dir(side, math.radians(-80.0), forward)
        place_arm(p, side, d, frontal_dir(side, math.radians(-82.0), forward + 0.15))


def pose_at(motion: str, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(root position, 24 x 3 pelvis-relative joints), world frame, at program time ``t``."""
    p = REST_REL.copy()
    root = np.array([0.0, 0.0, PELVIS_HEIGHT_M])
    if motion == "stand":
        hanging_arms(p)
    elif motion == "wave":
        hanging_arms(p)
        upper = frontal_dir("right", math.radians(20.0), 0.05)
        flex = math.radians(60.0 + 40.0 * math.sin(2.0 * math.pi * 1.0 * t))
        fore = frontal_dir("right", math.radians(20.0) + flex, 0.05)
        place_arm(p, "right", upper, fore)
    elif motion == "squat":
        depth = 0.25 * 0.5 * (1.0 - math.cos(2.0 * math.pi * 0.4 * t))
        root[2] -= depth
        # Feet stay on the floor: relative to the pelvis they rise by `depth`.
        for side, (hip, knee, ankle, foot) in LEG_CHAINS.items():
            p[ankle] = REST_REL[ankle] + [0.0, 0.0, depth]
            p[foot] = REST_REL[foot] + [0.0, 0.0, depth]
            p[knee] = _knee(p[hip], p[ankle], *_segment_lengths((hip, knee, ankle)))
        # The trunk leans forward with the depth (about the pelvis), the arms reach forward.
        lean = _rot_y(1.2 * depth)
        for j in UPPER_BODY:
            p[j] = lean @ REST_REL[j]
        reach = min(1.0, depth / 0.25)
        for side in ("left", "right"):
            elev = math.radians(-80.0 + 70.0 * reach)
            d = frontal_dir(side, elev, 0.1 + 3.0 * reach)
            place_arm(p, side, d, d)
    else:  # pragma: no cover - argparse refuses it
        raise ValueError(f"unknown motion {motion!r}")
    p -= p[J["pelvis"]]
    return root, p


def _knee(hip: np.ndarray, ankle: np.ndarray, l_thigh: float, l_shank: float) -> np.ndarray:
    """The knee of a two-link leg from ``hip`` to ``ankle``, bending forward (+X)."""
    v = ankle - hip
    d = float(np.linalg.norm(v))
    d = min(d, l_thigh + l_shank - 1e-6)
    u = v / np.linalg.norm(v)
    # Distance along the hip -> ankle line to the knee's foot point, and the knee's offset.
    a = (l_thigh**2 - l_shank**2 + d**2) / (2.0 * d)
    h = math.sqrt(max(l_thigh**2 - a**2, 0.0))
    fwd = np.array([1.0, 0.0, 0.0])
    n = fwd - u * float(fwd @ u)
    n /= np.linalg.norm(n)
    return hip + a * u + h * n


def camera_from_world(v: np.ndarray) -> np.ndarray:
    """World (x, y, z) -> HybrIK camera (y, -z, -x): the inverse of ``rot::world_from_camera``."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], -v[..., 2], -v[..., 0]], axis=-1)


def make_frame(motion: str, source: str, seq: int, t: float, stamp: float, *,
               camera_frame: bool = False, confidence: float | None = None) -> HumanPoseFrame:
    root, joints = pose_at(motion, t)
    if camera_frame:
        root, joints = camera_from_world(root), camera_from_world(joints)
    msg = HumanPoseFrame(
        source=source,
        seq=seq,
        capture_stamp_secs=stamp,
        label=LABELS[motion],
        root_pos_m=[float(v) for v in root],
        joints_m=[float(v) for v in joints.reshape(-1)],
        joint_rot_wxyz=None,
        confidence=None if confidence is None else [float(confidence)] * HUMAN_POSE_JOINTS,
        camera_frame=camera_frame,
    )
    return msg


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="pose")
    p.add_argument("--rate", "--rate-hz", dest="rate", type=float, default=30.0, help="frames per second")
    p.add_argument("--seconds", "--duration-secs", dest="seconds", type=float, default=None,
                   help="stop after this much program time (default: run until stopped)")
    p.add_argument("--motion", choices=MOTIONS, default="wave")
    p.add_argument("--camera-frame", action="store_true",
                   help="send in HybrIK's camera frame (X right, Y down, Z forward)")
    p.add_argument("--confidence", type=float, default=None, metavar="C",
                   help="send this confidence (0..1) for every joint (default: none)")
    p.add_argument("--stall-after", type=float, default=None, metavar="S",
                   help="after S seconds keep sending, with the capture stamp and pose frozen")
    p.add_argument("--dump", type=int, default=None, metavar="N",
                   help="print N frames as JSON lines and exit (no zenoh)")
    args = p.parse_args(argv)
    if not (args.rate > 0 and math.isfinite(args.rate)):
        p.error("--rate must be > 0")
    if args.seconds is not None and not (args.seconds >= 0 and math.isfinite(args.seconds)):
        p.error("--seconds must be >= 0")
    if args.confidence is not None and not 0.0 <= args.confidence <= 1.0:
        p.error("--confidence must be in [0, 1]")
    if args.dump is not None and args.dump < 0:
        p.error("--dump must be >= 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    return args


def frame_for(args: argparse.Namespace, seq: int, k: int, stamp0: float) -> HumanPoseFrame:
    t = k / args.rate
    if args.stall_after is not None and t > args.stall_after:
        t = math.floor(args.stall_after * args.rate) / args.rate  # frozen: same pose, same stamp
    msg = make_frame(args.motion, args.source, seq, t, stamp0 + t,
                     camera_frame=args.camera_frame, confidence=args.confidence)
    validate(msg)
    return msg


def dump(args: argparse.Namespace, n: int) -> None:
    out = sys.stdout
    for k in range(n):
        m = frame_for(args, k, k, 0.0)
        out.write(json.dumps({"t": k / args.rate, "stamp": m.capture_stamp_secs, "label": m.label,
                              "root_pos_m": m.root_pos_m, "joints_m": m.joints_m,
                              "camera_frame": m.camera_frame}) + "\n")
    out.flush()


def publish(args: argparse.Namespace) -> int:
    import zenoh

    from steady_publisher import publish_on_grid

    key = Keys(args.prefix).human(args.source)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    print(f"human_pose_source: publishing `{key}` ({args.motion}) at {args.rate:g} Hz "
          f"(mode {args.mode}, connect {args.connect or '-'}, listen {args.listen or '-'}, "
          f"{'camera' if args.camera_frame else 'world'} frame)", flush=True)
    stamp0 = time.time()
    stalled_logged = False

    def payload(seq: int, k: int, t: float) -> bytes:
        nonlocal stalled_logged
        msg = frame_for(args, seq, k, stamp0)
        if args.stall_after is not None and t > args.stall_after and not stalled_logged:
            print(f"human_pose_source: stalled at t={t:.2f}s (stamp {msg.capture_stamp_secs:.3f} frozen)", flush=True)
            stalled_logged = True
        return encode(msg)

    publish_on_grid(session, key, args.rate, args.seconds, payload, name="human_pose_source",
                    health=(Keys(args.prefix).health(args.source), args.source))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.dump is not None:
        dump(args, args.dump)
        return 0
    return publish(args)


if __name__ == "__main__":
    sys.exit(main())
