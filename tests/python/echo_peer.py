#!/usr/bin/env python3
"""Cross-process round trip for the Rust integration tests.

    python tests/python/echo_peer.py --connect tcp/127.0.0.1:PORT --prefix P \\
        --count N --timeout-secs T

Opens a zenoh peer session connected to the endpoint (no listener, no multicast scouting)
and subscribes to ``<P>/rt/out/*``. Until the first message arrives it puts ``b"ready"`` on
``<P>/rt/ready`` every 100 ms, so the other side knows the subscription is live. Every
payload received is decoded strictly with ``exbody_msgs``; a valid one is re-encoded and put
on ``<P>/rt/back/<kind>``, an invalid one has its error text (utf-8) put on ``<P>/rt/err``.

Exit status: 0 once N payloads were handled (echoed or answered on ``rt/err``),
1 on timeout (T seconds from start), 2 on a usage or startup error.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "motion_sources"))

import exbody_msgs  # noqa: E402


def log(msg: str) -> None:
    print(f"echo_peer: {msg}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--prefix", default="exbody")
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--timeout-secs", type=float, default=30.0)
    args = p.parse_args(argv)
    prefix = args.prefix.rstrip("/")

    try:
        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/endpoints", json.dumps(args.connect))
        config.insert_json5("listen/endpoints", "[]")
        deadline = time.monotonic() + args.timeout_secs
        session = zenoh.open(config)
    except Exception as e:  # noqa: BLE001
        log(f"cannot open zenoh session: {e}")
        return 2

    inbox: queue.Queue = queue.Queue()
    status = 1
    try:
        sub = session.declare_subscriber(
            f"{prefix}/rt/out/*", lambda s: inbox.put(s.payload.to_bytes())
        )
        log(f"subscribed to {prefix}/rt/out/*, expecting {args.count} message(s)")
        handled = echoed = errors = 0
        next_ready = 0.0
        while handled < args.count:
            now = time.monotonic()
            if now >= deadline:
                log(f"timeout after {args.timeout_secs:g}s: {handled}/{args.count} handled")
                break
            if handled == 0 and now >= next_ready:
                session.put(f"{prefix}/rt/ready", b"ready")
                next_ready = now + 0.1
            wait = min(deadline - now, 0.1 if handled == 0 else 0.5)
            try:
                payload = inbox.get(timeout=max(wait, 0.0))
            except queue.Empty:
                continue
            handled += 1
            try:
                msg = exbody_msgs.decode(payload)
            except exbody_msgs.SchemaError as e:
                errors += 1
                session.put(f"{prefix}/rt/err", str(e).encode("utf-8"))
                log(f"#{handled}: refused ({e.category}): {e}")
                continue
            kind = type(msg).KIND
            session.put(f"{prefix}/rt/back/{kind}", exbody_msgs.encode(msg))
            echoed += 1
            log(f"#{handled}: echoed {kind} ({len(payload)} bytes)")
        else:
            status = 0
            log(f"done: {echoed} echoed, {errors} refused")
        sub.undeclare()
        # Let the last replies leave before the transport closes.
        time.sleep(0.2)
    finally:
        session.close()
    sys.stdout.flush()
    return status


if __name__ == "__main__":
    sys.exit(main())
