"""Reads exbody session recordings (``.exrec``) from Python, for tests and benchmarks.

There is one reader of the block format, the server's (``server/recording/src/lib.rs``):
this runs ``exbody recordings dump`` and decodes the one CBOR map it writes (``header``,
``ticks``, ``footer``, ``truncated``), so the checksums, the cut at a truncated tail and the
version check are the Rust reader's. Tick entries' ``state`` is a ``TwinState`` body (the
wire's fields).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cbor2

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "motion_sources") not in sys.path:
    sys.path.insert(0, str(REPO / "motion_sources"))

import exbody_msgs as M  # noqa: E402
from builtin_motion import exbody_bin  # noqa: E402  (one definition of where the binary is)


@dataclass
class Exrec:
    header: dict
    ticks: list[dict] = field(default_factory=list)
    footer: dict | None = None
    truncated: str | None = None

    def state(self, tick: int):
        """The recorded ``TwinState`` at ``tick`` (an ``exbody_msgs.TwinState``)."""
        entry = self.ticks[tick]
        assert entry["tick"] == tick, (entry["tick"], tick)
        return M.from_body(M.TwinState, entry["state"])

    def compute_us(self) -> list[float]:
        """Each tick's loop compute time (µs), as the loop measured it."""
        return [float(t["compute_us"]) for t in self.ticks]

    def start_late_us(self) -> list[float | None]:
        """How late each tick started against its schedule (µs, the loop's wall clock); None
        where not measured (replays, headless runs, older recordings)."""
        return [None if t.get("start_late_us") is None else float(t["start_late_us"]) for t in self.ticks]


def read(path: Path) -> Exrec:
    """The recording at ``path`` as the server's reader reads it; ``ValueError`` with the
    reader's message when it refuses the file (not a recording, no header, another format)."""
    out = subprocess.run([str(exbody_bin()), "recordings", "dump", str(path)], capture_output=True, timeout=300)
    if out.returncode != 0:
        raise ValueError(f"{path}: {out.stderr.decode(errors='replace').strip()}")
    d = cbor2.loads(out.stdout)
    return Exrec(header=d["header"], ticks=d["ticks"], footer=d["footer"], truncated=d["truncated"])
