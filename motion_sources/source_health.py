"""The ``SourceHealth`` report of a Python source, about once a second, on
``<prefix>/health/<source>``: state, frames per second since the last report, the median
capture-to-publish latency, drops so far. The RGB source and the VR bridge make their own
(their states say more: no person, frozen camera, no XR session); the others use this one.
"""

from __future__ import annotations

import statistics
import time

from exbody_msgs import SchemaError, SourceHealth, encode


class HealthReporter:
    """Counts what a source publishes and drops; ``maybe_report`` sends a report when one is
    due (call it from the publishing loop), ``final`` sends the last one (``ended``)."""

    def __init__(self, session, key: str, source: str, every_secs: float = 1.0) -> None:
        self.pub = session.declare_publisher(key)
        self.source = source
        self.every = every_secs
        self.seq = 0
        self.drops = 0
        self.frames = 0
        self.latencies: list[float] = []
        self.last = time.monotonic()
        self.last_frames = 0

    def published(self, latency_ms: float | None = None) -> None:
        self.frames += 1
        if latency_ms is not None and latency_ms >= 0.0:
            self.latencies.append(latency_ms)

    def dropped(self, n: int = 1) -> None:
        self.drops += n

    def report(self, state: str, detail: str | None = None) -> SourceHealth:
        now = time.monotonic()
        fps = (self.frames - self.last_frames) / max(now - self.last, 1e-9)
        h = SourceHealth(source=self.source, seq=self.seq, stamp_secs=time.time(), state=state,
                         fps=min(max(fps, 0.0), 10_000.0),
                         latency_ms=statistics.median(self.latencies) if self.latencies else None,
                         drops=self.drops, detail=None if detail is None else detail[:200])
        try:
            self.pub.put(encode(h, check=True))
        except SchemaError as e:  # a state name too long, say: reported, not fatal
            print(f"{self.source}: health report not sent: {e}", flush=True)
        self.seq += 1
        self.latencies = []
        self.last, self.last_frames = now, self.frames
        return h

    def maybe_report(self, state: str = "running", detail: str | None = None) -> SourceHealth | None:
        if time.monotonic() - self.last >= self.every:
            return self.report(state, detail)
        return None

    def final(self, state: str = "ended", detail: str | None = None) -> None:
        self.report(state, detail)
        self.pub.undeclare()
