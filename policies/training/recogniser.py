#!/usr/bin/env python3
"""The action recogniser: which kind of motion the reference is doing, for policy selection when
the source carries no label (webcam, VR). A small MLP over a sliding window of the retargeted G1
reference, exported to ONNX and run by the server every 5th tick of its 50 Hz loop (10 Hz).

Feature contract "exbody-recogniser-v1" (the server computes exactly this; tests/golden/recogniser_v1.json
has a reference with its windows and the committed model's outputs):

Per 50 Hz tick u of the reference: root position p_u [3] (m, world, z up), root quaternion
q_u = (w, x, y, z) [4] (world from pelvis, unit), the 23 joint positions j_u [rad] in the ExBody2
order (`clips.NUM_JOINTS`, the order of the clip table). Any tick before 0 reads tick 0 (the first
frame repeated backwards), so the features of u <= 0 are those of tick 0. With L = 5 ticks
(0.1 s) and u' = max(u - L, 0), the 31 values of sample u, in this order:

  [0:23]   j_u
  [23]     p_u.z
  [24:27]  v = (p_u - p_u') / 0.1 in the heading frame of u:
           (cos psi_u vx + sin psi_u vy, -sin psi_u vx + cos psi_u vy, vz),
           psi_u = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)) of q_u
  [27]     yaw rate wrap(psi_u - psi_u') / 0.1, wrap(a) = (a + pi) mod 2 pi - pi into [-pi, pi)
           (mod the floored remainder)
  [28:31]  projected gravity R(q_u)^T (0, 0, -1)
           = (-2 (x z - w y), -2 (y z + w x), -(1 - 2 (x^2 + y^2)))

The window at tick t is the 20 samples u = t - 95, t - 90, ..., t - 5, t (oldest first),
flattened sample-major: 620 float32 values (value k of sample i at index 31 i + k). ONNX input
`window` [batch, 620], output `probs` [batch, 6], a softmax over LABELS (walk, run, dance, jump,
squat, other: every other motion-library label); the input normalisation is inside the graph.
Computed here in float64, then cast to float32.

Training (`train`): the labelled `.exmotion` clips (`./dev train-data`) tabulated at 50 Hz as
the server plays them (`clips.tabulate`), one window per tick 0 .. ticks of each clip. Held out
by clip: the generalist's held-out list (policies/exbody2_generalist/clips.txt, `--holdout-list`),
so the recogniser is scored on clips no shipped policy trained on. The other clips are dealt by
class into `--folds` cross-validation folds (seeded); the out-of-fold decisions choose the epoch
count (the best mean class recall) and the confidence threshold; then the model is fitted on all
the training clips for that many epochs and exported (`clips.txt` lists the split and folds).
Class-balanced cross-entropy, AdamW, dropout, input noise; optional left/right mirror
augmentation (the G1 is mirror symmetric about its sagittal plane: `mirror_features`), clip
speed augmentation and per-clip weighting. One CPU thread.

Evaluation (`eval`): the held-out clips, decisions at every 5th tick (0, 5, 10, ...) as the
server makes them: window-level accuracy per class, clip-level majority vote, the confusion
matrix; latency: every ordered pair (A, B) of held-out clips of different classes stitched (A
looped to at least 2 s, then B looped to 3 s, each piece turned about z and moved so that it
starts where and facing the way the previous one ended; the variant moved only, not turned, is
reported too), the time from the seam to the first decision whose argmax is B's class with
probability >= the manifest's threshold. Writes `eval.json`; `report` renders EVAL.md and the
confusion PNG from that JSON alone.

  python policies/training/recogniser.py train --clips ~/.cache/exbody/train-clips --out policies/recogniser
  python policies/training/recogniser.py eval --clips ~/.cache/exbody/train-clips --model policies/recogniser
  python policies/training/recogniser.py all ...      # both

The feature functions need numpy only; torch and onnxruntime are imported by the stages that
use them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
REPO = HERE.parents[1]

FORMAT = "exbody-recogniser-v1"
LABELS = ("walk", "run", "dance", "jump", "squat", "other")
CONTROL_HZ = 50.0
NUM_JOINTS = 23
LAG_TICKS = 5            # velocity and yaw rate over 5 ticks
LAG_SECS = LAG_TICKS / CONTROL_HZ
STRIDE_TICKS = 5         # between the window's samples, and between decisions
SAMPLES = 20
SAMPLE_FEATURES = NUM_JOINTS + 1 + 3 + 1 + 3
WINDOW = SAMPLES * SAMPLE_FEATURES
SPAN_TICKS = (SAMPLES - 1) * STRIDE_TICKS
INPUT, OUTPUT = "window", "probs"
DEFAULT_HOLDOUT = REPO / "policies" / "exbody2_generalist" / "clips.txt"
LATENCY_HORIZON_SECS = 3.0
LEAD_IN_TICKS = 100      # A plays at least this long before the seam (the window and its lag inside A)


def label_class(label: str) -> int:
    """The output index of a motion-library label (anything not named is `other`)."""
    return LABELS.index(label) if label in LABELS else LABELS.index("other")


# ---- the feature contract ----------------------------------------------------------------------


@dataclass
class Reference:
    """A reference as the loop sees it, one row per 50 Hz tick (`clips.ClipTable` has the same
    fields)."""

    root_pos: np.ndarray   # [N, 3]
    root_quat: np.ndarray  # [N, 4] wxyz
    joints: np.ndarray     # [N, 23]


from rotations import projected_gravity, wrap_to_pi, yaw_of  # noqa: E402,F401  (one definition, shared with the CVAE)


def tick_features(root_pos: np.ndarray, root_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """[N, 31] float64: the sample of every tick 0 .. N-1 (see the module doc)."""
    p = np.asarray(root_pos, dtype=np.float64)
    q = np.asarray(root_quat, dtype=np.float64)
    j = np.asarray(joints, dtype=np.float64)
    n = len(p)
    if not (p.shape == (n, 3) and q.shape == (n, 4) and j.shape == (n, NUM_JOINTS) and n > 0):
        raise ValueError(f"reference arrays {p.shape} {q.shape} {j.shape}: want [N,3] [N,4] [N,{NUM_JOINTS}]")
    prev = np.maximum(np.arange(n) - LAG_TICKS, 0)
    yaw = yaw_of(q)
    d = (p - p[prev]) / LAG_SECS
    c, s = np.cos(yaw), np.sin(yaw)
    v = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
    yaw_rate = wrap_to_pi(yaw - yaw[prev]) / LAG_SECS
    return np.concatenate([j, p[:, 2:3], v, yaw_rate[:, None], projected_gravity(q)], axis=1)


def window_rows(ticks: np.ndarray) -> np.ndarray:
    """[K, 20] the ticks of each window's samples, oldest first, clamped at 0."""
    ticks = np.asarray(ticks, dtype=np.int64).reshape(-1)
    return np.maximum(ticks[:, None] - SPAN_TICKS + STRIDE_TICKS * np.arange(SAMPLES)[None, :], 0)


def windows_from_samples(samples: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """[K, 620] float32 windows at `ticks` from the per-tick samples of `tick_features`."""
    ticks = np.asarray(ticks, dtype=np.int64).reshape(-1)
    if len(ticks) and (ticks.min() < 0 or ticks.max() >= len(samples)):
        raise ValueError(f"window ticks {ticks.min()}..{ticks.max()} outside the reference's 0..{len(samples) - 1}")
    return samples[window_rows(ticks)].reshape(len(ticks), WINDOW).astype(np.float32)


def window_features_batch(table, ticks) -> np.ndarray:
    """[K, 620] float32: the windows at `ticks` of a reference (`Reference` or `clips.ClipTable`)."""
    return windows_from_samples(tick_features(table.root_pos, table.root_quat, table.joints), ticks)


def window_features(table, t: int) -> np.ndarray:
    """[620] float32: the window at tick t."""
    return window_features_batch(table, np.array([t]))[0]


# Left/right mirror about the sagittal (x-z) plane. The G1's left and right joints share their
# axes (URDF), so a mirrored pose swaps the sides and negates the roll and yaw joints; the root
# mirrors y: lateral velocity, yaw rate and gravity's y change sign.
_SWAP = list(range(6, 12)) + list(range(0, 6)) + [12, 13, 14] + list(range(19, 23)) + list(range(15, 19))
_LEG_SIGN = [1, -1, -1, 1, 1, -1]      # hip pitch, roll, yaw, knee, ankle pitch, roll
_ARM_SIGN = [1, -1, -1, 1]             # shoulder pitch, roll, yaw, elbow
_JOINT_SIGN = _LEG_SIGN * 2 + [-1, -1, 1] + _ARM_SIGN * 2   # waist yaw, roll, pitch
MIRROR_INDEX = np.array(_SWAP + [23, 24, 25, 26, 27, 28, 29, 30])
MIRROR_SIGN = np.array(_JOINT_SIGN + [1, 1, -1, 1, -1, 1, -1, 1], dtype=np.float64)


def mirror_features(x: np.ndarray) -> np.ndarray:
    """Samples ([..., 31]) or windows ([..., 620]) of the mirrored motion."""
    x = np.asarray(x)
    shape = x.shape
    s = x.reshape(*shape[:-1], -1, SAMPLE_FEATURES)
    return (s[..., MIRROR_INDEX] * MIRROR_SIGN).astype(x.dtype).reshape(shape)


def mirror_reference(ref) -> Reference:
    """The mirrored motion itself (y negated, q -> (w, -x, y, -z), joints swapped and signed)."""
    q = np.asarray(ref.root_quat, dtype=np.float64) * np.array([1.0, -1.0, 1.0, -1.0])
    p = np.asarray(ref.root_pos, dtype=np.float64) * np.array([1.0, -1.0, 1.0])
    j = np.asarray(ref.joints, dtype=np.float64)[:, _SWAP] * np.array(_JOINT_SIGN, dtype=np.float64)
    return Reference(p, q, j)


# ---- clips, splits and stitching ---------------------------------------------------------------


def played(table) -> Reference:
    """The rows the loop plays of a clip played once: ticks 0 .. ticks (the table's last row is
    the one-tick look-ahead past the end)."""
    n = table.ticks + 1
    return Reference(np.asarray(table.root_pos[:n], dtype=np.float64), np.asarray(table.root_quat[:n], dtype=np.float64),
                     np.asarray(table.joints[:n], dtype=np.float64))


def continued(ref: Reference, end_pos: np.ndarray, end_yaw: float | None) -> Reference:
    """`ref` moved so that its first root xy is `end_pos`'s xy and, unless `end_yaw` is None,
    turned about z (about its first root position) so that its first heading is `end_yaw`."""
    dyaw = 0.0 if end_yaw is None else float(wrap_to_pi(end_yaw - yaw_of(ref.root_quat[0])))
    c, s = math.cos(dyaw), math.sin(dyaw)
    rel = ref.root_pos - np.array([ref.root_pos[0, 0], ref.root_pos[0, 1], 0.0])
    pos = np.stack([c * rel[:, 0] - s * rel[:, 1] + end_pos[0], s * rel[:, 0] + c * rel[:, 1] + end_pos[1], rel[:, 2]], axis=-1)
    hw, hz = math.cos(dyaw / 2.0), math.sin(dyaw / 2.0)
    w, x, y, z = ref.root_quat.T
    # (hw, 0, 0, hz) * q
    quat = np.stack([hw * w - hz * z, hw * x - hz * y, hw * y + hz * x, hw * z + hz * w], axis=-1)
    return Reference(pos, quat, ref.joints.copy())


def concat(parts: list[Reference], align_yaw: bool = True) -> Reference:
    """The parts played one after another, each continuing where the previous ended (see
    `continued`); the first stays where it is."""
    out = [parts[0]]
    for r in parts[1:]:
        prev = out[-1]
        out.append(continued(r, prev.root_pos[-1], float(yaw_of(prev.root_quat[-1])) if align_yaw else None))
    return Reference(*(np.concatenate([getattr(r, k) for r in out]) for k in ("root_pos", "root_quat", "joints")))


def looped(ref: Reference, min_rows: int) -> list[Reference]:
    """`ref` repeated (as the server's looping clip player would) until at least `min_rows`."""
    return [ref] * max(1, -(-min_rows // len(ref.joints)))


def read_split(path: Path) -> dict[str, list[tuple[str, str]]]:
    """`clips.txt` of a recogniser run (`<split>\t<name>\t<label>[\t<fold>]` lines, split train
    or held): split -> [(name, label)]."""
    out: dict[str, list[tuple[str, str]]] = {"train": [], "held": []}
    for ln in Path(path).read_text().splitlines():
        if ln and not ln.startswith("#"):
            split, name, label = ln.split("\t")[:3]
            out[split].append((name, label))
    return out


def held_names(path: Path) -> set[str]:
    """The `held\\t<name>\\t...` names of a clips.txt (the generalist's, or a recogniser run's)."""
    return {ln.split("\t")[1] for ln in Path(path).read_text().splitlines() if ln.startswith("held\t")}


def load_tables(clip_dir: list[str | Path]) -> dict[str, object]:
    """name -> ClipTable for every `.exmotion` under the given files or folders."""
    from clips import find_clips, read_exmotion, tabulate

    return {p.stem: tabulate(read_exmotion(p), CONTROL_HZ) for p in find_clips(clip_dir)}


def clip_windows(table, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(windows [K, 620], ticks [K]) at ticks 0, every, 2 every, ... <= the clip's last tick."""
    ref = played(table)
    ticks = np.arange(0, len(ref.joints), every)
    return window_features_batch(ref, ticks), ticks


# ---- the model (torch, imported lazily) --------------------------------------------------------


def _torch():
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    return torch


def build_model(mean: np.ndarray, std: np.ndarray, hidden: list[int], dropout: float, arch: str = "mlp"):
    """Normalise (constants in the graph), then logits: `mlp` on the 620 values, or `tcn`: the
    window as 20 samples of 31, a per-sample layer (hidden[0]) and two temporal convolutions
    (hidden[1], kernel 5), mean and max over time, a linear layer. `probs_model` adds the softmax."""
    torch = _torch()
    nn = torch.nn

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
            self.register_buffer("inv_std", torch.as_tensor(1.0 / std, dtype=torch.float32))
            if arch == "mlp":
                layers, d = [], WINDOW
                for h in hidden:
                    layers += [nn.Linear(d, h), nn.ReLU(), nn.Dropout(dropout)]
                    d = h
                layers.append(nn.Linear(d, len(LABELS)))
                self.mlp = nn.Sequential(*layers)
            elif arch == "tcn":
                h0, h1 = hidden[0], hidden[-1]
                self.conv = nn.Sequential(
                    nn.Conv1d(SAMPLE_FEATURES, h0, 1), nn.ReLU(),
                    nn.Conv1d(h0, h1, 5, padding=2), nn.ReLU(), nn.Dropout(dropout),
                    nn.Conv1d(h1, h1, 5, padding=2), nn.ReLU(), nn.Dropout(dropout))
                self.head = nn.Linear(2 * h1, len(LABELS))
            else:
                raise ValueError(f"architecture {arch!r}: mlp or tcn")

        def forward(self, x):
            z = (x - self.mean) * self.inv_std
            if arch == "mlp":
                return self.mlp(z)
            h = self.conv(z.reshape(-1, SAMPLES, SAMPLE_FEATURES).transpose(1, 2))
            return self.head(torch.cat([h.mean(dim=2), h.amax(dim=2)], dim=1))

    return Net()


def probs_model(net):
    torch = _torch()

    class Probs(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, window):
            return torch.softmax(self.net(window), dim=-1)

    return Probs()


def predict_torch(net, x: np.ndarray, batch: int = 4096) -> np.ndarray:
    torch = _torch()
    net.eval()
    with torch.no_grad():
        out = [torch.softmax(net(torch.from_numpy(x[i:i + batch])), dim=-1).numpy() for i in range(0, len(x), batch)]
    net.train()
    return np.concatenate(out) if out else np.zeros((0, len(LABELS)), dtype=np.float32)


def onnx_session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def predict_onnx(sess, x: np.ndarray, batch: int = 8192) -> np.ndarray:
    out = [sess.run([OUTPUT], {INPUT: x[i:i + batch]})[0] for i in range(0, len(x), batch)]
    return np.concatenate(out) if out else np.zeros((0, len(LABELS)), dtype=np.float32)


# ---- training ----------------------------------------------------------------------------------


def load_clips(clip_dir: list[str | Path]) -> dict[str, object]:
    """name -> Clip for every `.exmotion` under the given files or folders."""
    from clips import find_clips, read_exmotion

    return {p.stem: read_exmotion(p) for p in find_clips(clip_dir)}


def speed_table(clip, speed: float):
    """The clip played `speed` times as fast by the 50 Hz loop (tabulated at 50 / speed Hz)."""
    from clips import tabulate

    return tabulate(clip, CONTROL_HZ / speed)


def dataset(clips: dict, names: list[str], every: int, speeds: list[float] = (1.0,), clip_power: float = 1.0):
    """(windows, class, weight, clip index into `names`) of the named clips, at each speed.
    Weights: each clip-at-a-speed weighs (its windows)^clip_power in all (1: every window alike),
    then each class present is scaled to the same total (class balance); mean weight 1."""
    xs, ys, ws, cs = [], [], [], []
    for i, n in enumerate(names):
        for s in speeds:
            x, _ = clip_windows(speed_table(clips[n], s), every)
            xs.append(x)
            ys.append(np.full(len(x), label_class(clips[n].label)))
            ws.append(np.full(len(x), float(len(x)) ** (clip_power - 1.0)))
            cs.append(np.full(len(x), i))
    x, y, w, c = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws), np.concatenate(cs)
    present = np.unique(y)
    for k in present:
        w[y == k] *= len(y) / (len(present) * w[y == k].sum())
    return x, y, w, c


def scores(probs: np.ndarray, y: np.ndarray) -> dict:
    """Window accuracy, per-class recall and their mean over the classes present."""
    pred = probs.argmax(1)
    recall = {LABELS[c]: float(np.mean(pred[y == c] == c)) for c in range(len(LABELS)) if np.any(y == c)}
    return {"accuracy": float(np.mean(pred == y)), "recall": recall, "balanced": float(np.mean(list(recall.values())))}


def choose_threshold(probs: np.ndarray, y: np.ndarray, precision: float) -> dict:
    """The smallest threshold on a 0.05 grid from 0.5 whose confident decisions (max prob >= it)
    are right at least `precision` of the time; else the grid's most precise."""
    rows = []
    for thr in np.round(np.arange(0.5, 0.951, 0.05), 2):
        ok = probs.max(1) >= thr
        prec = float(np.mean(probs[ok].argmax(1) == y[ok])) if ok.any() else 0.0
        rows.append({"threshold": float(thr), "precision": prec, "coverage": float(ok.mean())})
    hit = [r for r in rows if r["precision"] >= precision]
    best = hit[0] if hit else max(rows, key=lambda r: r["precision"])
    return {"chosen": best, "target_precision": precision, "grid": rows}


def fit(x, y, w, args, epochs: int, log, phase: str, val_x=None):
    """Trains a fresh model (seeded) for `epochs`. Returns (model, [validation probs per epoch])."""
    torch = _torch()
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    mean = x.mean(0).astype(np.float64)
    std = np.maximum(x.std(0).astype(np.float64), args.std_floor)
    net = build_model(mean, std, args.hidden, args.dropout, args.arch)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    loss_fn = torch.nn.CrossEntropyLoss(reduction="none")
    xt, yt, wt = torch.from_numpy(x), torch.from_numpy(y.astype(np.int64)), torch.as_tensor(w, dtype=torch.float32)
    idx = torch.as_tensor(np.tile(MIRROR_INDEX, SAMPLES) + np.repeat(np.arange(SAMPLES) * SAMPLE_FEATURES, SAMPLE_FEATURES))
    sign = torch.as_tensor(np.tile(MIRROR_SIGN, SAMPLES), dtype=torch.float32)
    noise = torch.as_tensor(std * args.noise, dtype=torch.float32)
    val_probs = []
    for epoch in range(1, epochs + 1):
        t0 = time.time()
        perm = torch.randperm(len(xt), generator=gen)
        total, count = 0.0, 0
        for k in range(0, len(perm), args.batch):
            b = perm[k:k + args.batch]
            xb, yb = xt[b], yt[b]
            if args.mirror:
                flip = torch.rand(len(b), generator=gen) < 0.5
                xb = torch.where(flip[:, None], xb[:, idx] * sign, xb)
            if args.noise > 0:
                xb = xb + torch.randn(xb.shape, generator=gen) * noise
            loss = (loss_fn(net(xb), yb) * wt[b]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
            count += len(b)
        line = {"phase": phase, "epoch": epoch, "loss": total / count, "secs": time.time() - t0}
        if val_x is not None:
            val_probs.append(predict_torch(net, val_x))
        log(line)
    return net, val_probs


def export_onnx(net, path: Path, check_x: np.ndarray) -> float:
    """Writes the ONNX (window [batch, 620] -> probs [batch, 6]) and returns the largest
    |onnxruntime - torch| on `check_x`."""
    import warnings

    torch = _torch()
    model = probs_model(net).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (torch.zeros(1, WINDOW),), str(path), input_names=[INPUT], output_names=[OUTPUT],
                          dynamic_axes={INPUT: {0: "batch"}, OUTPUT: {0: "batch"}}, opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = model(torch.from_numpy(check_x)).numpy()
    got = predict_onnx(onnx_session(path), check_x)
    return float(np.max(np.abs(got - ref)))


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def write_manifest(out: Path, n_train: int, n_held: int, threshold: float, hidden: list[int]) -> None:
    onnx = out / "recogniser.onnx"
    text = f'''# The action recogniser (policies/training/recogniser.py): which kind of motion the reference
# is doing, from a window of the retargeted G1 reference, for policy selection when the source
# has no label. MLP {WINDOW} -> {" -> ".join(map(str, hidden))} -> {len(LABELS)}, softmax, the input normalisation in the graph.
# The feature contract is in the module doc of policies/training/recogniser.py; EVAL.md has its
# held-out accuracy and latency.
# Made by: {" ".join(["policies/training/recogniser.py", *sys.argv[1:]])}
format = "{FORMAT}"
onnx = "recogniser.onnx"                # beside this file
sha256 = "{sha256(onnx)}"
input = "{INPUT}"                       # [batch, {WINDOW}] float32
output = "{OUTPUT}"                       # [batch, {len(LABELS)}] softmax, in the order of labels
labels = [{", ".join(f'"{l}"' for l in LABELS)}]
control_hz = {int(CONTROL_HZ)}
samples = {SAMPLES}                         # samples per window, oldest first
stride_ticks = {STRIDE_TICKS}                    # ticks between samples, and between decisions (10 Hz)
lag_ticks = {LAG_TICKS}                       # velocity and yaw rate over this many ticks
sample_features = {SAMPLE_FEATURES}
threshold = {threshold:.2f}                    # suggested confidence: act on argmax only when its probability >= this
clips = "clips.txt"                     # the training and held-out clips (split, name, label, fold)
training_clips = {n_train}
held_out_clips = {n_held}
'''
    (out / "recogniser.toml").write_text(text)


def make_folds(clips: dict, holdout: set[str], k: int, seed: int) -> dict[str, int]:
    """Each clip not held out -> a cross-validation fold 0..k-1: every class's clips shuffled
    (seeded) and dealt round the folds, each class starting where the last one stopped."""
    rng = np.random.default_rng(seed)
    rest = sorted(n for n in clips if n not in holdout)
    folds, at = {}, 0
    for c in range(len(LABELS)):
        names = [n for n in rest if label_class(clips[n].label) == c]
        for i in rng.permutation(len(names)):
            folds[names[i]] = at % k
            at += 1
    return folds


def train(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    clips = load_clips(args.clips)
    held = sorted(n for n in clips if n in held_names(args.holdout_list))
    folds = make_folds(clips, set(held), args.folds, args.seed)
    names = sorted(folds)
    with open(out / "clips.txt", "w") as f:
        f.write(f"# recogniser clips: split, name, label, cross-validation fold. held: the clips held out in "
                f"{_rel(args.holdout_list)}, never trained on; train: the rest, dealt into {args.folds} folds by class "
                f"(seed {args.seed}) to choose the epoch count and threshold; the exported model is fitted on all of them.\n")
        for n in names:
            f.write(f"train\t{n}\t{clips[n].label}\t{folds[n]}\n")
        for n in held:
            f.write(f"held\t{n}\t{clips[n].label}\n")
    log_f = open(out / "log.jsonl", "w")

    def log(line):
        line["time"] = time.time()
        log_f.write(json.dumps(line) + "\n")
        log_f.flush()
        print(f"[{line['phase']}] epoch {line['epoch']:3d} loss {line['loss']:.4f} ({line['secs']:.1f} s)", flush=True)

    # Cross-validation: out-of-fold decisions (every 5th tick, speed 1) of each epoch.
    oof_y, oof_p = [], [[] for _ in range(args.epochs)]
    for f in range(args.folds):
        tr = [n for n in names if folds[n] != f]
        va = [n for n in names if folds[n] == f]
        x, y, w, _ = dataset(clips, tr, args.every, args.speeds, args.clip_power)
        xv, yv, _, _ = dataset(clips, va, STRIDE_TICKS)
        print(f"fold {f}: {len(tr)} clips / {len(x)} windows, validation {len(va)} clips / {len(xv)} decisions", flush=True)
        _, probs = fit(x, y, w, args, args.epochs, log, f"fold{f}", val_x=xv)
        oof_y.append(yv)
        for e in range(args.epochs):
            oof_p[e].append(probs[e])
            s = scores(probs[e], yv)
            log_f.write(json.dumps({"phase": f"fold{f}", "epoch": e + 1, "val_balanced": s["balanced"], "val_recall": s["recall"]}) + "\n")
    yv = np.concatenate(oof_y)
    curve = [scores(np.concatenate(p), yv) for p in oof_p]
    for e, s in enumerate(curve):
        log_f.write(json.dumps({"phase": "cv", "epoch": e + 1, "balanced": s["balanced"], "accuracy": s["accuracy"], "recall": s["recall"]}) + "\n")
    best_epoch = int(np.argmax([s["balanced"] for s in curve])) + 1
    pv = np.concatenate(oof_p[best_epoch - 1])
    thr = choose_threshold(pv, yv, args.precision)
    print(f"cross-validation: best epoch {best_epoch}, {curve[best_epoch - 1]}; threshold {thr['chosen']}", flush=True)
    x, y, w, _ = dataset(clips, names, args.every, args.speeds, args.clip_power)
    net, _ = fit(x, y, w, args, best_epoch, log, "final")
    log_f.close()
    gap = export_onnx(net, out / "recogniser.onnx", x[:: max(1, len(x) // 4000)])
    print(f"exported {out / 'recogniser.onnx'}: |onnxruntime - torch| <= {gap:.2e}", flush=True)
    if gap > 1e-5:
        raise SystemExit(f"the ONNX differs from torch by {gap}")
    threshold = thr["chosen"]["threshold"]
    write_manifest(out, len(names), len(held), threshold, args.hidden)
    config = {k: (_rel(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"}
    count = lambda ns: {l: sum(label_class(clips[n].label) == c for n in ns) for c, l in enumerate(LABELS)}  # noqa: E731
    config.update({
        "format": FORMAT, "labels": list(LABELS), "clips_found": len(clips),
        "clip_counts": {"train": count(names), "held": count(held)}, "windows_final": len(x),
        "cv_best_epoch": best_epoch, "cv_at_best": curve[best_epoch - 1],
        "cv_balanced_by_epoch": [round(s["balanced"], 4) for s in curve],
        "threshold": thr, "onnx_vs_torch_max_abs": gap, "train_secs": round(time.time() - t_start, 1),
    })
    (out / "config.json").write_text(json.dumps(config, indent=1) + "\n")


# ---- evaluation --------------------------------------------------------------------------------


def load_manifest(model_dir: Path) -> dict:
    import tomllib

    m = tomllib.loads((Path(model_dir) / "recogniser.toml").read_text())
    if m.get("format") != FORMAT:
        raise SystemExit(f"{model_dir}/recogniser.toml: format {m.get('format')!r}, this code knows {FORMAT!r}")
    if tuple(m["labels"]) != LABELS:
        raise SystemExit(f"{model_dir}/recogniser.toml: labels {m['labels']}, this code has {list(LABELS)}")
    got = sha256(Path(model_dir) / m["onnx"])
    if got != m["sha256"]:
        raise SystemExit(f"{model_dir}/{m['onnx']}: sha256 {got}, the manifest says {m['sha256']}")
    return m


def percentile(x: list[float], q: float) -> float:
    """Nearest-rank percentile (inf counts as larger than everything)."""
    if not x:
        return float("nan")
    s = sorted(x)
    return s[max(0, math.ceil(q / 100.0 * len(s)) - 1)]


def clip_level(probs: np.ndarray) -> int:
    """Majority vote of the decisions' argmax; ties to the larger mean probability."""
    votes = np.bincount(probs.argmax(1), minlength=len(LABELS))
    tied = np.flatnonzero(votes == votes.max())
    return int(tied[np.argmax(probs.mean(0)[tied])])


def evaluate_clips(sess, tables: dict, names: list[str], threshold: float) -> dict:
    xs, spans, at = [], [], 0
    for n in names:
        x, _ = clip_windows(tables[n], STRIDE_TICKS)
        spans.append((at, len(x)))
        at += len(x)
        xs.append(x)
    probs = predict_onnx(sess, np.concatenate(xs))
    clips, conf = [], np.zeros((len(LABELS), len(LABELS)), dtype=int)
    for n, (start, k) in zip(names, spans):
        p = probs[start:start + k]
        c = label_class(tables[n].label)
        pred = p.argmax(1)
        np.add.at(conf, (np.full(k, c), pred), 1)
        confident = p.max(1) >= threshold
        clips.append({"name": n, "label": tables[n].label, "class": LABELS[c], "secs": tables[n].ticks / CONTROL_HZ,
                      "decisions": int(k), "window_accuracy": float(np.mean(pred == c)),
                      "confident_correct": float(np.mean(confident & (pred == c))),
                      "confident_wrong": float(np.mean(confident & (pred != c))),
                      "vote": LABELS[clip_level(p)], "vote_correct": bool(clip_level(p) == c),
                      "predicted": {LABELS[k2]: int(v) for k2, v in enumerate(np.bincount(pred, minlength=len(LABELS))) if v}})
    per_class = {}
    for c, l in enumerate(LABELS):
        cs = [r for r in clips if r["class"] == l]
        if not cs:
            continue
        d = sum(r["decisions"] for r in cs)
        per_class[l] = {
            "clips": len(cs), "decisions": d,
            "window_accuracy": float(conf[c, c] / d),
            "confident_correct": float(sum(r["confident_correct"] * r["decisions"] for r in cs) / d),
            "confident_wrong": float(sum(r["confident_wrong"] * r["decisions"] for r in cs) / d),
            "clip_vote_correct": sum(r["vote_correct"] for r in cs),
            "clip_vote_accuracy": float(np.mean([r["vote_correct"] for r in cs])),
        }
    return {"clips": clips, "per_class": per_class, "confusion": conf.tolist(),
            "window_accuracy": float(np.trace(conf) / conf.sum()),
            "balanced_window_accuracy": float(np.mean([v["window_accuracy"] for v in per_class.values()]))}


def latency(sess, tables: dict, names: list[str], threshold: float, align_yaw: bool) -> dict:
    """Every ordered pair (A, B) of different classes: A looped to >= LEAD_IN_TICKS rows, then B
    looped to > the horizon; decisions at every 5th tick of the stitched reference."""
    horizon = int(round(LATENCY_HORIZON_SECS * CONTROL_HZ))
    pairs, xs, meta = [], [], []
    for a in names:
        for b in names:
            ca, cb = label_class(tables[a].label), label_class(tables[b].label)
            if ca == cb:
                continue
            ra, rb = played(tables[a]), played(tables[b])
            pa = looped(ra, LEAD_IN_TICKS)
            seam = sum(len(r.joints) for r in pa)
            ref = concat(pa + looped(rb, horizon + 1), align_yaw)
            first = seam + (-seam) % STRIDE_TICKS
            ticks = np.arange(first, seam + horizon + 1, STRIDE_TICKS)
            xs.append(window_features_batch(ref, ticks))
            meta.append((a, b, cb, seam, ticks))
    probs = predict_onnx(sess, np.concatenate(xs))
    at = 0
    by_class: dict[str, list[float]] = {}
    for (a, b, cb, seam, ticks), x in zip(meta, xs):
        p = probs[at:at + len(x)]
        at += len(x)
        hit = np.flatnonzero((p.argmax(1) == cb) & (p[:, cb] >= threshold))
        arg = np.flatnonzero(p.argmax(1) == cb)
        secs = float((ticks[hit[0]] - seam) / CONTROL_HZ) if len(hit) else math.inf
        pairs.append({"a": a, "b": b, "b_class": LABELS[cb], "secs": secs,
                      "argmax_secs": float((ticks[arg[0]] - seam) / CONTROL_HZ) if len(arg) else math.inf})
        by_class.setdefault(LABELS[cb], []).append(secs)

    def summary(v: list[float]) -> dict:
        return {"pairs": len(v), "median_secs": percentile(v, 50), "p90_secs": percentile(v, 90),
                "never_fraction": float(np.mean([math.isinf(s) for s in v]))}

    return {"align_yaw": align_yaw, "threshold": threshold, "horizon_secs": LATENCY_HORIZON_SECS,
            "all": summary([r["secs"] for r in pairs]),
            "argmax_only": summary([r["argmax_secs"] for r in pairs]),
            "by_b_class": {l: summary(by_class[l]) for l in LABELS if l in by_class},
            "pairs": pairs}


def _json_safe(x):
    if isinstance(x, float) and math.isinf(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


def training_summary(model: Path) -> dict | None:
    """What config.json says of the model's choice (cross-validation on the training clips)."""
    path = Path(model) / "config.json"
    if not path.is_file():
        return None
    c = json.loads(path.read_text())
    keys = ("hidden", "dropout", "lr", "weight_decay", "epochs", "folds", "mirror", "noise", "speeds", "clip_power",
            "cv_best_epoch", "cv_at_best", "threshold", "train_secs", "windows_final")
    return {k: c[k] for k in keys if k in c}


def evaluate(args) -> dict:
    model = Path(args.model)
    m = load_manifest(model)
    split = read_split(model / m["clips"])
    tables = load_tables(args.clips)
    held = [n for n, _ in split["held"]]
    missing = [n for n in held + [n for n, _ in split["train"]] if n not in tables]
    if missing:
        raise SystemExit(f"clips of {model}/{m['clips']} not in {args.clips}: {missing[:10]} (./dev train-data makes them)")
    for n, label in split["held"]:
        if tables[n].label != label:
            raise SystemExit(f"{n}: labelled {tables[n].label} in the clips, {label} in {model}/{m['clips']}")
    sess = onnx_session(model / m["onnx"])
    thr = float(m["threshold"])
    res = {"format": FORMAT, "labels": list(LABELS), "threshold": thr, "onnx_sha256": m["sha256"],
           "model": _rel(model), "split_counts": {s: len(v) for s, v in split.items()},
           "training": training_summary(model),
           "held_out": evaluate_clips(sess, tables, held, thr)}
    if not args.no_training_clips:
        res["training_clips"] = {k: v for k, v in evaluate_clips(sess, tables, [n for n, _ in split["train"]], thr).items()
                                 if k != "clips"}
    if not args.no_latency:
        res["latency"] = latency(sess, tables, held, thr, align_yaw=True)
        res["latency_translation_only"] = latency(sess, tables, held, thr, align_yaw=False)
    res = _json_safe(res)
    out_json = Path(args.json) if args.json else model / "eval.json"
    out_json.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out_json}", flush=True)
    if not args.json:
        report_files(out_json, model / "EVAL.md", model / "confusion.png")
    return res


# ---- the report (from eval.json alone) ---------------------------------------------------------


def _secs(x) -> str:
    return "never" if x is None else f"{x:.2f} s"


def render(res: dict, png_name: str = "confusion.png") -> str:
    h = res["held_out"]
    out = ["# Action recogniser: evaluation", "",
           f"Generated by `policies/training/recogniser.py report` from `eval.json` (made by `recogniser.py eval`); "
           "do not edit by hand.", "",
           f"Model `{res['model']}/recogniser.onnx` (sha256 `{res['onnx_sha256'][:16]}...`), format `{res['format']}`, "
           f"confidence threshold {res['threshold']:.2f} (chosen by cross-validation on the training clips, below). "
           f"Clips: {res['split_counts']['train']} training clips, {res['split_counts']['held']} held out: the generalist's "
           "held-out list, clips no shipped policy and not this model trained on. Decisions at every 5th tick (10 Hz) "
           "from the clip's first tick (the earliest windows repeat the first frame), as the server makes them.", "",
           "## Held-out accuracy per class", "",
           "| class | clips | decisions | window accuracy | confident & right | confident & wrong | clips right by majority vote | decisions predicting it that are right |",
           "|---|---:|---:|---:|---:|---:|---:|---:|"]
    conf = np.array(h["confusion"])
    for l, v in h["per_class"].items():
        col = conf[:, LABELS.index(l)]
        prec = f"{100 * col[LABELS.index(l)] / col.sum():.1f} % of {col.sum()}" if col.sum() else "-"
        out.append(f"| {l} | {v['clips']} | {v['decisions']} | {100 * v['window_accuracy']:.1f} % | "
                   f"{100 * v['confident_correct']:.1f} % | {100 * v['confident_wrong']:.1f} % | "
                   f"{v['clip_vote_correct']} / {v['clips']} | {prec} |")
    out += ["", f"All held-out decisions: {100 * h['window_accuracy']:.1f} % right; the mean over classes "
            f"{100 * h['balanced_window_accuracy']:.1f} %. *Confident*: the top probability >= the threshold. The last "
            "column is the precision: of the decisions whose argmax is the class, the share of the class.", ""]
    specialist = [l for l in ("walk", "dance") if l in h["per_class"]]
    verdict = ", ".join(f"{l} {100 * h['per_class'][l]['window_accuracy']:.1f} % "
                        f"({'meets' if h['per_class'][l]['window_accuracy'] >= 0.8 else 'misses'} 80 %)" for l in specialist)
    out += [f"The issue's target (>= 80 % held out on every label a shipped specialist serves), window level: {verdict}.", ""]
    if "training_clips" in res:
        t = res["training_clips"]
        out += [f"For comparison, on the clips it was fitted on: {100 * t['window_accuracy']:.1f} % of decisions right "
                "(per class: " + ", ".join(f"{l} {100 * v['window_accuracy']:.1f} %" for l, v in t["per_class"].items()) + ").", ""]
    out += ["## Confusion matrix (held out, decisions; rows: true class, columns: predicted)", "",
            f"![confusion matrix]({png_name})", "",
            "| true \\ predicted | " + " | ".join(LABELS) + " |", "|---|" + "---:|" * len(LABELS)]
    for c, l in enumerate(LABELS):
        if conf[c].sum():
            out.append(f"| {l} | " + " | ".join(str(v) for v in conf[c]) + " |")
    out += ["", "## Held-out clips", "",
            "| clip | label | class | length | decisions | right | majority vote | predicted (decisions) |",
            "|---|---|---|---:|---:|---:|---|---|"]
    for r in h["clips"]:
        pred = ", ".join(f"{k} {v}" for k, v in sorted(r["predicted"].items(), key=lambda kv: -kv[1]))
        out.append(f"| {r['name']} | {r['label']} | {r['class']} | {r['secs']:.1f} s | {r['decisions']} | "
                   f"{100 * r['window_accuracy']:.0f} % | {r['vote']}{'' if r['vote_correct'] else ' (wrong)'} | {pred} |")
    t = res.get("training")
    if t:
        cv = t["cv_at_best"]
        thr = t["threshold"]["chosen"]
        out += ["", "## How the model was chosen (training clips only)", "",
                f"MLP 620 -> {' -> '.join(map(str, t['hidden']))} -> 6, dropout {t['dropout']}, AdamW lr {t['lr']} "
                f"(weight decay {t['weight_decay']}), class-balanced cross-entropy, mirror augmentation "
                f"{'on' if t['mirror'] else 'off'}, input noise {t['noise']} std, clip speeds {t['speeds']}, clip weight "
                f"power {t['clip_power']}; {t['windows_final']} training windows. The epoch count ({t['cv_best_epoch']} of "
                f"{t['epochs']}) is the best mean class recall of the {t['folds']}-fold cross-validation over the training "
                f"clips (folds by clip); there: {100 * cv['balanced']:.1f} % mean class recall ("
                + ", ".join(f"{l} {100 * v:.1f} %" for l, v in cv["recall"].items())
                + ")."]
        target = t["threshold"]["target_precision"]
        there = f"{100 * thr['precision']:.1f} % right, {100 * thr['coverage']:.1f} % of decisions confident"
        if thr["precision"] >= target:
            out[-1] += (f" The threshold {thr['threshold']:.2f} is the lowest on a 0.05 grid from 0.50 whose confident "
                        f"out-of-fold decisions were right >= {100 * target:.0f} % of the time (there: {there}).")
        else:
            out[-1] += (f" No threshold on the grid (0.50 to 0.95 by 0.05) made the confident out-of-fold decisions right "
                        f"{100 * target:.0f} % of the time; {thr['threshold']:.2f} is the most precise (there: {there}).")
    if "latency" in res:
        lat, lt = res["latency"], res.get("latency_translation_only")
        a = lat["all"]
        out += ["", "## Latency from a change of motion to the decision", "",
                f"Every ordered pair (A, B) of held-out clips of different classes ({a['pairs']} pairs): A played "
                f"from its start and looped to at least {LEAD_IN_TICKS / CONTROL_HZ:.0f} s, then B (looped to "
                f"{lat['horizon_secs']:.0f} s), each piece moved so that its first root xy is where the previous piece "
                "ended and turned about z to face the way it faced. The time from the seam (B's first tick) to the first "
                f"10 Hz decision whose argmax is B's class with probability >= {lat['threshold']:.2f}; *never*: not "
                f"within {lat['horizon_secs']:.0f} s. Percentiles are nearest-rank over all pairs, never counted as longer "
                "than any time.", "",
                "| B's class | pairs | median | p90 | never within 3 s |", "|---|---:|---:|---:|---:|",
                f"| **all** | {a['pairs']} | {_secs(a['median_secs'])} | {_secs(a['p90_secs'])} | {100 * a['never_fraction']:.1f} % |"]
        for l, v in lat["by_b_class"].items():
            out.append(f"| {l} | {v['pairs']} | {_secs(v['median_secs'])} | {_secs(v['p90_secs'])} | {100 * v['never_fraction']:.1f} % |")
        g = lat["argmax_only"]
        out += ["", f"Without the threshold (first decision whose argmax is B's class): median {_secs(g['median_secs'])}, "
                f"p90 {_secs(g['p90_secs'])}, never {100 * g['never_fraction']:.1f} %."]
        if lt:
            b = lt["all"]
            out += [f"B moved only (its first root xy at A's last, not turned; a heading jump at the seam then enters "
                    f"the yaw rate of one sample, which stays in the window for 1.9 s): median {_secs(b['median_secs'])}, "
                    f"p90 {_secs(b['p90_secs'])}, never {100 * b['never_fraction']:.1f} %."]
    out += ["", "## Caveats", "",
            "- Held out by clip, not by performer: many CMU clips come from one session of one subject (subject 16's "
            "walks and runs, 105's jumps), so held-out clips resemble training clips more than a new person would.",
            "- squat and other have one held-out clip each (14_20 and 06_14 here); their numbers are one clip's.",
            "- The windows are of the retargeted mocap reference; a live source (webcam) gives a noisier one, which "
            "this evaluation does not measure.", ""]
    return "\n".join(out)


def plot_confusion(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conf = np.array(res["held_out"]["confusion"], dtype=float)
    rows = [c for c in range(len(LABELS)) if conf[c].sum()]
    norm = conf[rows] / conf[rows].sum(1, keepdims=True)
    fig, ax = plt.subplots(figsize=(6.4, 0.6 * len(rows) + 1.6))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i, c in enumerate(rows):
        for k in range(len(LABELS)):
            if conf[c, k]:
                ax.text(k, i, f"{100 * norm[i, k]:.0f}%\n({int(conf[c, k])})", ha="center", va="center", fontsize=8,
                        color="white" if norm[i, k] > 0.5 else "black")
    ax.set_xticks(range(len(LABELS)), LABELS)
    ax.set_yticks(range(len(rows)), [LABELS[c] for c in rows])
    ax.set_xlabel("predicted")
    ax.set_ylabel("true (held-out clips)")
    ax.set_title(f"recogniser, held-out decisions ({int(conf.sum())})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_files(json_path: Path, md_path: Path, png_path: Path) -> None:
    res = json.loads(Path(json_path).read_text())
    plot_confusion(res, png_path)
    Path(md_path).write_text(render(res, png_path.name))
    print(f"wrote {md_path} and {png_path}", flush=True)


# ---- the golden file for the server's implementation -------------------------------------------


def golden(args) -> None:
    """A reference (the first `--rows` ticks of each of `--clip`, stitched as the latency
    evaluation stitches, and turned so that its heading swings about pi) with the windows and
    the committed model's outputs at some ticks: what the server's feature code and ONNX run
    are checked against."""
    tables = load_tables(args.clips)
    parts = []
    for name in args.clip.split(","):
        r = played(tables[name])
        n = min(args.rows, len(r.joints))
        parts.append(Reference(r.root_pos[:n], r.root_quat[:n], r.joints[:n]))
    ref = concat(parts)
    # The yaw wraps inside the windows (the wrap is part of the contract).
    yaw = np.unwrap(yaw_of(ref.root_quat))
    ref = continued(ref, ref.root_pos[0], float(yaw[0] + math.pi - (yaw.max() + yaw.min()) / 2))
    n = len(ref.joints)
    ticks = sorted({t for t in (0, 3, 5, 50, 94, 95, 96, *range(100, n, 5), n - 1) if 0 <= t < n})
    x = window_features_batch(ref, ticks)
    model = Path(args.model)
    m = load_manifest(model)
    probs = predict_onnx(onnx_session(model / m["onnx"]), x)
    out = {"format": FORMAT, "clips": args.clip.split(","), "rows_per_clip": args.rows, "onnx_sha256": m["sha256"],
           "labels": list(LABELS),
           "note": "root_pos, root_quat (wxyz) and joints per 50 Hz tick (the clips' first rows, stitched and turned); "
                   "windows[k] is the window at ticks[k]; probs the committed ONNX's output on it",
           "root_pos": ref.root_pos.round(9).tolist(), "root_quat": ref.root_quat.round(9).tolist(),
           "joints": ref.joints.round(9).tolist(), "ticks": ticks,
           "windows": x.astype(float).round(7).tolist(), "probs": probs.astype(float).round(7).tolist()}
    Path(args.out).write_text(json.dumps(out) + "\n")
    print(f"wrote {args.out}", flush=True)


# ---- command line ------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    clips_default = [os.environ.get("EXBODY_TRAIN_CLIPS", str(Path.home() / ".cache" / "exbody" / "train-clips"))]

    def train_args(q):
        q.add_argument("--clips", nargs="+", default=clips_default, help=".exmotion files or folders")
        q.add_argument("--out", type=Path, default=REPO / "policies" / "recogniser")
        q.add_argument("--holdout-list", type=Path, default=DEFAULT_HOLDOUT,
                       help="clips.txt whose `held` clips are held out (the generalist's)")
        q.add_argument("--folds", type=int, default=4, help="cross-validation folds of the training clips (epochs, threshold)")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--arch", choices=["mlp", "tcn"], default="mlp", help="the network (the contract is the same)")
        q.add_argument("--hidden", type=lambda s: [int(v) for v in s.split(",")], default=[128, 64])
        q.add_argument("--dropout", type=float, default=0.2)
        q.add_argument("--lr", type=float, default=1e-3)
        q.add_argument("--weight-decay", type=float, default=1e-4)
        q.add_argument("--batch", type=int, default=256)
        q.add_argument("--epochs", type=int, default=40, help="epochs of each fold; the final fit runs the best by cross-validation")
        q.add_argument("--every", type=int, default=1, help="a training window every n ticks")
        q.add_argument("--speeds", type=lambda s: [float(v) for v in s.split(",")], default=[1.0],
                       help="play the training clips at these speeds (time-scale augmentation)")
        q.add_argument("--clip-power", type=float, default=1.0,
                       help="a clip weighs (its windows)^p: 1 every window alike, 0 every clip alike (then class balance)")
        q.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=False,
                       help="left/right mirror augmentation (cross-validation did not favour it: off)")
        q.add_argument("--noise", type=float, default=0.05, help="input noise, in units of each feature's std")
        q.add_argument("--std-floor", type=float, default=1e-2)
        q.add_argument("--precision", type=float, default=0.9, help="the threshold's target precision on validation")

    def eval_args(q, model_default=True):
        if model_default:
            q.add_argument("--clips", nargs="+", default=clips_default)
            q.add_argument("--model", type=Path, default=REPO / "policies" / "recogniser")
        q.add_argument("--json", help="write the results here instead of MODEL/eval.json (and no EVAL.md)")
        q.add_argument("--no-latency", action="store_true")
        q.add_argument("--no-training-clips", action="store_true")

    q = sub.add_parser("train", help="train and export")
    train_args(q)
    q = sub.add_parser("eval", help="score the model on its held-out clips; eval.json, EVAL.md, confusion.png")
    eval_args(q)
    q = sub.add_parser("all", help="train, then eval")
    train_args(q)
    eval_args(q, model_default=False)
    q = sub.add_parser("report", help="EVAL.md and confusion.png from eval.json alone")
    q.add_argument("--model", type=Path, default=REPO / "policies" / "recogniser")
    q = sub.add_parser("golden", help="a reference with its features and outputs, for the server's test")
    q.add_argument("--clips", nargs="+", default=clips_default)
    q.add_argument("--model", type=Path, default=REPO / "policies" / "recogniser")
    q.add_argument("--clip", default="16_13,49_22", help="held-out clips, comma separated, played one after another")
    q.add_argument("--rows", type=int, default=100, help="rows of each")
    q.add_argument("--out", type=Path, default=REPO / "tests" / "golden" / "recogniser_v1.json")
    args = p.parse_args(argv)
    if args.cmd == "train":
        train(args)
    elif args.cmd == "eval":
        evaluate(args)
    elif args.cmd == "all":
        train(args)
        args.model = args.out
        evaluate(args)
    elif args.cmd == "report":
        report_files(args.model / "eval.json", args.model / "EVAL.md", args.model / "confusion.png")
    elif args.cmd == "golden":
        golden(args)


if __name__ == "__main__":
    main()
