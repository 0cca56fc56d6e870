#!/usr/bin/env python3
"""CVAE motion synthesis: a conditional VAE over short windows of retargeted G1 motion, whose
decoder continues a motion from its last frames, for a label, indefinitely (the source
`motion_sources/cvae_source.py`).

Frames: the feature contract "exbody-cvae-v1" of `motion_sources/cvae_motion.py` (31 values a
50 Hz tick: the 23 joints, root height, the root's velocity over the tick in the heading frame,
yaw rate, gravity in the pelvis frame), which integrates back into a root trajectory.

Model. Condition c: the last K frames (normalised by the training set's statistics) and the
label one-hot (the recogniser's classes: walk, run, dance, jump, squat, other; a clip's class
is `recogniser.label_class` of its motion-library label). Target x: the next W frames. Encoder
q(z | c, x), a learned conditional prior p(z | c) (`--prior learned`, as HuMoR's; `standard`:
N(0, I)) and decoder p(x | c, z), MLPs (the decoder gets z at every layer, so it cannot ignore it
easily); the decoder predicts the W frames as offsets from the last condition frame. The
exported graph takes the prior's standard-normal noise eps as its `z` input and decodes
z = mu_p(c) + sigma_p(c) eps, so eps ~ N(0, T^2 I) samples and eps = 0 is the prior's mean.
(With the fixed N(0, I) prior the z = 0 rollouts damped every motion to a stand within a second
and sampled ones jittered; the learned prior keeps a walk going.) Loss per chunk:
reconstruction (mean squared error, normalised units) + beta * KL(q || p) (a linear warm-up over
the first steps; free bits: each latent dimension's batch-mean KL counts at least `--free-bits`
nats) + `--smooth` * the mean squared change of velocity over [the last two condition frames,
the W predictions], so that the seam counts too: second differences of the pose features (joints,
root height, gravity), first differences of the velocity features. KL and free bits are per
chunk of W x 31 values (the KL is divided by that count, as the reconstruction is a mean). Training rolls R chunks per sequence with scheduled sampling: a
chunk's condition is, with a probability that ramps from 0 to `--sched-max`, the model's own
previous predictions instead of the data (gradients flow through them), so the decoder learns
to continue its own output. Left/right mirror augmentation (`recogniser.mirror_features`,
the same layout); sequences sampled with class weights count^-`--label-power`; sequences that
start before a clip's first frame repeat it (the clip continued from a still pose). The clips'
root path and heading are smoothed over `--smooth-root` ticks before the features are taken (the
retargeted mocap root jitters tick to tick); clips more than `--max-unstable` of whose frames
the twin's fall rule calls fallen (crawls, get-ups, rolls, flips) are left out.

Held out: the generalist's held-out clips (`policies/exbody2_generalist/clips.txt`), scored every
`--val-every` steps (teacher-forced reconstruction with the posterior, free rollout with z = 0).

  python policies/training/cvae.py train  [--steps 4000] [--resume]   # checkpoints in --ckpt-dir
  python policies/training/cvae.py export                              # ONNX decoder + cvae.toml
  python policies/training/cvae.py eval                                # 60 s per label, stats, tracking: report.json + REPORT.md
  python policies/training/cvae.py report                              # REPORT.md from report.json alone
  python policies/training/cvae.py all    [train args]                 # train, export, eval

torch, onnxruntime, mujoco and the exbody binary are needed only by the stages that use them;
`render` (REPORT.md from report.json) needs the standard library and numpy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "motion_sources"))

import cvae_motion as cm  # noqa: E402
import recogniser as rec  # noqa: E402

LABELS = rec.LABELS
F = cm.FEATURES
DEFAULT_OUT = REPO / "policies" / "cvae"
DEFAULT_HOLDOUT = REPO / "policies" / "exbody2_generalist" / "clips.txt"
CACHE = Path(os.environ.get("EXBODY_CACHE_DIR", Path.home() / ".cache" / "exbody"))
TWIST2_ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
TWIST2 = REPO / "policies" / "twist2_g1_29dof_tracker.toml"
GENERALIST = REPO / "policies" / "exbody2_generalist.toml"
SWITCH_ORDER = ("walk", "dance", "squat", "run", "jump", "other")
# The architecture arguments a checkpoint must agree on to be resumed.
ARCH_KEYS = ("k", "w", "z_dim", "hidden", "chunks", "mirror", "prior")

assert tuple(LABELS) == ("walk", "run", "dance", "jump", "squat", "other")


def _torch(threads: int = 1):
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    os.environ.setdefault("MKL_NUM_THREADS", str(threads))
    import torch

    torch.set_num_threads(threads)
    return torch


def _rel(p) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


# ---- data --------------------------------------------------------------------------------------


def smooth_root(ref, ticks: int):
    """The reference with its root's horizontal path and heading smoothed by a centred moving
    average over `ticks` (odd; edges shrink the window), the rest as it was: the tick-to-tick
    jitter of the retargeted mocap root (its velocity and yaw rate per tick) is not motion the
    model should learn to reproduce. Returns (root_pos, root_quat)."""
    if ticks <= 1:
        return ref.root_pos, ref.root_quat
    import rotations as rot

    n, h = len(ref.root_pos), ticks // 2
    c = np.cumsum(np.concatenate([[0.0], np.ones(n)]))
    lo, hi = np.maximum(np.arange(n) - h, 0), np.minimum(np.arange(n) + h + 1, n)

    def avg(x):
        cs = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
        return (cs[hi] - cs[lo]) / (c[hi] - c[lo]).reshape((-1,) + (1,) * (x.ndim - 1))

    pos = ref.root_pos.copy()
    pos[:, :2] = avg(ref.root_pos[:, :2])
    yaw = np.unwrap(cm.yaw_of(ref.root_quat))
    dyaw = avg(yaw) - yaw
    quat = rot.mul(rot.from_yaw(dyaw), ref.root_quat)    # turned about world z: tilt unchanged
    return pos, quat


def clip_frames(tables: dict, names: list[str], smooth_ticks: int = 1) -> list[tuple[str, int, np.ndarray]]:
    """(name, class, frames [n, 31]) of the named clips, played once as the loop plays them
    (the root smoothed over `smooth_ticks`, see `smooth_root`)."""
    out = []
    for n in names:
        r = rec.played(tables[n])
        pos, quat = smooth_root(r, smooth_ticks)
        out.append((n, rec.label_class(tables[n].label), cm.frame_features(pos, quat, r.joints)))
    return out


class Sequences:
    """Every sequence of L = K + R W rows of every clip (starting up to K - 1 rows before its first
    row, which is repeated), gathered by (instance, start)."""

    def __init__(self, clips: list[tuple[str, int, np.ndarray]], k: int, length: int, mirror: bool):
        inst = [(n, c, f) for n, c, f in clips] + ([(n + "~m", c, rec.mirror_features(f)) for n, c, f in clips] if mirror else [])
        inst = [x for x in inst if len(x[2]) >= length - k + 1]
        self.names = [x[0] for x in inst]
        self.cls = np.array([x[1] for x in inst])
        self.lengths = np.array([len(x[2]) for x in inst])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        self.frames = np.concatenate([x[2] for x in inst]).astype(np.float64)
        self.k, self.length = k, length
        starts = [np.arange(-(k - 1), n - length + 1) for n in self.lengths]
        self.seq_inst = np.concatenate([np.full(len(s), i) for i, s in enumerate(starts)])
        self.seq_start = np.concatenate(starts)
        self.seq_cls = self.cls[self.seq_inst]

    def __len__(self) -> int:
        return len(self.seq_inst)

    def gather(self, idx: np.ndarray) -> np.ndarray:
        i, s = self.seq_inst[idx], self.seq_start[idx]
        rows = np.clip(s[:, None] + np.arange(self.length)[None, :], 0, self.lengths[i][:, None] - 1) + self.offsets[i][:, None]
        return self.frames[rows]

    def class_weights(self, power: float) -> np.ndarray:
        counts = np.bincount(self.seq_cls, minlength=len(LABELS)).astype(np.float64)
        w = np.where(counts[self.seq_cls] > 0, counts[self.seq_cls] ** -power, 0.0)
        return w / w.sum()


FALL_HEIGHT_M, FALL_TILT_RAD = 0.45, 1.0   # the twin's fall rule (server/config/g1_twin.toml)


def load_tables(clip_args) -> dict:
    """name -> ClipTable of every `.exmotion` under the given files or folders, leaving out
    hidden folders (the motion library's `.cache` that `exbody motion retarget --out` keeps
    beside its clips holds copies of them under hashed names)."""
    from clips import find_clips, read_exmotion, tabulate

    roots = [Path(a) for a in clip_args]
    out = {}
    for p in find_clips(clip_args):
        rel = next((p.relative_to(r) for r in roots if r.is_dir() and p.is_relative_to(r)), Path(p.name))
        if not any(part.startswith(".") for part in rel.parts[:-1]):
            out[p.stem] = tabulate(read_exmotion(p), rec.CONTROL_HZ)
    return out


def unstable_share(table) -> float:
    """The share of a clip's frames that the twin's fall rule calls fallen (pelvis below 0.45 m
    or tilted past 1 rad): references the server refuses (it holds the last upright one)."""
    r = rec.played(table)
    tilt = np.arccos(np.clip(-cm.projected_gravity(r.root_quat)[:, 2], -1.0, 1.0))
    return float(np.mean((r.root_pos[:, 2] < FALL_HEIGHT_M) | (tilt > FALL_TILT_RAD)))


def split_names(tables: dict, holdout_list: Path, max_unstable: float = 1.0) -> tuple[list[str], list[str], dict]:
    """(training clips, held-out clips, {excluded clip: its unstable share}): held out as the
    generalist held them; clips with more than `max_unstable` of their frames fallen by the
    twin's rule are left out of both."""
    held = rec.held_names(holdout_list)
    excluded = {n: round(unstable_share(t), 3) for n, t in tables.items()}
    excluded = {n: v for n, v in excluded.items() if v > max_unstable}
    keep = sorted(n for n in tables if n not in excluded)
    return [n for n in keep if n not in held], [n for n in keep if n in held], dict(sorted(excluded.items()))


# ---- the model ---------------------------------------------------------------------------------


def build_model(args, mean: np.ndarray, std: np.ndarray):
    torch = _torch()
    nn = torch.nn
    k, w, zd, h = args.k, args.w, args.z_dim, args.hidden
    nl = len(LABELS)

    class CVAE(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
            self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
            c = k * F + nl
            self.enc = nn.Sequential(nn.Linear(c + w * F, h), nn.ELU(), nn.Linear(h, h), nn.ELU(), nn.Linear(h, 2 * zd))
            self.d1 = nn.Linear(c + zd, h)
            self.d2 = nn.Linear(h + zd, h)
            self.d3 = nn.Linear(h + zd, w * F)
            self.act = nn.ELU()
            # The conditional prior p(z | c) (`--prior learned`): z = mu_p(c) + sigma_p(c) eps.
            hp = max(32, h // 2)
            self.prior = (nn.Sequential(nn.Linear(c, hp), nn.ELU(), nn.Linear(hp, hp), nn.ELU(), nn.Linear(hp, 2 * zd))
                          if args.prior == "learned" else None)

        def norm(self, x):
            return (x - self.mean) / self.std

        def encode(self, cn, label, xn):
            mu, logvar = self.enc(torch.cat([cn.flatten(1), label, xn.flatten(1)], 1)).chunk(2, dim=1)
            return mu, logvar.clamp(-10.0, 5.0)

        def prior_params(self, cn, label):
            """(mu_p, logvar_p) of p(z | c); zeros for the standard normal prior."""
            if self.prior is None:
                zero = torch.zeros(len(cn), zd)
                return zero, zero
            mu, logvar = self.prior(torch.cat([cn.flatten(1), label], 1)).chunk(2, dim=1)
            return mu, logvar.clamp(-10.0, 5.0)

        def from_noise(self, cn, label, eps):
            mu, logvar = self.prior_params(cn, label)
            return mu + torch.exp(0.5 * logvar) * eps

        def decode(self, cn, label, z):
            x = self.act(self.d1(torch.cat([cn.flatten(1), label, z], 1)))
            x = self.act(self.d2(torch.cat([x, z], 1)))
            return cn[:, -1:, :] + self.d3(torch.cat([x, z], 1)).view(-1, w, F)

    return CVAE()


def decoder_module(net):
    """condition [B, K, 31], label [B, L], z [B, Z] (raw units; z the standard-normal noise of the
    prior: the latent is mu_p + sigma_p z) -> frames [B, W, 31] (raw)."""
    torch = _torch()

    class Decoder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, condition, label, z):
            cn = self.net.norm(condition)
            return self.net.decode(cn, label, self.net.from_noise(cn, label, z)) * self.net.std + self.net.mean

    return Decoder().eval()


POSE = [*range(0, 24), 28, 29, 30]          # joints, root height, gravity: positions
RATES = [24, 25, 26, 27]                     # root velocity, yaw rate: already rates


def velocity_change(hist, pred):
    """[B, W, F]: the change of velocity from tick to tick over [the last two condition frames,
    the predictions] (normalised units): second differences of the pose features, first
    differences of the velocity features, so the seam with the condition counts."""
    torch = _torch()
    s = torch.cat([hist[:, -2:], pred], 1)
    return torch.cat([(s[:, 2:] - 2 * s[:, 1:-1] + s[:, :-2])[..., POSE], (s[:, 2:] - s[:, 1:-1])[..., RATES]], -1)


def gaussian_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, var_q) || N(mu_p, var_p)) per dimension."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0)


def chunk_losses(net, hist, label, target, free_bits: float, gen):
    """(recon, kl, smooth, pred) of one chunk (z drawn from the posterior with `gen`)."""
    torch = _torch()
    mu, logvar = net.encode(hist, label, target)
    z = mu + torch.randn(mu.shape, generator=gen) * torch.exp(0.5 * logvar)
    kl_dim = gaussian_kl(mu, logvar, *net.prior_params(hist, label)).mean(0)
    kl = torch.clamp(kl_dim, min=free_bits).sum() / target[0].numel()
    pred = net.decode(hist, label, z)
    recon = ((pred - target) ** 2).mean()
    smooth = (velocity_change(hist, pred) ** 2).mean()
    return recon, kl, smooth, pred


def sched_prob(step: int, args) -> float:
    a, b = args.sched[0] * args.steps, args.sched[1] * args.steps
    if step <= a:
        return 0.0
    return args.sched_max * min(1.0, (step - a) / max(1.0, b - a))


def rollout_loss(net, seq, label, args, step: int, gen):
    """Mean over R chunks of the loss terms, with scheduled sampling of the condition."""
    torch = _torch()
    k, w = args.k, args.w
    hist = seq[:, :k]
    p = sched_prob(step, args)
    beta = args.beta * min(1.0, step / max(1, args.beta_warmup))
    tot = {"recon": 0.0, "kl": 0.0, "smooth": 0.0, "smooth_data": 0.0}
    loss = 0.0
    for r in range(args.chunks):
        target = seq[:, k + r * w: k + (r + 1) * w]
        recon, kl, smooth, pred = chunk_losses(net, hist, label, target, args.free_bits, gen)
        loss = loss + recon + beta * kl + args.smooth * smooth
        tot["recon"] += recon.item() / args.chunks
        tot["kl"] += kl.item() * target[0].numel() / args.chunks   # nats per chunk
        tot["smooth"] += smooth.item() / args.chunks
        with torch.no_grad():
            tot["smooth_data"] += float((velocity_change(seq[:, r * w: k + r * w], target) ** 2).mean()) / args.chunks
        use = (torch.rand(len(seq), 1, 1, generator=gen) < p).float()
        nxt = use * pred + (1 - use) * target
        hist = torch.cat([hist, nxt], 1)[:, -k:]
    tot["beta"], tot["sched_p"] = beta, p
    return loss / args.chunks, tot


def validate(net, val_seq: np.ndarray, val_lab: np.ndarray, args) -> dict:
    """Teacher-forced first chunk (posterior z), and the free rollout (z = 0) over R chunks."""
    torch = _torch()
    net.eval()
    out = {}
    with torch.no_grad():
        seq = net.norm(torch.as_tensor(val_seq, dtype=torch.float32))
        lab = torch.as_tensor(val_lab, dtype=torch.float32)
        k, w = args.k, args.w
        g = torch.Generator().manual_seed(0)
        mu, logvar = net.encode(seq[:, :k], lab, seq[:, k:k + w])
        z = mu + torch.randn(mu.shape, generator=g) * torch.exp(0.5 * logvar)
        out["val_recon"] = float(((net.decode(seq[:, :k], lab, z) - seq[:, k:k + w]) ** 2).mean())
        out["val_kl_nats"] = float(gaussian_kl(mu, logvar, *net.prior_params(seq[:, :k], lab)).sum(1).mean())
        hist, errs = seq[:, :k], []
        for r in range(args.chunks):
            target = seq[:, k + r * w: k + (r + 1) * w]
            pred = net.decode(hist, lab, net.from_noise(hist, lab, torch.zeros(len(seq), args.z_dim)))
            errs.append(float(((pred - target) ** 2).mean()))
            hist = torch.cat([hist, pred], 1)[:, -k:]
        out["val_rollout_recon"] = errs
    net.train()
    return out


def onehot(cls: np.ndarray) -> np.ndarray:
    return np.eye(len(LABELS), dtype=np.float32)[cls]


class Progress:
    """A one-line progress bar on stderr (a line every 5 % when it is not a terminal)."""

    def __init__(self, total: int, start: int = 0):
        self.total, self.t0, self.s0 = total, time.time(), start
        self.tty = sys.stderr.isatty()
        self.last = -1

    def update(self, step: int, text: str) -> None:
        frac = step / self.total
        mark = int(frac * 20)
        if not self.tty and mark == self.last and step != self.total:
            return
        self.last = mark
        el = time.time() - self.t0
        rate = (step - self.s0) / el if el > 0 else 0.0
        eta = (self.total - step) / rate if rate > 0 else float("nan")
        bar = "#" * mark + "." * (20 - mark)
        line = f"[{bar}] {step}/{self.total} {text} {rate:.1f} it/s eta {eta:.0f} s"
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        if self.tty and step == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def save_checkpoint(path: Path, net, opt, step: int, rng, gen, args, extra: dict) -> None:
    torch = _torch()
    tmp = path.with_suffix(".tmp")
    torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "numpy_rng": rng.bit_generator.state,
                "torch_gen": gen.get_state(), "args": {k: getattr(args, k) for k in ARCH_KEYS}, **extra}, tmp)
    os.replace(tmp, path)


def train(args) -> None:
    torch = _torch(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir = Path(args.ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    ckpt = ckpt_dir / "checkpoint.pt"
    t_start = time.time()
    tables = load_tables(args.clips)
    train_names, held_names, excluded = split_names(tables, args.holdout_list, args.max_unstable)
    if not train_names or not held_names:
        raise SystemExit(f"{len(train_names)} training and {len(held_names)} held-out clips in {args.clips}")
    length = args.k + args.chunks * args.w
    tr = Sequences(clip_frames(tables, train_names, args.smooth_root), args.k, length, args.mirror)
    va = Sequences(clip_frames(tables, held_names, args.smooth_root), args.k, length, False)
    mean = tr.frames.mean(0)
    std = np.maximum(tr.frames.std(0), args.std_floor)
    with open(out / "clips.txt", "w") as f:
        f.write(f"# CVAE clips: split, name, label, class. held: the clips held out in {_rel(args.holdout_list)} "
                "(validation only); train: the rest.\n")
        f.write(f"# excluded: more than {args.max_unstable:.0%} of the clip's frames fallen by the twin's rule (pelvis "
                f"below {FALL_HEIGHT_M} m or tilted past {FALL_TILT_RAD} rad), with that share.\n")
        for split, names in (("train", train_names), ("held", held_names)):
            for n in names:
                f.write(f"{split}\t{n}\t{tables[n].label}\t{LABELS[rec.label_class(tables[n].label)]}\n")
        for n, share in excluded.items():
            f.write(f"excluded\t{n}\t{tables[n].label}\t{LABELS[rec.label_class(tables[n].label)]}\t{share}\n")
    rng = np.random.default_rng(args.seed)
    vi = np.random.default_rng(args.seed + 1).choice(len(va), size=min(args.val_size, len(va)), replace=False)
    val_seq, val_lab = va.gather(vi), onehot(va.seq_cls[vi])
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    net = build_model(args, mean, std)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    step = 0
    if args.resume:
        if not ckpt.is_file():
            raise SystemExit(f"--resume: no checkpoint at {ckpt}")
        state = torch.load(ckpt, weights_only=False)
        saved = state["args"]
        diff = {k: (saved[k], getattr(args, k)) for k in ARCH_KEYS if saved[k] != getattr(args, k)}
        if diff:
            raise SystemExit(f"--resume: the checkpoint's architecture differs: {diff}")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step = int(state["step"])
        rng.bit_generator.state = state["numpy_rng"]
        gen.set_state(state["torch_gen"])
        print(f"resumed {ckpt} at step {step}", flush=True)
    n_params = sum(p.numel() for p in net.parameters())
    n_dec = sum(p.numel() for n_, p in net.named_parameters() if n_.startswith(("d", "prior")))
    print(f"{len(train_names)} training clips ({len(tr)} sequences of {length} frames, mirror {args.mirror}), "
          f"{len(held_names)} held out ({len(va)}); {n_params} parameters ({n_dec} in the decoder)", flush=True)
    weights = tr.class_weights(args.label_power)
    log_f = open(out / "log.jsonl", "a" if args.resume else "w")
    bar = Progress(args.steps, step)
    run = {"recon": 0.0, "kl": 0.0, "smooth": 0.0, "smooth_data": 0.0, "n": 0}
    stop = min(args.steps, args.stop_at) if args.stop_at else args.steps
    while step < stop:
        for g_ in opt.param_groups:   # cosine decay to 10 % over the run
            g_["lr"] = args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / args.steps)))
        idx = rng.choice(len(tr), size=args.batch, p=weights)
        seq = net.norm(torch.as_tensor(tr.gather(idx), dtype=torch.float32))
        lab = torch.as_tensor(onehot(tr.seq_cls[idx]))
        if args.noise > 0:
            seq = seq + args.noise * torch.randn(seq.shape, generator=gen) * (torch.arange(seq.shape[1]) < args.k).float()[None, :, None]
        loss, parts = rollout_loss(net, seq, lab, args, step, gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        step += 1
        for key in ("recon", "kl", "smooth", "smooth_data"):
            run[key] += parts[key]
        run["n"] += 1
        if step % args.log_every == 0 or step == stop:
            line = {"step": step, "loss": loss.item(), **{k: run[k] / run["n"] for k in ("recon", "kl", "smooth", "smooth_data")},
                    "beta": parts["beta"], "sched_p": parts["sched_p"], "lr": opt.param_groups[0]["lr"],
                    "secs": round(time.time() - t_start, 1)}
            run = {"recon": 0.0, "kl": 0.0, "smooth": 0.0, "smooth_data": 0.0, "n": 0}
            if step % args.val_every == 0 or step == stop:
                line.update(validate(net, val_seq, val_lab, args))
            log_f.write(json.dumps(line) + "\n")
            log_f.flush()
            bar.update(step, f"recon {line['recon']:.4f} kl {line['kl']:.1f} nats"
                       + (f" val {line['val_recon']:.4f} roll {line['val_rollout_recon'][-1]:.3f}" if "val_recon" in line else ""))
        if step % args.ckpt_every == 0 or step == stop:
            save_checkpoint(ckpt, net, opt, step, rng, gen, args, {"mean": mean, "std": std})
    log_f.close()
    final = validate(net, val_seq, val_lab, args)
    config = {k: (_rel(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in ("func", "cmd")}
    config["clips"] = [_rel(c) for c in args.clips]
    count = lambda ns: {l: sum(rec.label_class(tables[n].label) == c for n in ns) for c, l in enumerate(LABELS)}  # noqa: E731
    config.update({
        "format": cm.FORMAT, "labels": list(LABELS), "features": cm.FEATURE_NAMES,
        "clip_counts": {"train": count(train_names), "held": count(held_names), "excluded": count(excluded)},
        "excluded": excluded,
        "sequences": {"train": len(tr), "held": len(va)}, "sequence_frames": length,
        "train_minutes": round(sum(tables[n].ticks + 1 for n in train_names) / rec.CONTROL_HZ / 60, 1),
        "parameters": n_params, "decoder_parameters": n_dec, "final_validation": final,
        "train_secs_this_run": round(time.time() - t_start, 1), "checkpoint": _rel(ckpt),
        "torch": torch.__version__,
    })
    (out / "train_config.json").write_text(json.dumps(config, indent=1) + "\n")
    print(f"trained to step {step} in {time.time() - t_start:.0f} s; held out: {final}", flush=True)


# ---- export ------------------------------------------------------------------------------------


def urdf_limits() -> tuple[np.ndarray, np.ndarray, str]:
    """(lower, upper) of the 23 joints from the G1 URDF (holosoma), and its path."""
    import xml.etree.ElementTree as ET

    sys.path.insert(0, str(REPO / "tests" / "bench"))
    import mujoco_g1
    from exbody_msgs import EXBODY2_JOINTS

    urdf = mujoco_g1.holosoma_g1_dir() / "g1_29dof.urdf"
    lim = {}
    for j in ET.parse(urdf).getroot().iter("joint"):
        e = j.find("limit")
        if e is not None and j.get("type") == "revolute":
            lim[j.get("name")] = (float(e.get("lower")), float(e.get("upper")))
    lo = np.array([lim[n][0] for n in EXBODY2_JOINTS])
    hi = np.array([lim[n][1] for n in EXBODY2_JOINTS])
    return lo, hi, str(urdf)


def _floats(v) -> str:
    return "[" + ", ".join(f"{float(x):.9g}" for x in v) + "]"


def export(args) -> None:
    import warnings

    torch = _torch()
    out = Path(args.out)
    ckpt = Path(args.ckpt_dir) / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=False)
    a = argparse.Namespace(**state["args"])
    net = build_model(a, state["mean"], state["std"])
    net.load_state_dict(state["model"])
    dec = decoder_module(net)
    onnx = out / "cvae_decoder.onnx"
    nl = len(LABELS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(dec, (torch.zeros(1, a.k, F), torch.zeros(1, nl), torch.zeros(1, a.z_dim)), str(onnx),
                          input_names=list(cm.INPUTS), output_names=[cm.OUTPUT],
                          dynamic_axes={**{n: {0: "batch"} for n in cm.INPUTS}, cm.OUTPUT: {0: "batch"}},
                          opset_version=17, dynamo=False)
    # The check: random conditions around the data, every label, random z.
    rng = np.random.default_rng(0)
    b = 64
    cond = (state["mean"] + state["std"] * rng.normal(0, 1, (b, a.k, F))).astype(np.float32)
    lab = onehot(np.arange(b) % nl)
    z = rng.normal(0, 1, (b, a.z_dim)).astype(np.float32)
    with torch.no_grad():
        ref = dec(torch.from_numpy(cond), torch.from_numpy(lab), torch.from_numpy(z)).numpy()
    got = cm.onnx_session(onnx).run([cm.OUTPUT], {"condition": cond, "label": lab, "z": z})[0]
    gap = float(np.max(np.abs(got - ref)))
    print(f"exported {onnx} ({onnx.stat().st_size} bytes): max |onnxruntime - torch| = {gap:.3e} over {b} random inputs",
          flush=True)
    assert gap < 1e-4, f"the ONNX differs from torch by {gap}"
    lo, hi, urdf = urdf_limits()
    start_z = standing_root_z(args.clips)
    from builtin_motion import load_twin_defaults
    defaults, _ = load_twin_defaults()
    text = f'''# The CVAE motion model's decoder (policies/training/cvae.py; the contract in motion_sources/cvae_motion.py):
# the next W frames of a G1 motion from its last K frames, a label and z ~ N(0, I), the noise of its
# learned prior (the latent is mu_p(condition) + sigma_p(condition) z; z = 0: the prior's mean).
# Made by: {" ".join(["policies/training/cvae.py", *sys.argv[1:]])} (checkpoint step {state["step"]})
format = "{cm.FORMAT}"
onnx = "{onnx.name}"
sha256 = "{cm.sha256(onnx)}"
inputs = ["condition", "label", "z"]    # [batch, k, 31], [batch, {nl}] one-hot, [batch, z_dim]; float32, raw units
output = "frames"                       # [batch, w, 31], raw units (the normalisation below is inside the graph)
control_hz = {cm.CONTROL_HZ}
k = {a.k}                                   # condition frames, oldest first
w = {a.w}                                    # predicted frames
z_dim = {a.z_dim}
labels = [{", ".join(f'"{l}"' for l in LABELS)}]
features = [{", ".join(f'"{n}"' for n in cm.FEATURE_NAMES)}]
clips = "clips.txt"
onnx_vs_torch_max_abs = {gap:.3e}

[joint_limits]                          # the G1 URDF's ({_rel(urdf) if Path(urdf).is_relative_to(REPO) else Path(urdf).name}), ExBody2 order; the source clamps into them
lower_rad = {_floats(lo)}
upper_rad = {_floats(hi)}

[start]                                 # a still standing pose to start from without a twin: the twin's default pose,
joints_rad = {_floats(defaults)}
root_z_m = {start_z:.4f}                     # the pelvis at the height that puts its lower ankle where the training clips' ankles stand

{feet_toml(args.clips)}
[stats]                                 # the training frames' (mirrored too) mean and std per feature
mean = {_floats(state["mean"])}
std = {_floats(state["std"])}
'''
    (out / "cvae.toml").write_text(text)
    print(f"wrote {out / 'cvae.toml'}", flush=True)


# ---- forward kinematics (feet) -----------------------------------------------------------------


def leg_chains() -> list[dict]:
    """The pelvis-to-ankle-roll-link chains of the training model (for the source's foot lock):
    per body its offset and rotation in its parent, its hinge's axis and ExBody2 joint index."""
    fk = feet_fk()
    entries = {e[0]: e for e in fk.chain}
    legs = []
    for kb in FEET:
        body, off = fk.targets[kb]
        assert not np.any(off), "the ankle-roll link is a body of the model"
        path = []
        while body != fk.root:
            b, parent, pos, mat, hinges = entries[body]
            (k, (K, _), anchor), = hinges
            assert not np.any(anchor)
            path.insert(0, {"pos": pos.tolist(), "rot": mat.ravel().tolist(), "axis": [K[2, 1], K[0, 2], K[1, 0]], "joint": k})
            body = parent
        legs.append({key: [e[key] for e in path] for key in ("pos", "rot", "axis", "joint")})
    return legs


def feet_toml(clip_args) -> str:
    floor = data_floor(clip_args)
    lines = ["[feet]                                  # the source's foot lock: the legs of the training model (keybodies.KeyBodyFk), ankle-roll links",
             f"floor_ankle_z_m = {floor['ankle_p5_m']:.4f}               # the training clips' ankle height on the floor (5th percentile)"]
    for side, leg in zip(("left", "right"), leg_chains()):
        lines.append(f"[feet.{side}]")
        for key in ("pos", "rot", "axis"):
            lines.append(f"{key} = [" + ", ".join(_floats(v) for v in leg[key]) + "]")
        lines.append("joint = [" + ", ".join(str(j) for j in leg["joint"]) + "]")
    return "\n".join(lines) + "\n"




_FK = None


def feet_fk():
    """KeyBodyFk of the training model (mujoco; the training venv)."""
    global _FK
    if _FK is None:
        import tomllib

        from g1_mujoco import TWIN_CONFIG, mujoco_g1
        from keybodies import KeyBodyFk

        cfg = tomllib.loads(TWIN_CONFIG.read_text())
        model, _, _ = mujoco_g1.build(cfg, twin_joint_params=False)
        _FK = KeyBodyFk(model, mujoco_g1.holosoma_g1_dir() / "g1_29dof.urdf")
    return _FK


FEET = (2, 8)   # left_ankle_roll_link, right_ankle_roll_link in KEY_BODIES


def feet_world(root_pos: np.ndarray, root_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """[N, 2, 3] the ankle-roll links in the world."""
    w = feet_fk().world(np.asarray(root_quat, dtype=np.float64), np.asarray(joints, dtype=np.float64))
    return np.asarray(root_pos)[:, None, :] + w[:, list(FEET), :]


def standing_root_z(clip_args) -> float:
    """The pelvis height at which the twin's default pose has its lower ankle at the training
    clips' median ankle height in contact (the contact threshold's frames)."""
    from builtin_motion import load_twin_defaults

    defaults, _ = load_twin_defaults()
    feet = feet_world(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.array([defaults]))
    floor = float(data_floor(clip_args)["ankle_median_in_contact_m"])
    return floor - float(feet[0, :, 2].min())


_FLOORS: dict = {}


def data_floor(clip_args) -> dict:
    """The ankle-height contact threshold from the training clips: the 5th percentile of every
    ankle height + 0.01 m; and the median ankle height below it."""
    key = tuple(map(str, clip_args))
    if key in _FLOORS:
        return _FLOORS[key]
    tables = load_tables(clip_args)
    zs = []
    for t in tables.values():
        r = rec.played(t)
        zs.append(feet_world(r.root_pos, r.root_quat, r.joints)[:, :, 2].ravel())
    z = np.concatenate(zs)
    thr = float(np.percentile(z, 5) + 0.01)
    _FLOORS[key] = {"contact_threshold_m": thr, "ankle_p5_m": float(np.percentile(z, 5)),
                    "ankle_median_in_contact_m": float(np.median(z[z < thr]))}
    return _FLOORS[key]


# ---- evaluation --------------------------------------------------------------------------------


def motion_stats(root_pos, root_quat, joints, contact_threshold: float) -> dict:
    """Sums and samples of one motion: joint velocity/acceleration magnitudes, foot sliding."""
    dt = cm.DT
    j = np.asarray(joints, dtype=np.float64)
    vel = np.abs(np.diff(j, axis=0)) / dt
    acc = np.abs(j[2:] - 2 * j[1:-1] + j[:-2]) / dt ** 2
    feet = feet_world(root_pos, root_quat, j)
    z = feet[:, :, 2]
    contact = (z[1:] < contact_threshold) & (z[:-1] < contact_threshold)
    speed = np.linalg.norm(feet[1:, :, :2] - feet[:-1, :, :2], axis=-1) / dt
    root = np.asarray(root_pos)
    return {"vel": vel.ravel(), "acc": acc.ravel(), "slide": speed[contact], "contact_frames": int(contact.sum()),
            "foot_frames": int(contact.size),
            "root_path_m": float(np.linalg.norm(np.diff(root[:, :2], axis=0), axis=1).sum()),
            "root_net_m": float(np.linalg.norm(root[-1, :2] - root[0, :2])), "secs": (len(root) - 1) * dt}


def summarise(parts: list[dict]) -> dict:
    vel = np.concatenate([p["vel"] for p in parts])
    acc = np.concatenate([p["acc"] for p in parts])
    slide = np.concatenate([p["slide"] for p in parts])
    cf = sum(p["contact_frames"] for p in parts)
    ff = sum(p["foot_frames"] for p in parts)
    pct = lambda x, q: float(np.percentile(x, q)) if len(x) else None  # noqa: E731
    return {"joint_vel_p99_radps": pct(vel, 99), "joint_vel_max_radps": float(vel.max()),
            "joint_acc_p99_radps2": pct(acc, 99), "joint_acc_max_radps2": float(acc.max()),
            "foot_contact_share": cf / ff if ff else 0.0,
            "slide_mean_mps": float(slide.mean()) if len(slide) else None, "slide_p95_mps": pct(slide, 95),
            "slide_over_0p2_share": float(np.mean(slide > 0.2)) if len(slide) else None,
            # root speed along its path, and net displacement per second (each clip's start to end)
            "root_speed_mps": sum(p["root_path_m"] for p in parts) / sum(p["secs"] for p in parts),
            "root_net_speed_mps": sum(p["root_net_m"] for p in parts) / sum(p["secs"] for p in parts)}


def tracker_policy() -> Path:
    return TWIST2 if TWIST2_ONNX.exists() else GENERALIST




def generate(m: cm.Manifest, sess, labels: list[str], seconds: float, temperature: float, seed: int, start,
             foot_lock: bool = True) -> tuple:
    """(features [N, 31], root_pos, root_quat, secs, counters) of one rollout that plays the
    labels one after another for `seconds` each, from the still start pose."""
    ro = cm.Rollout(m, label=labels[0], temperature=temperature, seed=seed, session=sess, foot_lock=foot_lock)
    ro.start(start[0], [0.0, 0.0, start[1]], [1.0, 0.0, 0.0, 0.0])
    n = int(round(seconds * cm.CONTROL_HZ))
    frames = []
    t0 = time.perf_counter()
    for label in labels:
        ro.set_label(label)
        frames += ro.generate(n)
    secs = time.perf_counter() - t0
    feats = np.stack([g.features for g in frames])
    return feats, np.stack([g.root_pos for g in frames]), np.stack([g.root_quat for g in frames]), secs, ro.counters


def run_tracking(files: list[Path], policy: Path, json_out: Path) -> dict:
    from builtin_motion import exbody_bin  # one definition of where the binary is

    cmd = [str(exbody_bin()), "eval", str(policy), *map(str, files), "--sims", "twin", "--loops", "1", "--json", str(json_out),
           "--category-from", "dir"]
    print("$ " + " ".join(cmd), flush=True)
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        raise SystemExit(f"exbody eval failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return json.loads(json_out.read_text())


def tracking_rows(results: list[dict]) -> dict:
    """category -> {loops, falls, first_fall_secs, tracked_secs, mpkpe_m, mpjpe_rad, e_vel_mps}."""
    by: dict[str, list[dict]] = {}
    for r in results:
        by.setdefault(r["category"], []).append(r)
    out = {}
    for cat, rs in sorted(by.items()):
        steps = sum(r["errors"]["steps"] for r in rs)
        s = {k: sum(r["errors"]["sum"][k] for r in rs) for k in rs[0]["errors"]["sum"]}
        falls = [f for r in rs for f in r["falls_at_secs"]]
        out[cat] = {"clips": len(rs), "loops": sum(r["loops"] for r in rs), "falls": len(falls),
                    "first_fall_secs": min(falls) if falls else None, "clip_secs": sum(r["clip_secs"] for r in rs),
                    "tracked_secs": steps / cm.CONTROL_HZ,
                    "mpkpe_m": 0.5 * (s["mpkpe_upper_m"] + s["mpkpe_lower_m"]) / steps if steps else None,
                    "mpjpe_rad": (s["mpjpe_upper_rad"] * 11 + s["mpjpe_lower_rad"] * 12) / (23 * steps) if steps else None,
                    "e_vel_mps": s["vel_mps"] / steps if steps else None}
    return out


def twist2_mocap_baseline(policy: Path) -> dict | None:
    """The tracker on the shared mocap clips, by class (policies/tracking_twist2.json, twin)."""
    path = REPO / "policies" / "tracking_twist2.json"
    if policy != TWIST2 or not path.is_file():
        return None
    d = json.loads(path.read_text())
    rs = [dict(r, category=LABELS[rec.label_class(r["category"].split("/")[-1])]) for r in d["results"] if r["sim"] == "twin"]
    return {"file": _rel(path), "loops_per_clip": rs[0]["loops"] if rs else 0, "by_class": tracking_rows(rs)}


def evaluate(args) -> dict:
    from builtin_motion import load_twin_defaults  # noqa: F401  (the start pose is the manifest's)

    out = Path(args.out)
    m = cm.load_manifest(out / "cvae.toml")
    sess = cm.onnx_session(m.onnx)
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    start = (np.array(m.raw["start"]["joints_rad"]), float(m.raw["start"]["root_z_m"]))
    floor = data_floor(args.clips)
    thr = floor["contact_threshold_m"]
    lo, hi, _ = urdf_limits()
    tables = load_tables(args.clips)
    train_names = [ln.split("\t")[1] for ln in (out / "clips.txt").read_text().splitlines() if ln.startswith("train\t")]
    missing = [n for n in train_names if n not in tables]
    if missing:
        raise SystemExit(f"training clips of {out}/clips.txt not in {args.clips}: {missing[:5]} (./dev train-data)")
    res = {"format": cm.FORMAT, "onnx_sha256": m.raw["sha256"], "model": _rel(out), "k": m.k, "w": m.w, "z_dim": m.z_dim,
           "seconds_per_label": args.seconds, "temperature": args.temperature, "seed": args.seed,
           "contact": floor, "labels": {}, "data": {},
           "host": {"cpus": os.cpu_count(), "load_avg_1min_at_start": round(os.getloadavg()[0], 2)}}
    # The training clips' statistics, by class (the same functions).
    per_class: dict[str, list[dict]] = {}
    for n in train_names:
        r = rec.played(tables[n])
        per_class.setdefault(LABELS[rec.label_class(tables[n].label)], []).append(motion_stats(r.root_pos, r.root_quat, r.joints, thr))
    for l in LABELS:
        if l in per_class:
            res["data"][l] = dict(summarise(per_class[l]), clips=len(per_class[l]))
    res["data"]["all"] = dict(summarise([p for v in per_class.values() for p in v]), clips=len(train_names))
    files = []
    runs = [(l, [l]) for l in LABELS] + [("switch", list(SWITCH_ORDER))]
    for i, (name, labels) in enumerate(runs):
        secs = args.seconds if name != "switch" else args.switch_seconds
        feats, pos, quat, gen_secs, c = generate(m, sess, labels, secs, args.temperature, args.seed + i, start)
        joints = feats[:, cm.J]
        path = work / name / f"cvae_{name}.npz"
        cm.write_g1_npz(path, pos, quat, joints, label=labels[0] if name != "switch" else None)
        files.append(path)
        # What the file holds, read back (what the server plays): the joints against the URDF's limits.
        rp, rq, rj, _ = cm.read_g1_npz(path)
        after = int(((rj < lo - 1e-9) | (rj > hi + 1e-9)).sum())
        tilt = np.arccos(np.clip(-feats[:, cm.G][:, 2], -1, 1))
        st = summarise([motion_stats(rp, rq, rj, thr)])
        f2, p2, q2, _, c2 = generate(m, sess, labels, secs, args.temperature, args.seed + i, start, foot_lock=False)
        raw = summarise([motion_stats(p2, q2, f2[:, cm.J], thr)])
        res["labels"][name] = dict(
            st, labels=labels, seconds=len(feats) / cm.CONTROL_HZ, file=str(path),
            gen_secs=gen_secs, x_real_time=len(feats) / cm.CONTROL_HZ / gen_secs, decoder_calls=c.decoder_calls,
            raw_joint_violations=c.raw_joint_violations, raw_frames_violating=c.raw_frames_violating,
            joint_values=int(joints.size), violations_after_clamp=after, root_z_clamped=c.root_z_clamped,
            tilt_clamped=c.tilt_clamped, foot_locked_frames=c.foot_locked,
            no_foot_lock={k: raw[k] for k in ("foot_contact_share", "slide_mean_mps", "slide_p95_mps", "slide_over_0p2_share",
                                               "joint_acc_p99_radps2")}
            | {"travel_m": float(np.linalg.norm(p2[-1, :2] - p2[0, :2]))},
            non_finite=c.non_finite, max_tilt_rad=float(tilt.max()),
            root_z_range_m=[float(pos[:, 2].min()), float(pos[:, 2].max())],
            mean_speed_mps=float(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1).mean() / cm.DT),
            travel_m=float(np.linalg.norm(pos[-1, :2] - pos[0, :2])))
        print(f"{name}: {len(feats)} frames in {gen_secs:.2f} s ({res['labels'][name]['x_real_time']:.0f}x real time), "
              f"raw violations {c.raw_joint_violations}, after clamp {after}, slide p95 {st['slide_p95_mps']}, "
              f"acc p99 {st['joint_acc_p99_radps2']:.1f}", flush=True)
    policy = tracker_policy()
    if args.no_tracking:
        res["tracking"] = None
    else:
        ev = run_tracking(files, policy, work / "eval.json")
        res["tracking"] = {"policy": _rel(policy), "command": f"exbody eval {_rel(policy)} <the {len(files)} files> "
                           "--sims twin --loops 1 --category-from dir", "by_label": tracking_rows(ev["results"]),
                           "baseline": twist2_mocap_baseline(policy)}
    res = _json_safe(res)
    (out / "report.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out / 'report.json'}", flush=True)
    report_files(out)
    return res


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


# ---- the report (from report.json alone) -------------------------------------------------------


def _f(x, fmt: str = ".3f", none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def render(res: dict, config: dict | None = None) -> str:
    L = res["labels"]
    d = res["data"]
    out = ["# CVAE motion synthesis: report", "",
           "Generated by `policies/training/cvae.py report` from `report.json` (made by `cvae.py eval`); do not edit by hand.", "",
           f"Model `{res['model']}/cvae_decoder.onnx` (sha256 `{res['onnx_sha256'][:16]}...`), format `{res['format']}`: "
           f"the next {res['w']} frames from the last {res['k']} (50 Hz) and a label, latent z of {res['z_dim']} "
           f"dimensions (from a learned prior p(z | condition): the decoder's noise input ~ N(0, {res['temperature']:g}^2 I) "
           f"per decoder call, seed {res['seed']}). For each label, one autoregressive rollout of "
           f"{res['seconds_per_label']:.0f} s from the twin's default pose held still, post-processed as the source does "
           "(joints clamped into the G1 URDF's limits, the pelvis kept above 0.55 m and within 0.7 rad of upright, the root "
           "integrated from the generated velocities with the foot lock below); *switch* is one rollout "
           "through " + ", ".join(L["switch"]["labels"]) + f" ({L['switch']['seconds'] / len(L['switch']['labels']):.0f} s each, "
           "the label changed on the fly as `source_cmd` does). Each was written as a G1 `.npz` and read back; the "
           "statistics are of the file's contents.", ""]
    names = list(LABELS) + ["switch"]
    out += ["## Joint limits and generation speed", "",
            "| motion | seconds | joint values outside the limits before clamping (frames with any) | after clamping (in the file) | frames with the root height / tilt clamped | decoder calls | generation speed |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for n in names:
        r = L[n]
        out.append(f"| {n} | {r['seconds']:.0f} | {r['raw_joint_violations']} of {r['joint_values']} ({r['raw_frames_violating']}) | "
                   f"{r['violations_after_clamp']} | {r['root_z_clamped']} / {r['tilt_clamped']} | {r['decoder_calls']} | {r['x_real_time']:.0f}x real time |")
    speeds = [L[n]["x_real_time"] for n in names]
    host = res.get("host")
    load = (f" on a {host['cpus']}-core machine whose 1-minute load average was {host['load_avg_1min_at_start']:.1f} when "
            "the evaluation started" if host else "")
    out += ["", f"Generation speed: frames generated per second of wall time / 50, one CPU thread, onnxruntime, batch 1, "
            f"including the post-processing, the foot lock and the root integration{load} (slowest {min(speeds):.0f}x, the "
            "issue's target is >= 10x).", ""]
    c = res["contact"]
    out += ["## Foot sliding and velocity spikes, against the training clips", "",
            f"Each generated motion is compared with the **training clips of the same class** (the clips it was trained on, "
            f"played as the server plays them), the same statistic computed by the same code. Feet: the ankle-roll links by "
            f"forward kinematics of the G1 (MuJoCo model, `keybodies.py`); a foot is *in contact* in a tick when its height "
            f"is below {c['contact_threshold_m']:.3f} m in that tick and the one before (the training clips' 5th-percentile "
            f"ankle height, {c['ankle_p5_m']:.3f} m, + 0.01 m); *sliding* is its horizontal speed then. Joint velocity and "
            "acceleration are first and second differences of every joint at 50 Hz (|rad/s|, |rad/s^2|), over all joints "
            "and frames.", "",
            "| motion | compared with | contact share (gen / data) | sliding mean m/s (gen / data) | sliding p95 m/s (gen / data) | sliding > 0.2 m/s (gen / data) | joint vel p99 / max rad/s (gen) | (data) | joint acc p99 / max rad/s^2 (gen) | (data) |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n in names:
        r = L[n]
        base = "all" if n == "switch" else n
        b = d[base]
        pc = lambda x: _f(None if x is None else 100 * x, ".1f") + (" %" if x is not None else "")  # noqa: E731
        out.append(f"| {n} | {'all' if base == 'all' else base} training clips ({b['clips']}) | {pc(r['foot_contact_share'])} / {pc(b['foot_contact_share'])} | "
                   f"{_f(r['slide_mean_mps'])} / {_f(b['slide_mean_mps'])} | {_f(r['slide_p95_mps'])} / {_f(b['slide_p95_mps'])} | "
                   f"{pc(r['slide_over_0p2_share'])} / {pc(b['slide_over_0p2_share'])} | "
                   f"{_f(r['joint_vel_p99_radps'], '.2f')} / {_f(r['joint_vel_max_radps'], '.1f')} | {_f(b['joint_vel_p99_radps'], '.2f')} / {_f(b['joint_vel_max_radps'], '.1f')} | "
                   f"{_f(r['joint_acc_p99_radps2'], '.1f')} / {_f(r['joint_acc_max_radps2'], '.0f')} | {_f(b['joint_acc_p99_radps2'], '.1f')} / {_f(b['joint_acc_max_radps2'], '.0f')} |")
    over = [n for n in names if L[n]["slide_p95_mps"] is not None and L[n]["slide_p95_mps"] > d["all" if n == "switch" else n]["slide_p95_mps"]]
    over_mean = [n for n in names if L[n]["slide_mean_mps"] is not None and L[n]["slide_mean_mps"] > d["all" if n == "switch" else n]["slide_mean_mps"]]
    slower = [n for n in names if L[n]["joint_vel_p99_radps"] < d["all" if n == "switch" else n]["joint_vel_p99_radps"]]
    slow_sentence = (f"The joints move less than in the data: joint velocity p99 below the data's in {len(slower)} of "
                     f"{len(names)} motions." if slower else "")
    spikes = [n for n in names if L[n]["joint_acc_max_radps2"] > d["all" if n == "switch" else n]["joint_acc_max_radps2"]
              or L[n]["joint_acc_p99_radps2"] > d["all" if n == "switch" else n]["joint_acc_p99_radps2"]]
    if all("no_foot_lock" in L[n] for n in names):
        locked = sum(L[n]["foot_locked_frames"] for n in names) / sum(L[n]["seconds"] * 50 for n in names)
        out += ["", f"The source removes foot sliding after the decoder: its foot lock (`cvae_motion.FootLock`) pins the "
                "root's horizontal motion to the feet that are on the floor (ankle within 0.01 m of the data's floor height, "
                f"fading out by 0.03 m; its own leg kinematics, exported from the same model), in {100 * locked:.0f} % of the "
                "frames here. The same rollouts without it (the decoder's own root velocity; same seeds, so the motions "
                "part after the first contact):", "",
                "| motion | sliding mean m/s (gen / data) | sliding p95 m/s (gen / data) | sliding > 0.2 m/s (gen / data) | travel (m) |",
                "|---|---:|---:|---:|---:|"]
        for n in names:
            r, b = L[n]["no_foot_lock"], d["all" if n == "switch" else n]
            out.append(f"| {n} | {_f(r['slide_mean_mps'])} / {_f(b['slide_mean_mps'])} | {_f(r['slide_p95_mps'])} / {_f(b['slide_p95_mps'])} | "
                       f"{_f(None if r['slide_over_0p2_share'] is None else 100 * r['slide_over_0p2_share'], '.1f')} % / "
                       f"{_f(None if b['slide_over_0p2_share'] is None else 100 * b['slide_over_0p2_share'], '.1f')} % | {r['travel_m']:.1f} |")
    out += ["", "Against the issue's bar (no foot sliding or velocity spikes beyond the training data's): sliding mean above "
            f"the data's: {', '.join(over_mean) if over_mean else 'none'}; sliding p95 above the data's: "
            f"{', '.join(over) if over else 'none'}; joint acceleration p99 or max above the data's: "
            f"{', '.join(spikes) if spikes else 'none'}. " + slow_sentence, "",
            "How far the root goes (its speed along its path, and the net displacement per second from start to end, "
            "against the same class's training clips):", "",
            "| motion | travel in the rollout (m) | root speed m/s (gen / data) | net displacement m/s (gen / data) | root height range (m) | largest tilt (rad) |",
            "|---|---:|---:|---:|---:|---:|"]
    for n in names:
        r, b = L[n], d["all" if n == "switch" else n]
        out.append(f"| {n} | {r['travel_m']:.1f} | {r['root_speed_mps']:.2f} / {b['root_speed_mps']:.2f} | "
                   f"{r['root_net_speed_mps']:.3f} / {b['root_net_speed_mps']:.3f} | "
                   f"{r['root_z_range_m'][0]:.2f} - {r['root_z_range_m'][1]:.2f} | {r['max_tilt_rad']:.2f} |")
    walk, dwalk = L["walk"], d["walk"]
    out += ["", f"The generated walk and run do not travel as the data does: from a still start the walk covers "
            f"{walk['travel_m']:.1f} m in {walk['seconds']:.0f} s (net {walk['root_net_speed_mps']:.3f} m/s against the walk "
            f"clips' {dwalk['root_net_speed_mps']:.2f} m/s)."]
    t = res.get("tracking")
    out += ["", "## Tracking: the twin under the tracker follows the generated motion", ""]
    if not t:
        out += ["Not run (no tracker or no exbody binary when the report was made).", ""]
    else:
        out += [f"`{t['command']}`: each generated file played once as an episode in the twin by `{t['policy']}` (the "
                "ExBody2 protocol of `exbody eval`: the twin starts at rest in the first frame; the episode ends at a fall "
                "or at the end). Compared with the **same tracker on the shared mocap clips of the same class** "
                + (f"(`{t['baseline']['file']}`, twin, {t['baseline']['loops_per_clip']} loops a clip; the switch row with all classes)" if t.get("baseline") else "(no baseline for this policy)")
                + ". MPKPE and MPJPE as `exbody eval` defines them (heading frame at the pelvis; 23 joints).", "",
                "| motion | falls (episodes) | first fall | tracked s | MPKPE (m) | MPJPE (rad) | E_vel (m/s) | tracker on mocap: falls / episodes | MPKPE | MPJPE | E_vel |",
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        base = (t.get("baseline") or {}).get("by_class", {})
        allb = None
        if base:
            steps = {k: v["tracked_secs"] for k, v in base.items()}
            tot = sum(steps.values())
            allb = {"falls": sum(v["falls"] for v in base.values()), "loops": sum(v["loops"] for v in base.values()),
                    **{m_: sum(v[m_] * steps[k] for k, v in base.items()) / tot for m_ in ("mpkpe_m", "mpjpe_rad", "e_vel_mps")}}
        for n in names:
            r = t["by_label"].get(n)
            if r is None:
                out.append(f"| {n} | not run | | | | | | | | | |")
                continue
            b = allb if n == "switch" else base.get(n)
            bt = (f"{b['falls']} / {b['loops']} | {_f(b['mpkpe_m'], '.4f')} | {_f(b['mpjpe_rad'], '.4f')} | {_f(b['e_vel_mps'], '.3f')}"
                  if b else "- | - | - | -")
            out.append(f"| {n} | {r['falls']} ({r['loops']}) | {_f(r['first_fall_secs'], '.2f', 'none')}{' s' if r['first_fall_secs'] is not None else ''} | "
                       f"{r['tracked_secs']:.1f} of {r['clip_secs']:.1f} | {_f(r['mpkpe_m'], '.4f')} | {_f(r['mpjpe_rad'], '.4f')} | {_f(r['e_vel_mps'], '.3f')} | {bt} |")
        fell = [n for n in names if t["by_label"].get(n, {}).get("falls")]
        fell_txt = ", ".join(f"{n} at {t['by_label'][n]['first_fall_secs']:.1f} s" for n in fell) if fell else "none"
        out += ["", f"Falls: {fell_txt} "
                f"(of {len(names)} generated motions, {sum(L[n]['seconds'] for n in names):.0f} s in all).", ""]
    if config:
        fv = config.get("final_validation", {})
        excl = config.get("excluded", {})
        out += ["## The model and its training", "",
                f"Encoder and decoder MLPs of {config['hidden']} units (ELU), z at every decoder layer, a "
                f"{'learned conditional prior (MLP of ' + str(max(32, config['hidden'] // 2)) + ' units)' if config.get('prior', 'standard') == 'learned' else 'standard normal prior'}; "
                f"{config['parameters']} parameters, {config['decoder_parameters']} in the exported graph (prior and decoder). {config['steps']} steps of {config['batch']} "
                f"sequences of {config['sequence_frames']} frames ({config['chunks']} chunks of {config['w']} after {config['k']}), "
                f"Adam lr {config['lr']} (cosine to 10 %), beta {config['beta']} (warm-up {config['beta_warmup']} steps), free bits "
                f"{config['free_bits']} nats a dimension, smoothness weight {config['smooth']}, scheduled sampling to "
                f"{config['sched_max']} between {config['sched'][0]:.0%} and {config['sched'][1]:.0%} of the run, mirror "
                f"{'on' if config['mirror'] else 'off'}, class weights count^-{config['label_power']}. Clips: "
                + ", ".join(f"{l} {config['clip_counts']['train'][l]}" for l in LABELS) + " for training; "
                + ", ".join(f"{l} {config['clip_counts']['held'][l]}" for l in LABELS) + " held out (the generalist's held-out list); "
                f"{len(excl)} left out because more than {config.get('max_unstable', 0.1):.0%} of their frames are fallen by the "
                "twin's rule (" + ", ".join(sorted(excl)) + f"). The clips' root path and heading smoothed over "
                f"{config.get('smooth_root', 1)} ticks. "
                f"Held out at the end: teacher-forced reconstruction {fv.get('val_recon', float('nan')):.4f} (normalised MSE), "
                f"KL {fv.get('val_kl_nats', float('nan')):.1f} nats, free rollout with z = 0 over "
                f"{len(fv.get('val_rollout_recon', []))} chunks: "
                + ", ".join(f"{x:.3f}" for x in fv.get("val_rollout_recon", [])) + ". Training config: `train_config.json`.", ""]
    minutes = f"{config['train_minutes']:.0f} minutes of motion, mirrored" if config and "train_minutes" in config else "a few minutes of motion"
    out += ["## Caveats", "",
            f"- The training clips are few ({minutes}) and each carries one label: the model has never seen a transition "
            "between labels, so a label switch is an extrapolation (the *switch* row measures it).",
            "- The tracking check is one episode per motion in the twin; MuJoCo was not run.",
            "- Foot contact is a height threshold on the ankle link, not a contact model; the same rule is applied to the data.", ""]
    return "\n".join(out)


def report_files(out: Path) -> None:
    out = Path(out)
    res = json.loads((out / "report.json").read_text())
    cfg_path = out / "train_config.json"
    config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else None
    (out / "REPORT.md").write_text(render(res, config))
    print(f"wrote {out / 'REPORT.md'}", flush=True)


# ---- command line ------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    clips_default = [os.environ.get("EXBODY_TRAIN_CLIPS", str(CACHE / "train-clips"))]

    def common(q):
        q.add_argument("--clips", nargs="+", default=clips_default, help=".exmotion files or folders")
        q.add_argument("--out", type=Path, default=DEFAULT_OUT)
        q.add_argument("--ckpt-dir", type=Path, default=CACHE / "cvae-run", help="checkpoints (not committed)")
        q.add_argument("--holdout-list", type=Path, default=DEFAULT_HOLDOUT)

    def train_args(q):
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--threads", type=int, default=1)
        q.add_argument("--k", type=int, default=10, help="condition frames")
        q.add_argument("--w", type=int, default=8, help="predicted frames")
        q.add_argument("--z-dim", type=int, default=24)
        q.add_argument("--hidden", type=int, default=256)
        q.add_argument("--prior", choices=["learned", "standard"], default="learned",
                       help="p(z | condition) learned (its mean and spread in the exported graph) or N(0, I)")
        q.add_argument("--chunks", type=int, default=6, help="chunks rolled per training sequence (scheduled sampling)")
        q.add_argument("--steps", type=int, default=3000)
        q.add_argument("--batch", type=int, default=128)
        q.add_argument("--lr", type=float, default=1e-3)
        q.add_argument("--beta", type=float, default=0.5, help="KL weight (KL per chunk value, as the reconstruction)")
        q.add_argument("--beta-warmup", type=int, default=500, help="steps of the linear KL warm-up")
        q.add_argument("--free-bits", type=float, default=0.05, help="nats a latent dimension counts at least")
        q.add_argument("--smooth", type=float, default=0.1, help="weight of the second-difference penalty")
        q.add_argument("--sched", type=lambda s: [float(v) for v in s.split(",")], default=[0.1, 0.6],
                       help="scheduled sampling ramps between these fractions of the run")
        q.add_argument("--sched-max", type=float, default=1.0)
        q.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True)
        q.add_argument("--label-power", type=float, default=0.5, help="class weight count^-p")
        q.add_argument("--noise", type=float, default=0.0, help="condition noise (normalised units)")
        q.add_argument("--std-floor", type=float, default=1e-2)
        q.add_argument("--smooth-root", type=int, default=5,
                       help="smooth the clips' root path and heading over this many ticks before taking the features (1: off)")
        q.add_argument("--max-unstable", type=float, default=0.1,
                       help="leave out clips with more than this share of frames fallen by the twin's rule")
        q.add_argument("--val-size", type=int, default=1024)
        q.add_argument("--val-every", type=int, default=250)
        q.add_argument("--log-every", type=int, default=50)
        q.add_argument("--ckpt-every", type=int, default=250)
        q.add_argument("--resume", action="store_true", help="continue from --ckpt-dir/checkpoint.pt up to --steps")
        q.add_argument("--stop-at", type=int, default=None, help="stop (with a checkpoint) at this step of a --steps run")

    def eval_args(q):
        q.add_argument("--seconds", type=float, default=60.0, help="generated per label")
        q.add_argument("--switch-seconds", type=float, default=10.0, help="per label of the switch rollout")
        q.add_argument("--temperature", type=float, default=0.7, help="z noise scale (the source's default)")
        q.add_argument("--eval-seed", dest="seed_eval", type=int, default=0)
        q.add_argument("--work-dir", type=Path, default=CACHE / "cvae-eval", help="the generated clips and eval.json")
        q.add_argument("--no-tracking", action="store_true")

    q = sub.add_parser("train", help="train (checkpoints, resume)")
    common(q)
    train_args(q)
    q = sub.add_parser("export", help="the ONNX decoder and cvae.toml from the checkpoint")
    common(q)
    q = sub.add_parser("eval", help="60 s a label: statistics and tracking -> report.json, REPORT.md")
    common(q)
    eval_args(q)
    q = sub.add_parser("report", help="REPORT.md from report.json alone")
    q.add_argument("--out", type=Path, default=DEFAULT_OUT)
    q = sub.add_parser("all", help="train, export, eval")
    common(q)
    train_args(q)
    eval_args(q)
    args = p.parse_args(argv)
    if hasattr(args, "seed_eval"):
        eval_seed = args.seed_eval
    if args.cmd in ("train", "all"):
        train(args)
    if args.cmd in ("export", "all"):
        export(args)
    if args.cmd in ("eval", "all"):
        args.seed = eval_seed
        evaluate(args)
    if args.cmd == "report":
        report_files(args.out)


if __name__ == "__main__":
    main()
