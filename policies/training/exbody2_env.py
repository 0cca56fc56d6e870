"""ExBody2's MDP for the PPO teacher, once: an rsl-rl (rsl-rl-lib 6.1) `VecEnv` over `G1Batch`
(batched MuJoCo G1) and a `MotionSet` (50 Hz reference tables).

Action: 23 values; PD targets = default + 0.25 clip(a, -10, 10) with the joints, gains and
default pose of `policies/exbody2_teacher.toml` (the manifest the exported teacher ships with).

Observations (a TensorDict, batch [N]):
  "policy": the teacher manifest's layout exactly (206: `observations.TeacherObs`, checked
            against the manifest's [[obs]] list at construction): proprio 75 | target 69 at the
            current tick | dof_diff 23 | keybody_diff 36 | base_lin_vel 3. The robot's key
            bodies come from `keybodies.KeyBodyFk` on the state the step ends in (local only:
            the pelvis' heading frame, as the clips' keypoints and the server's `KeypointFk`; no
            global keypoints, so there is no drift to reset).
  "critic": the same 206 plus the environment's physical properties, each minus its nominal 1
            (floor friction scale, total mass scale, mean kp scale, mean kd scale, motor strength).

Rewards (per step: the sum of weight x term x dt, legged_gym's convention; ExBody2's weights;
|x| is the Euclidean norm; velocities in each one's heading frame, the robot's from the world
velocity):
  tracking    dof_pos       exp(-0.7 |q_ref - q|)                            x3
              keypoint      exp(-|p_ref - p|) over the 36 local key-body values x2
              lin_vel       exp(-4 |v_ref - v|)                               x6
              vel_dir       exp(-4 (1 - cos(v_ref, v))) in the ground plane;  x6
                            1 where the reference moves slower than 0.1 m/s (no direction). The
                            paper's table prints exp(-4 cos), largest for opposite directions: the
                            distance form is used.
              roll_pitch    exp(-|(roll, pitch)_ref - (roll, pitch)|)         x1
              yaw           exp(-|wrap(yaw_ref - yaw)|)                       x1
  regularisation
              dof_limits    sum of excursions beyond 0.9 of each joint's range     -10
              dof_acc       sum ((qd - qd_prev) / dt)^2                            -3e-7
              dof_error     sum (q - default)^2                                    -0.1
              action_rate   sum (a - a_prev)^2                                     -0.1
              feet_air_time sum over touchdowns of (T_air - 0.5 s) (legged_gym's) +10
              feet_contact_force  sum max(0, |F_foot| - 350 N)                     -0.003
              stumble       1 when a foot's |F_xy| > 5 |F_z|                        -2
              waist_roll_pitch  sum (q - default)^2 of waist roll and pitch        -0.5
              ankle_action  sum a^2 of the 4 ankle joints                          -0.1
  Foot forces: the floor's net force on each foot at the last physics step (MuJoCo contact
  sensors, `G1Batch(foot_sensors=True)`); contact = F_z > 1 N. Nothing of the paper's list is
  skipped; the interpretations above (norms, the direction form, the 350 N threshold, the waist
  error taken from the default pose) are this project's.

Episodes: reference state initialisation from random clip frames (`episodes.start_episodes`:
dagger.py's rule), domain randomisation redrawn at every start and pushes (`--randomise`,
`--push-*`, `--delay-substeps` as dagger.py), and an end at a fall (`G1Batch.fallen`, the twin's
rule: terminal), at the clip's end or at `episode_secs` (time-outs: `extras["time_outs"]`, which
PPO bootstraps). `extras["log"]` carries each reward term's mean weighted contribution per step
("/reward/<term>") and the raw tracking terms ("/track/<term>"), which the runner prints.
The reward code itself is `rewards.py` (numpy only, unit-tested on hand-made states).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from clips import MotionSet
from episodes import clip_weights, push_some, start_episodes
from g1_mujoco import G1Batch, Randomisation, mujoco_g1
from keybodies import KeyBodyFk
from observations import TEACHER_LAYOUT, Manifest, Reference, RobotState, TeacherObs, check_teacher_layout
from rewards import CONTACT_N, SOFT_LIMIT, TRACKING, WEIGHTS, StepState, reward_terms, total_reward

CRITIC_EXTRA = 5  # physical properties in the critic's observation


@dataclass
class EnvConfig:
    envs: int = 64
    threads: int = 1
    seed: int = 0
    randomise: str = "paper"
    push_mps: float = 0.5
    push_every_secs: float = 8.0
    delay_substeps: tuple[int, int] = (0, 0)
    init_yaw_noise: float = 0.3
    init_joint_noise: float = 0.02
    episode_secs: float = 10.0
    weights: dict = field(default_factory=lambda: dict(WEIGHTS))

    @classmethod
    def of(cls, args) -> "EnvConfig":
        return cls(envs=args.envs, threads=args.threads, seed=args.seed, randomise=args.randomise, push_mps=args.push_mps,
                   push_every_secs=args.push_every_secs, delay_substeps=tuple(args.delay_substeps),
                   init_yaw_noise=args.init_yaw_noise, init_joint_noise=args.init_joint_noise,
                   episode_secs=args.episode_secs)


class Exbody2Env(VecEnv):
    def __init__(self, motion: MotionSet, config: EnvConfig, manifest_path: Path = TEACHER_LAYOUT):
        self.motion, self.config = motion, config
        self.manifest = Manifest.load(manifest_path)
        check_teacher_layout(self.manifest)
        n = config.envs
        rnd = Randomisation.paper() if config.randomise == "paper" else Randomisation()
        self.sim = G1Batch(n, self.manifest.kp, self.manifest.kd, nthread=config.threads, randomisation=rnd,
                           seed=config.seed, foot_sensors=True)
        self.fk = KeyBodyFk(self.sim.base_model, mujoco_g1.holosoma_g1_dir() / "g1_29dof.urdf")
        self.obs_builder = TeacherObs(n, self.manifest)
        self.rng = np.random.default_rng(config.seed + 1)
        self.clip_p = clip_weights(motion)
        ranges = self.sim.base_model.jnt_range[[int(self.sim.base_model.dof_jntid[a]) for a in self.sim.vadr]]
        mid, half = ranges.mean(axis=1), 0.5 * (ranges[:, 1] - ranges[:, 0])
        self.limits = np.stack([mid - SOFT_LIMIT * half, mid + SOFT_LIMIT * half], axis=1)
        self.dt = self.sim.dt
        self.push_p = self.dt / config.push_every_secs if config.push_every_secs > 0 else 0.0

        # VecEnv's attributes
        self.num_envs = n
        self.num_actions = 23
        self.max_episode_length = int(round(config.episode_secs / self.dt))
        self.device = "cpu"
        self.cfg = {k: v for k, v in vars(config).items()} | {"manifest": str(manifest_path)}
        self.ep_len = np.zeros(n, dtype=np.int64)
        self.episode_length_buf = torch.from_numpy(self.ep_len)

        self.clip = np.zeros(n, dtype=int)
        self.tick = np.zeros(n, dtype=int)
        self.delay = np.zeros(n, dtype=int)
        self.action = np.zeros((n, 23))
        self.qd_prev = np.zeros((n, 23))
        self.air_time = np.zeros((n, 2))
        self.last_contact = np.zeros((n, 2), dtype=bool)
        self.physics = np.zeros((n, CRITIC_EXTRA))
        self.stats = self._fresh_stats()
        self._reset(np.arange(n))
        self.obs = self._observe()

    # ---- episodes ---------------------------------------------------------------------------

    def _reset(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        c = self.config
        clip, tick = start_episodes(self.sim, self.motion, ids, self.rng, self.clip_p, c.init_yaw_noise,
                                    c.init_joint_noise, rerandomise=c.randomise == "paper")
        self.clip[ids], self.tick[ids] = clip, tick
        self.ep_len[ids] = 0
        lo, hi = c.delay_substeps
        self.delay[ids] = self.rng.integers(lo, hi + 1, size=len(ids))
        self.action[ids] = 0.0
        self.qd_prev[ids] = self.sim.qd[ids]
        self.air_time[ids] = 0.0
        self.last_contact[ids] = True
        self.obs_builder.reset(ids)
        s = self.sim
        for i in ids:
            m = s.models[i]
            self.physics[i] = [m.geom_friction[s.floor, 0] / s.base_friction[0], m.body_mass.sum() / s.base_mass.sum(),
                               np.mean(m.actuator_gainprm[s.act, 0] / s.kp), np.mean(-m.actuator_biasprm[s.act, 2] / s.kd),
                               m.actuator_forcerange[s.act[0], 1] / s.effort[0]]
        self.physics[ids] -= 1.0

    def _reference(self) -> tuple[Reference, np.ndarray]:
        rows = self.motion.row(self.clip, self.tick)
        return Reference.of(self.motion, rows), rows

    def _observe(self, keypoints: np.ndarray | None = None) -> TensorDict:
        s = RobotState.of(self.sim)
        ref, _ = self._reference()
        if keypoints is None:
            keypoints = self.fk.local(s.base_quat, s.q)
        policy = self.obs_builder.build(s, ref, keypoints)
        critic = np.concatenate([policy, self.physics.astype(np.float32)], axis=1)
        return TensorDict({"policy": torch.from_numpy(policy), "critic": torch.from_numpy(critic)},
                          batch_size=[self.num_envs])

    # ---- VecEnv -------------------------------------------------------------------------------

    def get_observations(self) -> TensorDict:
        return self.obs

    def step(self, actions: torch.Tensor):
        t0 = time.perf_counter()
        m = self.manifest
        a = np.clip(np.nan_to_num(actions.detach().cpu().numpy().astype(np.float64)), -m.action_clip, m.action_clip)
        targets = m.default + m.action_scale * a
        c = self.config
        ts = time.perf_counter()
        self.sim.step(targets, self.delay if c.delay_substeps[1] > 0 else None)
        self.stats["physics_secs"] += time.perf_counter() - ts
        push_some(self.sim, self.rng, self.push_p, c.push_mps)
        self.tick += 1
        self.ep_len += 1

        s = RobotState.of(self.sim)
        ref, _ = self._reference()
        kp = self.fk.local(s.base_quat, s.q)
        forces = self.sim.foot_forces
        contact = forces[..., 2] > CONTACT_N
        filt = contact | self.last_contact
        self.last_contact = contact
        first = (self.air_time > 0) & filt
        self.air_time += self.dt
        state = StepState(q=s.q, qd=s.qd, qd_prev=self.qd_prev, action=a, action_prev=self.action,
                          base_quat=s.base_quat, lin_vel_world=s.lin_vel_world, keypoints=kp, ref=ref,
                          foot_forces=forces, first_contact=first,
                          air_time=self.air_time.copy(), default=m.default, limits=self.limits, dt=self.dt)
        terms = reward_terms(state)
        reward = total_reward(terms, self.dt, c.weights)
        self.air_time *= ~filt
        self.qd_prev = s.qd.copy()
        self.action = a

        fell = self.sim.fallen()
        ended = self.tick >= self.motion.ticks[self.clip]
        timeout = self.ep_len >= self.max_episode_length
        done = fell | ended | timeout
        time_outs = (ended | timeout) & ~fell
        st = self.stats
        st["steps"] += self.num_envs
        st["falls"] += int(fell.sum())
        st["reward"] += float(reward.sum())
        st["episodes"] += int(done.sum())
        st["episode_steps"] += int(self.ep_len[done].sum())
        for k, v in terms.items():
            st["terms"][k] = st["terms"].get(k, 0.0) + float(v.sum())
        log = {f"/reward/{k}": float(np.mean(v)) * c.weights[k] * self.dt for k, v in terms.items()}
        log |= {f"/track/{k}": float(np.mean(terms[k])) for k in TRACKING}
        log["/episode/falls_per_1k_steps"] = 1000.0 * float(fell.mean())

        ids = np.nonzero(done)[0]
        self._reset(ids)
        # The policy's last action: this step's (clipped), zero where an episode starts.
        self.obs_builder.last_action = self.action.copy()
        self.obs_builder.last_action[ids] = 0.0
        self.action[ids] = 0.0
        if len(ids):
            kp[ids] = self.fk.local(self.sim.base_quat[ids], self.sim.q[ids])
        self.obs = self._observe(kp)
        st["env_secs"] += time.perf_counter() - t0
        extras = {"time_outs": torch.from_numpy(time_outs), "log": log}
        return (self.obs, torch.from_numpy(reward.astype(np.float32)), torch.from_numpy(done.astype(np.int64)), extras)

    # ---- progress ---------------------------------------------------------------------------

    @staticmethod
    def _fresh_stats() -> dict:
        return {"steps": 0, "falls": 0, "reward": 0.0, "episodes": 0, "episode_steps": 0, "terms": {},
                "physics_secs": 0.0, "env_secs": 0.0}

    def take_stats(self) -> dict:
        """The totals since the last call (for the progress line), then zeroed."""
        st, self.stats = self.stats, self._fresh_stats()
        n = max(st["steps"], 1)
        return {"env_steps": st["steps"], "falls_per_1k_steps": 1000.0 * st["falls"] / n,
                "reward_per_step": st["reward"] / n,
                "episode_secs": st["episode_steps"] / st["episodes"] * self.dt if st["episodes"] else None,
                "episodes": st["episodes"], "terms": {k: v / n for k, v in st["terms"].items()},
                "physics_secs": st["physics_secs"], "env_secs": st["env_secs"]}
