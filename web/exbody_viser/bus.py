"""The viewer's side of the zenoh bus: the server's state in, control requests out.

Callbacks from zenoh only decode and store: the latest ``TwinState``, ``LinkPoses`` and ``SessionInfo``
sit in single slots (a newer one replaces an older one; nothing queues up), and payloads the
schema refuses are counted per key with the last error kept. The viewer reads a consistent
:class:`Snapshot` whenever it draws.

The session is a zenoh peer that connects to the server's endpoint and keeps retrying in
the background, so the viewer starts before the server, and a restarted server is picked
up again without restarting the viewer. It listens nowhere unless asked.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from .msgs import M

log = logging.getLogger("exbody_viser.bus")

# A server that has sent nothing for this long is "lost"; the HUD says so.
STATE_TIMEOUT_S = 1.0
# The tick rate is measured over this window of received states.
RATE_WINDOW_S = 2.0
# How often to ask for SessionInfo while none has arrived recently.
INFO_QUERY_PERIOD_S = 2.0


def zenoh_config(connect: list[str], listen: list[str], mode: str = "peer", scouting: bool = False,
                 config_file: str | None = None):
    """A zenoh config like the other exbody tools: no multicast scouting, listen only where
    asked, and retry the connect endpoints forever (in the background) when they fail."""
    import zenoh

    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "true" if scouting else "false")
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/exit_on_failure", "false")
    config.insert_json5("connect/retry", "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}")
    return config


@dataclass
class KeyStats:
    """What arrived on one subscribed key."""

    received: int = 0
    refused: int = 0
    last_error: str | None = None


@dataclass
class Snapshot:
    """A consistent copy of what the viewer knows, at ``now`` (monotonic seconds)."""

    now: float
    state: Any | None  # M.TwinState
    state_seq: int  # increments with every accepted TwinState
    links: Any | None  # M.LinkPoses: where the twin's and the ghost's links are (the server's FK)
    state_age_s: float | None
    info: Any | None  # M.SessionInfo
    info_age_s: float | None
    tick_rate_hz: float | None  # server ticks per second, measured from the states' ticks
    recv_rate_hz: float | None  # states received per second
    stats: dict[str, KeyStats] = field(default_factory=dict)
    restarts_seen: int = 0

    @property
    def connected(self) -> bool:
        return self.state is not None and self.state_age_s is not None and self.state_age_s < STATE_TIMEOUT_S

    @property
    def refused_total(self) -> int:
        return sum(s.refused for s in self.stats.values())

    @property
    def last_error(self) -> str | None:
        errs = [(k, s.last_error) for k, s in self.stats.items() if s.last_error]
        return f"{errs[-1][0]}: {errs[-1][1]}" if errs else None


class ViewerBus:
    """Subscribes to the server's state and session info; sends ``Control`` requests."""

    def __init__(self, session, prefix: str = M.DEFAULT_PREFIX, *, clock=time.monotonic) -> None:
        self.session = session
        self.keys = M.Keys(prefix)
        self.clock = clock
        self._lock = threading.Lock()
        self._state = None
        self._state_seq = 0
        self._state_at: float | None = None
        self._links = None
        self._info = None
        self._info_at: float | None = None
        self._ticks: collections.deque[tuple[float, int]] = collections.deque()
        self._restarts = 0
        self._stats = {self.keys.twin_state(): KeyStats(), self.keys.twin_links(): KeyStats(),
                       self.keys.session_info(): KeyStats()}
        self._seq: dict[str, int] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._subs = [
            session.declare_subscriber(self.keys.twin_state(), self._on_state),
            session.declare_subscriber(self.keys.twin_links(), self._on_links),
            session.declare_subscriber(self.keys.session_info(), self._on_info),
        ]
        self._query_thread = threading.Thread(target=self._query_loop, name="exbody-viser-info", daemon=True)
        self._query_thread.start()

    # -- incoming --------------------------------------------------------------------------

    def _refuse(self, key: str, err: Exception) -> None:
        with self._lock:
            st = self._stats.setdefault(key, KeyStats())
            st.refused += 1
            first = st.refused == 1
            st.last_error = str(err)
        if first:
            log.warning("refused payload on %s: %s", key, err)

    def _on_state(self, sample) -> None:
        key = self.keys.twin_state()
        try:
            st = M.decode(bytes(sample.payload.to_bytes()), M.TwinState)
        except M.SchemaError as e:
            self._refuse(key, e)
            return
        except Exception as e:  # noqa: BLE001 - a callback must never raise into zenoh
            self._refuse(key, e)
            return
        now = self.clock()
        wake = False
        with self._lock:
            self._stats[key].received += 1
            prev = self._state
            gap = self._state_at is None or now - self._state_at > STATE_TIMEOUT_S
            if prev is not None and st.tick < prev.tick:
                # Ticks went back: a new server (or session) behind the same key.
                self._ticks.clear()
                self._restarts += 1
                wake = True
            if gap:
                wake = True
            self._state = st
            self._state_seq += 1
            self._state_at = now
            self._ticks.append((now, st.tick))
            while self._ticks and now - self._ticks[0][0] > RATE_WINDOW_S:
                self._ticks.popleft()
        if wake:
            self._wake.set()

    def _on_links(self, sample) -> None:
        key = self.keys.twin_links()
        try:
            links = M.decode(bytes(sample.payload.to_bytes()), M.LinkPoses)
        except Exception as e:  # noqa: BLE001 - SchemaError, or anything odd; never into zenoh
            self._refuse(key, e)
            return
        with self._lock:
            self._stats[key].received += 1
            self._links = links

    def _on_info(self, sample) -> None:
        self._accept_info(self.keys.session_info(), bytes(sample.payload.to_bytes()))

    def _accept_info(self, key: str, payload: bytes) -> None:
        try:
            info = M.decode(payload, M.SessionInfo)
        except Exception as e:  # noqa: BLE001 - SchemaError, or anything odd in a reply
            self._refuse(key, e)
            return
        with self._lock:
            self._stats[key].received += 1
            self._info = info
            self._info_at = self.clock()

    def _query_loop(self) -> None:
        """Asks for SessionInfo when there is none, when it is old, or when woken (states
        resumed after a gap, or ticks went back: a new server). Published info is taken as
        it comes; the query covers a viewer that starts between two publications."""
        while not self._stop.is_set():
            woken = self._wake.wait(INFO_QUERY_PERIOD_S)
            self._wake.clear()
            if self._stop.is_set():
                break
            with self._lock:
                age = None if self._info_at is None else self.clock() - self._info_at
            if not woken and age is not None and age < INFO_QUERY_PERIOD_S:
                continue
            try:
                replies = self.session.get(self.keys.session_info(), timeout=1.0)
                for reply in replies:
                    if reply.ok is not None:
                        self._accept_info(self.keys.session_info(), bytes(reply.ok.payload.to_bytes()))
            except Exception as e:  # noqa: BLE001 - a closed session while stopping, a timeout
                if not self._stop.is_set():
                    log.debug("session info query failed: %s", e)
            time.sleep(0.2)  # at most a few queries a second, however often woken

    # -- reading ---------------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        now = self.clock()
        with self._lock:
            tick_rate = recv_rate = None
            if len(self._ticks) >= 2:
                (t0, k0), (t1, k1) = self._ticks[0], self._ticks[-1]
                if t1 - t0 > 0.25:
                    tick_rate = (k1 - k0) / (t1 - t0)
                    recv_rate = (len(self._ticks) - 1) / (t1 - t0)
            return Snapshot(
                now=now,
                state=self._state,
                state_seq=self._state_seq,
                links=self._links,
                state_age_s=None if self._state_at is None else now - self._state_at,
                info=self._info,
                info_age_s=None if self._info_at is None else now - self._info_at,
                tick_rate_hz=tick_rate,
                recv_rate_hz=recv_rate,
                stats={k: KeyStats(v.received, v.refused, v.last_error) for k, v in self._stats.items()},
                restarts_seen=self._restarts,
            )

    # -- outgoing --------------------------------------------------------------------------

    def send_control(self, sender: str, command) -> int:
        """Puts one ``Control`` on the server's control key; returns its ``seq``."""
        with self._lock:
            seq = self._seq.get(sender, 0)
            self._seq[sender] = seq + 1
        msg = M.Control(sender=sender, seq=seq, command=command)
        M.validate(msg)
        self.session.put(self.keys.control(), M.encode(msg))
        log.info("control %s seq %d: %s%s", sender, seq, command.op, f" {command.name!r}" if command.name is not None else "")
        return seq

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._query_thread.join(timeout=2.0)
