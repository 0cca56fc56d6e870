"""One steady-clock publishing loop for the Python sources that publish on a time grid.

Frame k is due at ``start + k / rate`` on the monotonic clock. A loop that falls behind by more
than one period (suspended, overloaded) resumes on the grid at the current time and counts the
frames it skipped, instead of bursting them out. SIGINT and SIGTERM stop it between frames;
the publisher and session are closed after a short grace period so the last frames leave.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Callable


def publish_on_grid(session, key: str, rate_hz: float, duration_secs: float | None,
                    payload: Callable[[int, int, float], bytes], *, name: str,
                    status: Callable[[int, float], str] = lambda seq, t: "",
                    health: tuple[str, str] | None = None) -> int:
    """Publishes ``payload(seq, k, t)`` on ``key`` at ``rate_hz`` until ``duration_secs`` of
    grid time (None: until stopped); prints a status line a second (``status(seq, t)`` adds to
    it). ``health = (key, source)``: a ``SourceHealth`` a second on that key (frames skipped
    behind the grid are its drops; latency is how late each frame left after its due time).
    Closes the session. Returns the number of frames published."""
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    pub = session.declare_publisher(key)
    reporter = None
    if health is not None:
        from source_health import HealthReporter

        reporter = HealthReporter(session, health[0], health[1])
    period = 1.0 / rate_hz
    seq = 0
    k = 0  # frame index on the time grid
    skipped = 0
    start = time.monotonic()
    last_status = start
    last_status_seq = 0
    try:
        while not stop.is_set():
            t = k * period
            if duration_secs is not None and t > duration_secs + 1e-9:
                break
            due = start + t
            now = time.monotonic()
            if due > now:
                if stop.wait(due - now):
                    break
            elif now - due > period:
                k_now = int((now - start) / period)
                skipped += k_now - k
                if reporter is not None:
                    reporter.dropped(k_now - k)
                k = k_now
                continue
            pub.put(payload(seq, k, t))
            seq += 1
            k += 1
            now = time.monotonic()
            if reporter is not None:
                reporter.published(1e3 * (now - due))
                reporter.maybe_report()
            if now - last_status >= 1.0:
                rate = (seq - last_status_seq) / (now - last_status)
                extra = status(seq, t)
                print(f"{name}: seq={seq} t={t:.2f}s{' ' + extra if extra else ''} rate={rate:.1f}Hz skipped={skipped}",
                      flush=True)
                last_status = now
                last_status_seq = seq
    except KeyboardInterrupt:
        pass
    finally:
        try:
            if reporter is not None:
                reporter.final()
            time.sleep(0.1)  # let the last frames leave before the transport closes
            pub.undeclare()
        finally:
            session.close()
    print(f"{name}: stopped after {seq} frames", flush=True)
    return seq
