#!/usr/bin/env python3
"""MuJoCo side of `exbody fidelity`: the reference simulator, driven line by line over stdio.

The Rust harness runs the policy (the same runtime, observation engine and controller as the
server) and sends PD targets; this process only simulates. That way the two simulators are the
only difference between the two columns of the fidelity table.

Model: holosoma's G1 MJCF, built exactly as the MuJoCo benchmark builds it
(``tests/bench/mujoco_g1.py``: wrists welded, 23 PD position actuators with torque caps,
self-collision off, dt from the twin config). The MJCF's own armature, frictionloss, foot
spheres, contact pairs (friction 0.8) and solver (Newton, 50 iterations) are kept as shipped:
MuJoCo is the reference, the twin is what gets tuned.

Protocol: one JSON object per line each way. The peer first prints
``{"ready": true, "mujoco": version, "joints": [...23 names...], ...}``. Requests:

* ``{"op": "reset", "q": [23], "base_pos": [x, y, z], "kp": [23], "kd": [23]}``: the base at
  ``base_pos`` upright and at rest, joints at ``q`` (ExBody2 order), PD gains set, targets = q.
* ``{"op": "step", "targets": [23], "n": 10}``: ``n`` physics steps of PD towards targets.

With a twin config whose wrists are simulated (``[model] wrists = "pd"``) the six wrists stay
joints with PD actuators: reset also takes ``wrist_q``, ``wrist_kp``, ``wrist_kd`` [6], step
``wrist_targets``, ``wrist_kp``, ``wrist_kd``, and states carry ``wrist_q``, ``wrist_qd``.
* ``{"op": "quit"}``.

Each reset/step is answered with the raw state: ``t``, ``base_pos``, ``quat`` (w, x, y, z),
``lin_vel`` (world), ``ang_vel`` (base frame), ``q``, ``qd``, ``tau`` (mean actuator torque
over the step), ``contact`` ([left, right] foot touches the floor). Errors are answered as
``{"error": "..."}`` and the peer keeps serving.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

import mujoco
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests" / "bench"))
sys.path.insert(0, str(REPO_ROOT / "motion_sources"))

import mujoco_g1  # noqa: E402
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402

WRISTS = ["left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint",
          "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint"]


class Peer:
    def __init__(self, cfg: dict, integrator: str | None = None):
        self.cfg = cfg
        self.model, self.table, _ = mujoco_g1.build(cfg, twin_joint_params=False, integrator=integrator)
        self.data = mujoco.MjData(self.model)
        m = self.model
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1:
            raise SystemExit(f"expected one free joint, found {len(free)}")
        self.free_q = int(m.jnt_qposadr[free[0]])
        self.free_v = int(m.jnt_dofadr[free[0]])
        # Actuator index, qpos and qvel address of each ExBody2 joint.
        by_joint = {}
        for i in range(m.nu):
            jid = int(m.actuator_trnid[i, 0])
            by_joint[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)] = (
                i, int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid]))
        missing = [n for n in EXBODY2_JOINTS if n not in by_joint]
        if missing:
            raise SystemExit(f"MJCF lacks actuated joints {missing}")
        self.act = np.array([by_joint[n][0] for n in EXBODY2_JOINTS])
        self.qadr = np.array([by_joint[n][1] for n in EXBODY2_JOINTS])
        self.vadr = np.array([by_joint[n][2] for n in EXBODY2_JOINTS])
        # The wrists, when the twin config simulates them (wrists = "pd").
        self.wrists = mujoco_g1.wrists_pd(cfg)
        if self.wrists:
            self.w_act = np.array([by_joint[n][0] for n in WRISTS])
            self.w_qadr = np.array([by_joint[n][1] for n in WRISTS])
            self.w_vadr = np.array([by_joint[n][2] for n in WRISTS])
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        feet = cfg["contact"]["foot_links"]
        self.foot_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f) for f in feet[:2]]
        if min(self.foot_bodies) < 0 or self.floor < 0:
            raise SystemExit(f"foot bodies {feet} or the floor geom are not in the MJCF")
        self.tau_mean = np.zeros(len(EXBODY2_JOINTS))

    def hello(self) -> dict:
        m = self.model
        return {
            "ready": True,
            "mujoco": mujoco.__version__,
            "model": "holosoma 0.0.3 g1_29dof.xml via scenes/scene_g1_29dof_wbt_plane.xml, wrists "
                     + ("under PD" if self.wrists else "welded"),
            "joints": list(EXBODY2_JOINTS),
            "wrists": WRISTS if self.wrists else [],
            "dt": float(m.opt.timestep),
            "integrator": mujoco.mjtIntegrator(m.opt.integrator).name,
            "solver": mujoco.mjtSolver(m.opt.solver).name,
            "iterations": int(m.opt.iterations),
        }

    def _vec(self, req: dict, key: str, n: int) -> np.ndarray:
        v = np.asarray(req.get(key), dtype=float)
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise ValueError(f"`{key}` must be {n} finite numbers")
        return v

    def reset(self, req: dict) -> dict:
        n = len(EXBODY2_JOINTS)
        q = self._vec(req, "q", n)
        base = self._vec(req, "base_pos", 3)
        kp, kd = self._vec(req, "kp", n), self._vec(req, "kd", n)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.free_q:self.free_q + 3] = base
        d.qpos[self.free_q + 3:self.free_q + 7] = [1.0, 0.0, 0.0, 0.0]
        d.qpos[self.qadr] = q
        d.qvel[:] = 0.0
        # PD as a position actuator: force = kp * ctrl - kp * q - kd * qd, capped.
        m.actuator_gainprm[self.act, 0] = kp
        m.actuator_biasprm[self.act, 1] = -kp
        m.actuator_biasprm[self.act, 2] = -kd
        d.ctrl[self.act] = q
        if self.wrists:
            wq = self._vec(req, "wrist_q", len(WRISTS))
            d.qpos[self.w_qadr] = wq
            d.ctrl[self.w_act] = wq
            self._wrist_gains(req)
        mujoco.mj_forward(m, d)
        self.tau_mean[:] = 0.0
        return self.state()

    def step(self, req: dict) -> dict:
        targets = self._vec(req, "targets", len(EXBODY2_JOINTS))
        steps = int(req.get("n", 10))
        if not 1 <= steps <= 1000:
            raise ValueError("`n` must be in [1, 1000]")
        d = self.data
        d.ctrl[self.act] = targets
        if self.wrists:
            d.ctrl[self.w_act] = self._vec(req, "wrist_targets", len(WRISTS))
            self._wrist_gains(req)
        tau = np.zeros(len(EXBODY2_JOINTS))
        for _ in range(steps):
            mujoco.mj_step(self.model, d)
            tau += d.actuator_force[self.act]
        self.tau_mean = tau / steps
        return self.state()

    def _wrist_gains(self, req: dict) -> None:
        kp, kd = self._vec(req, "wrist_kp", len(WRISTS)), self._vec(req, "wrist_kd", len(WRISTS))
        self.model.actuator_gainprm[self.w_act, 0] = kp
        self.model.actuator_biasprm[self.w_act, 1] = -kp
        self.model.actuator_biasprm[self.w_act, 2] = -kd

    def _contacts(self) -> list[bool]:
        d, m = self.data, self.model
        out = [False, False]
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.floor not in (g1, g2):
                continue
            other = g2 if g1 == self.floor else g1
            body = int(m.geom_bodyid[other])
            for side, fb in enumerate(self.foot_bodies):
                if body == fb:
                    out[side] = True
        return out

    def state(self) -> dict:
        d = self.data
        fq, fv = self.free_q, self.free_v
        quat = d.qpos[fq + 3:fq + 7]
        quat = quat / max(float(np.linalg.norm(quat)), 1e-12)
        out = {
            "t": float(d.time),
            "base_pos": d.qpos[fq:fq + 3].tolist(),
            "quat": quat.tolist(),
            # Free joint: linear velocity in the world frame, angular in the body frame.
            "lin_vel": d.qvel[fv:fv + 3].tolist(),
            "ang_vel": d.qvel[fv + 3:fv + 6].tolist(),
            "q": d.qpos[self.qadr].tolist(),
            "qd": d.qvel[self.vadr].tolist(),
            "tau": self.tau_mean.tolist(),
            "contact": self._contacts(),
        }
        if self.wrists:
            out["wrist_q"] = d.qpos[self.w_qadr].tolist()
            out["wrist_qd"] = d.qvel[self.w_vadr].tolist()
        return out


def finite_or_flagged(reply: dict) -> dict:
    """JSON has no NaN: a diverged simulation answers zeros and `diverged: true`."""
    bad = False
    for k, v in reply.items():
        if isinstance(v, list) and v and isinstance(v[0], float):
            if not all(math.isfinite(x) for x in v):
                bad = True
                reply[k] = [x if math.isfinite(x) else 0.0 for x in v]
    if bad:
        reply["diverged"] = True
    return reply


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--twin-config", type=Path, default=mujoco_g1.TWIN_CONFIG,
                   help="twin config TOML (dt, gravity, foot links, effort limits)")
    p.add_argument("--integrator", choices=sorted(mujoco_g1.INTEGRATORS), default=None,
                   help="override the scene's integrator (default: as shipped, Euler)")
    args = p.parse_args(argv)
    with args.twin_config.open("rb") as f:
        cfg = tomllib.load(f)
    peer = Peer(cfg, args.integrator)
    out = sys.stdout
    out.write(json.dumps(peer.hello()) + "\n")
    out.flush()
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "quit":
                break
            if op == "reset":
                reply = peer.reset(req)
            elif op == "step":
                reply = peer.step(req)
            else:
                reply = {"error": f"unknown op {op!r}"}
            reply = finite_or_flagged(reply)
        except (ValueError, TypeError, json.JSONDecodeError) as e:
            reply = {"error": str(e)}
        out.write(json.dumps(reply) + "\n")
        out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
