#!/usr/bin/env python3
"""The golden observation of `server/policy/src/tests.rs`
`isaaclab_term_major_history_5_after_two_steps`, made independently of the Rust runtime and of
the project's manifest: the layout read from the policy's own `deploy.yaml` (joint_ids_map,
default_joint_pos, each term's scale and history length, the command ranges) and the G1
URDF's joint order, in numpy, on the test's two synthetic sensor readings (`sensors(k)` there;
restated below) on a twin whose wrists are welded (their position relative to the default and
their velocity read 0).

Term-major history of 5, oldest first, the first step repeated to fill it (Isaac Lab's
CircularBuffer): [s1, s1, s1, s1, s2] per term, terms in deploy.yaml's order.

    python tests/golden/isaaclab_velocity_obs.py [deploy.yaml] [--write]

prints the 480 values, or with --write puts them in tests/golden/isaaclab_velocity_obs.json
(which the Rust test reads).
"""

from __future__ import annotations

import json
import math
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DEFAULT_DEPLOY = REPO.parent / "shared" / "data" / "policies" / "unitree_rl_lab_g1_29dof_velocity" / "deploy.yaml"
OUT = Path(__file__).resolve().parent / "isaaclab_velocity_obs.json"

# The twin's 23 joints (ExBody2 order): legs, waist, arms without the wrists.
TWIN_JOINTS = [
    "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint", "left_ankle_pitch_joint",
    "left_ankle_roll_joint", "right_hip_pitch_joint", "right_hip_roll_joint", "right_hip_yaw_joint", "right_knee_joint",
    "right_ankle_pitch_joint", "right_ankle_roll_joint", "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    "left_shoulder_pitch_joint", "left_shoulder_roll_joint", "left_shoulder_yaw_joint", "left_elbow_joint",
    "right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint", "right_elbow_joint",
]


def flow_list(text: str, key: str, start: int = 0) -> tuple[list[float], int]:
    """The first `key: [a, b, ...]` (a YAML flow list, possibly over several lines) at or after
    `start`, and where it ends. Enough YAML for this file; no YAML library is in the venv."""
    m = re.compile(rf"^\s*{re.escape(key)}:\s*\[(.*?)\]", re.S | re.M).search(text, start)
    if not m:
        raise SystemExit(f"deploy.yaml: no `{key}: [...]` after byte {start}")
    return [float(v) for v in m.group(1).replace("\n", " ").split(",") if v.strip()], m.end()


def term_block(text: str, term: str) -> int:
    m = re.search(rf"^  {re.escape(term)}:\s*$", text, re.M)
    if not m:
        raise SystemExit(f"deploy.yaml: no observation term `{term}`")
    return m.end()


def urdf_joints() -> list[str]:
    sys.path.insert(0, str(REPO))
    from web.exbody_viser.model import holosoma_urdf

    root = ET.parse(holosoma_urdf()).getroot()
    return [j.get("name") for j in root.findall("joint") if j.get("type") in ("revolute", "continuous")]


def sensors(k: float) -> dict:
    """`sensors(k)` of the Rust test (twin's 23 joints)."""
    return {
        "ang_vel": np.array([0.1 * k, -0.2, 0.3]),
        "gravity": np.array([0.1, -0.05, -0.99]),
        "q": np.array([0.01 * (i + 1) * k for i in range(23)]),
        "dq": np.array([0.1 * i - 1.0 + k for i in range(23)]),
    }


def observation(deploy: Path) -> np.ndarray:
    text = deploy.read_text()
    ids, _ = flow_list(text, "joint_ids_map")
    urdf = urdf_joints()
    names = [urdf[int(i)] for i in ids]
    defaults, _ = flow_list(text, "default_joint_pos")
    ranges = [flow_list(text, k)[0] for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")]
    terms = ["base_ang_vel", "projected_gravity", "velocity_commands", "joint_pos_rel", "joint_vel_rel", "last_action"]
    scale, hist = {}, {}
    for t in terms:
        at = term_block(text, t)
        scale[t], _ = flow_list(text, "scale", at)
        h = re.compile(r"^\s*history_length:\s*(\d+)", re.M).search(text, at)
        hist[t] = int(h.group(1))
    if set(hist.values()) != {5}:
        raise SystemExit(f"history lengths {hist}: this script handles 5 for every term")

    def step(s: dict, cmd, action) -> dict:
        pos, vel = [], []
        for n, d in zip(names, defaults):
            if n in TWIN_JOINTS:
                t = TWIN_JOINTS.index(n)
                pos.append(s["q"][t] - d)
                vel.append(s["dq"][t])
            else:  # a welded wrist: held at its default, still
                pos.append(0.0)
                vel.append(0.0)
        c = [min(max(v, lo), hi) for v, (lo, hi) in zip(cmd, ranges)]
        raw = {"base_ang_vel": s["ang_vel"], "projected_gravity": s["gravity"], "velocity_commands": np.array(c),
               "joint_pos_rel": np.array(pos), "joint_vel_rel": np.array(vel), "last_action": np.asarray(action)}
        return {t: raw[t] * np.asarray(scale[t]) for t in terms}

    a1 = np.zeros(29)
    a2 = np.array([np.float32(0.1) * np.float32(i) - np.float32(1.0) for i in range(29)], dtype=np.float64)
    s1 = step(sensors(1.0), [0.3, 0.0, 0.1], a1)
    s2 = step(sensors(2.0), [2.0, -0.5, 0.1], a2)
    return np.concatenate([np.concatenate([s1[t]] * 4 + [s2[t]]) for t in terms])


def main(argv: list[str]) -> int:
    args = [a for a in argv if a != "--write"]
    deploy = Path(args[0]) if args else DEFAULT_DEPLOY
    obs = observation(deploy)
    assert obs.shape == (480,) and all(math.isfinite(v) for v in obs)
    if "--write" in argv:
        OUT.write_text(json.dumps({"source": "tests/golden/isaaclab_velocity_obs.py from the policy's deploy.yaml",
                                   "obs": [round(float(v), 9) for v in obs]}, indent=None) + "\n")
        print(f"wrote {OUT}")
    else:
        print(" ".join(f"{v:.9g}" for v in obs))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
