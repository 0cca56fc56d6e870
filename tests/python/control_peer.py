#!/usr/bin/env python3
"""An operator's control sender that stays connected, for tests that cut the network under it.

    python tests/python/control_peer.py --connect tcp/10.213.0.1:PORT --prefix P --sender NAME

Opens a zenoh peer session connected to the endpoint (no listener, no multicast scouting) and
subscribes to ``<P>/twin/state``; prints ``ready`` once the session is open. Then reads
commands from stdin, one a line:

- ``<op> [name]`` (``estop``, ``release``, ``select_policy walk`` ...): puts one ``Control``
  with the next ``seq`` (1, 2, ...) on ``<P>/control`` and prints ``sent <op> <seq>``;
- ``states``: prints ``states <n>``, the twin states received so far.

Exits 0 at the end of stdin.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "motion_sources"))

import exbody_msgs as M  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--prefix", default="exbody")
    p.add_argument("--sender", default="control_peer")
    args = p.parse_args(argv)

    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps(args.connect))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/exit_on_failure", "false")
    session = zenoh.open(config)
    keys = M.Keys(args.prefix)
    lock = threading.Lock()
    received = [0]

    def on_state(_sample) -> None:
        with lock:
            received[0] += 1

    sub = session.declare_subscriber(keys.twin_state(), on_state)
    print("ready", flush=True)
    seq = 0
    try:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "states":
                with lock:
                    print(f"states {received[0]}", flush=True)
                continue
            command = getattr(M.ControlCommand, words[0])(*words[1:])
            seq += 1
            session.put(keys.control(), M.encode(M.Control(sender=args.sender, seq=seq, command=command)))
            print(f"sent {words[0]} {seq}", flush=True)
    finally:
        sub.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
