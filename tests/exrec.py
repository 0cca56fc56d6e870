"""Reads exbody session recordings (``.exrec``) from Python, for tests and benchmarks.

The layout is ``server/exbody/src/recording.rs``'s: the magic ``EXREC\\0v1``, then blocks
``[kind u8][len u32 LE][crc32 u32 LE][CBOR body]`` (1 header, 2 ticks, 3 footer). Tick bodies
are CBOR arrays of tick entries whose ``state`` is a ``TwinState`` body (the wire's fields).
Reading stops at the first truncated or corrupt block, as the Rust reader does.
"""

from __future__ import annotations

import struct
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cbor2

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "motion_sources") not in sys.path:
    sys.path.insert(0, str(REPO / "motion_sources"))

import exbody_msgs as M  # noqa: E402

MAGIC = b"EXREC\x00v1"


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


def read(path: Path) -> Exrec:
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path}: not an exbody recording")
    pos, header, ticks, footer, truncated = len(MAGIC), None, [], None, None
    while pos < len(data):
        if len(data) - pos < 9:
            truncated = "incomplete block header"
            break
        kind = data[pos]
        length, crc = struct.unpack_from("<II", data, pos + 1)
        body = data[pos + 9: pos + 9 + length]
        if len(body) < length or zlib.crc32(body) != crc:
            truncated = "truncated or corrupt block"
            break
        obj = cbor2.loads(body)
        if kind == 1:
            header = obj
        elif kind == 2:
            ticks.extend(obj)
        elif kind == 3:
            footer = obj
        pos += 9 + length
    if header is None:
        raise ValueError(f"{path}: no header")
    return Exrec(header=header, ticks=ticks, footer=footer, truncated=truncated)
