"""Batched observations of the teacher (TWIST2's 1432 values), the ExBody2 student (819) and the
ExBody2 PPO teacher (206), and the manifests they come from.

All are written for [N] environments at once from the simulator's state arrays and the motion
set's rows. Joint orders, default poses, gains and action scales are read from the policy
manifests (`policies/*.toml`), the same files the server loads, so the policy trained here and
the server agree on them by construction; the value-by-value agreement of the observations
with the server's observation engine is what `tests/test_training.py` checks on an
`exbody eval --trace-obs` trace (and, for the teacher, on an independent numpy implementation
written from TWIST2's README: `tests/twist2_obs_reference.py`); `tests/test_training_ppo.py`
does the same for the PPO teacher's layout.

Teacher (TWIST2 manifest): frame = mimic 35 (the reference one tick ahead: root vel x, y in the
reference root frame, height, roll, pitch, yaw rate in the root frame, 29 joints) | proprio 92
(gyro x 0.25, roll, pitch, q - default, qd x 0.05 with the ankles zeroed, last action); input =
frame | 10 previous frames oldest first (zeros at the start) | the mimic again.

Student (ExBody2 paper layout, `policies/exbody2_student.toml`): 10 steps of proprio 75
(q - default 23 | qd x 0.05 | last action | gyro x 0.25 | roll, pitch, yaw), oldest first, the
first filling the history; then the target 69 at the current tick (23 joints | 36 local key
bodies | root lin vel 3 and ang vel 3 in the heading frame | roll, pitch, yaw | height).

PPO teacher (ExBody2 privileged layout, `policies/exbody2_teacher.toml`, 206, no history): the
proprio 75 and the target 69 as the student's (current step), then dof_diff 23 (reference - q) |
keybody_diff 36 (reference key bodies - the robot's, both local: `keybodies.KeyBodyFk`) |
base_lin_vel 3 (the world velocity in the base frame).
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import rotations as rot
from clips import MotionSet

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "motion_sources"))
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402

TWIST2_MANIFEST = REPO / "policies" / "twist2_g1_29dof_tracker.toml"
STUDENT_LAYOUT = REPO / "policies" / "exbody2_student.toml"
TEACHER_LAYOUT = REPO / "policies" / "exbody2_teacher.toml"
ANKLES = ("left_ankle_pitch_joint", "left_ankle_roll_joint", "right_ankle_pitch_joint", "right_ankle_roll_joint")


@dataclass
class Manifest:
    path: Path
    raw: dict
    names: list[str]
    default: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    action_scale: float
    action_clip: float

    @classmethod
    def load(cls, path: Path) -> "Manifest":
        with open(path, "rb") as f:
            raw = tomllib.load(f)
        j = raw["joints"]
        return cls(path=Path(path), raw=raw, names=[x["name"] for x in j],
                   default=np.array([x["default_rad"] for x in j]), kp=np.array([x["kp"] for x in j]),
                   kd=np.array([x["kd"] for x in j]), action_scale=float(raw["action"]["scale"]),
                   action_clip=float(raw["action"]["clip"]))

    def index_of(self, names: list[str]) -> np.ndarray:
        return np.array([self.names.index(n) for n in names])


@dataclass
class RobotState:
    """What a policy sees of the robot, batched, joints in ExBody2 order."""

    base_quat: np.ndarray
    ang_vel_body: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    lin_vel_world: np.ndarray | None = None  # privileged (the teacher's base_lin_vel)

    @classmethod
    def of(cls, sim) -> "RobotState":
        return cls(base_quat=sim.base_quat, ang_vel_body=sim.ang_vel_body, q=sim.q, qd=sim.qd,
                   lin_vel_world=sim.lin_vel_world)


@dataclass
class Reference:
    """The reference of N environments at one tick (MotionSet rows, or a trace's frames)."""

    joints: np.ndarray      # [N, 23]
    keypoints: np.ndarray   # [N, 36] heading frame at the pelvis
    lin_vel_h: np.ndarray   # [N, 3] heading frame
    ang_vel_h: np.ndarray   # [N, 3] heading frame
    rpy: np.ndarray         # [N, 3]
    height: np.ndarray      # [N]

    @classmethod
    def of(cls, motion: MotionSet, rows: np.ndarray) -> "Reference":
        return cls(joints=motion.joints[rows], keypoints=motion.keypoints[rows], lin_vel_h=motion.lin_vel_h[rows],
                   ang_vel_h=motion.ang_vel_h[rows], rpy=motion.rpy[rows], height=motion.root_pos[rows, 2])


def proprio75(s: RobotState, default: np.ndarray, last_action: np.ndarray) -> np.ndarray:
    """ExBody2's proprioception of one step: q - default | qd x 0.05 | last action | gyro x 0.25 |
    roll, pitch, yaw."""
    return np.concatenate([s.q - default, s.qd * 0.05, last_action, s.ang_vel_body * 0.25, rot.rpy(s.base_quat)], axis=1)


def target69(r: Reference) -> np.ndarray:
    """ExBody2's tracking target: joints | local key bodies | root lin and ang vel (heading
    frame) | roll, pitch, yaw | height."""
    return np.concatenate([r.joints, r.keypoints, r.lin_vel_h, r.ang_vel_h, r.rpy, r.height[:, None]], axis=1)


class Twist2Obs:
    """TWIST2's observation for N environments. Its 23 body joints are the ExBody2 joints; the
    six wrists are welded in training (q = default = 0, qd = 0)."""

    MIMIC, FRAME, HISTORY, SIZE = 35, 127, 10, 1432

    def __init__(self, n: int, manifest: Manifest):
        self.m = manifest
        self.n = n
        self.body = manifest.index_of(list(EXBODY2_JOINTS))  # TWIST2 index of each ExBody2 joint
        self.ankles = manifest.index_of(list(ANKLES))
        self.hist = np.zeros((n, self.HISTORY, self.FRAME))
        self.last_action = np.zeros((n, len(manifest.names)))

    def reset(self, ids: np.ndarray) -> None:
        self.hist[ids] = 0.0
        self.last_action[ids] = 0.0

    def _joints29(self, q23: np.ndarray, fill: np.ndarray) -> np.ndarray:
        out = np.repeat(fill[None, :], len(q23), axis=0)
        out[:, self.body] = q23
        return out

    def mimic(self, motion: MotionSet, rows: np.ndarray) -> np.ndarray:
        quat = motion.root_quat[rows]
        rpy = motion.rpy[rows]
        heading = rot.from_yaw(rpy[:, 2])
        to_root = lambda v: rot.rotate_inv(quat, rot.rotate(heading, v))  # noqa: E731
        lin = to_root(motion.lin_vel_h[rows])
        ang = to_root(motion.ang_vel_h[rows])
        return np.concatenate([lin[:, :2], motion.root_pos[rows, 2:3], rpy[:, :2], ang[:, 2:3],
                               self._joints29(motion.joints[rows], np.zeros(len(self.m.names)))], axis=1)

    def build(self, s: RobotState, motion: MotionSet, lead_rows: np.ndarray) -> np.ndarray:
        """The observation at this tick; `lead_rows`: the reference one tick ahead."""
        mimic = self.mimic(motion, lead_rows)
        q = self._joints29(s.q, self.m.default)
        qd = self._joints29(s.qd, np.zeros(len(self.m.names))) * 0.05
        qd[:, self.ankles] = 0.0
        rpy = rot.rpy(s.base_quat)
        proprio = np.concatenate([s.ang_vel_body * 0.25, rpy[:, :2], q - self.m.default, qd, self.last_action], axis=1)
        frame = np.concatenate([mimic, proprio], axis=1)
        obs = np.concatenate([frame, self.hist.reshape(self.n, -1), mimic], axis=1)
        self.hist[:, :-1] = self.hist[:, 1:]
        self.hist[:, -1] = frame
        return obs.astype(np.float32)

    def targets(self, raw: np.ndarray) -> np.ndarray:
        """PD targets of the 23 body joints (ExBody2 order) from TWIST2's raw output."""
        a = np.clip(raw, -self.m.action_clip, self.m.action_clip)
        t = self.m.default + self.m.action_scale * a
        return t[:, self.body]


class StudentObs:
    """The ExBody2 student observation (819) in the layout of `policies/exbody2_student.toml`,
    for a student manifest whose joints are the 23 ExBody2 joints (any gains and defaults)."""

    PROPRIO, HISTORY, TARGET = 75, 10, 69
    SIZE = PROPRIO * HISTORY + TARGET

    def __init__(self, n: int, manifest: Manifest):
        if manifest.names != list(EXBODY2_JOINTS):
            raise ValueError(f"{manifest.path}: the student's joints must be the 23 ExBody2 joints in order")
        self.m = manifest
        self.n = n
        self.hist = np.zeros((n, self.HISTORY, self.PROPRIO))
        self.fresh = np.ones(n, dtype=bool)
        self.last_action = np.zeros((n, 23))

    def reset(self, ids: np.ndarray) -> None:
        self.fresh[ids] = True
        self.last_action[ids] = 0.0

    def build(self, s: RobotState, motion: MotionSet, rows: np.ndarray) -> np.ndarray:
        proprio = proprio75(s, self.m.default, self.last_action)
        self.hist[:, :-1] = self.hist[:, 1:]
        self.hist[:, -1] = proprio
        if self.fresh.any():
            self.hist[self.fresh] = proprio[self.fresh, None, :]
            self.fresh[:] = False
        target = target69(Reference.of(motion, rows))
        return np.concatenate([self.hist.reshape(self.n, -1), target], axis=1).astype(np.float32)

    def targets(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(action, -self.m.action_clip, self.m.action_clip)
        return self.m.default + self.m.action_scale * a


def check_student_layout(manifest: Manifest) -> None:
    """The student manifest's [[obs]] list must be the ExBody2 layout this module builds."""
    want = [("joint_pos_rel", 10), ("joint_vel", 10), ("last_action", 10), ("base_ang_vel", 10),
            ("roll_pitch_yaw", 10), ("ref_joint_pos", 1), ("ref_keypoints_local", 1), ("ref_root_lin_vel", 1),
            ("ref_root_ang_vel", 1), ("ref_roll_pitch_yaw", 1), ("ref_height", 1)]
    got = [(o["term"], int(o.get("history", 1))) for o in manifest.raw["obs"]]
    if got != want:
        raise ValueError(f"{manifest.path}: observation terms {got} are not the ExBody2 student layout {want}")
    scales = {o["term"]: o.get("scale", 1.0) for o in manifest.raw["obs"]}
    if scales["joint_vel"] != 0.05 or scales["base_ang_vel"] != 0.25:
        raise ValueError(f"{manifest.path}: joint_vel / base_ang_vel scales must be 0.05 / 0.25")
    if manifest.raw.get("history_order") != "step_major" or manifest.raw.get("history_init") != "repeat_first":
        raise ValueError(f"{manifest.path}: history must be step_major, repeat_first")


class TeacherObs:
    """The ExBody2 PPO teacher's observation (206) in the layout of `policies/exbody2_teacher.toml`:
    proprio 75 | target 69 | dof_diff 23 | keybody_diff 36 | base_lin_vel 3, one step, no history."""

    PROPRIO, TARGET, PRIVILEGED = 75, 69, 62
    SIZE = PROPRIO + TARGET + PRIVILEGED

    def __init__(self, n: int, manifest: Manifest):
        if manifest.names != list(EXBODY2_JOINTS):
            raise ValueError(f"{manifest.path}: the teacher's joints must be the 23 ExBody2 joints in order")
        self.m = manifest
        self.n = n
        self.last_action = np.zeros((n, 23))

    def reset(self, ids: np.ndarray) -> None:
        self.last_action[ids] = 0.0

    def build(self, s: RobotState, r: Reference, robot_keypoints: np.ndarray) -> np.ndarray:
        """`robot_keypoints` [N, 36]: the robot's key bodies in its local frame (KeyBodyFk.local)."""
        privileged = np.concatenate([r.joints - s.q, r.keypoints - robot_keypoints,
                                     rot.rotate_inv(s.base_quat, s.lin_vel_world)], axis=1)
        return np.concatenate([proprio75(s, self.m.default, self.last_action), target69(r), privileged],
                              axis=1).astype(np.float32)

    def targets(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(action, -self.m.action_clip, self.m.action_clip)
        return self.m.default + self.m.action_scale * a


TEACHER_TERMS = [("joint_pos_rel", 23), ("joint_vel", 23), ("last_action", 23), ("base_ang_vel", 3), ("roll_pitch_yaw", 3),
                 ("ref_joint_pos", 23), ("ref_keypoints_local", 36), ("ref_root_lin_vel", 3), ("ref_root_ang_vel", 3),
                 ("ref_roll_pitch_yaw", 3), ("ref_height", 1), ("dof_diff", 23), ("keybody_diff", 36), ("base_lin_vel", 3)]


def check_teacher_layout(manifest: Manifest) -> None:
    """The teacher manifest's [[obs]] list must be the layout `TeacherObs` builds (terms, one step
    each, the two scales, no clips or index selections)."""
    got = [(o["term"], int(o.get("history", 1))) for o in manifest.raw["obs"]]
    want = [(t, 1) for t, _ in TEACHER_TERMS]
    if got != want:
        raise ValueError(f"{manifest.path}: observation terms {got} are not the ExBody2 teacher layout {want}")
    scales = {o["term"]: o.get("scale", 1.0) for o in manifest.raw["obs"]}
    want_scales = {t: 1.0 for t, _ in TEACHER_TERMS} | {"joint_vel": 0.05, "base_ang_vel": 0.25}
    if scales != want_scales:
        raise ValueError(f"{manifest.path}: scales {scales}, the layout's are {want_scales}")
    extra = [(o["term"], k) for o in manifest.raw["obs"] for k in o if k not in ("term", "scale", "history")]
    if extra:
        raise ValueError(f"{manifest.path}: the teacher layout has no term options; found {extra}")
    if manifest.names != list(EXBODY2_JOINTS):
        raise ValueError(f"{manifest.path}: the teacher's joints must be the 23 ExBody2 joints in order")
    if sum(n for _, n in TEACHER_TERMS) != TeacherObs.SIZE or manifest.raw["model"]["input_size"] != TeacherObs.SIZE:
        raise ValueError(f"{manifest.path}: input_size {manifest.raw['model']['input_size']}, the layout has {TeacherObs.SIZE}")
