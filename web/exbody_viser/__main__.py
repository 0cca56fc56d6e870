"""exbody browser viewer (viser).

    .venv/bin/python -m web.exbody_viser --connect tcp/127.0.0.1:7447 --prefix exbody --port 8080

Then open http://127.0.0.1:8080 (several tabs or browsers at once: each has its own camera
and GUI; all show and steer the same session). The viewer can start before the server and
survives server restarts.

For viewers on other machines, bind an address they reach and give a token: the viewer then
serves on loopback behind a token gate (``web/token_gate.py``) on that address, and a browser
gets in by opening the printed URL with ``?token=`` once:

    python -m web.token_gate --make-token ~/.config/exbody/viewer-token
    .venv/bin/python -m web.exbody_viser --host 192.168.1.20 --port 8080 --token-file ~/.config/exbody/viewer-token
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time

from .msgs import M


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m web.exbody_viser", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    z = p.add_argument_group("zenoh (as for every exbody tool)")
    z.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint of the server (repeatable; default tcp/127.0.0.1:7447)")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; none by default)")
    z.add_argument("--mode", choices=["peer", "client"], default="peer")
    z.add_argument("--config", default=None, metavar="ZENOH_JSON5", help="zenoh config file to start from")
    z.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")
    z.add_argument("--prefix", default=M.DEFAULT_PREFIX, help="key prefix of the server (default exbody)")
    w = p.add_argument_group("viewer")
    w.add_argument("--host", default="127.0.0.1",
                   help="address the web server binds (default 127.0.0.1); any other needs --token-file")
    w.add_argument("--token-file", default=None, metavar="FILE",
                   help="the viewer token (python -m web.token_gate --make-token FILE): browsers need it to get in")
    w.add_argument("--port", type=int, default=8080, help="web port (default 8080)")
    w.add_argument("--rate-hz", type=float, default=25.0, help="scene update rate (default 25)")
    w.add_argument("--ghost-offset", type=float, nargs=3, default=[0.0, 0.9, 0.0], metavar=("X", "Y", "Z"),
                   help="where the reference ghost stands relative to the twin, m (0 0 0: overlaid)")
    w.add_argument("--urdf", default=None, help="G1 URDF (default: the holosoma package's g1_29dof.urdf)")
    w.add_argument("--mesh-cell-mm", type=float, default=4.0,
                   help="twin mesh thinning grid, mm (default 4: ~100k triangles; 0: full, ~400k)")
    w.add_argument("--ghost-cell-mm", type=float, default=8.0,
                   help="ghost mesh thinning grid, mm (default 8: ~50k triangles)")
    w.add_argument("--shadows", action="store_true",
                   help="the twin casts shadows on the floor (costly with software WebGL)")
    w.add_argument("--duration-secs", type=float, default=None, help="exit after this long (tests)")
    w.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    args = p.parse_args(argv)
    if args.connect is None:
        args.connect = ["tcp/127.0.0.1:7447"]
    if not (math.isfinite(args.rate_hz) and 0 < args.rate_hz <= 120):
        p.error("--rate-hz must be in (0, 120]")
    if not 0 <= args.port <= 65535:
        p.error("--port must be a TCP port")
    if args.mesh_cell_mm < 0 or args.ghost_cell_mm < 0:
        p.error("--mesh-cell-mm and --ghost-cell-mm must be >= 0")
    from web.token_gate import is_loopback

    if not is_loopback(args.host) and args.token_file is None:
        p.error(f"--host {args.host} lets other machines in: give --token-file too (a token they must present; "
                "make one with `python -m web.token_gate --make-token FILE`), or use an SSH tunnel to 127.0.0.1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("exbody_viser")

    import zenoh

    from pathlib import Path

    from .app import FOOT_MARKERS, ViewerApp
    from .bus import ViewerBus, zenoh_config
    from .model import build_model

    t0 = time.monotonic()
    model = build_model(Path(args.urdf) if args.urdf else None, markers=FOOT_MARKERS)
    twin_cell, ghost_cell = args.mesh_cell_mm / 1000.0, args.ghost_cell_mm / 1000.0
    log.info("G1 model: %d links; twin %d, ghost %d of %d triangles (%.1f s)", len(model.links),
             sum(len(f) for _, f in model.meshes(twin_cell)), sum(len(f) for _, f in model.meshes(ghost_cell)),
             model.num_faces, time.monotonic() - t0)
    session = zenoh.open(zenoh_config(args.connect, args.listen, args.mode, args.scouting, args.config))
    bus = ViewerBus(session, args.prefix)
    gate = None
    if args.token_file is not None:
        import socket

        from web.token_gate import Gate, read_token

        token = read_token(Path(args.token_file))
        with socket.socket() as s:  # the viewer itself on a free loopback port, behind the gate
            s.bind(("127.0.0.1", 0))
            inner = s.getsockname()[1]
        host, port = "127.0.0.1", inner
    else:
        host, port = args.host, args.port
    app = ViewerApp(bus, model, host=host, port=port, rate_hz=args.rate_hz,
                    ghost_offset=tuple(args.ghost_offset), twin_cell_m=twin_cell, ghost_cell_m=ghost_cell,
                    shadows=args.shadows)
    app.start()
    url, gated = f"http://{args.host}:{app.port}", ""
    if args.token_file is not None:
        gate = Gate(args.host, args.port, f"http://127.0.0.1:{app.port}", token).start()
        url = f"http://{args.host}:{gate.port}"
        gated = f"token gate: open {url}/?token=<the token in {args.token_file}> once; the viewer on 127.0.0.1:{app.port}; "
    # Tests and scripts wait for this line.
    print(f"exbody viewer: {url} ({gated}zenoh {', '.join(args.connect)}, prefix {args.prefix}/)", flush=True)

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait(args.duration_secs)
    log.info("stopping")
    if gate is not None:
        gate.stop()
    app.stop()
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
