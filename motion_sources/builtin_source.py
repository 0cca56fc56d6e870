#!/usr/bin/env python3
"""Publishes the built-in motion program as MotionFrame messages over zenoh.

    python motion_sources/builtin_source.py --connect tcp/127.0.0.1:7447 \\
        --prefix exbody --source builtin_py --rate-hz 50 [--duration-secs S]

Frames go to ``<prefix>/motion/<source>`` on a steady clock: frame k is due at
``start + k / rate`` on the monotonic clock and carries ``stamp_secs = k / rate`` (program
time), so there is no drift; when the process falls more than one period behind it skips
ahead on the same grid instead of bursting. ``seq`` counts published frames from 0.

The frames come from the program's one implementation, the server's, through
``exbody motion builtin`` (:class:`builtin_motion.ProgramStream`): the binary must be built
(``./dev setup``) or named by ``--exbody`` / ``EXBODY_BIN``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from builtin_motion import ProgramStream  # noqa: E402
from exbody_msgs import DEFAULT_PREFIX, Keys, encode, validate  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="builtin_py")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--duration-secs", type=float, default=None,
                   help="stop after this much program time (default: run until stopped)")
    p.add_argument("--motions", default=None, help="motions TOML (default: builtin_motions.toml)")
    p.add_argument("--twin-config", default=None, help="twin TOML (default: g1_twin.toml)")
    p.add_argument("--walk", action="store_true",
                   help="include the stepping clips (the walk): for a controller that can step")
    p.add_argument("--exbody", default=None, help="the exbody binary (default: EXBODY_BIN, the build, the PATH)")
    args = p.parse_args(argv)
    if not (args.rate_hz > 0 and math.isfinite(args.rate_hz)):
        p.error("--rate-hz must be > 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    return args


def make_program(args: argparse.Namespace) -> ProgramStream:
    return ProgramStream(rate_hz=args.rate_hz, walk=args.walk, source=args.source, motions=args.motions,
                         twin_config=args.twin_config, exbody=args.exbody)


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """The zenoh flags every publisher takes (read back by :func:`zenoh_config`)."""
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (repeatable); none by default")
    p.add_argument("--mode", choices=["peer", "client"], default="peer")
    p.add_argument("--scouting", action="store_true",
                   help="enable multicast scouting (disabled by default)")
    p.add_argument("--zenoh-config", "--config", dest="zenoh_config", default=None, metavar="FILE",
                   help="a zenoh JSON5 config as the base (TLS, user/password); flags override its endpoints")


def zenoh_config(mode: str, connect: list[str], listen: list[str], scouting: bool, config_file: str | None = None):
    """A zenoh config: no multicast scouting unless asked, listen only where asked. With
    ``config_file`` (a zenoh JSON5 file, e.g. a TLS + user/password client config made by
    ``server/config/make_secure_config.py``) that file is the base and only the given
    endpoints override it."""
    import zenoh

    if config_file:
        config = zenoh.Config.from_file(config_file)
        config.insert_json5("mode", json.dumps(mode))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(connect))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(listen))
        if scouting:
            config.insert_json5("scouting/multicast/enabled", "true")
        return config
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "true" if scouting else "false")
    config.insert_json5("connect/endpoints", json.dumps(connect))
    # A peer listens on tcp/[::]:0 by default: listen only where asked.
    config.insert_json5("listen/endpoints", json.dumps(listen))
    return config


def publish(args: argparse.Namespace, program: ProgramStream) -> int:
    import zenoh

    from steady_publisher import publish_on_grid

    key = Keys(args.prefix).motion(args.source)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    print(f"builtin_source: publishing `{key}` at {args.rate_hz:g} Hz "
          f"(mode {args.mode}, connect {args.connect or '-'}, listen {args.listen or '-'})",
          flush=True)

    label = [""]

    def payload(seq: int, k: int, _t: float) -> bytes:
        msg = program.frame(k)
        msg.seq = seq
        label[0] = msg.label or ""
        validate(msg)
        return encode(msg)

    try:
        publish_on_grid(session, key, args.rate_hz, args.duration_secs, payload, name="builtin_source",
                        status=lambda _seq, _t: f"label={label[0]}",
                        health=(Keys(args.prefix).health(args.source), args.source))
    finally:
        program.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        program = make_program(args)
    except (OSError, ValueError, EOFError) as e:  # no binary, or it refused the program
        print(f"builtin_source: {e}", file=sys.stderr)
        return 2
    return publish(args, program)


if __name__ == "__main__":
    sys.exit(main())
