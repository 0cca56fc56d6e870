#!/usr/bin/env python3
"""Publishes the built-in motion program as MotionFrame messages over zenoh.

    python motion_sources/builtin_source.py --connect tcp/127.0.0.1:7447 \\
        --prefix exbody --source builtin_py --rate-hz 50 [--duration-secs S]

Frames go to ``<prefix>/motion/<source>`` on a steady clock: frame k is due at
``start + k / rate`` on the monotonic clock and carries ``stamp_secs = k / rate`` (program
time), so there is no drift; when the process falls more than one period behind it skips
ahead on the same grid instead of bursting. ``seq`` counts published frames from 0.

``--dump N [--dt 0.02]`` prints N frames as JSON lines ``{"t", "clip", "label", "joints",
"root_z"}`` (t = i * dt) without opening zenoh, for cross-language comparisons.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from builtin_motion import BuiltinProgram  # noqa: E402
from exbody_msgs import DEFAULT_PREFIX, Keys, LookaheadFrame, MotionFrame, encode, validate  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX)
    p.add_argument("--source", default="builtin_py")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--duration-secs", type=float, default=None,
                   help="stop after this much program time (default: run until stopped)")
    p.add_argument("--dump", type=int, default=None, metavar="N",
                   help="print N frames as JSON lines and exit (no zenoh)")
    p.add_argument("--dt", type=float, default=0.02, help="time step of --dump")
    p.add_argument("--motions", default=None, help="motions TOML (default: builtin_motions.toml)")
    p.add_argument("--twin-config", default=None, help="twin TOML (default: g1_twin.toml)")
    p.add_argument("--walk", action="store_true",
                   help="include the stepping clips (the walk): for a controller that can step")
    args = p.parse_args(argv)
    if not (args.rate_hz > 0 and math.isfinite(args.rate_hz)):
        p.error("--rate-hz must be > 0")
    if args.dump is not None and args.dump < 0:
        p.error("--dump must be >= 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    return args


def make_program(args: argparse.Namespace) -> BuiltinProgram:
    kwargs = {}
    if args.motions:
        kwargs["motions_path"] = args.motions
    if args.twin_config:
        kwargs["twin_config_path"] = args.twin_config
    return BuiltinProgram(stepping=args.walk, **kwargs)


def dump(program: BuiltinProgram, n: int, dt: float) -> None:
    out = sys.stdout
    for i in range(n):
        t = i * dt
        f = program.frame_at(t)
        out.write(json.dumps({"t": t, "clip": f.clip, "label": f.label,
                              "joints": f.joint_pos_rad, "root_z": f.root_z,
                              "root_x": f.root_x, "root_vx": f.root_vx}) + "\n")
    out.flush()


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


def make_frame(program: BuiltinProgram, source: str, seq: int, t: float) -> MotionFrame:
    f = program.frame_at(t)
    return MotionFrame(
        source=source,
        seq=seq,
        stamp_secs=t,
        label=f.label,
        root_pos_m=[f.root_x, 0.0, f.root_z],
        root_quat_wxyz=[1.0, 0.0, 0.0, 0.0],
        joint_pos_rad=f.joint_pos_rad,
        # It walks along +X (the walk) or stands; it knows its future (look-ahead, as the Rust source).
        root_lin_vel_mps=[f.root_vx, 0.0, 0.0],
        root_ang_vel_radps=[0.0, 0.0, 0.0],
        keypoints_m=None,
        lookahead=[_ahead(program, t, dt) for dt in (0.02, 0.1)],
    )


def _ahead(program: BuiltinProgram, t: float, dt: float) -> LookaheadFrame:
    a = program.frame_at(t + dt)
    return LookaheadFrame(dt_secs=dt, root_pos_m=[a.root_x, 0.0, a.root_z], root_quat_wxyz=[1.0, 0.0, 0.0, 0.0],
                          joint_pos_rad=a.joint_pos_rad, wrist_pos_rad=None,
                          root_lin_vel_mps=[a.root_vx, 0.0, 0.0], root_ang_vel_radps=[0.0, 0.0, 0.0])


def publish(args: argparse.Namespace, program: BuiltinProgram) -> int:
    import zenoh

    from steady_publisher import publish_on_grid

    key = Keys(args.prefix).motion(args.source)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    print(f"builtin_source: publishing `{key}` at {args.rate_hz:g} Hz "
          f"(mode {args.mode}, connect {args.connect or '-'}, listen {args.listen or '-'})",
          flush=True)

    def payload(seq: int, _k: int, t: float) -> bytes:
        msg = make_frame(program, args.source, seq, t)
        validate(msg)
        return encode(msg)

    publish_on_grid(session, key, args.rate_hz, args.duration_secs, payload, name="builtin_source",
                    status=lambda _seq, t: f"clip={program.frame_at(t).clip}",
                    health=(Keys(args.prefix).health(args.source), args.source))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    program = make_program(args)
    if args.dump is not None:
        dump(program, args.dump, args.dt)
        return 0
    return publish(args, program)


if __name__ == "__main__":
    sys.exit(main())
