#!/usr/bin/env python3
"""DAgger: distil a reference-tracking teacher into an ExBody2-layout student, on CPU (MuJoCo C).

The teacher is TWIST2's general tracker (its ONNX, through onnxruntime, with its own observation
built here from its manifest); the student is an MLP on the ExBody2 student observation (819:
10 steps of proprioception and the tracking target, `policies/exbody2_student.toml`), trained
with MSE to the teacher's action on the states the student itself visits (DAgger, Ross et al.
2011; ExBody2 distils its privileged teacher the same way). The student acts through the same PD
gains, default pose and action scale as the teacher's 23 body joints, so the teacher's action is
the student's target action as it is.

Each iteration: every environment runs `--steps` policy steps (the teacher's action executed
with probability beta, decaying from 1 to 0 over `--beta-iters`, the student's otherwise; one
draw per episode), the student observations and teacher actions go into a FIFO buffer, then
`--updates` minibatch steps of Adam. Episodes start at a random frame of a random clip (weighted
by length) in the reference's pose and velocity (reference state initialisation), with domain
randomisation and pushes, and end at a fall (the twin's rule) or the clip's end.

Output folder: `log.jsonl` (one line per iteration), `checkpoint.pt` (every `--ckpt-every`
iterations and at the end; `--resume` continues from it; the buffer is refilled), `curves.png`,
the exported `<name>.onnx` and `<name>.toml` (a manifest the server loads as it is), `config.json`
(every argument) and `clips.txt` (the training and held-out clips).

  python policies/training/dagger.py --clips ~/.cache/exbody/train-clips --out runs/generalist
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from clips import MotionSet  # noqa: E402
from episodes import add_clip_args, add_episode_args, clip_weights, push_some, select_clips, start_episodes  # noqa: E402
from g1_mujoco import G1Batch, Randomisation  # noqa: E402
from observations import STUDENT_LAYOUT, TWIST2_MANIFEST, Manifest, RobotState, StudentObs, Twist2Obs, check_student_layout  # noqa: E402

REPO = HERE.parents[1]
TWIST2_ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"


class Teacher:
    def __init__(self, onnx_path: Path, manifest: Manifest, threads: int):
        import onnxruntime as ort

        if not onnx_path.is_file():
            raise SystemExit(f"teacher ONNX {onnx_path} not found (./dev setup links or downloads TWIST2)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        self.input = self.sess.get_inputs()[0].name
        self.manifest = manifest

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        out = self.sess.run(None, {self.input: obs})[0]
        return np.nan_to_num(out, nan=0.0)


def make_student(obs_dim: int, act_dim: int, hidden: list[int]):
    import torch
    from torch import nn

    class Student(nn.Module):
        """Normalise (frozen statistics, part of the exported graph) then an ELU MLP."""

        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.zeros(obs_dim))
            self.register_buffer("std", torch.ones(obs_dim))
            layers, d = [], obs_dim
            for h in hidden:
                layers += [nn.Linear(d, h), nn.ELU()]
                d = h
            layers.append(nn.Linear(d, act_dim))
            self.mlp = nn.Sequential(*layers)

        def forward(self, obs):
            return self.mlp((obs - self.mean) / self.std)

    return Student()


class Buffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.act = np.zeros((capacity, act_dim), dtype=np.float32)
        self.capacity, self.size, self.head = capacity, 0, 0

    def add(self, obs: np.ndarray, act: np.ndarray) -> None:
        n = len(obs)
        idx = (self.head + np.arange(n)) % self.capacity
        self.obs[idx], self.act[idx] = obs, act
        self.head = (self.head + n) % self.capacity
        self.size = min(self.capacity, self.size + n)


class Rollouts:
    """The environments: simulator, motion set, both observations, episode bookkeeping."""

    def __init__(self, args, motion: MotionSet, teacher_m: Manifest, student_m: Manifest, seed: int):
        self.args, self.motion = args, motion
        self.rng = np.random.default_rng(seed)
        n = args.envs
        body = teacher_m.index_of(student_m.names)
        rnd = Randomisation.paper() if args.randomise == "paper" else Randomisation()
        self.sim = G1Batch(n, teacher_m.kp[body], teacher_m.kd[body], nthread=args.threads, randomisation=rnd, seed=seed)
        self.tobs = Twist2Obs(n, teacher_m)
        self.sobs = StudentObs(n, student_m)
        self.clip = np.zeros(n, dtype=int)
        self.tick = np.zeros(n, dtype=int)
        self.use_teacher = np.ones(n, dtype=bool)
        self.ep_len = np.zeros(n, dtype=int)
        self.delay = np.zeros(n, dtype=int)
        self.clip_p = clip_weights(motion)
        self.reset(np.arange(n), beta=1.0)

    def reset(self, ids: np.ndarray, beta: float) -> None:
        if len(ids) == 0:
            return
        k = len(ids)
        clip, tick = start_episodes(self.sim, self.motion, ids, self.rng, self.clip_p, self.args.init_yaw_noise,
                                    self.args.init_joint_noise, rerandomise=self.args.randomise == "paper")
        self.clip[ids], self.tick[ids] = clip, tick
        self.use_teacher[ids] = self.rng.random(k) < beta
        self.ep_len[ids] = 0
        lo, hi = self.args.delay_substeps
        self.delay[ids] = self.rng.integers(lo, hi + 1, size=k)
        self.tobs.reset(ids)
        self.sobs.reset(ids)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_clip_args(p)  # --clips, --holdout-every, --holdout-list, --exclude, --labels
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, logs, exported policy)")
    p.add_argument("--name", default="exbody2_generalist", help="policy name (ONNX and manifest file names)")
    p.add_argument("--teacher-onnx", type=Path, default=TWIST2_ONNX)
    p.add_argument("--init", type=Path, help="start from this checkpoint's student (weights and normaliser): "
                   "fine-tuning, e.g. a specialist from the generalist")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--steps", type=int, default=25, help="policy steps per environment per iteration")
    p.add_argument("--updates", type=int, default=40, help="minibatch updates per iteration")
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--hidden", default="512,512,256", help="student MLP widths (the paper: 1024,1024,512)")
    p.add_argument("--buffer", type=int, default=300_000, help="samples kept (FIFO)")
    p.add_argument("--beta-iters", type=int, default=30, help="iterations over which beta goes 1 -> 0")
    p.add_argument("--warmup-iters", type=int, default=3, help="collect only; then freeze the normaliser")
    add_episode_args(p)  # --randomise, --push-mps, --push-every-secs, --delay-substeps, --init-*-noise
    p.add_argument("--ckpt-every", type=int, default=10)
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    hidden = [int(h) for h in args.hidden.split(",") if h]
    args.out.mkdir(parents=True, exist_ok=True)

    train, held = select_clips(args, args.out)  # also writes clips.txt
    motion = MotionSet.load(train)
    teacher_m = Manifest.load(TWIST2_MANIFEST)
    layout = Manifest.load(STUDENT_LAYOUT)
    check_student_layout(layout)
    student_m = student_manifest_values(teacher_m, layout)
    teacher = Teacher(args.teacher_onnx, teacher_m, args.threads)
    env = Rollouts(args, motion, teacher_m, student_m, args.seed)
    body = teacher_m.index_of(student_m.names)

    student = make_student(StudentObs.SIZE, 23, hidden)
    opt = torch.optim.Adam(student.parameters(), lr=args.lr)
    buf = Buffer(args.buffer, StudentObs.SIZE, 23)
    start_it, total_steps, log = 0, 0, []
    ckpt = args.out / "checkpoint.pt"
    if args.init and not (args.resume and ckpt.is_file()):
        c = torch.load(args.init, weights_only=False)
        student.load_state_dict(c["student"])
        print(f"[dagger] initialised from {args.init} (iteration {c['iter']}, {c['steps']} steps)", flush=True)
    if args.resume and ckpt.is_file():
        c = torch.load(ckpt, weights_only=False)
        student.load_state_dict(c["student"])
        opt.load_state_dict(c["opt"])
        start_it, total_steps, log = c["iter"], c["steps"], c["log"]
        print(f"[dagger] resumed from {ckpt} at iteration {start_it} ({total_steps} steps); the buffer refills", flush=True)
        # The log as of the checkpoint: iterations after it (lost with the interruption) go.
        (args.out / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    elif args.resume:
        print(f"[dagger] --resume: no {ckpt}, starting afresh", flush=True)
    (args.out / "config.json").write_text(json.dumps({k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, indent=1))
    print(f"[dagger] {len(train)} training clips ({int(motion.ticks.sum())} ticks, {motion.ticks.sum() / 50 / 60:.1f} min), "
          f"{len(held)} held out; {args.envs} environments on {args.threads} threads; student {StudentObs.SIZE} -> {hidden} -> 23", flush=True)

    push_p = (env.sim.dt / args.push_every_secs) if args.push_every_secs > 0 else 0.0
    # A fine-tune keeps its initial student's normaliser (the features it was trained on).
    frozen = start_it > args.warmup_iters or args.init is not None
    for it in range(start_it, args.iters):
        beta = max(0.0, 1.0 - it / args.beta_iters) if args.beta_iters > 0 else 0.0
        t0 = time.time()
        falls = ends = 0
        ep_lens = []
        dev_sum = 0.0
        obs_rows, act_rows = [], []
        sim_secs = 0.0
        for _ in range(args.steps):
            s = RobotState.of(env.sim)
            lead = motion.row(env.clip, env.tick + 1)
            now = motion.row(env.clip, env.tick)
            t_obs = env.tobs.build(s, motion, lead)
            s_obs = env.sobs.build(s, motion, now)
            raw_t = np.clip(teacher(t_obs), -teacher_m.action_clip, teacher_m.action_clip)
            label = raw_t[:, body]
            with torch.no_grad():
                a_s = student(torch.from_numpy(s_obs)).numpy().astype(np.float64)
            a_s = np.clip(a_s, -student_m.action_clip, student_m.action_clip)
            executed = np.where(env.use_teacher[:, None], label, a_s)
            dev_sum += float(np.mean(np.abs(a_s - label)))
            obs_rows.append(s_obs)
            act_rows.append(label.astype(np.float32))
            env.tobs.last_action = raw_t.copy()
            env.tobs.last_action[:, body] = executed
            env.sobs.last_action = executed.copy()
            targets = student_m.default + student_m.action_scale * executed
            ts = time.time()
            env.sim.step(targets, env.delay if args.delay_substeps[1] > 0 else None)
            sim_secs += time.time() - ts
            push_some(env.sim, env.rng, push_p, args.push_mps)
            env.tick += 1
            env.ep_len += 1
            fell = env.sim.fallen()
            ended = env.tick >= motion.ticks[env.clip]
            done = np.nonzero(fell | ended)[0]
            falls += int(fell.sum())
            ends += int((ended & ~fell).sum())
            ep_lens += list(env.ep_len[done])
            env.reset(done, beta)
        n_new = args.steps * args.envs
        buf.add(np.concatenate(obs_rows), np.concatenate(act_rows))
        total_steps += n_new
        collect_secs = time.time() - t0

        t1 = time.time()
        losses = []
        if it >= args.warmup_iters or args.init is not None:
            if not frozen:
                x = buf.obs[: buf.size]
                student.mean.copy_(torch.from_numpy(x.mean(0)))
                student.std.copy_(torch.from_numpy(np.maximum(x.std(0), 1e-2)))
                frozen = True
            gen = np.random.default_rng(args.seed * 100_003 + it)
            for _ in range(args.updates):
                idx = gen.integers(0, buf.size, size=min(args.batch, buf.size))
                xb = torch.from_numpy(buf.obs[idx])
                yb = torch.from_numpy(buf.act[idx])
                loss = torch.mean((student(xb) - yb) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
        train_secs = time.time() - t1
        row = {
            "iter": it + 1, "steps": total_steps, "beta": round(beta, 3),
            "loss": float(np.mean(losses)) if losses else None,
            "action_gap": dev_sum / args.steps,
            "falls_per_1k_steps": 1000.0 * falls / n_new,
            "episode_secs": float(np.mean(ep_lens)) * env.sim.dt if ep_lens else None,
            "steps_per_sec_collect": n_new / collect_secs, "steps_per_sec_physics": n_new / max(sim_secs, 1e-9),
            "collect_secs": collect_secs, "train_secs": train_secs, "time": time.time(),
        }
        log.append(row)
        with open(args.out / "log.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"[dagger] it {it + 1}/{args.iters} steps {total_steps} beta {beta:.2f} "
              f"loss {row['loss'] if row['loss'] is None else round(row['loss'], 4)} gap {row['action_gap']:.3f} "
              f"falls/1k {row['falls_per_1k_steps']:.1f} ep {row['episode_secs'] or 0:.1f}s "
              f"| {row['steps_per_sec_collect']:.0f} steps/s collect ({row['steps_per_sec_physics']:.0f} physics), "
              f"train {train_secs:.1f}s", flush=True)
        last = it + 1 == args.iters
        if frozen and ((it + 1) % args.ckpt_every == 0 or last):
            save_checkpoint(ckpt, student, opt, it + 1, total_steps, log)
            export(student, student_m, layout, args.out, args.name, hidden, train, held, teacher_m, role_of(args))
            plot_curves(log, args.out / "curves.png")
    return 0


def student_manifest_values(teacher_m: Manifest, layout: Manifest) -> Manifest:
    """The student's joint values: ExBody2's 23 joints with the teacher's gains, default pose and
    action scale (so the teacher's action is the student's label as it is)."""
    body = teacher_m.index_of(layout.names)
    return Manifest(path=layout.path, raw=layout.raw, names=list(layout.names), default=teacher_m.default[body],
                    kp=teacher_m.kp[body], kd=teacher_m.kd[body], action_scale=teacher_m.action_scale,
                    action_clip=teacher_m.action_clip)


def save_checkpoint(path: Path, student, opt, it: int, steps: int, log: list) -> None:
    import torch

    tmp = path.with_suffix(".tmp")
    torch.save({"student": student.state_dict(), "opt": opt.state_dict(), "iter": it, "steps": steps, "log": log}, tmp)
    os.replace(tmp, path)


def role_of(args) -> tuple[str, str]:
    """(what the exported student is, its one-line description) for the manifest."""
    if args.labels:
        start = f"fine-tuned from {args.init}" if args.init else "trained from scratch"
        return (f"ExBody2-layout specialist for {args.labels}, {start}",
                f"specialist tracker for {args.labels} motions in the ExBody2 student layout, distilled from TWIST2")
    return ("ExBody2-layout generalist student", "general whole-body tracker in the ExBody2 student layout, distilled from TWIST2")


def export(student, m: Manifest, layout: Manifest, out: Path, name: str, hidden: list[int], train, held, teacher_m,
           role: tuple[str, str] = ("ExBody2-layout generalist student", "general whole-body tracker in the ExBody2 student layout, distilled from TWIST2")) -> Path:
    """`<name>.onnx` (obs [batch, 819] -> actions [batch, 23]) and `<name>.toml`, the manifest:
    the ExBody2 student layout (its [[obs]] list as in policies/exbody2_student.toml) with the
    student's joint values."""
    import warnings

    import torch

    onnx_path = out / f"{name}.onnx"
    student.eval()
    dummy = torch.zeros(1, StudentObs.SIZE)
    with warnings.catch_warnings():
        # The TorchScript exporter: a plain MLP needs nothing of the torch.export one (onnxscript).
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(student, (dummy,), str(onnx_path), input_names=["obs"], output_names=["actions"],
                          dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}}, opset_version=17, dynamo=False)
    student.train()
    text = layout.path.read_text()
    obs_block = text[text.index("# --- proprioception"):]
    joints = "\n".join(
        f'  {{ name = "{n}", kp = {kp:.1f}, kd = {kd:.1f}, default_rad = {d:.4f} }},'
        for n, kp, kd, d in zip(m.names, m.kp, m.kd, m.default))
    manifest = f'''# {role[0]}, trained here (policies/training/dagger.py): DAgger from
# TWIST2's general tracker (MIT, copyright Yanjie Ze; Ze et al. 2025) in MuJoCo on {len(train)} retargeted
# clips ({len(held)} held out). Observation: the ExBody2 student layout (policies/exbody2_student.toml,
# 819 values); MLP {StudentObs.SIZE} -> {" -> ".join(map(str, hidden))} -> 23 with its normaliser in the graph.
# Gains, default pose and action scale: TWIST2's for the 23 body joints (wrists welded).
# Made by: {" ".join(sys.argv)}
name = "{name}"
kind = "exbody2_student"
source = "exbody policies/training/dagger.py (teacher: {teacher_m.path.name})"
license = "Apache-2.0"
description = "{role[1]}"
control_rate_hz = 50.0
history_order = "step_major"
history_init = "repeat_first"

joints = [
{joints}
]

[model]
path = "{onnx_path.relative_to(REPO) if onnx_path.resolve().is_relative_to(REPO) else onnx_path}"
input = "obs"
input_size = {StudentObs.SIZE}
output = "actions"
output_size = 23

[action]
scale = {m.action_scale}
clip = {m.action_clip}

[reference]
source = "motion_frame"
neutral_height_m = 0.79

{obs_block}'''
    (out / f"{name}.toml").write_text(manifest)
    return onnx_path


def plot_curves(log: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["steps"] for r in log]) / 1e6
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    loss = [(s, r["loss"]) for s, r in zip(steps, log) if r["loss"] is not None]
    if loss:
        ax[0].semilogy(*zip(*loss))
    ax[0].set(title="MSE to the teacher's action", xlabel="env steps (M)")
    ax[1].plot(steps, [r["falls_per_1k_steps"] for r in log], label="falls / 1k steps")
    ax[1].plot(steps, [r["beta"] * 10 for r in log], "--", label="beta x 10")
    ax[1].set(title="falls (student acting as beta -> 0)", xlabel="env steps (M)")
    ax[1].legend()
    ax[2].plot(steps, [r["episode_secs"] or 0 for r in log])
    ax[2].set(title="mean episode length (s)", xlabel="env steps (M)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
