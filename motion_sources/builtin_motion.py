"""The built-in procedural motion program, from its one implementation: the server's.

The program (``motion_sources/builtin_motions.toml``, the formula documented there) lives in
``server/motion/src/builtin.rs``. Python reads its frames from the binary,
``exbody motion builtin``, which writes frame k (the program at ``t = k / rate``, with its
look-ahead, exactly as ``serve``'s in-process source makes it) as a wire payload behind its
length (u32 little-endian). The pipe paces the binary: it writes only as fast as this reads.

Also here: :func:`exbody_bin` (where the binary is) and :func:`load_twin_defaults` (the twin
config's default pose and spawn height, for tests and tools that start from it).
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import tomllib
from pathlib import Path

try:  # run as a module of the motion_sources directory or as a script next to it
    from exbody_msgs import EXBODY2_JOINTS, MotionFrame, decode
except ImportError:  # pragma: no cover - imported as a package
    from .exbody_msgs import EXBODY2_JOINTS, MotionFrame, decode  # type: ignore[no-redef]

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TWIN_CONFIG_PATH = REPO_ROOT / "server" / "config" / "g1_twin.toml"


class MotionConfigError(ValueError):
    """The program or the twin config could not be loaded (the binary's message)."""


def exbody_bin() -> Path:
    """The server binary: ``EXBODY_BIN``; else the release build in ``CARGO_TARGET_DIR``
    (default ``target/`` in the clone) when it exists; else ``exbody`` on the PATH."""
    env = os.environ.get("EXBODY_BIN")
    if env:
        return Path(env)
    built = Path(os.environ.get("CARGO_TARGET_DIR", REPO_ROOT / "target")) / "release" / "exbody"
    if built.exists():
        return built
    on_path = shutil.which("exbody")
    return Path(on_path) if on_path else built


class ProgramStream:
    """Frames of the built-in program at ``rate_hz`` from ``exbody motion builtin``.

    ``frame(k)`` returns frame k (``seq`` = k, ``stamp_secs`` = k / rate); k never goes back
    (a publisher that falls behind skips ahead; the frames between are read and dropped)."""

    def __init__(self, *, rate_hz: float = 50.0, walk: bool = False, source: str = "builtin",
                 motions: Path | str | None = None, twin_config: Path | str | None = None,
                 frames: int | None = None, exbody: Path | str | None = None) -> None:
        binary = Path(exbody) if exbody else exbody_bin()
        if not binary.exists():
            raise FileNotFoundError(f"the exbody binary is not at {binary} (./dev setup builds it; or set EXBODY_BIN)")
        cmd = [str(binary), "motion", "builtin", "--rate-hz", repr(float(rate_hz)), "--source", source]
        if walk:
            cmd.append("--walk")
        if motions:
            cmd += ["--motions", str(motions)]
        if twin_config:
            cmd += ["--twin-config", str(twin_config)]
        if frames is not None:
            cmd += ["--frames", str(int(frames))]
        self.rate_hz = float(rate_hz)
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._next = 0  # index of the next frame in the pipe
        try:  # frame 0 now: a program the binary refuses fails here, with its message
            self._first: MotionFrame | None = self._take()
        except BaseException:
            self.close()
            raise

    def _read(self, n: int) -> bytes:
        data = self._proc.stdout.read(n)
        if len(data) < n:
            self._proc.wait(timeout=10)
            err = self._proc.stderr.read().decode(errors="replace").strip()
            if self._proc.returncode:
                raise MotionConfigError(err or f"exbody motion builtin exited with {self._proc.returncode}")
            raise EOFError(f"the program's stream ended at frame {self._next}")
        return data

    def _take(self) -> MotionFrame:
        (n,) = struct.unpack("<I", self._read(4))
        frame = decode(self._read(n), MotionFrame)
        self._next += 1
        return frame

    def frame(self, k: int) -> MotionFrame:
        if k == 0 and self._first is not None:
            first, self._first = self._first, None
            return first
        self._first = None
        if k < self._next:
            raise ValueError(f"frame {k} has gone by (the next is {self._next})")
        while self._next < k:  # skipped frames: read past them
            (n,) = struct.unpack("<I", self._read(4))
            self._read(n)
            self._next += 1
        return self._take()

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdout.close()  # the binary stops at its next write (broken pipe)
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for f in (self._proc.stdout, self._proc.stderr):
            if f and not f.closed:
                f.close()

    def __enter__(self) -> "ProgramStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_twin_defaults(path: Path | str = DEFAULT_TWIN_CONFIG_PATH) -> tuple[list[float], float]:
    """``(default_rad per joint in EXBODY2_JOINTS order, sim.spawn_height_m)`` of a twin TOML."""
    path = Path(path)
    with path.open("rb") as f:
        cfg = tomllib.load(f)
    joints, sim = cfg.get("joints"), cfg.get("sim")
    if not isinstance(joints, dict) or not isinstance(sim, dict):
        raise MotionConfigError(f"{path}: needs [joints.*] and [sim] tables")
    missing = [j for j in EXBODY2_JOINTS if "default_rad" not in joints.get(j, {})]
    if missing or "spawn_height_m" not in sim:
        raise MotionConfigError(f"{path}: lacks default_rad of {missing} or sim.spawn_height_m")
    return [float(joints[j]["default_rad"]) for j in EXBODY2_JOINTS], float(sim["spawn_height_m"])
