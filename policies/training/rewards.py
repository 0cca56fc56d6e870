"""ExBody2's reward terms (the PPO teacher's), numpy only: `reward_terms` on a `StepState` of
N environments, `total_reward` = dt x the weighted sum. The definitions, weights and the
interpretations made are listed in `exbody2_env`'s module doc.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import rotations as rot
from keybodies import EXBODY2_JOINTS, heading_yaw
from observations import Reference

TRACKING = {"dof_pos": 3.0, "keypoint": 2.0, "lin_vel": 6.0, "vel_dir": 6.0, "roll_pitch": 1.0, "yaw": 1.0}
REGULARISATION = {"dof_limits": -10.0, "dof_acc": -3e-7, "dof_error": -0.1, "action_rate": -0.1, "feet_air_time": 10.0,
                  "feet_contact_force": -0.003, "stumble": -2.0, "waist_roll_pitch": -0.5, "ankle_action": -0.1}
WEIGHTS = TRACKING | REGULARISATION
WAIST_ROLL_PITCH = [EXBODY2_JOINTS.index(n) for n in ("waist_roll_joint", "waist_pitch_joint")]
ANKLES = [EXBODY2_JOINTS.index(n) for n in ("left_ankle_pitch_joint", "left_ankle_roll_joint", "right_ankle_pitch_joint",
                                             "right_ankle_roll_joint")]
SOFT_LIMIT = 0.9
MAX_FOOT_FORCE_N = 350.0
AIR_TIME_S = 0.5
STUMBLE_RATIO = 5.0
CONTACT_N = 1.0
VEL_DIR_MIN_MPS = 0.1


@dataclass
class StepState:
    """What the rewards of one step read, [N] environments (joints in ExBody2 order)."""

    q: np.ndarray
    qd: np.ndarray
    qd_prev: np.ndarray
    action: np.ndarray           # clipped, this step's
    action_prev: np.ndarray
    base_quat: np.ndarray
    lin_vel_world: np.ndarray
    keypoints: np.ndarray        # [N, 36] robot, local
    ref: Reference
    foot_forces: np.ndarray      # [N, 2, 3] world
    first_contact: np.ndarray    # [N, 2] bool: touchdown this step
    air_time: np.ndarray         # [N, 2] s in the air before this step's touchdown
    default: np.ndarray
    limits: np.ndarray           # [23, 2] soft limits
    dt: float


def wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi


def heading_velocity(quat: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    return rot.rotate_z(-heading_yaw(quat), v_world)


def reward_terms(s: StepState) -> dict[str, np.ndarray]:
    """Every term's raw value per environment (unweighted, no dt); see the module doc."""
    r = s.ref
    v = heading_velocity(s.base_quat, s.lin_vel_world)
    v_ref = r.lin_vel_h
    sp, sp_ref = np.linalg.norm(v[:, :2], axis=1), np.linalg.norm(v_ref[:, :2], axis=1)
    cos = np.sum(v[:, :2] * v_ref[:, :2], axis=1) / np.maximum(sp * sp_ref, 1e-9)
    cos = np.where(sp_ref < VEL_DIR_MIN_MPS, 1.0, np.where(sp < 1e-9, 0.0, cos))
    rpy = rot.rpy(s.base_quat)
    ref_rpy = r.rpy
    lo, hi = s.limits[:, 0], s.limits[:, 1]
    f = s.foot_forces
    fz, fxy = np.abs(f[..., 2]), np.linalg.norm(f[..., :2], axis=-1)
    return {
        "dof_pos": np.exp(-0.7 * np.linalg.norm(r.joints - s.q, axis=1)),
        "keypoint": np.exp(-np.linalg.norm(r.keypoints - s.keypoints, axis=1)),
        "lin_vel": np.exp(-4.0 * np.linalg.norm(v_ref - v, axis=1)),
        "vel_dir": np.exp(-4.0 * (1.0 - cos)),
        "roll_pitch": np.exp(-np.linalg.norm(wrap(ref_rpy[:, :2] - rpy[:, :2]), axis=1)),
        "yaw": np.exp(-np.abs(wrap(ref_rpy[:, 2] - rpy[:, 2]))),
        "dof_limits": np.sum(np.maximum(lo - s.q, 0.0) + np.maximum(s.q - hi, 0.0), axis=1),
        "dof_acc": np.sum(((s.qd - s.qd_prev) / s.dt) ** 2, axis=1),
        "dof_error": np.sum((s.q - s.default) ** 2, axis=1),
        "action_rate": np.sum((s.action - s.action_prev) ** 2, axis=1),
        "feet_air_time": np.sum((s.air_time - AIR_TIME_S) * s.first_contact, axis=1),
        "feet_contact_force": np.sum(np.maximum(np.linalg.norm(f, axis=-1) - MAX_FOOT_FORCE_N, 0.0), axis=1),
        "stumble": np.any(fxy > STUMBLE_RATIO * fz, axis=1).astype(float),
        "waist_roll_pitch": np.sum((s.q[:, WAIST_ROLL_PITCH] - s.default[WAIST_ROLL_PITCH]) ** 2, axis=1),
        "ankle_action": np.sum(s.action[:, ANKLES] ** 2, axis=1),
    }


def total_reward(terms: dict[str, np.ndarray], dt: float, weights: dict[str, float] = WEIGHTS) -> np.ndarray:
    return dt * sum(weights[k] * terms[k] for k in weights)
