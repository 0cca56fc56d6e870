"""An independent numpy implementation of the TWIST2 tracker's 1432-value observation.

Written only from the layout in ``../shared/data/policies/twist2/README.md`` (nothing here is
taken from the Rust runtime), to check the observation the Rust server feeds the network.
Input: the lines of an ``exbody eval --trace-obs`` trace (one dict per control tick, from tick 0).

Layout (README): one frame = mimic (35) | proprio (92) = 127;
full input = current frame (127) | the previous 10 frames (1270, oldest first, current not
included, zeros before there were any, as upstream deployment) | "future" mimic (35, a copy of
the current mimic).

- mimic, from the reference one control step ahead (the lookahead frame with dt 0.02 s):
  root lin vel x, y in the reference root frame (2) | root height z (1) | roll, pitch (2) |
  yaw angular velocity in the reference root frame (1) | 29 absolute joint positions (29).
- proprio: pelvis-frame gyro x 0.25 (3) | roll, pitch (2) | q - default (29) |
  qd x 0.05 with the ankles (4, 5, 10, 11) zeroed (29) | last raw action (29).

Conventions of the trace (this project's): reference velocities are given in the heading frame
of their frame (world vector rotated by Rz(-yaw)); quaternions are wxyz, world-from-body;
joint vectors are in the ExBody2 23-joint order plus the 6 wrists, or null wrists (-> 0, the
default pose of the wrists).
"""

from __future__ import annotations

import sys
from collections import deque
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "motion_sources"))
from exbody_msgs import EXBODY2_JOINTS, G1_WRIST_JOINTS  # noqa: E402

# ---- G1-29 joint order and default pose (README) ---------------------------------------------

_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
TWIST2_JOINTS: tuple[str, ...] = (
    tuple(f"left_{j}_joint" for j in _LEG)
    + tuple(f"right_{j}_joint" for j in _LEG)
    + ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
    + tuple(f"left_{j}_joint" for j in _ARM)
    + tuple(f"right_{j}_joint" for j in _ARM)
)
assert len(TWIST2_JOINTS) == 29


def _default_pose() -> np.ndarray:
    d = np.zeros(29)
    for i, name in enumerate(TWIST2_JOINTS):
        if name.endswith("hip_pitch_joint") or name.endswith("ankle_pitch_joint"):
            d[i] = -0.2
        elif name.endswith("knee_joint"):
            d[i] = 0.4
        elif name == "left_shoulder_roll_joint":
            d[i] = 0.4
        elif name == "right_shoulder_roll_joint":
            d[i] = -0.4
        elif name.endswith("elbow_joint"):
            d[i] = 1.2
    return d


DEFAULT_POSE = _default_pose()
ANKLES = (4, 5, 10, 11)
assert all("ankle" in TWIST2_JOINTS[i] for i in ANKLES)

# The 29 values (ExBody2 23 | wrists 6) -> TWIST2 order.
_SRC_NAMES = tuple(EXBODY2_JOINTS) + tuple(G1_WRIST_JOINTS)
TO_TWIST2 = np.array([_SRC_NAMES.index(n) for n in TWIST2_JOINTS])

MIMIC, PROPRIO, FRAME, HISTORY, OBS = 35, 92, 127, 10, 1432
BLOCKS = {
    "mimic": (0, MIMIC),
    "proprio": (MIMIC, FRAME),
    "history": (FRAME, FRAME + HISTORY * FRAME),
    "future": (FRAME + HISTORY * FRAME, OBS),
}
assert FRAME * (1 + HISTORY) + MIMIC == OBS
LEAD_SECS = 0.02

# ---- rotations, by hand ----------------------------------------------------------------------


def quat_to_matrix(q_wxyz: Sequence[float]) -> np.ndarray:
    """World-from-body rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_rpy(r: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll = np.arctan2(r[2, 1], r[2, 2])
    pitch = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[1, 0], r[0, 0])
    return np.array([roll, pitch, yaw])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---- one frame -------------------------------------------------------------------------------


def joints29(joints23: Sequence[float], wrists6: Sequence[float] | None) -> np.ndarray:
    """ExBody2 23 joints + 6 wrists (None -> 0, the wrists' default) in TWIST2 order."""
    j = np.asarray(joints23, dtype=float)
    assert j.shape == (23,), j.shape
    w = np.zeros(6) if wrists6 is None else np.asarray(wrists6, dtype=float)
    assert w.shape == (6,), w.shape
    return np.concatenate([j, w])[TO_TWIST2]


def mimic_of(ref: dict[str, Any]) -> np.ndarray:
    """The 35 mimic values of one reference frame (its velocities in its own heading frame)."""
    r = quat_to_matrix(ref["root_quat_wxyz"])
    roll, pitch, yaw = matrix_to_rpy(r)
    heading_to_root = r.T @ rot_z(yaw)  # heading -> world (Rz(yaw)), world -> root (R^T)
    lin = heading_to_root @ np.asarray(ref["root_lin_vel_mps"], dtype=float)
    ang = heading_to_root @ np.asarray(ref["root_ang_vel_radps"], dtype=float)
    out = np.concatenate([
        lin[:2],
        [float(ref["root_pos_m"][2])],
        [roll, pitch],
        [ang[2]],
        joints29(ref["joint_pos_rad"], ref.get("wrist_pos_rad")),
    ])
    assert out.shape == (MIMIC,)
    return out


def reference_ahead(line: dict[str, Any], lead: float = LEAD_SECS) -> dict[str, Any]:
    """The lookahead frame ``lead`` seconds ahead of this tick's reference."""
    for f in line["reference"].get("lookahead") or []:
        if abs(float(f["dt_secs"]) - lead) < 1e-6:
            return f
    raise KeyError(f"tick {line.get('tick')}: no reference lookahead frame at dt {lead} s")


def proprio_of(line: dict[str, Any]) -> np.ndarray:
    s = line["sensors"]
    q = joints29(s["joint_pos_rad"], s.get("wrist_pos_rad"))
    qd = joints29(s["joint_vel_radps"], s.get("wrist_vel_radps")) * 0.05
    qd[list(ANKLES)] = 0.0
    last = np.asarray(line["last_action"], dtype=float)
    assert last.shape == (29,), last.shape
    out = np.concatenate([
        np.asarray(s["base_ang_vel_radps"], dtype=float) * 0.25,
        np.asarray(s["roll_pitch_yaw_rad"], dtype=float)[:2],
        q - DEFAULT_POSE,
        qd,
        last,
    ])
    assert out.shape == (PROPRIO,)
    return out


# ---- the whole observation -------------------------------------------------------------------


def observation_sequence(trace_lines: Iterable[dict[str, Any] | str], *, lead: float = LEAD_SECS,
                         _swap_proprio: bool = False) -> np.ndarray:
    """[T, 1432] observations of consecutive ticks starting at the first line.

    ``lead`` is the mimic's lead (0.02 s per README; 0 means the reference at t, the top-level
    ``reference`` fields). ``_swap_proprio`` swaps the q and qd terms: both exist only for the
    negative self-check that the comparison can fail.
    """
    import json

    hist: deque[np.ndarray] = deque([np.zeros(FRAME)] * HISTORY, maxlen=HISTORY)
    rows = []
    for raw in trace_lines:
        line = json.loads(raw) if isinstance(raw, str) else raw
        ref = line["reference"] if lead == 0 else reference_ahead(line, lead)
        mimic = mimic_of(ref)
        prop = proprio_of(line)
        if _swap_proprio:
            prop = np.concatenate([prop[:5], prop[34:63], prop[5:34], prop[63:]])
        frame = np.concatenate([mimic, prop])
        obs = np.concatenate([frame, np.concatenate(list(hist)), mimic])
        assert obs.shape == (OBS,)
        rows.append(obs)
        hist.append(frame)  # the current frame joins the history from the next tick on
    return np.array(rows).reshape(-1, OBS)
