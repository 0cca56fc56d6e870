"""The robot's 12 key bodies in its local frame, batched forward kinematics in numpy.

Convention (the server's `exbody_twin::KeypointFk` and the `.exmotion` keypoints of the motion
library, `server/motion/src/retarget/batch.rs`): each of `KEY_BODIES` (`exbody_msgs`, the schema's
list) relative to the pelvis, rotated into the heading frame (yaw of the pelvis x axis only), from
the base orientation and the 23 joint angles; the base position does not enter.

The chain is read from the training model (`G1Batch.base_model`: body offsets, hinge axes and
anchors, the welded wrists as fixed bodies); a key body that is a URDF link merged away in the
MJCF (the rubber hands, fixed to the wrist-yaw links) is placed by its fixed-joint origins in the
URDF both were made from. One pass over the bodies in tree order on [N] arrays: no per-
environment Python. `tests/test_training_ppo.py` checks it against `mujoco.mj_kinematics` and
against the clips' own keypoints.
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

import rotations as rot

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "motion_sources"))
from exbody_msgs import EXBODY2_JOINTS, KEY_BODIES  # noqa: E402


def _rpy_quat(rpy: np.ndarray) -> np.ndarray:
    """URDF origin rpy (fixed-axis roll, pitch, yaw: R = Rz Ry Rx) as a wxyz quaternion."""
    r, p, y = rpy
    qx = np.array([np.cos(r / 2), np.sin(r / 2), 0.0, 0.0])
    qy = np.array([np.cos(p / 2), 0.0, np.sin(p / 2), 0.0])
    qz = np.array([np.cos(y / 2), 0.0, 0.0, np.sin(y / 2)])
    return rot.mul(qz, rot.mul(qy, qx))


def urdf_fixed_offsets(urdf: Path, names: list[str], bodies: set[str]) -> dict[str, tuple[str, np.ndarray]]:
    """For each link in `names` that is not in `bodies`: (ancestor body, position in its frame),
    composing the fixed-joint origins of the URDF up to the first link that is a body."""
    joints = {}
    for j in ET.parse(urdf).getroot().iter("joint"):
        child = j.find("child").get("link")
        o = j.find("origin")
        xyz = np.array([float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()])
        rpy = np.array([float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()])
        joints[child] = (j.get("type"), j.find("parent").get("link"), xyz, rpy)
    out = {}
    for name in names:
        if name in bodies:
            continue
        pos, link = np.zeros(3), name
        while link not in bodies:
            if link not in joints or joints[link][0] != "fixed":
                raise ValueError(f"{urdf}: key body {name} is neither a body of the model nor fixed to one")
            _, parent, xyz, rpy = joints[link]
            pos = xyz + rot.rotate(_rpy_quat(rpy), pos)
            link = parent
        out[name] = (link, pos)
    return out


class KeyBodyFk:
    """`local(base_quat [N, 4], q [N, 23] ExBody2 order) -> [N, 36]` (key bodies x, y, z)."""

    def __init__(self, model: mujoco.MjModel, urdf: Path):
        m = model
        name = lambda i: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i)  # noqa: E731
        bodies = {name(i): i for i in range(m.nbody)}
        fixed = urdf_fixed_offsets(urdf, list(KEY_BODIES), set(bodies))
        self.targets = []  # (body id, offset in the body frame)
        for kb in KEY_BODIES:
            body, off = fixed.get(kb, (kb, np.zeros(3)))
            self.targets.append((bodies[body], off))
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.root = int(m.jnt_bodyid[free[0]])
        jname = lambda j: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)  # noqa: E731
        action_of = {n: k for k, n in enumerate(EXBODY2_JOINTS)}
        # Only the bodies on the way to a key body, in tree order (parents have lower ids).
        need = set()
        for b, _ in self.targets:
            while b > self.root:
                need.add(b)
                b = int(m.body_parentid[b])
        self.chain = []  # (body, parent, pos, quat, [(action index, axis, anchor)])
        for b in sorted(need):
            hinges = []
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(f"joint {jname(j)}: only hinges are expected below the base")
                if abs(m.qpos0[m.jnt_qposadr[j]]) > 0:
                    raise ValueError(f"joint {jname(j)}: a non-zero reference angle is not handled")
                x, y, z = m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])
                K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
                hinges.append((action_of[jname(j)], (K, K @ K), m.jnt_pos[j].copy()))
            self.chain.append((b, int(m.body_parentid[b]), m.body_pos[b].copy(), rot.matrix(m.body_quat[b]), hinges))

    def world(self, base_quat: np.ndarray, q: np.ndarray) -> np.ndarray:
        """[N, 12, 3] key bodies relative to the base position, world axes."""
        n = len(q)
        pos = {self.root: np.zeros((n, 3))}
        mat = {self.root: rot.matrix(base_quat)}
        for b, parent, bpos, bmat, hinges in self.chain:
            rp = mat[parent]
            rb = rp @ bmat
            pb = pos[parent] + rp @ bpos
            for k, (K, K2), anchor in hinges:
                s, c = np.sin(q[:, k])[:, None, None], np.cos(q[:, k])[:, None, None]
                rj = np.eye(3) + s * K + (1.0 - c) * K2  # Rodrigues: rotation about the unit axis
                if np.any(anchor):
                    pb = pb + rb @ anchor - (rb @ rj) @ anchor
                rb = rb @ rj
            pos[b], mat[b] = pb, rb
        return np.stack([pos[b] + mat[b] @ off for b, off in self.targets], axis=1)

    def local(self, base_quat: np.ndarray, q: np.ndarray) -> np.ndarray:
        """[N, 36]: the key bodies in the heading frame at the pelvis (the `.exmotion` layout)."""
        w = self.world(base_quat, q)
        yaw = heading_yaw(base_quat)
        return rot.rotate_z(-yaw[:, None], w).reshape(len(q), -1)


def heading_yaw(quat: np.ndarray) -> np.ndarray:
    """Yaw of the body x axis (the server's `heading_yaw`; its z-axis fallback when x points
    straight up or down)."""
    m = rot.matrix(quat)
    x, z = m[..., :, 0], m[..., :, 2]
    s = np.where(x[..., 2] > 0, -1.0, 1.0)
    flat = np.hypot(x[..., 0], x[..., 1]) > 1e-6
    return np.where(flat, np.arctan2(x[..., 1], x[..., 0]), np.arctan2(s * z[..., 1], s * z[..., 0]))
