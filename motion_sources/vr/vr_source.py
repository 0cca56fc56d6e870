#!/usr/bin/env python3
"""The VR source: a WebXR page (``web/webxr/``) and its bridge onto the zenoh bus.

    .venv/bin/python motion_sources/vr/vr_source.py --connect tcp/127.0.0.1:7447 [--prefix exbody]
        [--source quest] [--host 127.0.0.1] [--port 8766] [--cert FILE --key FILE]
        [--viewer-url URL] [--label L] [--health-every SECS] [--log-every SECS]
    # then open http://127.0.0.1:8766/ in a WebXR browser and press Enter VR

One port serves both the page's static files (plain HTTP GETs, answered in the ``websockets``
server's ``process_request`` hook) and the WebSocket the page streams on (``/ws``). On every XR
frame the page sends one JSON message::

    {"type": "frame", "seq": 17, "sent_ms": 1234.5, "age_ms": 0.4,
     "head":  {"pos": [x, y, z], "quat_xyzw": [x, y, z, w]},
     "left":  {"pos": [...], "quat_xyzw": [...]} | null,      # grip space; null: not tracked
     "right": {...} | null,
     "left_stick": [x, y], "right_stick": [x, y]}             # xr-standard axes[2], axes[3]

in the page's ``local-floor`` reference space as WebXR gives them (metres, +Y up, -Z forward,
floor at y = 0; quaternions x, y, z, w), and ``{"type": "hello", "session": ...}`` when it
connects, ``{"type": "session", "state": "started" | "ended", "detail": ...}`` when its XR session
starts or ends. Each frame is checked (JSON, lengths, finite values, positions within
``MAX_ABS_XR_POS_M`` of the origin, unit quaternions, sticks in [-1, 1]) and published as a
``VrPoseFrame`` on ``<prefix>/vr/<source>`` (quaternions reordered to w, x, y, z; a hand not
tracked is None); a frame that fails is a drop, counted and logged at most every 5 s, never
fatal. ``seq`` counts published frames from 0 across page reconnects.

Capture time: the browser's clock is not trusted (a headset's may be off by seconds), so the
stamp is the bridge's Unix time at arrival, less the frame's age on the page when it was sent
(``age_ms``) and half the WebSocket round trip (measured by pings once a second), made strictly
increasing. The capture-to-publish latency of the health report is measured from it.

Health (``SourceHealth`` on ``<prefix>/health/<source>``, every ``--health-every`` s, 1):
``no_page`` (no page connected), ``no_session`` (a page, no XR session), ``running`` (frames
arriving), ``stalled`` (the page has a session but sent no frame for 0.5 s: a hidden page),
``session_ended`` (the page's XR session ended), ``stopped`` (this process is stopping); the
published rate, the median capture-to-publish latency, the drops so far. One page drives at a
time: a second page's frames are ignored (and it is told) while the first one sends.

A Quest on the LAN needs HTTPS (WebXR is only offered to secure contexts: https or localhost):
``--host 0.0.0.0 --cert cert.pem --key key.pem`` (the default bind is 127.0.0.1). Exit codes:
0 on Ctrl-C or SIGTERM, 2 for a port in use, a missing certificate or a bad flag.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import logging
import math
import signal
import ssl
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from exbody_msgs import (  # noqa: E402
    DEFAULT_PREFIX,
    MAX_ABS_XR_POS_M,
    MAX_HEALTH_TEXT,
    Keys,
    SchemaError,
    SourceHealth,
    VrPoseFrame,
    XrPose,
    encode,
)

REPO = HERE.parents[1]
WEB_DIR = REPO / "web" / "webxr"
WS_PATH = "/ws"
STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/webxr.js": ("webxr.js", "text/javascript; charset=utf-8"),
}
#: Largest WebSocket message accepted (a frame is ~400 bytes).
MAX_MESSAGE_BYTES = 64 * 1024
#: A quaternion whose norm is this close to 1 is renormalised; farther, the frame is refused.
QUAT_RENORM_TOLERANCE = 1e-2
#: A stick axis this far past +-1 is clamped; farther, the frame is refused.
STICK_TOLERANCE = 0.05
#: Frames are "arriving" while the last one is younger than this.
RUNNING_WITHIN_SECS = 0.5
#: Another page's frames are accepted once the driving page has been silent this long.
TAKEOVER_SECS = 0.5
#: Most time a frame may have spent on the page (age_ms) or the network (half the round trip)
#: in the capture stamp's estimate.
MAX_AGE_SECS = 1.0
DROP_LOG_EVERY_SECS = 5.0


def log(msg: str) -> None:
    print(f"vr_source: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# JSON -> VrPoseFrame
# --------------------------------------------------------------------------------------------


class FrameError(ValueError):
    """A page message that cannot be published; the text says which field and why."""


def _numbers(value: Any, n: int, what: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        got = f"{len(value)} values" if isinstance(value, list) else type(value).__name__
        raise FrameError(f"{what}: expected {n} numbers, got {got}")
    out = []
    for i, v in enumerate(value):
        # bool is an int in Python: refused, as JSON true is not a coordinate.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise FrameError(f"{what}[{i}]: not a number ({v!r})")
        v = float(v)
        if not math.isfinite(v):
            raise FrameError(f"{what}[{i}]: not finite ({v})")
        out.append(v)
    return out


def xr_pose(obj: Any, what: str) -> XrPose:
    """``{"pos": [x, y, z], "quat_xyzw": [x, y, z, w]}`` (WebXR's order) -> XrPose (w, x, y, z)."""
    if not isinstance(obj, dict):
        raise FrameError(f"{what}: expected an object, got {type(obj).__name__}")
    pos = _numbers(obj.get("pos"), 3, f"{what}.pos")
    for i, v in enumerate(pos):
        if abs(v) > MAX_ABS_XR_POS_M:
            raise FrameError(f"{what}.pos[{i}]: {v} m is farther than {MAX_ABS_XR_POS_M:g} m from the origin")
    x, y, z, w = _numbers(obj.get("quat_xyzw"), 4, f"{what}.quat_xyzw")
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > QUAT_RENORM_TOLERANCE:
        raise FrameError(f"{what}.quat_xyzw: norm {norm:.4f} is not 1")
    return XrPose(pos_m=pos, quat_wxyz=[w / norm, x / norm, y / norm, z / norm])


def _stick(value: Any, what: str) -> list[float]:
    if value is None:
        return [0.0, 0.0]
    axes = _numbers(value, 2, what)
    for i, v in enumerate(axes):
        if abs(v) > 1.0 + STICK_TOLERANCE:
            raise FrameError(f"{what}[{i}]: {v} is outside [-1, 1]")
    return [min(1.0, max(-1.0, v)) for v in axes]


def frame_from_json(msg: dict, *, source: str, seq: int, capture_stamp_secs: float,
                    label: str | None = None) -> VrPoseFrame:
    """A page's ``frame`` message as a checked VrPoseFrame (raises FrameError)."""
    if not isinstance(msg, dict):
        raise FrameError(f"expected an object, got {type(msg).__name__}")
    hands = {}
    for side in ("left", "right"):
        v = msg.get(side)
        hands[side] = None if v is None else xr_pose(v, side)
    return VrPoseFrame(
        source=source, seq=seq, capture_stamp_secs=capture_stamp_secs, label=label,
        head=xr_pose(msg.get("head"), "head"), left_hand=hands["left"], right_hand=hands["right"],
        left_stick=_stick(msg.get("left_stick"), "left_stick"),
        right_stick=_stick(msg.get("right_stick"), "right_stick"),
    )


def parse_message(data: str | bytes) -> dict:
    """A page message: a JSON object with a string ``type`` (raises FrameError)."""
    if isinstance(data, bytes):
        raise FrameError("binary message (the page sends JSON text)")
    try:
        msg = json.loads(data)
    except ValueError as e:  # json.JSONDecodeError, and NaN/Infinity are parsed: checked later
        raise FrameError(f"not JSON: {e}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise FrameError("not a JSON object with a `type`")
    return msg


def _clamped_secs(value: Any, limit: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return 0.0
    return min(max(float(value), 0.0), limit)


# --------------------------------------------------------------------------------------------
# The bridge's state: pages, frames, health (no I/O: unit-tested on its own)
# --------------------------------------------------------------------------------------------


@dataclass
class Page:
    peer: str
    session: str = "none"  # the page's own word: none, ready, running, ended, failed, unavailable
    last_ack_mono: float = -math.inf
    told_inactive: bool = False


@dataclass
class Stats:
    published: int = 0
    drops: int = 0
    ignored: int = 0
    drops_since_log: int = 0
    last_drop: str | None = None
    last_drop_log_mono: float = -math.inf
    period_published: int = 0
    period_latency_ms: list[float] = field(default_factory=list)


class Bridge:
    """Turns page messages into published VrPoseFrames and reports health.

    ``publish(key_kind, payload)`` sends encoded bytes: ``"vr"`` for frames, ``"health"`` for
    reports. Times are passed in (``unix``: time.time(), ``mono``: time.monotonic()) so tests
    drive it with their own clock."""

    def __init__(self, *, source: str, label: str | None, publish: Callable[[str, bytes], None],
                 now_mono: float, log: Callable[[str], None] = log):
        self.source = source
        self.label = label
        self.publish = publish
        self.log = log
        self.pages: dict[int, Page] = {}
        self.next_page = 0
        self.driver: int | None = None  # the page whose frames are published
        self.last_frame_mono = -math.inf
        self.last_stamp = -math.inf
        self.session = "none"  # the latest session word any page reported
        self.session_detail: str | None = None
        self.stats = Stats()
        self.health_seq = 0
        self.state = "no_page"
        self.period_start_mono = now_mono
        self.stopping = False

    # -- pages --------------------------------------------------------------------------

    def connect(self, peer: str) -> int:
        pid = self.next_page
        self.next_page += 1
        self.pages[pid] = Page(peer=peer)
        self.log(f"page connected from {peer} ({len(self.pages)} connected)")
        return pid

    def disconnect(self, pid: int, why: str = "") -> None:
        page = self.pages.pop(pid, None)
        if page is None:
            return
        if self.driver == pid:
            self.driver = None
        self.log(f"page {page.peer} disconnected{f' ({why})' if why else ''} ({len(self.pages)} connected)")

    def on_message(self, pid: int, data: str | bytes, *, unix: float, mono: float,
                   rtt_secs: float = 0.0) -> list[dict]:
        """Handles one message from page ``pid``; returns the replies to send it."""
        page = self.pages.get(pid)
        if page is None:
            return []
        try:
            msg = parse_message(data)
            kind = msg["type"]
            if kind == "frame":
                return self._on_frame(pid, page, msg, unix=unix, mono=mono, rtt_secs=rtt_secs)
            if kind == "hello":
                self._set_session(page, str(msg.get("session", "none")), None)
                return [self._status(pid)]
            if kind == "session":
                word = {"started": "running", "ended": "ended"}.get(msg.get("state"), str(msg.get("state")))
                detail = msg.get("detail")
                self._set_session(page, word, detail if isinstance(detail, str) else None)
                return []
            raise FrameError(f"unknown message type `{kind[:40]}`")
        except FrameError as e:
            self.drop(str(e), mono)
            return []

    def _status(self, pid: int) -> dict:
        return {"type": "status", "source": self.source, "active": self.driver in (None, pid)}

    def _set_session(self, page: Page, word: str, detail: str | None) -> None:
        word = word[:40]
        if word != page.session:
            self.log(f"page {page.peer}: XR session {word}{f': {detail[:120]}' if detail else ''}")
        page.session = word
        self.session = word
        self.session_detail = detail[:120] if detail else None

    def _on_frame(self, pid: int, page: Page, msg: dict, *, unix: float, mono: float,
                  rtt_secs: float) -> list[dict]:
        t0 = time.perf_counter()
        age = _clamped_secs(msg.get("age_ms", 0.0), 1000.0 * MAX_AGE_SECS) / 1000.0
        stamp = unix - age - min(max(rtt_secs, 0.0), 2.0 * MAX_AGE_SECS) / 2.0
        stamp = max(stamp, self.last_stamp + 1e-6)
        # Checked first: a bad frame is a drop whichever page sent it.
        frame = frame_from_json(msg, source=self.source, seq=self.stats.published,
                                capture_stamp_secs=stamp, label=self.label)
        if self.driver not in (None, pid) and mono - self.last_frame_mono < TAKEOVER_SECS:
            self.stats.ignored += 1
            if not page.told_inactive:
                page.told_inactive = True
                self.log(f"page {page.peer}: ignored, another page is sending")
                return [self._status(pid)]
            return []
        if self.driver != pid:
            if self.driver is not None:
                self.log(f"page {page.peer} takes over (the other page went silent)")
            self.driver = pid
            page.told_inactive = False
        page.session = "running"
        self.session = "running"
        try:
            payload = encode(frame, check=True)
        except SchemaError as e:
            raise FrameError(f"schema: {e}") from None
        self.publish("vr", payload)
        self.last_stamp = stamp
        self.last_frame_mono = mono
        self.stats.published += 1
        self.stats.period_published += 1
        published_unix = unix + (time.perf_counter() - t0)
        self.stats.period_latency_ms.append(1000.0 * (published_unix - stamp))
        replies = []
        if mono - page.last_ack_mono >= 0.5 and isinstance(msg.get("sent_ms"), (int, float)):
            page.last_ack_mono = mono
            replies.append({"type": "ack", "seq": msg.get("seq"), "sent_ms": msg["sent_ms"]})
        return replies

    def drop(self, why: str, mono: float) -> None:
        self.stats.drops += 1
        self.stats.drops_since_log += 1
        self.stats.last_drop = why[:160]
        if mono - self.stats.last_drop_log_mono >= DROP_LOG_EVERY_SECS:
            self.log(f"dropped {self.stats.drops_since_log} message(s) since the last report "
                     f"({self.stats.drops} in all); last: {self.stats.last_drop}")
            self.stats.last_drop_log_mono = mono
            self.stats.drops_since_log = 0

    # -- health -------------------------------------------------------------------------

    def current_state(self, mono: float) -> str:
        if self.stopping:
            return "stopped"
        if not self.pages:
            return "no_page"
        if mono - self.last_frame_mono < RUNNING_WITHIN_SECS:
            return "running"
        if self.session == "ended":
            return "session_ended"
        if self.session == "running":
            return "stalled"
        return "no_session"

    def health(self, *, unix: float, mono: float) -> SourceHealth:
        """The report for the period since the last one (and starts the next period)."""
        state = self.current_state(mono)
        if state != self.state:
            self.log(f"state {self.state} -> {state}")
            self.state = state
        secs = max(mono - self.period_start_mono, 1e-3)
        lat = self.stats.period_latency_ms
        parts = [f"{len(self.pages)} page(s)"]
        if self.pages:
            parts.append(f"session {self.session}" + (f" ({self.session_detail})" if self.session_detail else ""))
        if self.stats.ignored:
            parts.append(f"{self.stats.ignored} frames of a second page ignored")
        if self.stats.last_drop:
            parts.append(f"last drop: {self.stats.last_drop}")
        detail = "; ".join(parts).encode()[:MAX_HEALTH_TEXT].decode(errors="ignore")
        h = SourceHealth(
            source=self.source, seq=self.health_seq, stamp_secs=unix, state=state,
            fps=min(self.stats.period_published / secs, 10_000.0),
            latency_ms=min(max(statistics.median(lat), 0.0), 3.6e6) if lat else None,
            drops=self.stats.drops, detail=detail,
        )
        self.health_seq += 1
        self.period_start_mono = mono
        self.stats.period_published = 0
        self.stats.period_latency_ms = []
        return h

    def publish_health(self, *, unix: float, mono: float) -> SourceHealth:
        h = self.health(unix=unix, mono=mono)
        self.publish("health", encode(h, check=True))
        return h


def health_line(h: SourceHealth, published: int) -> str:
    lat = "-" if h.latency_ms is None else f"{h.latency_ms:.1f} ms"
    return f"health: {h.state}, {h.fps:.1f} frames/s, capture-to-publish {lat}, {published} published, {h.drops} drops"


# --------------------------------------------------------------------------------------------
# The server: static files and the WebSocket on one port
# --------------------------------------------------------------------------------------------


class _QuietHandshakes(logging.Filter):
    """Browsers open and drop spare connections: a failed opening handshake is not news."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.getMessage() != "opening handshake failed"


def _http_response(status: int, reason: str, body: bytes, ctype: str):
    import email.utils

    from websockets.datastructures import Headers
    from websockets.http11 import Response

    return Response(status, reason, Headers([
        ("Date", email.utils.formatdate(usegmt=True)),
        ("Connection", "close"),
        ("Content-Length", str(len(body))),
        ("Content-Type", ctype),
        ("Cache-Control", "no-store"),
    ]), body)


def make_process_request(config: dict):
    config_body = json.dumps(config).encode()

    def process_request(connection, request):
        path = request.path.split("?", 1)[0]
        if path == WS_PATH:
            return None  # the WebSocket handshake goes on
        if path == "/config.json":
            return _http_response(200, "OK", config_body, "application/json")
        if path in STATIC:
            name, ctype = STATIC[path]
            return _http_response(200, "OK", (WEB_DIR / name).read_bytes(), ctype)
        return _http_response(404, "Not Found", b"not found\n", "text/plain; charset=utf-8")

    return process_request


def ssl_context(cert: str | None, key: str | None) -> ssl.SSLContext | None:
    if not cert and not key:
        return None
    if not (cert and key):
        raise InputError("--cert and --key go together")
    for what, p in (("certificate", cert), ("key", key)):
        if not Path(p).is_file():
            raise InputError(f"{what} not found: {p}")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as e:
        raise InputError(f"cannot load the certificate {cert} and key {key}: {e}") from None
    return ctx


class InputError(Exception):
    """A bad flag or file: exit 2 with the message."""


async def run_server(args: argparse.Namespace, bridge: Bridge, ctx: ssl.SSLContext | None,
                     stop: asyncio.Event) -> None:
    import websockets
    from websockets.asyncio.server import serve

    config = {"source": bridge.source, "viewer_url": args.viewer_url, "label": args.label, "ws_path": WS_PATH}

    async def handler(conn) -> None:
        pid = bridge.connect(f"{conn.remote_address[0]}:{conn.remote_address[1]}")
        why = ""
        try:
            async for data in conn:
                for reply in bridge.on_message(pid, data, unix=time.time(), mono=time.monotonic(),
                                               rtt_secs=conn.latency):
                    await conn.send(json.dumps(reply))
        except websockets.ConnectionClosed as e:
            why = f"code {e.rcvd.code}" if e.rcvd else "no close frame"
            if e.sent is not None and e.sent.code == 1009:  # this side closed it: a message too big
                why = f"a message over {MAX_MESSAGE_BYTES} bytes"
                bridge.drop(why, time.monotonic())
        finally:
            bridge.disconnect(pid, why)

    ws_log = logging.getLogger("vr_source.websockets")
    ws_log.addFilter(_QuietHandshakes())
    try:
        server = await serve(handler, args.host, args.port, process_request=make_process_request(config),
                             ssl=ctx, max_size=MAX_MESSAGE_BYTES, ping_interval=1.0, ping_timeout=10.0,
                             compression=None, logger=ws_log)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise InputError(f"port {args.port} on {args.host} is in use (another vr_source.py? "
                             f"pass --port)") from None
        if e.errno == errno.EADDRNOTAVAIL:
            raise InputError(f"cannot bind {args.host}: not an address of this machine") from None
        raise InputError(f"cannot listen on {args.host}:{args.port}: {e}") from None
    port = server.sockets[0].getsockname()[1]
    scheme = "https" if ctx else "http"
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "") else args.host
    log(f"VR page: {scheme}://{shown}:{port}/ (WebSocket {WS_PATH}; bound to {args.host})")
    if args.host not in ("127.0.0.1", "localhost", "::1") and ctx is None:
        log("note: a headset on the network needs https (WebXR wants a secure context): pass --cert/--key")

    async def health_loop() -> None:
        last_log = time.monotonic()
        while True:
            try:
                await asyncio.wait_for(stop.wait(), timeout=args.health_every)
                return
            except TimeoutError:
                pass
            h = bridge.publish_health(unix=time.time(), mono=time.monotonic())
            if args.log_every > 0 and time.monotonic() - last_log >= args.log_every:
                last_log = time.monotonic()
                log(health_line(h, bridge.stats.published))

    health = asyncio.create_task(health_loop())
    try:
        await stop.wait()
    finally:
        health.cancel()
        server.close()
        await server.wait_closed()


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from builtin_source import add_zenoh_arguments

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="quest", help="the source name: key <prefix>/vr/<source> (default quest)")
    p.add_argument("--label", default=None, help="label sent with every frame")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the page and WebSocket bind to (default 127.0.0.1; 0.0.0.0 for a headset on the LAN)")
    p.add_argument("--port", type=int, default=8766, help="port of the page and WebSocket (default 8766; 0: any free port)")
    p.add_argument("--cert", default=None, help="TLS certificate (PEM): serve https/wss")
    p.add_argument("--key", default=None, help="TLS private key (PEM) of --cert")
    p.add_argument("--viewer-url", default=None, help="the twin's viewer URL, linked from the page")
    p.add_argument("--health-every", type=float, default=1.0, metavar="SECS",
                   help="period of the SourceHealth reports (default 1)")
    p.add_argument("--log-every", type=float, default=10.0, metavar="SECS",
                   help="period of the health line on stderr (default 10; 0: only state changes)")
    args = p.parse_args(argv)
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    if not 0 <= args.port <= 65535:
        p.error("--port must be in 0..65535")
    if not (args.health_every > 0 and math.isfinite(args.health_every)):
        p.error("--health-every must be > 0")
    if args.log_every < 0:
        p.error("--log-every must be >= 0")
    return args


def run(args: argparse.Namespace) -> int:
    import zenoh

    from builtin_source import zenoh_config

    ctx = ssl_context(args.cert, args.key)
    keys = Keys(args.prefix)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    pubs = {"vr": session.declare_publisher(keys.vr(args.source)),
            "health": session.declare_publisher(keys.health(args.source))}
    bridge = Bridge(source=args.source, label=args.label, publish=lambda kind, b: pubs[kind].put(b),
                    now_mono=time.monotonic())
    log(f"publishing `{keys.vr(args.source)}` and `{keys.health(args.source)}` "
        f"(mode {args.mode}, connect {args.connect or '-'}, listen {args.listen or '-'})")

    async def main_async() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await run_server(args, bridge, ctx, stop)

    try:
        asyncio.run(main_async())
    finally:
        bridge.stopping = True
        try:
            h = bridge.publish_health(unix=time.time(), mono=time.monotonic())
            time.sleep(0.1)  # let the last report leave before the transport closes
            log(health_line(h, bridge.stats.published))
            for pub in pubs.values():
                pub.undeclare()
        finally:
            session.close()
    log(f"stopped after {bridge.stats.published} frames published, {bridge.stats.drops} drops")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return run(args)
    except InputError as e:
        log(f"error: {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
