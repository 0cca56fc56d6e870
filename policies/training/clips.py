"""Motion library clips (`.exmotion`) as tables at the control rate, for batched training.

A clip is read strictly (magic, format, frame layout, sizes) and played the way the server's
`exbody_motion::player::ClipPlayer` plays a clip once (not looping): linear interpolation between
the clip's frames (slerp for the root), root velocities as central differences of the clip's
own frames at the lower frame of the pair, expressed in the heading frame of the sample. The
table holds tick 0 .. T+1 (T = floor(duration * hz)), so the reference one tick ahead (TWIST2's
mimic lead, 0.02 s = one tick at 50 Hz) is the next row; past the end the last frame holds, as
the player clamps.

`MotionSet` concatenates the tables of many clips so that a batch of environments indexes them
with one gather (clip id, tick) -> row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cbor2
import numpy as np

import rotations as rot

MAGIC = "exbody-motion-clip"
FORMAT = 1
FRAME_FLOATS = 72
FRAME_BYTES = FRAME_FLOATS * 4 + 1
NUM_JOINTS = 23
NUM_KEYS = 12
KEYS = {"magic", "format", "name", "label", "source_file", "source_fps", "fps", "retarget_version",
        "num_frames", "frame_layout", "frames"}


class ClipError(ValueError):
    pass


@dataclass
class Clip:
    name: str
    label: str
    fps: float
    root_pos: np.ndarray    # [F, 3]
    root_quat: np.ndarray   # [F, 4] wxyz
    joints: np.ndarray      # [F, 23] ExBody2 order
    keypoints: np.ndarray   # [F, 36] heading frame
    path: Path | None = None


def read_exmotion(path: Path) -> Clip:
    """One `.exmotion` file; `ClipError` names what is wrong with a bad one."""
    path = Path(path)
    try:
        d = cbor2.loads(path.read_bytes())
    except (cbor2.CBORDecodeError, OSError) as e:
        raise ClipError(f"{path}: not a readable CBOR clip ({e})") from e
    if not isinstance(d, dict) or d.get("magic") != MAGIC:
        raise ClipError(f"{path}: not a motion library clip (magic)")
    if set(d) != KEYS:
        raise ClipError(f"{path}: keys differ from the format's: {sorted(set(d) ^ KEYS)}")
    if d["format"] != FORMAT:
        raise ClipError(f"{path}: library format {d['format']}, this reader knows {FORMAT}")
    n = int(d["num_frames"])
    raw = d["frames"]
    if n < 2 or len(raw) != n * FRAME_BYTES:
        raise ClipError(f"{path}: {len(raw)} frame bytes for {n} frames of {FRAME_BYTES}")
    fps = float(d["fps"])
    if not (np.isfinite(fps) and fps > 0):
        raise ClipError(f"{path}: frame rate {fps}")
    rec = np.frombuffer(raw, dtype=np.uint8).reshape(n, FRAME_BYTES)
    x = rec[:, : FRAME_FLOATS * 4].copy().view("<f4").astype(np.float64)
    if not np.all(np.isfinite(x)):
        raise ClipError(f"{path}: non-finite values")
    q = x[:, 3:7]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return Clip(name=str(d["name"]), label=str(d["label"]), fps=fps, root_pos=x[:, 0:3], root_quat=q,
                joints=x[:, 7:30], keypoints=x[:, 30:66], path=path)


@dataclass
class ClipTable:
    """A clip sampled at the control rate: rows 0 .. ticks+1 (see the module doc)."""

    name: str
    label: str
    ticks: int
    root_pos: np.ndarray
    root_quat: np.ndarray
    rpy: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray
    lin_vel_h: np.ndarray   # heading frame
    ang_vel_h: np.ndarray   # heading frame


def tabulate(clip: Clip, hz: float = 50.0) -> ClipTable:
    f = clip.fps
    n = len(clip.joints)
    duration = (n - 1) / f
    ticks = int(np.floor(duration * hz))
    # t * (1 / hz), as the server computes tick times (`t as f64 * dt`): t / hz differs from it in
    # the last bit at some ticks, enough to floor onto the frame below (and take its velocity).
    t = np.arange(ticks + 2) * (1.0 / hz)
    local = np.clip(t, 0.0, duration)
    x = local * f
    # As the player: within 1e-9 of a frame is that frame (tick times are not exact in binary).
    x = np.where(np.abs(x - np.round(x)) < 1e-9, np.round(x), x)
    i = np.minimum(np.floor(x).astype(int), n - 1)
    j = np.minimum(i + 1, n - 1)
    a = np.clip(x - i, 0.0, 1.0)[:, None]
    lerp = lambda v: v[i] + (v[j] - v[i]) * a  # noqa: E731
    quat = rot.slerp(clip.root_quat[i], clip.root_quat[j], a[:, 0])
    # Central differences of the clip's frames at the lower frame i (one-sided at the ends).
    lo, hi = np.maximum(i - 1, 0), np.minimum(i + 1, n - 1)
    dt = ((hi - lo) / f)[:, None]
    lin_w = np.where(dt > 0, (clip.root_pos[hi] - clip.root_pos[lo]) / np.maximum(dt, 1e-12), 0.0)
    dq = rot.mul(clip.root_quat[hi], rot.conj(clip.root_quat[lo]))
    ang_w = np.where(dt > 0, rot.scaled_axis(dq) / np.maximum(dt, 1e-12), 0.0)
    rpy = rot.rpy(quat)
    yaw = rpy[:, 2]
    return ClipTable(name=clip.name, label=clip.label, ticks=ticks, root_pos=lerp(clip.root_pos),
                     root_quat=quat, rpy=rpy, joints=lerp(clip.joints), keypoints=lerp(clip.keypoints),
                     lin_vel_h=rot.rotate_z(-yaw, lin_w), ang_vel_h=rot.rotate_z(-yaw, ang_w))


@dataclass
class MotionSet:
    """Many clip tables, concatenated; `row(clip, tick)` clamps the tick to the clip's table."""

    tables: list[ClipTable]
    offsets: np.ndarray = field(init=False)
    lengths: np.ndarray = field(init=False)

    def __post_init__(self):
        if not self.tables:
            raise ClipError("no clips")
        self.lengths = np.array([len(t.joints) for t in self.tables])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        cat = lambda k: np.concatenate([getattr(t, k) for t in self.tables])  # noqa: E731
        for k in ("root_pos", "root_quat", "rpy", "joints", "keypoints", "lin_vel_h", "ang_vel_h"):
            setattr(self, k, cat(k))
        self.ticks = np.array([t.ticks for t in self.tables])

    @classmethod
    def load(cls, paths: list[Path], hz: float = 50.0) -> "MotionSet":
        return cls([tabulate(read_exmotion(p), hz) for p in paths])

    def row(self, clip: np.ndarray, tick: np.ndarray) -> np.ndarray:
        return self.offsets[clip] + np.clip(tick, 0, self.lengths[clip] - 1)

    def names(self) -> list[str]:
        return [t.name for t in self.tables]


def find_clips(args: list[str | Path]) -> list[Path]:
    """`.exmotion` files from files and folders (sorted, folders searched recursively)."""
    out: list[Path] = []
    for a in args:
        p = Path(a)
        if p.is_dir():
            out += sorted(p.rglob("*.exmotion"))
        elif p.suffix == ".exmotion" and p.is_file():
            out.append(p)
        else:
            raise ClipError(f"{p}: not an .exmotion file or a folder")
    if not out:
        raise ClipError(f"no .exmotion clips in {[str(a) for a in args]}")
    return out
