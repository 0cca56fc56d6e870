#!/usr/bin/env python3
"""The ExBody2 teacher: PPO with privileged observations, on CPU (MuJoCo C), with rsl-rl-lib 6.1.

The environment is `exbody2_env.Exbody2Env` (ExBody2's MDP: the teacher layout of
`policies/exbody2_teacher.toml` as the actor's observation, the same plus physical properties
for the critic, the paper's reward terms and weights, reference state initialisation, domain
randomisation and pushes as dagger.py, falls terminal and clip ends / `--episode-secs` as
time-outs). The learner is rsl_rl's `OnPolicyRunner` with its `PPO` and two `MLPModel`s (actor:
Gaussian output, empirical observation normaliser; critic: normaliser), at the paper's
hyper-parameters where they fit: lr 1e-4 (fixed schedule; `--schedule adaptive` for rsl_rl's
KL-adaptive one), gamma 0.99, lambda 0.95, clip 0.2, entropy 0.005, max grad norm 1, 5 epochs,
4 mini-batches, value loss coefficient 1, actor and critic MLP [512, 256, 128] (ELU). The paper's
batch is 4096 environments on a GPU; here `--envs` (default 64) on the CPU's cores.

Output folder: `log.jsonl` (one line per iteration: reward per step, episode length, falls,
every reward term's mean, losses, throughput), `rsl_rl.jsonl` (the runner's own scalars),
`model_<it>.pt` (rsl_rl's checkpoints: every `--ckpt-every` iterations and at the end;
`--resume` continues from the newest), `curves.png`, the exported `<name>.onnx` (obs
[batch, 206] -> actions [batch, 23], the actor's mean with its normaliser in the graph) and
`<name>.toml` (policies/exbody2_teacher.toml with its [model] path on the export: the server loads
it as it is), `config.json` and `clips.txt`.

  python policies/training/ppo_teacher.py --clips ~/.cache/exbody/train-clips --out runs/teacher
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from clips import MotionSet  # noqa: E402
from episodes import add_clip_args, add_episode_args, select_clips  # noqa: E402
from observations import TEACHER_LAYOUT, TeacherObs  # noqa: E402

REPO = HERE.parents[1]
TRACK_SHORT = {"dof_pos": "dof", "keypoint": "kp", "lin_vel": "vel", "vel_dir": "dir", "roll_pitch": "rp", "yaw": "yaw"}


def train_config(args, hidden: list[int]) -> dict:
    """The OnPolicyRunner configuration (rsl-rl-lib 6.1 keys)."""
    from rsl_rl.utils.log_writer import LogWriter

    class JsonlWriter(LogWriter):
        """rsl_rl's scalars, one JSON line per iteration, in `<out>/rsl_rl.jsonl`."""

        def __init__(self, log_dir: str):
            self.path, self.it, self.row = Path(log_dir) / "rsl_rl.jsonl", None, {}

        def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None:
            if self.it is not None and global_step != self.it:
                self.flush()
            self.it = global_step
            self.row[tag] = float(scalar_value)

        def flush(self) -> None:
            if self.it is not None and self.row:
                with open(self.path, "a") as f:
                    f.write(json.dumps({"iter": self.it + 1} | self.row) + "\n")
            self.row = {}

        def stop(self) -> None:
            self.flush()

    return {
        "num_steps_per_env": args.steps,
        "save_interval": args.ckpt_every,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {"class_name": "PPO", "learning_rate": args.lr, "gamma": args.gamma, "lam": args.lam,
                      "clip_param": args.clip, "entropy_coef": args.entropy, "max_grad_norm": args.max_grad_norm,
                      "num_learning_epochs": args.epochs, "num_mini_batches": args.minibatches,
                      "value_loss_coef": args.value_coef, "use_clipped_value_loss": True, "schedule": args.schedule,
                      "desired_kl": 0.01},
        "actor": {"class_name": "MLPModel", "hidden_dims": hidden, "activation": "elu", "obs_normalization": True,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": args.init_std,
                                       "std_type": "scalar"}},
        "critic": {"class_name": "MLPModel", "hidden_dims": hidden, "activation": "elu", "obs_normalization": True},
        "logger": {"class_name": JsonlWriter},
        "check_for_nan": True,
        "run_name": args.name,
    }


def latest_checkpoint(out: Path) -> Path | None:
    found = [(int(m.group(1)), p) for p in out.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))]
    return max(found)[1] if found else None


def truncate_jsonl(path: Path, last_iter: int) -> None:
    """Keeps the lines of iterations up to `last_iter` (1-based): those after the checkpoint are
    lost with the interruption and come again."""
    if path.is_file():
        rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
        path.write_text("".join(json.dumps(r) + "\n" for r in rows if r["iter"] <= last_iter))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_clip_args(p)
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, logs, exported policy)")
    p.add_argument("--name", default="exbody2_teacher", help="policy name (ONNX and manifest file names)")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--iters", type=int, default=1000, help="PPO iterations in all (a resumed run stops there too)")
    p.add_argument("--steps", type=int, default=24, help="policy steps per environment per iteration")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--schedule", choices=["fixed", "adaptive"], default="fixed")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lam", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--entropy", type=float, default=0.005)
    p.add_argument("--max-grad-norm", type=float, default=1.0)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--value-coef", type=float, default=1.0)
    p.add_argument("--hidden", default="512,256,128", help="actor and critic MLP widths")
    p.add_argument("--init-std", type=float, default=1.0, help="initial action noise (std of the Gaussian)")
    p.add_argument("--episode-secs", type=float, default=10.0, help="longest episode (a time-out, like the clip's end)")
    add_episode_args(p)
    p.add_argument("--ckpt-every", type=int, default=50)
    p.add_argument("--resume", action="store_true", help="continue from the newest <out>/model_<it>.pt")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import torch
    from rsl_rl.runners import OnPolicyRunner

    from exbody2_env import TRACKING, EnvConfig, Exbody2Env

    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    hidden = [int(h) for h in args.hidden.split(",") if h]
    args.out.mkdir(parents=True, exist_ok=True)
    train, held = select_clips(args, args.out)
    motion = MotionSet.load(train)
    env = Exbody2Env(motion, EnvConfig.of(args))
    runner = OnPolicyRunner(env, train_config(args, hidden), log_dir=str(args.out), device="cpu")
    runner.add_git_repo_to_log(str(REPO))  # <out>/git/: the commit and diff the run was made from

    ckpt = latest_checkpoint(args.out) if args.resume else None
    if ckpt is not None:
        runner.load(str(ckpt))
        done = runner.current_learning_iteration + 1
        print(f"[ppo] resumed from {ckpt} at iteration {done}", flush=True)
        truncate_jsonl(args.out / "log.jsonl", done)
        truncate_jsonl(args.out / "rsl_rl.jsonl", done)
    else:
        if args.resume:
            print(f"[ppo] --resume: no checkpoint in {args.out}, starting afresh", flush=True)
        done = 0
        for f in ("log.jsonl", "rsl_rl.jsonl"):
            (args.out / f).unlink(missing_ok=True)
    (args.out / "config.json").write_text(json.dumps({k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, indent=1))
    print(f"[ppo] {len(train)} training clips ({int(motion.ticks.sum())} ticks, {motion.ticks.sum() / 50 / 60:.1f} min), "
          f"{len(held)} held out; {args.envs} environments on {args.threads} threads; actor {TeacherObs.SIZE} -> {hidden} -> 23, "
          f"critic {TeacherObs.SIZE + 5} -> {hidden} -> 1; {args.steps * args.envs} samples per iteration", flush=True)

    log = [json.loads(ln) for ln in (args.out / "log.jsonl").read_text().splitlines()] if (args.out / "log.jsonl").is_file() else []
    clock = {"t": time.time()}

    def on_iteration(runner, it: int, loss: dict, stats: dict) -> None:
        now = time.time()
        secs, clock["t"] = now - clock["t"], now
        s = env.take_stats()
        row = {"iter": it + 1, "steps": (it + 1) * args.steps * args.envs, "reward_per_step": s["reward_per_step"],
               "episode_secs": s["episode_secs"], "falls_per_1k_steps": s["falls_per_1k_steps"], "terms": s["terms"],
               "loss": loss, "learning_rate": stats.get("Optimizer/learning_rate"),
               "action_std": stats.get("Model/mean_policy_std"), "steps_per_sec": s["env_steps"] / max(secs, 1e-9),
               "steps_per_sec_physics": s["env_steps"] / max(s["physics_secs"], 1e-9), "iter_secs": secs, "time": now}
        log.append(row)
        with open(args.out / "log.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        track = " ".join(f"{TRACK_SHORT[k]} {s['terms'].get(k, 0.0):.2f}" for k in TRACKING)
        print(f"[ppo] it {it + 1}/{args.iters} steps {row['steps']} reward/step {row['reward_per_step']:.4f} "
              f"ep {row['episode_secs'] or 0:.2f}s falls/1k {row['falls_per_1k_steps']:.1f} | {track} | "
              f"value {loss['value']:.4f} surrogate {loss['surrogate']:.4f} std {row['action_std']:.3f} "
              f"| {row['steps_per_sec']:.0f} steps/s ({row['steps_per_sec_physics']:.0f} physics), {secs:.1f}s", flush=True)
        if it % args.ckpt_every == 0 or it + 1 == args.iters:
            export(runner, args.out, args.name, hidden, train, held)
            plot_curves(log, args.out / "curves.png")

    runner.iteration_callbacks.append(on_iteration)
    if args.iters > done:
        runner.learn(num_learning_iterations=args.iters - done)
    else:
        print(f"[ppo] {done} iterations done already (--iters {args.iters}): exporting only", flush=True)
        export(runner, args.out, args.name, hidden, train, held)
    return 0


def export(runner, out: Path, name: str, hidden: list[int], train, held) -> Path:
    """`<name>.onnx` (obs [batch, 206] -> actions [batch, 23]: the actor's mean, its normaliser in
    the graph; checked against the torch actor with onnxruntime) and `<name>.toml`: the teacher
    layout manifest, pointing at it."""
    import warnings

    import onnxruntime as ort
    import torch

    onnx_path = out / f"{name}.onnx"
    actor = runner.alg.get_policy()
    model = actor.as_onnx()  # rsl_rl's export wrapper: normaliser, MLP, the distribution's mean
    model.eval()
    dummy = torch.zeros(1, TeacherObs.SIZE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (dummy,), str(onnx_path), input_names=["obs"], output_names=["actions"],
                          dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}}, opset_version=17, dynamo=False)
    x = runner.env.get_observations()["policy"][:8].numpy()
    with torch.no_grad():
        want = model(torch.from_numpy(x)).numpy()
    got = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).run(None, {"obs": x})[0]
    if got.shape != (len(x), 23) or not np.allclose(got, want, atol=1e-4):
        raise SystemExit(f"{onnx_path}: onnxruntime differs from the torch actor by {np.abs(got - want).max()}")

    text = TEACHER_LAYOUT.read_text()
    body = text[text.index("\nname = ") + 1:]
    model_path = onnx_path.relative_to(REPO) if onnx_path.resolve().is_relative_to(REPO) else onnx_path.resolve()
    subs = [(r'^name = ".*"$', f'name = "{name}"'),
            (r'^source = ".*"$', 'source = "exbody policies/training/ppo_teacher.py (PPO with privileged observations, '
                                 'the ExBody2 teacher layout)"'),
            (r'^path = ".*"$', f'path = "{model_path}"')]
    for pat, rep in subs:
        body, k = re.subn(pat, rep, body, count=1, flags=re.M)
        if k != 1:
            raise SystemExit(f"{TEACHER_LAYOUT}: no line matching {pat}")
    header = (f"# ExBody2 teacher (privileged observations), trained here (policies/training/ppo_teacher.py): PPO\n"
              f"# (rsl-rl-lib) in MuJoCo on {len(train)} retargeted clips ({len(held)} held out), iteration "
              f"{runner.current_learning_iteration + 1}.\n"
              f"# Observation: the ExBody2 teacher layout of policies/exbody2_teacher.toml (206 values: proprio 75 |\n"
              f"# target 69 | dof_diff 23 | keybody_diff 36 | base_lin_vel 3); MLP 206 -> {' -> '.join(map(str, hidden))} -> 23\n"
              f"# with its normaliser in the graph. Gains, default pose, action scale: the ExBody2 config's (below).\n"
              f"# keybody_diff needs the robot's key bodies: the server wires them (exbody serve).\n"
              f"# Made by: {' '.join(sys.argv)}\n")
    (out / f"{name}.toml").write_text(header + body)
    return onnx_path


def plot_curves(log: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from exbody2_env import TRACKING

    steps = np.array([r["steps"] for r in log]) / 1e6
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(steps, [r["reward_per_step"] for r in log])
    ax[0].set(title="reward per step", xlabel="env steps (M)")
    for k in TRACKING:
        ax[1].plot(steps, [r["terms"].get(k, 0.0) for r in log], label=k)
    ax[1].set(title="tracking terms (1 = on the reference)", xlabel="env steps (M)", ylim=(0, 1))
    ax[1].legend(fontsize=7)
    ax[2].plot(steps, [r["episode_secs"] or 0 for r in log], label="episode (s)")
    ax[2].plot(steps, [r["falls_per_1k_steps"] for r in log], label="falls / 1k steps")
    ax[2].set(title="episodes", xlabel="env steps (M)")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
