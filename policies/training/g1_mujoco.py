"""The CPU simulator backend of training: many G1s in MuJoCo C, stepped across all cores.

The model is the fidelity peer's (`policies/tools/mujoco_peer.py`): holosoma's G1 MJCF built by
`tests/bench/mujoco_g1.build` from the twin config (wrists welded, 23 PD position actuators with
torque caps, self-collision off, dt and gravity from the config), so what a policy learns here is
what `exbody eval`'s MuJoCo column measures. PD runs inside MuJoCo at the physics rate (position
actuators: force = kp (target - q) - kd qd, capped), `decimation` physics steps per policy step.

One policy step of every environment is one `mujoco.rollout` call: the batch's states and PD
targets go in, the thread pool steps them (no per-environment Python in the inner loop), the
last states come back. Per-environment models carry the domain randomisation (floor friction,
link masses, PD gains, motor strength).

The simulator interface the environment uses is `reset(ids, ...)`, `step(targets)` and the
state arrays (`base_pos`, `base_quat`, `lin_vel_world`, `ang_vel_body`, `q`, `qd`; with
`foot_sensors`, `foot_forces`: the floor's net force on each foot at the last physics step, from
MuJoCo contact sensors, for the PPO teacher's contact rewards); a MuJoCo Warp backend for CUDA
implements the same (see policies/training/README.md).
"""

from __future__ import annotations

import copy
import os
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "bench"))
sys.path.insert(0, str(REPO / "motion_sources"))

import mujoco_g1  # noqa: E402
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402

TWIN_CONFIG = REPO / "server" / "config" / "g1_twin.toml"


@dataclass
class Randomisation:
    """Domain randomisation ranges (uniform, per environment, drawn at construction and at
    `rerandomise`). Scale 1 everywhere = none."""

    friction: tuple[float, float] = (1.0, 1.0)
    mass_scale: tuple[float, float] = (1.0, 1.0)
    kp_scale: tuple[float, float] = (1.0, 1.0)
    kd_scale: tuple[float, float] = (1.0, 1.0)
    motor_strength: tuple[float, float] = (1.0, 1.0)

    @classmethod
    def paper(cls) -> "Randomisation":
        """Close to ExBody2's table (friction 0.6-2.0 is the floor's friction coefficient scale
        here; masses ±10 %; gains ±10 %; motor strength 0.9-1.1)."""
        return cls(friction=(0.6, 2.0), mass_scale=(0.9, 1.1), kp_scale=(0.9, 1.1), kd_scale=(0.9, 1.1),
                   motor_strength=(0.9, 1.1))


def strip_visual_meshes(spec) -> None:
    """Deletes the visual meshes (mesh geoms that touch nothing, and the mesh assets): 76 MB of
    the model's 81, copied into every environment's model otherwise. The bodies' inertials are
    explicit in the MJCF, so masses and inertias do not change (`tests/test_training.py` checks
    that the trajectories are the same)."""
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH and g.contype == 0 and g.conaffinity == 0:
            spec.delete(g)
    for mesh in list(spec.meshes):
        spec.delete(mesh)


class G1Batch:
    def __init__(self, n: int, kp: np.ndarray, kd: np.ndarray, *, twin_config: Path = TWIN_CONFIG,
                 nthread: int | None = None, randomisation: Randomisation | None = None, seed: int = 0,
                 foot_sensors: bool = False, visual_meshes: bool = False):
        with open(twin_config, "rb") as f:
            self.cfg = tomllib.load(f)
        if mujoco_g1.wrists_pd(self.cfg):
            raise ValueError(f"{twin_config}: training uses the 23-DoF G1 (wrists welded)")
        feet = self.cfg["contact"]["foot_links"][:2]

        def add_foot_sensors(spec):
            # Net contact force between each foot's subtree and the floor, world axes (the
            # sensor gives it on the floor: `foot_forces` negates it).
            for f in feet:
                spec.add_sensor(name=f"contact_{f}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                                objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=f, reftype=mujoco.mjtObj.mjOBJ_GEOM,
                                refname="floor", intprm=[3, 3, 1])  # data found|force, reduce netforce, num 1

        def edit(spec):
            if not visual_meshes:
                strip_visual_meshes(spec)
            if foot_sensors:
                add_foot_sensors(spec)

        base, _, _ = mujoco_g1.build(self.cfg, twin_joint_params=False, edit=edit)
        self.foot_sensor_adr = None
        if foot_sensors:
            self.foot_sensor_adr = np.array([int(base.sensor_adr[mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_SENSOR, f"contact_{f}")])
                                             for f in feet])
        self.n = n
        self.rng = np.random.default_rng(seed)
        m = base
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.fq, self.fv = int(m.jnt_qposadr[free[0]]), int(m.jnt_dofadr[free[0]])
        by_joint = {}
        for i in range(m.nu):
            jid = int(m.actuator_trnid[i, 0])
            by_joint[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)] = (i, int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid]))
        self.act = np.array([by_joint[j][0] for j in EXBODY2_JOINTS])
        self.qadr = np.array([by_joint[j][1] for j in EXBODY2_JOINTS])
        self.vadr = np.array([by_joint[j][2] for j in EXBODY2_JOINTS])
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        self.base_model = base
        self.effort = base.actuator_forcerange[self.act, 1].copy()
        self.base_mass = base.body_mass.copy()
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.base_friction = base.geom_friction[self.floor].copy()
        foot_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f) for f in feet]
        # The feet's colliding geoms (the visual meshes have contype 0).
        self.foot_geoms = np.array([g for g in range(m.ngeom)
                                    if int(m.geom_bodyid[g]) in foot_bodies and m.geom_contype[g] != 0])
        if len(self.foot_geoms) == 0:
            raise ValueError(f"no colliding geoms on the foot bodies {feet}")
        self.randomisation = randomisation or Randomisation()
        # One model per environment only when something is randomised (a shared one is 5 MB
        # instead of 5 MB x n; no consistent speed difference, BENCHMARKS.md).
        self.shared_model = self.randomisation == Randomisation()
        if self.shared_model:
            m0 = copy.deepcopy(base)
            self.models = [m0] * n
        else:
            self.models = [copy.deepcopy(base) for _ in range(n)]
        self.rerandomise(np.arange(n))
        self.nthread = nthread or max(1, os.cpu_count() or 1)
        self.datas = [mujoco.MjData(base) for _ in range(self.nthread)]
        self.scratch = mujoco.MjData(base)
        self.pool = rollout.Rollout(nthread=self.nthread)
        # rollout takes and returns mjSTATE_FULLPHYSICS: the solver's warm start does not carry
        # over between policy steps (it does between mj_step calls).
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(base, self.spec)
        self.decimation = int(self.cfg["sim"]["decimation"])
        self.dt = float(self.cfg["sim"]["dt_secs"]) * self.decimation
        # The twin's fall rule (the same `Sensors` rule `exbody eval` applies to both simulators).
        self.fallen_height = float(self.cfg["sim"]["fallen_height_m"])
        self.fallen_tilt = float(self.cfg["sim"]["fallen_tilt_rad"])
        self.state = np.zeros((n, self.nstate))
        self.ctrl = np.zeros((n, 1, base.nu))
        self.sensordata = np.zeros((n, base.nsensordata))  # the last physics step's
        # State layout: time, qpos, qvel, ... (mjSTATE_FULLPHYSICS bit order), checked once.
        self.qpos0, self.qvel0 = 1, 1 + base.nq
        d = mujoco.MjData(base)
        d.qpos[:] = np.arange(base.nq) * 0.001
        d.qvel[:] = np.arange(base.nv) * 0.002
        s = np.zeros(self.nstate)
        mujoco.mj_getState(base, d, s, self.spec)
        assert np.allclose(s[self.qpos0:self.qpos0 + base.nq], d.qpos), "unexpected mjtState layout"
        assert np.allclose(s[self.qvel0:self.qvel0 + base.nv], d.qvel), "unexpected mjtState layout"
        self.nq, self.nv = base.nq, base.nv

    # ---- domain randomisation ---------------------------------------------------------------

    def rerandomise(self, ids: np.ndarray) -> None:
        r, u = self.randomisation, self.rng.uniform
        if self.shared_model:
            ids = np.arange(1)  # one model; its draws are all 1 (no randomisation)
        for i in ids:
            m = self.models[i]
            m.geom_friction[self.floor, 0] = self.base_friction[0] * u(*r.friction)
            m.body_mass[:] = self.base_mass * u(*r.mass_scale, size=self.base_mass.shape)
            kp = self.kp * u(*r.kp_scale, size=self.kp.shape)
            kd = self.kd * u(*r.kd_scale, size=self.kd.shape)
            m.actuator_gainprm[self.act, 0] = kp
            m.actuator_biasprm[self.act, 1] = -kp
            m.actuator_biasprm[self.act, 2] = -kd
            strength = u(*r.motor_strength)
            m.actuator_forcerange[self.act, 0] = -self.effort * strength
            m.actuator_forcerange[self.act, 1] = self.effort * strength

    # ---- views of the state -------------------------------------------------------------------

    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self.qpos0:self.qpos0 + self.nq]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self.qvel0:self.qvel0 + self.nv]

    @property
    def base_pos(self) -> np.ndarray:
        return self.qpos[:, self.fq:self.fq + 3]

    @property
    def base_quat(self) -> np.ndarray:
        q = self.qpos[:, self.fq + 3:self.fq + 7]
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    @property
    def lin_vel_world(self) -> np.ndarray:
        return self.qvel[:, self.fv:self.fv + 3]

    @property
    def ang_vel_body(self) -> np.ndarray:
        return self.qvel[:, self.fv + 3:self.fv + 6]

    @property
    def q(self) -> np.ndarray:
        return self.qpos[:, self.qadr]

    @property
    def qd(self) -> np.ndarray:
        return self.qvel[:, self.vadr]

    @property
    def foot_forces(self) -> np.ndarray:
        """[n, 2, 3] the floor's net force on the left and right foot (N, world axes) at the last
        physics step of the last `step` (zeros before any); needs `foot_sensors`."""
        if self.foot_sensor_adr is None:
            raise ValueError("G1Batch(foot_sensors=True) measures the foot forces")
        idx = self.foot_sensor_adr[:, None] + 1 + np.arange(3)[None, :]  # after `found`
        return -self.sensordata[:, idx]

    def fallen(self) -> np.ndarray:
        quat = self.base_quat
        # Tilt: angle between the body z axis and the world z axis.
        w, x, y, z = quat.T
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        return (self.base_pos[:, 2] < self.fallen_height) | (np.arccos(np.clip(cos_tilt, -1, 1)) > self.fallen_tilt)

    # ---- reset and step -----------------------------------------------------------------------

    def reset(self, ids: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray, q: np.ndarray,
              lin_vel_world: np.ndarray | None = None, ang_vel_body: np.ndarray | None = None,
              qd: np.ndarray | None = None, ground_feet: bool = True) -> None:
        """Puts environments `ids` in a pose (the base lifted so no foot is below the floor when
        `ground_feet`), velocities as given (zero otherwise), PD targets at `q`."""
        m, d = self.base_model, self.scratch
        for k, i in enumerate(ids):
            mujoco.mj_resetData(m, d)
            d.qpos[self.fq:self.fq + 3] = base_pos[k]
            d.qpos[self.fq + 3:self.fq + 7] = base_quat[k]
            d.qpos[self.qadr] = q[k]
            if ground_feet:
                mujoco.mj_kinematics(m, d)
                bottom = np.min(d.geom_xpos[self.foot_geoms, 2] - m.geom_rbound[self.foot_geoms])
                # rbound bounds the geom: a sphere's bottom exactly, a box's conservatively.
                d.qpos[self.fq + 2] += max(0.0, -bottom) + 0.002
            if lin_vel_world is not None:
                d.qvel[self.fv:self.fv + 3] = lin_vel_world[k]
            if ang_vel_body is not None:
                d.qvel[self.fv + 3:self.fv + 6] = ang_vel_body[k]
            if qd is not None:
                d.qvel[self.vadr] = qd[k]
            mujoco.mj_getState(m, d, self.state[i], self.spec)
            self.ctrl[i, 0, self.act] = q[k]
            if hasattr(self, "prev_targets"):
                self.prev_targets[i] = q[k]
                self.prev2_targets[i] = q[k]

    def push(self, ids: np.ndarray, dv_world: np.ndarray) -> None:
        """A push: a base velocity change (m/s, world frame)."""
        a = self.qvel0 + self.fv
        self.state[ids, a:a + 3] += dv_world

    def step(self, targets: np.ndarray, delay_substeps: np.ndarray | None = None) -> None:
        """One policy step: `decimation` physics steps of PD towards `targets` [n, 23].

        `delay_substeps` [n] (action delay, in physics steps, < 2 policy steps): until it has
        passed, the targets of the previous step(s) act, as on a robot whose command arrives late.
        """
        d = self.decimation
        if not hasattr(self, "prev_targets"):
            self.prev_targets = self.ctrl[:, 0, self.act].copy()
            self.prev2_targets = self.prev_targets.copy()
        ctrl = np.repeat(self.ctrl, d, axis=1)
        if delay_substeps is None or not np.any(delay_substeps):
            ctrl[:, :, self.act] = targets[:, None, :]
        else:
            s = np.arange(d)[None, :]
            delay = np.asarray(delay_substeps)[:, None]
            now = s >= delay                 # issued this step, old enough
            prev = (~now) & (s + d >= delay)  # issued one step ago
            ctrl[:, :, self.act] = np.where(
                now[..., None], targets[:, None, :],
                np.where(prev[..., None], self.prev_targets[:, None, :], self.prev2_targets[:, None, :]))
        self.prev2_targets = self.prev_targets
        self.prev_targets = np.array(targets, dtype=float, copy=True)
        self.ctrl[:, 0, self.act] = targets
        if getattr(self, "_out", None) is None or self._out.shape[0] != self.n:
            self._out = np.zeros((self.n, d, self.nstate))
            self._sens = np.zeros((self.n, d, self.base_model.nsensordata))
        # skip_checks: shapes are right by construction (full [n, d, nu] controls).
        states, _ = self.pool.rollout(self.models, self.datas, self.state, ctrl, nstep=d, skip_checks=True,
                                      state=self._out, sensordata=self._sens)
        self.state = states[:, -1].copy()
        self.sensordata = np.nan_to_num(self._sens[:, -1], nan=0.0, posinf=0.0, neginf=0.0)
        bad = ~np.all(np.isfinite(self.state), axis=1)
        if bad.any():
            # A diverged environment: mark it fallen (the caller resets it).
            self.state[bad, self.qpos0 + self.fq + 2] = -1.0
            self.state[bad] = np.nan_to_num(self.state[bad], nan=0.0, posinf=0.0, neginf=0.0)
            self.state[bad, self.qpos0 + self.fq + 3] = 1.0
