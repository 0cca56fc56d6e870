"""The built-in procedural motion program (``motion_sources/builtin_motions.toml``).

Each clip is a sum of sinusoid terms added to the G1 default pose
(``server/config/g1_twin.toml``)::

    q_j(t)    = default_j    + env(t) * sum_terms_j (offset + amp * sin(2*pi*freq*t + phase))
    root_z(t) = spawn_height + env(t) * sum_root_z  (offset + amp * sin(2*pi*freq*t + phase))
    env(t)    = smoothstep(min(1, t / c, (D - t) / c)),   smoothstep(x) = x*x*(3 - 2*x)

with ``t`` the clip-local time, ``D`` the clip duration and ``c`` the crossfade. The program
plays the clips in file order and loops; for absolute program time ``T`` the clip is the one
whose span ``[start, start + D)`` contains ``T mod total`` and its local time is
``(T - start) mod total``.

Evaluation order (so other implementations can match bit for bit): each term is
``offset + amp * sin(((2.0 * pi) * freq_hz) * t + phase_rad)`` in IEEE double; the terms of a
joint are summed in file order starting from 0.0; the joint value is
``default + env * sum``. ``env``'s argument is clamped to [0, 1] and ``c <= 0`` means env = 1.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

try:  # run as a module of the motion_sources directory or as a script next to it
    from exbody_msgs import EXBODY2_JOINTS
except ImportError:  # pragma: no cover - imported as a package
    from .exbody_msgs import EXBODY2_JOINTS  # type: ignore[no-redef]

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MOTIONS_PATH = REPO_ROOT / "motion_sources" / "builtin_motions.toml"
DEFAULT_TWIN_CONFIG_PATH = REPO_ROOT / "server" / "config" / "g1_twin.toml"

SUPPORTED_VERSION = 1

_JOINT_INDEX = {name: i for i, name in enumerate(EXBODY2_JOINTS)}


class MotionConfigError(ValueError):
    """The motion or twin TOML is not what the program expects."""


@dataclass(frozen=True)
class Term:
    amp: float
    freq_hz: float
    phase_rad: float
    offset: float

    def value(self, t: float) -> float:
        return self.offset + self.amp * math.sin(2.0 * math.pi * self.freq_hz * t + self.phase_rad)


@dataclass(frozen=True)
class Clip:
    name: str
    label: str
    duration_secs: float
    # (joint index in EXBODY2_JOINTS order, term), in file order.
    joint_terms: tuple[tuple[int, Term], ...]
    root_z_terms: tuple[Term, ...]
    # Forward root speed at full envelope (m/s); a stepping clip plays only when asked for.
    root_vx_mps: float = 0.0
    stepping: bool = False


class Frame(NamedTuple):
    clip: str
    label: str
    joint_pos_rad: list[float]
    root_z: float
    root_x: float = 0.0
    root_vx: float = 0.0


def smoothstep(x: float) -> float:
    return x * x * (3.0 - 2.0 * x)


def envelope(t: float, duration: float, crossfade: float) -> float:
    if crossfade <= 0.0:
        return 1.0
    x = min(1.0, t / crossfade, (duration - t) / crossfade)
    x = min(1.0, max(0.0, x))
    return smoothstep(x)


def envelope_integral(t: float, duration: float, crossfade: float) -> float:
    """The integral of :func:`envelope` from 0 to ``t``, in closed form."""
    t = min(max(t, 0.0), duration)
    c = crossfade
    if c <= 0.0:
        return t

    def ramp(u: float) -> float:
        return c * (u ** 3 - 0.5 * u ** 4)

    if t <= c:
        return ramp(t / c)
    if t <= duration - c:
        return t - 0.5 * c
    return (duration - c) - ramp((duration - t) / c)


def _number(where: str, table: dict, key: str) -> float:
    if key not in table:
        raise MotionConfigError(f"{where}: missing `{key}`")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MotionConfigError(f"{where}: `{key}` must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise MotionConfigError(f"{where}: `{key}` must be finite, got {v!r}")
    return v


def _term(where: str, table: object) -> Term:
    if not isinstance(table, dict):
        raise MotionConfigError(f"{where}: expected a table, got {table!r}")
    return Term(
        amp=_number(where, table, "amp"),
        freq_hz=_number(where, table, "freq_hz"),
        phase_rad=_number(where, table, "phase_rad"),
        offset=_number(where, table, "offset"),
    )


def load_twin_defaults(path: Path | str = DEFAULT_TWIN_CONFIG_PATH) -> tuple[list[float], float]:
    """``(default_rad per joint in EXBODY2_JOINTS order, sim.spawn_height_m)``."""
    path = Path(path)
    with path.open("rb") as f:
        cfg = tomllib.load(f)
    joints = cfg.get("joints")
    if not isinstance(joints, dict):
        raise MotionConfigError(f"{path}: missing [joints.*] tables")
    unknown = sorted(set(joints) - set(EXBODY2_JOINTS))
    if unknown:
        raise MotionConfigError(f"{path}: unknown joint name(s) in [joints]: {', '.join(unknown)}")
    missing = [j for j in EXBODY2_JOINTS if j not in joints]
    if missing:
        raise MotionConfigError(f"{path}: [joints] lacks: {', '.join(missing)}")
    defaults = [_number(f"{path} [joints.{j}]", joints[j], "default_rad") for j in EXBODY2_JOINTS]
    sim = cfg.get("sim")
    if not isinstance(sim, dict):
        raise MotionConfigError(f"{path}: missing [sim]")
    spawn = _number(f"{path} [sim]", sim, "spawn_height_m")
    return defaults, spawn


def load_clips(path: Path | str = DEFAULT_MOTIONS_PATH) -> tuple[float, list[Clip]]:
    """``(crossfade_secs, clips)`` from the motions TOML; unknown joints are an error."""
    path = Path(path)
    with path.open("rb") as f:
        cfg = tomllib.load(f)
    version = cfg.get("version")
    if version != SUPPORTED_VERSION:
        raise MotionConfigError(f"{path}: version {version!r} is not {SUPPORTED_VERSION}")
    crossfade = _number(str(path), cfg, "crossfade_secs")
    if crossfade < 0.0:
        raise MotionConfigError(f"{path}: crossfade_secs must be >= 0")
    raw_clips = cfg.get("clip")
    if not isinstance(raw_clips, list) or not raw_clips:
        raise MotionConfigError(f"{path}: no [[clip]] entries")
    clips = []
    names = set()
    for ci, raw in enumerate(raw_clips):
        where = f"{path} clip #{ci}"
        name = raw.get("name")
        if not isinstance(name, str) or not name:
            raise MotionConfigError(f"{where}: `name` must be a non-empty string")
        where = f"{path} clip `{name}`"
        if name in names:
            raise MotionConfigError(f"{where}: duplicate clip name")
        names.add(name)
        label = raw.get("label", name)
        if not isinstance(label, str):
            raise MotionConfigError(f"{where}: `label` must be a string")
        duration = _number(where, raw, "duration_secs")
        if duration <= 0.0:
            raise MotionConfigError(f"{where}: duration_secs must be > 0")
        joint_terms = []
        for ti, t in enumerate(raw.get("terms", [])):
            twhere = f"{where} term #{ti}"
            if not isinstance(t, dict):
                raise MotionConfigError(f"{twhere}: expected a table")
            joint = t.get("joint")
            if joint not in _JOINT_INDEX:
                raise MotionConfigError(
                    f"{twhere}: unknown joint {joint!r} (not one of the 23 ExBody2 joints)"
                )
            joint_terms.append((_JOINT_INDEX[joint], _term(twhere, t)))
        root_terms = tuple(
            _term(f"{where} root_z #{ri}", t) for ri, t in enumerate(raw.get("root_z", []))
        )
        vx = _number(where, raw, "root_vx_mps") if "root_vx_mps" in raw else 0.0
        if abs(vx) > 2.0:
            raise MotionConfigError(f"{where}: root_vx_mps must be within ±2 m/s")
        stepping = raw.get("stepping", False)
        if not isinstance(stepping, bool):
            raise MotionConfigError(f"{where}: `stepping` must be true or false")
        clips.append(Clip(name, label, duration, tuple(joint_terms), root_terms, vx, stepping))
    return crossfade, clips


class BuiltinProgram:
    """The looping clip program; :meth:`frame_at` evaluates it at absolute program time."""

    def __init__(
        self,
        motions_path: Path | str = DEFAULT_MOTIONS_PATH,
        twin_config_path: Path | str = DEFAULT_TWIN_CONFIG_PATH,
        stepping: bool = False,
    ) -> None:
        self.default_pose, self.spawn_height_m = load_twin_defaults(twin_config_path)
        self.crossfade_secs, clips = load_clips(motions_path)
        # Stepping clips (the walk) only for a controller that can take steps.
        self.clips = [c for c in clips if stepping or not c.stepping]
        if not self.clips:
            raise MotionConfigError(f"{motions_path}: no clips without `stepping`")
        self.starts: list[float] = []
        self.start_x: list[float] = []
        total = 0.0
        x = 0.0
        for c in self.clips:
            self.starts.append(total)
            self.start_x.append(x)
            total += c.duration_secs
            x += c.root_vx_mps * envelope_integral(c.duration_secs, c.duration_secs, self.crossfade_secs)
        self.total_secs = total
        self.loop_x = x

    def clip_at(self, t_secs: float) -> tuple[int, float]:
        """``(clip index, clip-local time)`` at absolute program time ``t_secs``."""
        if not math.isfinite(t_secs):
            raise ValueError(f"program time must be finite, got {t_secs!r}")
        phase = t_secs % self.total_secs
        index = len(self.clips) - 1
        for i, c in enumerate(self.clips):
            if phase < self.starts[i] + c.duration_secs:
                index = i
                break
        clip = self.clips[index]
        local = (t_secs - self.starts[index]) % self.total_secs
        # Guard the rounding of the two modulos at a clip boundary.
        local = min(max(local, 0.0), clip.duration_secs)
        return index, local

    def frame_at(self, t_secs: float) -> Frame:
        """``(clip_name, label, joint_pos_rad[23], root_z)`` at program time ``t_secs``."""
        index, t = self.clip_at(t_secs)
        clip = self.clips[index]
        env = envelope(t, clip.duration_secs, self.crossfade_secs)
        sums = [0.0] * len(self.default_pose)
        for j, term in clip.joint_terms:
            sums[j] += term.value(t)
        joints = [d + env * s for d, s in zip(self.default_pose, sums)]
        root_sum = 0.0
        for term in clip.root_z_terms:
            root_sum += term.value(t)
        root_z = self.spawn_height_m + env * root_sum
        loops = round((t_secs - self.starts[index] - t) / self.total_secs)
        walked = clip.root_vx_mps * envelope_integral(t, clip.duration_secs, self.crossfade_secs) if clip.root_vx_mps else 0.0
        root_x = loops * self.loop_x + self.start_x[index] + walked
        return Frame(clip.name, clip.label, joints, root_z, root_x, env * clip.root_vx_mps)
