#!/usr/bin/env python3
"""Retargeting quality measured against the human, not against the retargeter's own targets.

    .venv/bin/python tests/bench/retarget_quality.py measure --human DIR --robot NAME=DIR ... --json out.json
    .venv/bin/python tests/bench/retarget_quality.py report --json out.json [--write motion_sources/RETARGETING.md]

Inputs: the human clips as ``exbody motion export-human`` writes them (``<clip>.human.json``:
19 canonical joints per frame, world frame, metres, Z up) and, for each retargeter under test,
a folder of its G1 output per clip: ``<clip>.exmotion`` (this project's motion library) or
``<clip>.npz`` (G1 npz: ``joint_pos`` (N, 29) URDF order, ``root_pos``, ``root_quat`` w x y z,
``fps``). Nothing here comes from the retargeter under test but its joint angles and root pose:

* the robot's bodies come from MuJoCo's forward kinematics of holosoma's G1 MJCF (the fidelity
  peer's model), its collision capsules from the same file, joint ranges from the MJCF and
  velocity limits from the URDF beside it;
* the human's key points, bone directions and foot contacts come from the exported human joints.

Measures, per clip and retargeter (robot frame k is compared with the human at t = k / fps,
linearly interpolated):

* **Key-body error (cm)**, human-relative: hips, knees, ankles (lower) and shoulders, elbows,
  wrists (upper) of the robot against the human's, the human scaled by one global factor
  ``s`` = G1 leg length / the human's (hip → knee → ankle, median over the clip), both
  expressed in their own heading frame at their own mid-hip (root position and heading
  aligned per frame, nothing else). The human's proportions are not the G1's, so this has a
  floor above zero for any retargeter.
* **Limb direction error (deg)**: angle between the human's and the robot's thigh, shank,
  upper arm, forearm and torso (mid-hip → mid-shoulder), each in its heading frame; foot yaw
  (ankle → toe, horizontal) relative to the heading, robot minus human.
* **Twisted feet**: share of frames where a robot foot's yaw relative to the pelvis heading
  differs from the human's by more than 45°. Counted only
  while the human's torso is within 45° of vertical (lying or flipping has no heading) and
  the foot is not pointing steeply up or down; formats without toes (DeepMimic) get none.
  And legs turned about their own axis: leg-frames with hip yaw beyond 1.5 rad on a straight
  knee (< 0.2 rad) where the human's knee bends more than 0.5 rad.
* **Root**: travel ratio (robot path length over ``s`` × the human's, clips where the human
  travels ≥ 0.5 m); root path error (cm) after aligning the start position and turning the
  robot's path by the one yaw that fits it best to the scaled human's;
  bounce ratio (std of the mid-hip height, robot over ``s`` × human).
* **Feet**, with contact decided from the human alone (a foot is down when its ankle or toe is
  within 5 cm of that point's lowest height in the clip, 2nd percentile, and moves slower than
  0.4 m/s horizontally): robot foot skating (horizontal speed of the ankle-roll link during human
  contact, cm/s); sole height during human contact (mean, mm; the sole is the lowest point of
  the foot's collision capsules, the floor is z = 0); penetration (deepest sole below the floor,
  mm, over all frames) and the share of frames more than 5 mm below.
* **Self-penetration**: signed distance (``mj_geomDistance``) between the arm capsules
  (shoulder, elbow, hand) and the torso, head, pelvis and leg capsules, and between the left
  and right leg capsules; pairs already touching in the twin's default standing pose are left
  out (listed in the output). Share of frames with a pair more than 1 cm deep, and the deepest.
  Wrist joints are set to zero for every retargeter (this project's clips carry 23 joints).
* **Joint motion**: max and p99 joint speed over the URDF velocity limit (23 body joints,
  finite differences at the output rate), p99 joint acceleration (rad/s²) at the output rate
  and on a common 30 Hz grid (each trajectory linearly interpolated there first: second
  differences of the same motion's noise grow with the square of the rate, so outputs at 50
  and 30 Hz compare only on one grid), share of joint-frames within 0.01 rad of a joint range
  end (a clamp at work: a symptom).

``report`` turns the JSON into Markdown tables (per clip and a summary with, for every measure,
which retargeter did better and by how much). Tests: ``tests/test_retarget_quality.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests" / "bench"))
sys.path.insert(0, str(REPO_ROOT / "motion_sources"))
sys.path.insert(0, str(REPO_ROOT / "policies" / "training"))

import mujoco_g1  # noqa: E402
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402

CANON = ["pelvis", "spine", "chest", "neck", "head", "left_hip", "left_knee", "left_ankle", "left_foot",
         "right_hip", "right_knee", "right_ankle", "right_foot", "left_shoulder", "left_elbow", "left_wrist",
         "right_shoulder", "right_elbow", "right_wrist"]

# Canonical joint -> G1 body whose origin stands for it.
ROBOT_POINT = {
    "left_hip": "left_hip_roll_link", "left_knee": "left_knee_link", "left_ankle": "left_ankle_roll_link",
    "right_hip": "right_hip_roll_link", "right_knee": "right_knee_link", "right_ankle": "right_ankle_roll_link",
    "left_shoulder": "left_shoulder_roll_link", "left_elbow": "left_elbow_link", "left_wrist": "left_wrist_roll_link",
    "right_shoulder": "right_shoulder_roll_link", "right_elbow": "right_elbow_link",
    "right_wrist": "right_wrist_roll_link",
}
LOWER = ["left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"]
UPPER = ["left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist"]
LIMBS = {
    "thigh": [("left_hip", "left_knee"), ("right_hip", "right_knee")],
    "shank": [("left_knee", "left_ankle"), ("right_knee", "right_ankle")],
    "upper arm": [("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow")],
    "forearm": [("left_elbow", "left_wrist"), ("right_elbow", "right_wrist")],
}
FEET = {"left": "left_ankle_roll_link", "right": "right_ankle_roll_link"}
ARM_GEOMS = [f"{s}_{g}" for s in ("left", "right") for g in ("shoulder_yaw_collision", "elbow_yaw_collision",
                                                             "hand_collision")]
BODY_GEOMS = ["pelvis_collision", "torso_collision1", "torso_collision2", "torso_collision3", "head_collision",
              "left_thigh", "left_shin", "right_thigh", "right_shin"]
LEG_PAIRS = [("left_thigh", "right_thigh"), ("left_shin", "right_shin"), ("left_thigh", "right_shin"),
             ("left_shin", "right_thigh")]

CONTACT_HEIGHT_M = 0.05
CONTACT_SPEED_MPS = 0.4
TWIST_DEG = 45.0
SELF_DEEP_M = 0.01
PENETRATION_M = 0.005
LIMIT_NEAR_RAD = 0.01
# The grid joint accelerations of every retargeter are compared on (the peer's output rate).
COMMON_FPS = 30.0
TRAVEL_MIN_M = 0.5


class QualityError(ValueError):
    pass


# ------------------------------------------------------------------ inputs

@dataclass
class Human:
    name: str
    fps: float
    label: str
    points: np.ndarray  # [T, 19, 3], NaN where the format lacks the joint

    def joint(self, name: str) -> np.ndarray:
        return self.points[:, CANON.index(name)]

    def has(self, name: str) -> bool:
        return bool(np.all(np.isfinite(self.joint(name))))


def load_human(path: Path) -> Human:
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise QualityError(f"{path}: not a readable human export ({e})") from e
    if d.get("joints") != CANON:
        raise QualityError(f"{path}: joints {d.get('joints')} are not the canonical 19")
    rows = d.get("positions_m") or []
    if len(rows) < 2:
        raise QualityError(f"{path}: fewer than 2 frames")
    pts = np.full((len(rows), len(CANON), 3), np.nan)
    for k, row in enumerate(rows):
        if len(row) != len(CANON):
            raise QualityError(f"{path}: frame {k} has {len(row)} joints")
        for j, p in enumerate(row):
            if p is not None:
                pts[k, j] = p
    fps = float(d["fps"])
    if not (math.isfinite(fps) and fps > 0):
        raise QualityError(f"{path}: frame rate {fps}")
    return Human(name=str(d["name"]), fps=fps, label=str(d.get("label", "")), points=pts)


@dataclass
class RobotClip:
    fps: float
    root_pos: np.ndarray   # [N, 3]
    root_quat: np.ndarray  # [N, 4] w x y z
    joints: dict[str, np.ndarray]  # joint name (MJCF) -> [N]


G1_URDF_JOINTS = [
    "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint",
    "left_ankle_pitch_joint", "left_ankle_roll_joint", "right_hip_pitch_joint", "right_hip_roll_joint",
    "right_hip_yaw_joint", "right_knee_joint", "right_ankle_pitch_joint", "right_ankle_roll_joint",
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint", "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint", "left_shoulder_yaw_joint", "left_elbow_joint", "left_wrist_roll_joint",
    "left_wrist_pitch_joint", "left_wrist_yaw_joint", "right_shoulder_pitch_joint", "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint", "right_elbow_joint", "right_wrist_roll_joint", "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
]


def load_robot(path: Path) -> RobotClip:
    path = Path(path)
    if path.suffix == ".exmotion":
        import clips  # policies/training/clips.py: the library reader
        c = clips.read_exmotion(path)
        joints = {n: c.joints[:, i] for i, n in enumerate(EXBODY2_JOINTS)}
        return RobotClip(fps=c.fps, root_pos=c.root_pos, root_quat=c.root_quat, joints=joints)
    if path.suffix == ".npz":
        try:
            z = np.load(path)
            q = np.asarray(z["joint_pos"], dtype=np.float64)
            pos = np.asarray(z["root_pos"], dtype=np.float64)
            quat = np.asarray(z["root_quat"], dtype=np.float64)
            fps = float(np.asarray(z["fps"]).reshape(-1)[0])
        except (OSError, KeyError, ValueError) as e:
            raise QualityError(f"{path}: not a G1 npz with joint_pos, root_pos, root_quat, fps ({e})") from e
        if q.ndim != 2 or q.shape[1] != len(G1_URDF_JOINTS) or pos.shape != (len(q), 3) or quat.shape != (len(q), 4):
            raise QualityError(f"{path}: shapes joint_pos {q.shape}, root_pos {pos.shape}, root_quat {quat.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise QualityError(f"{path}: non-finite values")
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        return RobotClip(fps=fps, root_pos=pos, root_quat=quat,
                         joints={n: q[:, i] for i, n in enumerate(G1_URDF_JOINTS)})
    raise QualityError(f"{path}: a robot clip is an .exmotion or a G1 .npz")


# ------------------------------------------------------------------ the G1 in MuJoCo

class G1:
    """holosoma's G1 MJCF: forward kinematics and capsule distances, nothing simulated."""

    def __init__(self):
        d = mujoco_g1.holosoma_g1_dir()
        self.model = mujoco.MjModel.from_xml_path(str(d / "scenes" / "scene_g1_29dof_wbt_plane.xml"))
        self.data = mujoco.MjData(self.model)
        m = self.model
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.free_q = int(m.jnt_qposadr[free[0]])
        self.qadr = {}
        self.range = {}
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                n = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
                self.qadr[n] = int(m.jnt_qposadr[j])
                self.range[n] = (float(m.jnt_range[j, 0]), float(m.jnt_range[j, 1]))
        missing = [n for n in G1_URDF_JOINTS if n not in self.qadr]
        if missing:
            raise QualityError(f"the MJCF lacks joints {missing}")
        self.vel_limit = urdf_velocity_limits(d / "g1_29dof.urdf")
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self.point_body = {c: body(b) for c, b in ROBOT_POINT.items()}
        self.foot_body = {s: body(b) for s, b in FEET.items()}
        geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self.sole_geoms = {
            s: [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.foot_body[s]
                and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
            for s in FEET
        }
        pairs = [(a, b) for a in ARM_GEOMS for b in BODY_GEOMS] + LEG_PAIRS
        ids = [(geom(a), geom(b)) for a, b in pairs]
        bad = [p for p, i in zip(pairs, ids) if min(i) < 0]
        if bad:
            raise QualityError(f"collision capsules not in the MJCF: {bad}")
        self.pairs = list(zip(pairs, ids))
        self.leg_length = self._leg_length()

    def set_pose(self, root_pos, root_quat, joints: dict[str, float]):
        q = self.data.qpos
        q[:] = 0.0
        q[self.free_q:self.free_q + 3] = root_pos
        q[self.free_q + 3:self.free_q + 7] = root_quat
        for n, v in joints.items():
            q[self.qadr[n]] = v
        mujoco.mj_kinematics(self.model, self.data)

    def _leg_length(self) -> float:
        self.set_pose([0, 0, 1], [1, 0, 0, 0], {})
        p = {c: self.data.xpos[b].copy() for c, b in self.point_body.items()}
        return float(np.linalg.norm(p["left_hip"] - p["left_knee"]) + np.linalg.norm(p["left_knee"] - p["left_ankle"]))

    def points(self) -> dict[str, np.ndarray]:
        return {c: self.data.xpos[b].copy() for c, b in self.point_body.items()}

    def foot_x_axis(self, side: str) -> np.ndarray:
        return self.data.xmat[self.foot_body[side]].reshape(3, 3)[:, 0].copy()

    def sole_height(self, side: str) -> float:
        """Lowest point of the foot's collision capsules (world z)."""
        lowest = math.inf
        for g in self.sole_geoms[side]:
            c = self.data.geom_xpos[g]
            axis = self.data.geom_xmat[g].reshape(3, 3)[:, 2]
            half, r = self.model.geom_size[g, 1], self.model.geom_size[g, 0]
            lowest = min(lowest, c[2] - abs(axis[2]) * half - r)
        return lowest

    def pair_distances(self) -> np.ndarray:
        fromto = np.zeros(6)
        return np.array([mujoco.mj_geomDistance(self.model, self.data, a, b, 0.2, fromto) for _, (a, b) in self.pairs])


def urdf_velocity_limits(path: Path) -> dict[str, float]:
    root = ET.parse(path).getroot()
    out = {}
    for j in root.iter("joint"):
        lim = j.find("limit")
        if lim is not None and lim.get("velocity"):
            out[j.get("name")] = float(lim.get("velocity"))
    return out


def default_pose() -> dict[str, float]:
    import tomllib
    cfg = tomllib.loads((REPO_ROOT / "server" / "config" / "g1_twin.toml").read_text())
    return {n: float(cfg["joints"][n]["default_rad"]) for n in EXBODY2_JOINTS}


# ------------------------------------------------------------------ geometry helpers

def heading_from_hips(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Yaw (rad) of the forward direction: the left-to-right hip line turned -90° about Z."""
    d = left - right
    return np.arctan2(-d[..., 0], d[..., 1])


def rot_z(points: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotates [..., 3] points by -yaw about Z (into the heading frame); yaw broadcasts on [...]."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x, y = points[..., 0:1], points[..., 1:2]
    return np.concatenate([c * x + s * y, -s * x + c * y, points[..., 2:3]], axis=-1)


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na = a / np.linalg.norm(a, axis=-1, keepdims=True)
    nb = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(na * nb, axis=-1), -1.0, 1.0)))


def resample_human(h: Human, times: np.ndarray) -> np.ndarray:
    """Human points at `times` (s), linear interpolation; times beyond the clip are clamped."""
    x = np.clip(times * h.fps, 0, len(h.points) - 1)
    i0 = np.floor(x).astype(int)
    i1 = np.minimum(i0 + 1, len(h.points) - 1)
    w = (x - i0)[:, None, None]
    return h.points[i0] * (1 - w) + h.points[i1] * w


def human_contacts(ankle: np.ndarray, toe: np.ndarray | None, fps: float) -> np.ndarray:
    """Foot down (bool per frame) from the human's own ankle and toe trajectories."""
    down = np.zeros(len(ankle), dtype=bool)
    for p in (ankle, toe):
        if p is None:
            continue
        height = p[:, 2] - np.percentile(p[:, 2], 2)
        v = np.zeros(len(p))
        v[1:] = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) * fps
        v[0] = v[1] if len(v) > 1 else 0.0
        down |= (height < CONTACT_HEIGHT_M) & (v < CONTACT_SPEED_MPS)
    return down


# ------------------------------------------------------------------ the measures

def measure(g1: G1, human: Human, robot: RobotClip, excluded_pairs: np.ndarray, max_secs: float | None = None) -> dict:
    n = len(robot.root_pos)
    if n < 3:
        raise QualityError(f"{human.name}: the robot clip has {n} frames")
    times = np.arange(n) / robot.fps
    keep = times <= (len(human.points) - 1) / human.fps + 1e-9
    if max_secs is not None:
        keep &= times <= max_secs + 1e-9
    times = times[keep]
    n = len(times)
    hp = resample_human(human, times)
    hj = {c: hp[:, CANON.index(c)] for c in CANON}

    # The robot, frame by frame.
    rp = {c: np.zeros((n, 3)) for c in ROBOT_POINT}
    foot_axis = {s: np.zeros((n, 3)) for s in FEET}
    foot_pos = {s: np.zeros((n, 3)) for s in FEET}
    sole = {s: np.zeros(n) for s in FEET}
    dist = np.zeros((n, len(g1.pairs)))
    for k in range(n):
        g1.set_pose(robot.root_pos[k], robot.root_quat[k], {j: v[k] for j, v in robot.joints.items()})
        for c, p in g1.points().items():
            rp[c][k] = p
        for s in FEET:
            foot_axis[s][k] = g1.foot_x_axis(s)
            foot_pos[s][k] = g1.data.xpos[g1.foot_body[s]]
            sole[s][k] = g1.sole_height(s)
        dist[k] = g1.pair_distances()

    # One global scale: the G1's leg over the human's (median over the clip).
    human_leg = np.median(np.linalg.norm(hj["left_hip"] - hj["left_knee"], axis=1)
                          + np.linalg.norm(hj["left_knee"] - hj["left_ankle"], axis=1))
    s = g1.leg_length / human_leg

    h_mid = 0.5 * (hj["left_hip"] + hj["right_hip"])
    r_mid = 0.5 * (rp["left_hip"] + rp["right_hip"])
    h_yaw = heading_from_hips(hj["left_hip"], hj["right_hip"])
    r_yaw = heading_from_hips(rp["left_hip"], rp["right_hip"])

    def local_h(c):
        return rot_z(s * (hj[c] - h_mid), h_yaw)

    def local_r(c):
        return rot_z(rp[c] - r_mid, r_yaw)

    err = {c: np.linalg.norm(local_h(c) - local_r(c), axis=1) for c in ROBOT_POINT}
    out: dict = {"frames": int(n), "fps": float(robot.fps), "scale": float(s)}
    out["keybody_cm"] = 100 * float(np.mean([err[c] for c in ROBOT_POINT]))
    out["keybody_lower_cm"] = 100 * float(np.mean([err[c] for c in LOWER]))
    out["keybody_upper_cm"] = 100 * float(np.mean([err[c] for c in UPPER]))

    # Limb directions.
    limb_err = {}
    for limb, pairs in LIMBS.items():
        limb_err[limb] = float(np.mean([angle_between(local_h(b) - local_h(a), local_r(b) - local_r(a))
                                        for a, b in pairs]))
    h_sh = 0.5 * (hj["left_shoulder"] + hj["right_shoulder"])
    r_sh = 0.5 * (rp["left_shoulder"] + rp["right_shoulder"])
    limb_err["torso"] = float(np.mean(angle_between(rot_z(h_sh - h_mid, h_yaw), rot_z(r_sh - r_mid, r_yaw))))
    out["limb_deg"] = limb_err
    out["limb_mean_deg"] = float(np.mean(list(limb_err.values())))

    # Foot yaw relative to the heading, and twisted feet.
    # A foot's yaw is only defined while it is not pointing steeply up or down: frames where
    # either side's horizontal ankle -> toe length is under half its median are left out.
    # Only while the human stands upright (torso within 45° of vertical: lying, rolling and
    # flipping have no heading to measure a foot's yaw from) and only for formats with toes.
    h_torso = h_sh - h_mid
    upright = h_torso[:, 2] > np.cos(np.radians(45)) * np.linalg.norm(h_torso, axis=1)
    twisted = np.zeros(n, dtype=bool)
    foot_yaw_err, robot_yaw = [], []
    toes = human.has("left_foot") and human.has("right_foot")
    for side in FEET:
        ax = foot_axis[side]
        r_foot_yaw = wrap(np.arctan2(ax[:, 1], ax[:, 0]) - r_yaw)
        flat = upright & (np.linalg.norm(ax[:, :2], axis=1) > 0.5)
        robot_yaw.append(np.degrees(np.abs(r_foot_yaw[flat])))
        if not toes:
            continue
        d = hj[f"{side}_foot"] - hj[f"{side}_ankle"]
        h_foot_yaw = wrap(np.arctan2(d[:, 1], d[:, 0]) - h_yaw)
        horizontal = np.linalg.norm(d[:, :2], axis=1)
        flat &= horizontal > 0.5 * np.median(horizontal)
        e = np.degrees(np.abs(wrap(r_foot_yaw - h_foot_yaw)))
        foot_yaw_err.append(e[flat])
        twisted |= flat & (e > TWIST_DEG)
    measured = np.concatenate(foot_yaw_err) if foot_yaw_err else np.zeros(0)
    out["foot_yaw_deg"] = float(np.mean(measured)) if measured.size else None
    out["twisted_share"] = float(np.mean(twisted)) if toes else None
    # A leg turned about its own axis: hip yaw beyond 1.5 rad on a straight knee (< 0.2 rad)
    # while the human's knee bends more than 0.5 rad (the bend went the wrong way round).
    flipped = 0
    for side in FEET:
        th = hj[f"{side}_knee"] - hj[f"{side}_hip"]
        sh = hj[f"{side}_ankle"] - hj[f"{side}_knee"]
        bend = np.radians(angle_between(th, sh))
        yaw = np.abs(robot.joints[f"{side}_hip_yaw_joint"][:n])
        knee = robot.joints[f"{side}_knee_joint"][:n]
        flipped += int(np.sum((yaw > 1.5) & (knee < 0.2) & (bend > 0.5)))
    out["flipped_leg_share"] = flipped / (2 * n)

    # Root: travel, drift after aligning the start, bounce.
    # Both paths from their start; the robot's turned by the one yaw that fits it best to the
    # human's (a one-frame heading would make a few degrees of start yaw look like drift).
    h_xy = s * (h_mid - h_mid[0])[:, :2]
    r_xy = (r_mid - r_mid[0])[:, :2]
    fit = math.atan2(float(np.sum(r_xy[:, 0] * h_xy[:, 1] - r_xy[:, 1] * h_xy[:, 0])),
                     float(np.sum(r_xy[:, 0] * h_xy[:, 0] + r_xy[:, 1] * h_xy[:, 1])))
    r_xy = rot_z(np.concatenate([r_xy, np.zeros((n, 1))], axis=1), np.full(n, -fit))[:, :2]
    h_path = float(np.sum(np.linalg.norm(np.diff(h_xy, axis=0), axis=1)))
    r_path = float(np.sum(np.linalg.norm(np.diff(r_xy, axis=0), axis=1)))
    out["human_travel_m"] = h_path
    out["travel_ratio"] = r_path / h_path if h_path >= TRAVEL_MIN_M else None
    out["root_cm"] = 100 * float(np.mean(np.linalg.norm(h_xy - r_xy, axis=1)))
    h_bounce = float(np.std(s * h_mid[:, 2]))
    out["bounce_ratio"] = float(np.std(r_mid[:, 2])) / h_bounce if h_bounce > 1e-3 else None

    # Feet against the human's contacts.
    skate, height, contact_frames = [], [], 0
    deepest = 0.0
    below = np.zeros(n, dtype=bool)
    for side in FEET:
        toe = hj[f"{side}_foot"] if human.has(f"{side}_foot") else None
        down = human_contacts(hj[f"{side}_ankle"], toe, robot.fps)
        v = np.zeros(n)
        v[1:] = np.linalg.norm(np.diff(foot_pos[side][:, :2], axis=0), axis=1) * robot.fps
        v[0] = v[1]
        skate.extend(v[down])
        height.extend(sole[side][down])
        contact_frames += int(down.sum())
        deepest = max(deepest, float(-sole[side].min()))
        below |= sole[side] < -PENETRATION_M
    out["contact_foot_frames"] = contact_frames
    out["skate_cmps"] = 100 * float(np.mean(skate)) if skate else None
    out["contact_height_mm"] = 1000 * float(np.mean(height)) if height else None
    out["penetration_max_mm"] = 1000 * max(deepest, 0.0)
    out["penetration_share"] = float(np.mean(below))

    # Self-penetration, pairs apart in the default pose only.
    d = dist[:, ~excluded_pairs]
    depth = np.maximum(-d, 0.0)
    out["self_share"] = float(np.mean(depth.max(axis=1) > SELF_DEEP_M)) if d.size else 0.0
    out["self_max_cm"] = 100 * float(depth.max()) if d.size else 0.0
    if d.size and depth.max() > 0:
        names = [p for (p, _), ex in zip(g1.pairs, excluded_pairs) if not ex]
        out["self_worst_pair"] = "/".join(names[int(np.argmax(depth.max(axis=0)))])

    # Joint motion, the 23 body joints.
    q = np.stack([robot.joints[j][: n] for j in EXBODY2_JOINTS], axis=1)
    vel = np.abs(np.diff(q, axis=0)) * robot.fps
    limits = np.array([g1.vel_limit[j] for j in EXBODY2_JOINTS])
    ratio = vel / limits
    out["speed_max_ratio"] = float(ratio.max())
    out["speed_p99_ratio"] = float(np.percentile(ratio, 99))
    acc = np.abs(np.diff(q, n=2, axis=0)) * robot.fps ** 2
    out["acc_p99"] = float(np.percentile(acc, 99))
    t = np.arange(len(q)) / robot.fps
    grid = np.arange(0.0, t[-1] + 1e-9, 1.0 / COMMON_FPS)
    if len(grid) >= 3:
        qg = np.stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])], axis=1)
        out["acc_p99_common"] = float(np.percentile(np.abs(np.diff(qg, n=2, axis=0)) * COMMON_FPS ** 2, 99))
    lo = np.array([g1.range[j][0] for j in EXBODY2_JOINTS])
    hi = np.array([g1.range[j][1] for j in EXBODY2_JOINTS])
    out["near_limit_share"] = float(np.mean((q - lo < LIMIT_NEAR_RAD) | (hi - q < LIMIT_NEAR_RAD)))
    return out


def excluded_in_default_pose(g1: G1) -> np.ndarray:
    g1.set_pose([0, 0, 0.8], [1, 0, 0, 0], default_pose())
    return g1.pair_distances() < 0.005


# ------------------------------------------------------------------ CLI: measure

def find_robot(folder: Path, name: str) -> Path | None:
    for ext in (".exmotion", ".npz"):
        p = folder / f"{name}{ext}"
        if p.exists():
            return p
    return None


def cmd_measure(args) -> int:
    g1 = G1()
    excluded = excluded_in_default_pose(g1)
    robots = []
    for spec in args.robot:
        if "=" not in spec:
            raise QualityError(f"--robot {spec}: expected NAME=FOLDER")
        name, folder = spec.split("=", 1)
        robots.append((name, Path(folder)))
    humans = sorted(Path(args.human).glob("*.human.json"))
    if not humans:
        raise QualityError(f"{args.human}: no *.human.json (make them with `exbody motion export-human`)")
    clips = []
    for hp in humans:
        h = load_human(hp)
        row = {"clip": h.name, "label": h.label, "human_fps": h.fps, "human_secs": (len(h.points) - 1) / h.fps,
               "by": {}}
        for name, folder in robots:
            rpath = find_robot(folder, h.name)
            if rpath is None:
                row["by"][name] = {"missing": f"no {h.name}.exmotion or .npz in {folder}"}
                continue
            row["by"][name] = measure(g1, h, load_robot(rpath), excluded, args.max_secs)
            row["by"][name]["file"] = str(rpath)
        clips.append(row)
        print(f"{h.name}: " + ", ".join(f"{n} key-body {r['by'][n].get('keybody_cm', float('nan')):.1f} cm"
                                        for n, _ in robots for r in [row]), file=sys.stderr)
    out = {"retargeters": [n for n, _ in robots], "clips": clips,
           "excluded_pairs": ["/".join(p) for (p, _), ex in zip(g1.pairs, excluded) if ex],
           "model": "holosoma 0.0.3 g1_29dof.xml (MuJoCo " + mujoco.__version__ + ")"}
    Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


# ------------------------------------------------------------------ CLI: report

# (key, label, better: "low" | "high" | "one" (closest to 1), digits)
MEASURES = [
    ("keybody_cm", "key-body error vs the scaled human (cm)", "low", 1),
    ("keybody_lower_cm", "  lower body (cm)", "low", 1),
    ("keybody_upper_cm", "  upper body (cm)", "low", 1),
    ("limb_mean_deg", "limb direction error, mean of 5 limbs (deg)", "low", 1),
    ("foot_yaw_deg", "foot yaw error vs the human (deg)", "low", 1),
    ("twisted_share", "frames with a foot twisted > 45° from the human's", "low", 3),
    ("flipped_leg_share", "leg-frames turned about the leg's axis (hip yaw > 1.5 rad, knee straight, human's bent)", "low", 4),
    ("travel_ratio", "root travel / scaled human travel", "one", 2),
    ("root_cm", "root path error, start and best yaw aligned (cm)", "low", 1),
    ("bounce_ratio", "vertical bounce / scaled human bounce", "one", 2),
    ("skate_cmps", "foot skating during human contact (cm/s)", "low", 1),
    ("contact_height_mm", "sole height during human contact (mm)", "zero", 1),
    ("penetration_max_mm", "deepest floor penetration (mm)", "low", 1),
    ("penetration_share", "frames with a sole > 5 mm below the floor", "low", 3),
    ("self_share", "frames with a self-penetration > 1 cm", "low", 3),
    ("self_max_cm", "deepest self-penetration (cm)", "low", 1),
    ("speed_max_ratio", "max joint speed / URDF limit", "low", 2),
    ("speed_p99_ratio", "p99 joint speed / URDF limit", "low", 3),
    ("acc_p99", "p99 joint acceleration at the output rate (rad/s²)", "low", 0),
    ("acc_p99_common", "p99 joint acceleration on a common 30 Hz grid (rad/s²)", "low", 0),
    ("near_limit_share", "joint-frames within 0.01 rad of a range end", "low", 4),
]


MAX_KEYS = ("penetration_max_mm", "self_max_cm", "speed_max_ratio")


def aggregate(clips: list[dict], name: str, key: str) -> float | None:
    """Frame-weighted mean over the clips that have the measure (max for the max measures)."""
    vals, w = [], []
    for c in clips:
        r = c["by"].get(name, {})
        v = r.get(key)
        if v is None:
            continue
        vals.append(v)
        w.append(r["frames"])
    if not vals:
        return None
    if key in MAX_KEYS:
        return float(max(vals))
    return float(np.average(vals, weights=w))


def judge(a: float | None, b: float | None, better: str) -> str:
    """Which of the two (a: first retargeter, b: second) is better, two-sided, with a 10% band."""
    if a is None or b is None:
        return "-"
    if better == "one":
        a, b = abs(a - 1), abs(b - 1)
    elif better == "zero":
        a, b = abs(a), abs(b)
    elif better == "high":
        a, b = -a, -b
        if abs(a - b) <= 0.1 * max(abs(a), abs(b)):
            return "within 10%"
        return "first" if a < b else "second"
    if max(a, b) < 1e-9:
        return "equal"
    if abs(a - b) <= 0.1 * max(a, b):
        return "within 10%"
    return "first" if a < b else "second"


def fmt(v, digits: int) -> str:
    if v is None:
        return "-"
    return f"{v:.{digits}f}"


def render(report: dict) -> str:
    names = report["retargeters"]
    clips = report["clips"]
    speed, trackability, command = report.get("speed"), report.get("trackability"), report.get("command")
    lines = []
    if command:
        lines += [f"Made by `{command}`" + (f" on {report['machine']}" if report.get("machine") else "") + ".", ""]
    lines += [f"{len(clips)} clips; robot bodies from {report['model']}; human from `exbody motion export-human`. "
              f"Self-penetration leaves out the pairs that touch in the default pose: "
              f"{', '.join(report['excluded_pairs']) or 'none'}.", ""]
    head = "| measure | " + " | ".join(names) + " | better |"
    lines += [head, "|---|" + "---:|" * len(names) + "---|"]
    verdicts = {"first": 0, "second": 0, "within 10%": 0, "equal": 0}
    for key, label, better, digits in MEASURES:
        vals = [aggregate(clips, n, key) for n in names]
        if len(names) == 2:
            v = judge(vals[0], vals[1], better)
            if v in verdicts:
                verdicts[v] += 1
            verdict = {"first": names[0], "second": names[1]}.get(v, v)
        else:
            verdict = "-"
        lines.append(f"| {label} | " + " | ".join(fmt(x, digits) for x in vals) + f" | {verdict} |")
    if speed:
        vals = [speed.get(n) for n in names]
        v = judge(*vals, "high") if len(names) == 2 else "-"
        if v in verdicts:
            verdicts[v] += 1
        lines.append("| frames/s on one core (output frames) | " + " | ".join(fmt(x, 1) for x in vals) + " | "
                     + {"first": names[0], "second": names[1]}.get(v, v) + " |")
    if trackability:
        for sim in ("twin", "mujoco"):
            vals = [trackability.get(n, {}).get(sim) for n in names]
            v = judge(*vals, "high") if len(names) == 2 else "-"
            if v in verdicts:
                verdicts[v] += 1
            lines.append(f"| loops without a fall, TWIST2 in {'the twin' if sim == 'twin' else 'MuJoCo'} | "
                         + " | ".join(fmt(None if x is None else 100 * x, 1) + ("%" if x is not None else "")
                                      for x in vals) + " | " + {"first": names[0], "second": names[1]}.get(v, v) + " |")
    for n, detail in (report.get("speed_detail") or {}).items():
        lines.append(f"\nSpeed, {n}: {detail}.")
    if trackability:
        lines.append(f"\nTrackability: TWIST2 (`{TWIST2_MANIFEST}`) tracking each retargeter's clips with "
                     f"`exbody eval`, {report.get('loops', '?')} loops a clip in each simulator.")
    if len(names) == 2:
        lines += ["", f"**{names[0]} better on {verdicts['first']}, {names[1]} better on {verdicts['second']}, "
                      f"within 10% on {verdicts['within 10%'] + verdicts['equal']}** (frame-weighted means over the "
                      "clips; maxima for the max rows; \"better\" is closer to 1 for the ratios, to 0 for the sole "
                      "height)."]
    lines += ["", "Per clip:", "", "| clip | label | human (s) | " + " | ".join(
        f"{n}: key-body (cm) / limbs (deg) / skating (cm/s) / travel / self > 1 cm" for n in names) + " |",
        "|---|---|---:|" + "---|" * len(names)]
    for c in clips:
        cells = []
        for n in names:
            r = c["by"].get(n, {})
            if "missing" in r:
                cells.append(r["missing"])
                continue
            cells.append(" / ".join([fmt(r.get("keybody_cm"), 1), fmt(r.get("limb_mean_deg"), 1),
                                     fmt(r.get("skate_cmps"), 1), fmt(r.get("travel_ratio"), 2),
                                     fmt(r.get("self_share"), 2)]))
        lines.append(f"| {c['clip']} | {c['label']} | {c['human_secs']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


TWIST2_MANIFEST = "policies/twist2_g1_29dof_tracker.toml"
SECTION_INTRO = (
    "Written by `tests/bench/retarget_bench.py` (`./dev bench-retarget-peer`); the tables above come from "
    "another program and are kept. These measures do not come from either retargeter: the human's own key points "
    "(one global scale, root position and heading aligned), MuJoCo's forward kinematics and collision capsules of "
    "holosoma's G1 MJCF, contacts from the human's feet; their definitions are in "
    "`tests/bench/retarget_quality.py` and `tests/test_retarget_quality.py` shows each can fail. The peer is "
    "[holosoma-retargeting](https://pypi.org/project/holosoma-retargeting/) 0.1.0 in its own venv "
    "(`tests/bench/retarget_peer/`), fed the same human joints. GMR publishes 35-70 frames/s; it was not run here.")
MARK_BEGIN = "<!-- human-relative -->"
MARK_END = "<!-- /human-relative -->"


def write_section(doc: Path, body: str) -> None:
    text = doc.read_text() if doc.exists() else ""
    section = (f"{MARK_BEGIN}\n## Against the human, side by side with a peer retargeter (generated)\n\n"
               f"{SECTION_INTRO}\n\n{body}{MARK_END}\n")
    if MARK_BEGIN in text and MARK_END in text:
        a = text.index(MARK_BEGIN)
        b = text.index(MARK_END) + len(MARK_END) + 1
        text = text[:a] + section + text[b:]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    doc.write_text(text)


def cmd_report(args) -> int:
    report = json.loads(Path(args.json).read_text())
    body = render(report)
    if args.write:
        write_section(Path(args.write), body)
    else:
        print(body, end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("measure")
    m.add_argument("--human", required=True, help="folder of <clip>.human.json")
    m.add_argument("--robot", action="append", required=True, help="NAME=FOLDER of <clip>.exmotion / .npz")
    m.add_argument("--json", required=True)
    m.add_argument("--max-secs", type=float, help="measure the first seconds of each clip only")
    r = sub.add_parser("report")
    r.add_argument("--json", required=True)
    r.add_argument("--write", help="a Markdown file whose human-relative section to (re)write")
    args = ap.parse_args(argv)
    try:
        return cmd_measure(args) if args.cmd == "measure" else cmd_report(args)
    except QualityError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
