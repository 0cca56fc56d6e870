"""The CVAE motion model's contract and its rollout (numpy + onnxruntime; no torch, no zenoh).

Shared by the training (`policies/training/cvae.py`, which fits and exports the model), the
zenoh source (`cvae_source.py`) and the report, so that the frame layout, the integration of the
root and the post-processing exist once.

Feature contract "exbody-cvae-v1". A frame u of a 50 Hz G1 reference (root position p_u [3], m,
world z up; root quaternion q_u (w, x, y, z), world from pelvis; the 23 joints j_u in the
ExBody2 order) is 31 values, with u' = max(u - 1, 0) and dt = 0.02 s:

  [0:23]   j_u (rad)
  [23]     p_u.z (m)
  [24:27]  v_u = Rz(-psi_u') (p_u - p_u') / dt: the root's velocity over the last tick in the
           heading frame of the tick before (m/s); psi = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))
  [27]     r_u = wrap(psi_u - psi_u') / dt: the yaw rate (rad/s), wrap into [-pi, pi)
  [28:31]  g_u = R(q_u)^T (0, 0, -1): gravity in the pelvis frame

(the order of the recogniser's per-sample features, `policies/training/recogniser.py`, with
one-tick differences). The first frame of a reference has zero velocity and yaw rate. The
layout integrates back into a root trajectory exactly: psi_u = psi_u' + r_u dt,
p_u.xy = p_u'.xy + (Rz(psi_u') v_u).xy dt, p_u.z from [23], and q_u = Rz(psi_u) Ry(theta) Rx(phi)
with the pitch theta = asin(g_x) and roll phi = atan2(-g_y, -g_z) of the unit gravity vector.

The decoder (ONNX): `condition` [batch, K, 31] (the last K frames, oldest first, raw units),
`label` [batch, L] (one-hot over the manifest's labels), `z` [batch, Z] (the standard-normal
noise of the model's learned prior: the latent is mu_p + sigma_p z inside the graph) -> `frames`
[batch, W, 31] (the next W frames, raw units; the normalisation is inside the graph). The
manifest (`cvae.toml`, format "exbody-cvae-v1") names K, W, Z, the labels, the feature layout,
the joint limits (the G1 URDF's), a standing start pose, the legs' kinematics (the foot lock)
and the training set's feature statistics.

A rollout (`Rollout`) keeps the last K frames, asks the decoder for the next W, post-processes
each (joints clamped into the limits, gravity renormalised, the tilt kept within 0.7 rad and
the root height within 0.55 .. 1.2 m: clear of the twin's fall rule), pins the root's
horizontal motion to the feet on the floor (`FootLock`), feeds the post-processed frames back
as the next condition, and integrates the root.
"""

from __future__ import annotations

import hashlib
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "exbody-cvae-v1"
CONTROL_HZ = 50.0
DT = 1.0 / CONTROL_HZ
NUM_JOINTS = 23
FEATURES = 31
J, Z_H, V, YAW_RATE, G = slice(0, 23), 23, slice(24, 27), 27, slice(28, 31)
FEATURE_NAMES = ([f"joint[{i}]" for i in range(NUM_JOINTS)] + ["root_z"] + ["vel_x", "vel_y", "vel_z"]
                 + ["yaw_rate"] + ["grav_x", "grav_y", "grav_z"])
INPUTS = ("condition", "label", "z")
OUTPUT = "frames"
# The source's safety envelope (clamped, and counted): the twin's fall rule is a pelvis below
# 0.45 m or a tilt past 1 rad (server/config/g1_twin.toml), and the server refuses references
# tilted past 1 rad; a generated frame stays clear of both.
ROOT_Z_RANGE_M = (0.55, 1.2)
MAX_TILT_RAD = 0.7

HERE = Path(__file__).resolve().parent
DEFAULT_MODEL = HERE.parent / "policies" / "cvae" / "cvae.toml"
# The G1's 29 joints in URDF order (`exbody_schema::G1_JOINTS_29`): the ExBody2 joints with the
# wrists after each elbow. EXBODY2_FROM_G1[k] is ExBody2 joint k's index there.
EXBODY2_FROM_G1 = list(range(19)) + [22, 23, 24, 25]


# ---- the frame layout --------------------------------------------------------------------------


# The quaternion helpers the recogniser's features use too: one definition, numpy only.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policies" / "training"))
from rotations import projected_gravity, wrap_to_pi, yaw_of  # noqa: E402,F401


def quat_from_gravity_yaw(g: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz: Rz(yaw) Ry(pitch) Rx(roll) with pitch and roll from the gravity vector."""
    g = np.asarray(g, dtype=np.float64)
    g = g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9)
    pitch = np.arcsin(np.clip(g[..., 0], -1.0, 1.0))
    roll = np.arctan2(-g[..., 1], -g[..., 2])
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr], axis=-1)


def frame_features(root_pos: np.ndarray, root_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """[N, 31] float64: the frames of a reference (see the module doc)."""
    p = np.asarray(root_pos, dtype=np.float64)
    q = np.asarray(root_quat, dtype=np.float64)
    j = np.asarray(joints, dtype=np.float64)
    n = len(p)
    if not (n > 0 and p.shape == (n, 3) and q.shape == (n, 4) and j.shape == (n, NUM_JOINTS)):
        raise ValueError(f"reference arrays {p.shape} {q.shape} {j.shape}: want [N,3] [N,4] [N,{NUM_JOINTS}]")
    prev = np.maximum(np.arange(n) - 1, 0)
    yaw = yaw_of(q)
    d = (p - p[prev]) / DT
    c, s = np.cos(yaw[prev]), np.sin(yaw[prev])
    v = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
    r = wrap_to_pi(yaw - yaw[prev]) / DT
    return np.concatenate([j, p[:, 2:3], v, r[:, None], projected_gravity(q)], axis=1)


def integrate(frames: np.ndarray, start_pos: np.ndarray, start_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """(root_pos [N, 3], root_quat [N, 4]) of frames that follow a root at `start_pos` (xy used)
    facing `start_yaw` (the frame before the first)."""
    f = np.asarray(frames, dtype=np.float64)
    yaw = start_yaw + np.cumsum(f[:, YAW_RATE]) * DT
    yaw_before = np.concatenate([[start_yaw], yaw[:-1]])
    c, s = np.cos(yaw_before), np.sin(yaw_before)
    dx = (c * f[:, V.start] - s * f[:, V.start + 1]) * DT
    dy = (s * f[:, V.start] + c * f[:, V.start + 1]) * DT
    pos = np.stack([start_pos[0] + np.cumsum(dx), start_pos[1] + np.cumsum(dy), f[:, Z_H]], axis=-1)
    return pos, quat_from_gravity_yaw(f[:, G], yaw)


def standing_history(k: int, joints, root_z: float, gravity=(0.0, 0.0, -1.0)) -> np.ndarray:
    """[k, 31]: a pose held still for k frames (zero velocity)."""
    f = np.zeros(FEATURES)
    f[J] = joints
    f[Z_H] = root_z
    f[G] = gravity
    return np.tile(f, (k, 1))


# ---- the feet (foot lock) ----------------------------------------------------------------------


class LegFk:
    """The two ankle-roll links relative to the pelvis (world axes) from the base orientation and
    the joints: each leg a chain of bodies, each (offset in its parent, rotation in its parent
    (3x3), hinge axis, ExBody2 joint index), as the manifest's [feet] table has them (exported
    from the training model, `keybodies.KeyBodyFk`; the report checks the feet with that)."""

    def __init__(self, legs: list[dict]):
        def skew(a):
            x, y, z = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
            return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])

        self.legs = [[(np.array(p, dtype=np.float64), np.array(r, dtype=np.float64).reshape(3, 3), skew(a),
                       skew(a) @ skew(a), int(j))
                      for p, r, a, j in zip(leg["pos"], leg["rot"], leg["axis"], leg["joint"])] for leg in legs]
        self._eye = np.eye(3)

    def feet(self, base_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """[2, 3]."""
        out = np.zeros((len(self.legs), 3))
        base = _matrix(base_quat)
        for i, leg in enumerate(self.legs):
            r, p = base, np.zeros(3)
            for off, rot, k, k2, j in leg:
                p = p + r @ off
                a = joints[j]
                r = r @ (rot @ (self._eye + math.sin(a) * k + (1.0 - math.cos(a)) * k2))
            out[i] = p
        return out


def _matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class FootLock:
    """Foot sliding removed from a generated frame: a foot near the floor (its ankle below
    `floor + lo`, fully; fading out by `floor + hi`) in this frame and the one before pins the
    root's horizontal motion, which becomes minus that foot's motion relative to the pelvis (the
    mean over both feet, weighted, when both are down); the model's velocity is kept in
    proportion to how far the lower foot is from contact. The frame's velocity features are
    rewritten to match, so the next condition sees the motion that was published."""

    def __init__(self, fk: LegFk, floor_m: float, lo_m: float = 0.01, hi_m: float = 0.03):
        self.fk, self.floor, self.lo, self.hi = fk, floor_m, lo_m, hi_m
        self.prev_rel = None
        self.prev_z = None

    def reset(self) -> None:
        self.prev_rel = self.prev_z = None

    def weight(self, z: np.ndarray) -> np.ndarray:
        return np.clip((self.floor + self.hi - z) / (self.hi - self.lo), 0.0, 1.0)

    def displacement(self, quat: np.ndarray, joints: np.ndarray, root_z: float, d_model: np.ndarray) -> tuple[np.ndarray, float]:
        """(root xy displacement over this tick, lock strength 0..1)."""
        rel = self.fk.feet(quat, joints)
        z = root_z + rel[:, 2]
        if self.prev_rel is None:
            self.prev_rel, self.prev_z = rel, z
            return d_model, 0.0
        c = np.minimum(self.weight(z), self.weight(self.prev_z))
        d_rel = rel[:, :2] - self.prev_rel[:, :2]
        self.prev_rel, self.prev_z = rel, z
        strength = float(c.max())
        if strength <= 0.0:
            return d_model, 0.0
        d_lock = -(c[:, None] * d_rel).sum(0) / c.sum()
        return strength * d_lock + (1.0 - strength) * d_model, strength


# ---- the manifest ------------------------------------------------------------------------------


class ModelError(ValueError):
    pass


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass
class Manifest:
    path: Path
    onnx: Path
    k: int
    w: int
    z_dim: int
    labels: list[str]
    lower: np.ndarray
    upper: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    raw: dict = field(repr=False)

    def label_index(self, label: str) -> int:
        if label not in self.labels:
            raise ModelError(f"unknown label {label!r}: the model knows {', '.join(self.labels)}")
        return self.labels.index(label)


def load_manifest(path: Path | str = DEFAULT_MODEL, check_sha: bool = True) -> Manifest:
    """`cvae.toml` (or its folder); refuses another format, a wrong layout or a changed ONNX."""
    path = Path(path)
    if path.is_dir():
        path = path / "cvae.toml"
    try:
        m = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ModelError(f"{path}: {e}") from e
    if m.get("format") != FORMAT:
        raise ModelError(f"{path}: format {m.get('format')!r}, this code knows {FORMAT!r}")
    if m.get("features") != FEATURE_NAMES or m.get("control_hz") != CONTROL_HZ:
        raise ModelError(f"{path}: its feature layout or rate is not this code's")
    onnx = path.parent / m["onnx"]
    if check_sha and sha256(onnx) != m["sha256"]:
        raise ModelError(f"{onnx}: sha256 differs from the manifest's")
    lim = m["joint_limits"]
    return Manifest(path=path, onnx=onnx, k=int(m["k"]), w=int(m["w"]), z_dim=int(m["z_dim"]), labels=list(m["labels"]),
                    lower=np.array(lim["lower_rad"], dtype=np.float64), upper=np.array(lim["upper_rad"], dtype=np.float64),
                    mean=np.array(m["stats"]["mean"], dtype=np.float64), std=np.array(m["stats"]["std"], dtype=np.float64),
                    raw=m)


def onnx_session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


# ---- the rollout -------------------------------------------------------------------------------


@dataclass
class Generated:
    """One generated 50 Hz frame."""

    features: np.ndarray       # [31] post-processed
    root_pos: np.ndarray       # [3] world
    root_quat: np.ndarray      # [4] wxyz
    lin_vel_h: np.ndarray      # [3] heading frame of the frame before
    ang_vel_h: np.ndarray      # [3] world angular velocity in the heading frame
    label: str


@dataclass
class Counters:
    frames: int = 0
    decoder_calls: int = 0
    decoder_secs: float = 0.0
    raw_joint_violations: int = 0    # joint values outside the limits before clamping (frame x joint)
    raw_frames_violating: int = 0    # frames with at least one
    foot_locked: int = 0             # frames whose root motion the foot lock set (strength > 0)
    root_z_clamped: int = 0
    tilt_clamped: int = 0
    non_finite: int = 0


class Rollout:
    """Autoregressive generation from the decoder. `temperature` scales z ~ N(0, I) (the noise of
    the model's learned prior); `prior_mean` uses z = 0 (that prior's mean). `commit` of the W predicted frames are kept per decoder call (the
    rest are predicted again from them)."""

    def __init__(self, manifest: Manifest, *, label: str, temperature: float = 0.7, prior_mean: bool = False,
                 seed: int = 0, commit: int | None = None, session=None, foot_lock: bool = True):
        self.m = manifest
        feet = manifest.raw.get("feet")
        self.lock = (FootLock(LegFk([feet["left"], feet["right"]]), float(feet["floor_ankle_z_m"]))
                     if foot_lock and feet else None)
        self.sess = session if session is not None else onnx_session(manifest.onnx)
        self.temperature = float(temperature)
        self.prior_mean = prior_mean
        self.rng = np.random.default_rng(seed)
        self.commit = manifest.w if commit is None else int(commit)
        if not 1 <= self.commit <= manifest.w:
            raise ModelError(f"commit {self.commit}: 1 .. {manifest.w}")
        self.label = label
        self._onehot = self._label_vec(label)
        self.counters = Counters()
        self.history = standing_history(manifest.k, np.clip(np.zeros(NUM_JOINTS), manifest.lower, manifest.upper), 0.78)
        self.pos = np.zeros(3)
        self.yaw = 0.0
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])
        self.pending: list[Generated] = []

    def _label_vec(self, label: str) -> np.ndarray:
        v = np.zeros((1, len(self.m.labels)), dtype=np.float32)
        v[0, self.m.label_index(label)] = 1.0
        return v

    def set_label(self, label: str) -> None:
        """Raises ModelError for a label the model does not know (nothing changes then)."""
        v = self._label_vec(label)
        self.label, self._onehot = label, v

    def start(self, joints, root_pos, root_quat) -> None:
        """Continue from a pose held still: the condition is that pose K times (zero velocity)."""
        q = np.asarray(root_quat, dtype=np.float64)
        q = q / np.linalg.norm(q)
        j = np.clip(np.asarray(joints, dtype=np.float64), self.m.lower, self.m.upper)
        self.history = standing_history(self.m.k, j, float(root_pos[2]), projected_gravity(q))
        self.pos = np.array(root_pos, dtype=np.float64)
        self.yaw = float(yaw_of(q))
        self.quat = q
        self.pending = []
        if self.lock is not None:
            self.lock.reset()

    def start_from_history(self, features: np.ndarray, root_pos, root_yaw: float) -> None:
        """Continue from the last K frames of a reference (features), its root at `root_pos`
        facing `root_yaw` at the last of them."""
        self.history = np.asarray(features, dtype=np.float64)[-self.m.k:].copy()
        if len(self.history) != self.m.k:
            raise ModelError(f"{len(self.history)} frames of history, the model needs {self.m.k}")
        self.pos = np.array(root_pos, dtype=np.float64)
        self.yaw = float(root_yaw)
        self.quat = quat_from_gravity_yaw(self.history[-1, G], self.yaw)
        self.pending = []
        if self.lock is not None:
            self.lock.reset()

    def _z(self) -> np.ndarray:
        if self.prior_mean:
            return np.zeros((1, self.m.z_dim), dtype=np.float32)
        return (self.temperature * self.rng.standard_normal((1, self.m.z_dim))).astype(np.float32)

    def postprocess(self, f: np.ndarray) -> np.ndarray:
        c = self.counters
        if not np.all(np.isfinite(f)):
            c.non_finite += 1
            held = self.history[-1].copy()   # hold the last frame, still
            held[V] = 0.0
            held[YAW_RATE] = 0.0
            return held
        out = f.astype(np.float64).copy()
        bad = (out[J] < self.m.lower) | (out[J] > self.m.upper)
        c.raw_joint_violations += int(bad.sum())
        c.raw_frames_violating += int(bad.any())
        out[J] = np.clip(out[J], self.m.lower, self.m.upper)
        z = float(np.clip(out[Z_H], *ROOT_Z_RANGE_M))
        c.root_z_clamped += int(z != out[Z_H])
        out[Z_H] = z
        g = out[G]
        n = np.linalg.norm(g)
        g = g / n if n > 1e-6 else np.array([0.0, 0.0, -1.0])
        if -g[2] < math.cos(MAX_TILT_RAD):
            h = np.hypot(g[0], g[1])
            g = np.array([g[0] / h * math.sin(MAX_TILT_RAD), g[1] / h * math.sin(MAX_TILT_RAD), -math.cos(MAX_TILT_RAD)])
            c.tilt_clamped += 1
        out[G] = g
        return out

    def _chunk(self) -> None:
        import time

        t0 = time.perf_counter()
        y = self.sess.run([OUTPUT], {"condition": self.history[None].astype(np.float32), "label": self._onehot,
                                     "z": self._z()})[0][0]
        self.counters.decoder_secs += time.perf_counter() - t0
        self.counters.decoder_calls += 1
        for f in y[: self.commit]:
            self._push(self.postprocess(f))

    def _push(self, f: np.ndarray) -> None:
        yaw_before = self.yaw
        c, s = math.cos(yaw_before), math.sin(yaw_before)
        self.yaw = float(wrap_to_pi(yaw_before + f[YAW_RATE] * DT))
        q = quat_from_gravity_yaw(f[G], self.yaw)
        v = f[V]
        d = np.array([(c * v[0] - s * v[1]) * DT, (s * v[0] + c * v[1]) * DT])
        if self.lock is not None:
            d, strength = self.lock.displacement(q, f[J], f[Z_H], d)
            if strength > 0.0:
                self.counters.foot_locked += 1
                f = f.copy()
                f[V.start] = (c * d[0] + s * d[1]) / DT
                f[V.start + 1] = (-s * d[0] + c * d[1]) / DT
                v = f[V]
        self.pos = np.array([self.pos[0] + d[0], self.pos[1] + d[1], f[Z_H]])
        # World angular velocity of q_prev -> q over a tick, in the heading frame.
        w0, x0, y0, z0 = self.quat
        w1, x1, y1, z1 = q
        dq = np.array([w1 * w0 + x1 * x0 + y1 * y0 + z1 * z0, -w1 * x0 + x1 * w0 - y1 * z0 + z1 * y0,
                       -w1 * y0 + x1 * z0 + y1 * w0 - z1 * x0, -w1 * z0 - x1 * y0 + y1 * x0 + z1 * w0])
        if dq[0] < 0:
            dq = -dq
        sn = np.linalg.norm(dq[1:])
        ang_w = dq[1:] * (2.0 * math.atan2(sn, dq[0]) / sn if sn > 1e-12 else 2.0) / DT
        ca, sa = math.cos(self.yaw), math.sin(self.yaw)
        ang_h = np.array([ca * ang_w[0] + sa * ang_w[1], -sa * ang_w[0] + ca * ang_w[1], ang_w[2]])
        self.quat = q
        self.history = np.concatenate([self.history[1:], f[None]])
        self.counters.frames += 1
        self.pending.append(Generated(features=f, root_pos=self.pos.copy(), root_quat=q, lin_vel_h=v.copy(),
                                      ang_vel_h=ang_h, label=self.label))

    def ensure(self, n: int) -> None:
        """At least n frames generated ahead in `pending`."""
        while len(self.pending) < n:
            self._chunk()

    def next(self) -> Generated:
        self.ensure(1)
        return self.pending.pop(0)

    def generate(self, n: int) -> list[Generated]:
        self.ensure(n)
        out, self.pending = self.pending[:n], self.pending[n:]
        return out


# ---- files -------------------------------------------------------------------------------------


def write_g1_npz(path: Path, root_pos: np.ndarray, root_quat: np.ndarray, joints: np.ndarray, fps: float = CONTROL_HZ,
                 label: str | None = None) -> None:
    """A G1 clip the server's importer reads (`parse_g1_npz`): joint_pos [N, 29] in URDF order
    (wrists 0), root_pos [N, 3], root_quat [N, 4] wxyz, fps."""
    joints = np.asarray(joints, dtype=np.float64)
    q29 = np.zeros((len(joints), 29))
    q29[:, EXBODY2_FROM_G1] = joints
    extra = {"label": np.array(label)} if label else {}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, joint_pos=q29, root_pos=np.asarray(root_pos, dtype=np.float64),
                 root_quat=np.asarray(root_quat, dtype=np.float64), fps=np.array(float(fps)), **extra)


def read_g1_npz(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(root_pos, root_quat, joints [N, 23] ExBody2 order, fps) of a file `write_g1_npz` wrote."""
    d = np.load(path)
    return d["root_pos"], d["root_quat"], d["joint_pos"][:, EXBODY2_FROM_G1], float(d["fps"])
