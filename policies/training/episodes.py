"""Episode pieces the training stages share: which clips a run trains on, where an episode starts
(reference state initialisation), pushes.

The rules are the ones dagger.py (the student stage, written first) had: clips by name with every n-th held
out, a curation exclude list, a label filter, or another run's held-out list; an episode starts at
a random frame of a random clip (weighted by its length) in the reference's pose and velocities,
its yaw turned by a little noise and its joints perturbed, the feet put on the floor; pushes are
random base velocity changes at a mean interval. dagger.py and ppo_teacher.py / exbody2_env.py
take their clip and episode arguments and these rules from here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import rotations as rot
from clips import MotionSet, find_clips, read_exmotion


def add_clip_args(p: argparse.ArgumentParser, holdout_every: int = 5) -> None:
    p.add_argument("--clips", nargs="+", default=[str(Path.home() / ".cache" / "exbody" / "train-clips")],
                   help=".exmotion files or folders (exbody motion retarget ... --out <folder>)")
    p.add_argument("--holdout-every", type=int, default=holdout_every, help="hold out every n-th clip by name (0: none)")
    p.add_argument("--holdout-list", type=Path, help="hold out the clips another run held out (its clips.txt) "
                   "instead of every n-th: specialists and the generalist then share one held-out set")
    p.add_argument("--exclude", type=Path, help="file of clip names to leave out (curation), one per line")
    p.add_argument("--labels", help="train only on clips with these labels (comma separated: a specialist's group)")


def split_clips(paths: list[Path], holdout_every: int, exclude: set[str]) -> tuple[list[Path], list[Path]]:
    """Every `holdout_every`-th clip (sorted by name) is held out of training; excluded names
    (curation) are dropped from both."""
    kept = sorted((p for p in paths if p.stem not in exclude), key=lambda p: p.stem)
    if holdout_every <= 0:
        return kept, []
    held = [p for i, p in enumerate(kept) if i % holdout_every == holdout_every - 1]
    return [p for p in kept if p not in held], held


def select_clips(args, out: Path) -> tuple[list[Path], list[Path]]:
    """(training clips, held-out clips) from the `add_clip_args` arguments; writes `out/clips.txt`
    (the training clips, then `held\\t<name>\\t<path>` lines, the format `--holdout-list` reads)."""
    exclude = set()
    if args.exclude:
        exclude = {ln.split("#")[0].strip() for ln in args.exclude.read_text().splitlines()} - {""}
    paths = find_clips(args.clips)
    if args.labels:
        want = {x.strip() for x in args.labels.split(",") if x.strip()}
        paths = [p for p in paths if read_exmotion(p).label in want]
        if not paths:
            raise SystemExit(f"no clips labelled {sorted(want)}")
    if args.holdout_list:
        names = {ln.split("\t")[1] for ln in args.holdout_list.read_text().splitlines() if ln.startswith("held\t")}
        kept = sorted((p for p in paths if p.stem not in exclude), key=lambda p: p.stem)
        train, held = [p for p in kept if p.stem not in names], [p for p in kept if p.stem in names]
    else:
        train, held = split_clips(paths, args.holdout_every, exclude)
    if not train:
        raise SystemExit("no training clips left after the hold-out and exclusions")
    (out / "clips.txt").write_text(
        "# training clips\n" + "".join(f"{p.stem}\t{p}\n" for p in train)
        + "# held out (not trained on)\n" + "".join(f"held\t{p.stem}\t{p}\n" for p in held))
    return train, held


def add_episode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--randomise", choices=["none", "paper"], default="paper")
    p.add_argument("--push-mps", type=float, default=0.5, help="push size (base velocity change, m/s)")
    p.add_argument("--push-every-secs", type=float, default=8.0, help="mean time between pushes")
    p.add_argument("--delay-substeps", type=int, nargs=2, default=[0, 0], metavar=("LO", "HI"),
                   help="action delay range in physics steps (2 ms each; the paper: 18-30 ms = 9 15)")
    p.add_argument("--init-yaw-noise", type=float, default=0.3)
    p.add_argument("--init-joint-noise", type=float, default=0.02)


def clip_weights(motion: MotionSet) -> np.ndarray:
    """Start probabilities: by clip length."""
    w = motion.ticks.astype(float)
    return w / w.sum()


def start_episodes(sim, motion: MotionSet, ids: np.ndarray, rng: np.random.Generator, clip_p: np.ndarray,
                   yaw_noise: float, joint_noise: float, rerandomise: bool) -> tuple[np.ndarray, np.ndarray]:
    """Reference state initialisation of environments `ids`: a random clip (by `clip_p`) at a
    random tick, the base in the reference's pose (yaw turned by U(-yaw_noise, yaw_noise)) and
    velocities, joints at the reference + N(0, joint_noise), joint velocities from the next row;
    domain randomisation drawn anew when `rerandomise`. Returns (clip, tick) of each."""
    m, k = motion, len(ids)
    clip = rng.choice(len(clip_p), size=k, p=clip_p)
    tick = (rng.random(k) * np.maximum(m.ticks[clip] - 1, 1)).astype(int)
    rows = m.row(clip, tick)
    noise = rng.uniform(-yaw_noise, yaw_noise, size=k)
    quat = rot.mul(rot.from_yaw(noise), m.root_quat[rows])
    yaw = m.rpy[rows, 2] + noise
    lin_w = rot.rotate_z(yaw, m.lin_vel_h[rows])
    ang_b = rot.rotate_inv(quat, rot.rotate_z(yaw, m.ang_vel_h[rows]))
    q = m.joints[rows] + rng.normal(0.0, joint_noise, size=(k, m.joints.shape[1]))
    qd = (m.joints[m.row(clip, tick + 1)] - m.joints[rows]) * (1.0 / sim.dt)
    sim.reset(ids, m.root_pos[rows], quat, q, lin_vel_world=lin_w, ang_vel_body=ang_b, qd=qd)
    if rerandomise:
        sim.rerandomise(ids)
    return clip, tick


def push_some(sim, rng: np.random.Generator, p: float, mps: float) -> np.ndarray:
    """Each environment pushed with probability `p` this step (horizontal base velocity change,
    each axis U(-mps, mps)); returns the pushed ids."""
    if p <= 0:
        return np.zeros(0, dtype=int)
    hit = np.nonzero(rng.random(sim.n) < p)[0]
    if len(hit):
        dv = np.zeros((len(hit), 3))
        dv[:, :2] = rng.uniform(-mps, mps, size=(len(hit), 2))
        sim.push(hit, dv)
    return hit
