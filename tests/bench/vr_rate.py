"""VR: the WebXR page's pose rate onto the bus, and the age of a headset frame when the loop
uses it, repeated (`./dev bench-vr`).

The rig is the VR e2e test's (``tests/test_e2e_vr.py``): headless Chromium on the page
``motion_sources/vr/vr_source.py`` serves, iwer 2.5.0 emulating a Meta Quest 3 whose display
the emulation steps at 90 Hz, the bridge publishing ``VrPoseFrame``s on zenoh. Each of
``--sessions`` fresh browsers runs ``--windows`` windows of ``--secs`` seconds, and for each
window this prints the frames that reached a zenoh subscriber (Hz, by arrival), what the page
itself sent meanwhile (its counter), and their ratio: the page's rate is the reference, so
that the ratio is the bridge's share and the rate is the browser's (which follows the
machine's load). With the TWIST2 tracker present (``policies/third_party/twist2``), the
server runs too, the VR source selected, and its recording gives the reference's age at
every tick (``reference_age_ms``: the server's clock less the frame's capture stamp, from the
page's clock on the same machine).

    .venv/bin/python tests/bench/vr_rate.py [--sessions 3] [--windows 3] [--secs 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))

import exrec  # noqa: E402
from test_e2e_vr import (  # noqa: E402
    SETUP_IWER, SOURCE, TWIST2, TWIST2_ARGS, Headset, VrBus, VrSource, _select_vr, _start_pose,
)
from web_harness import M, Server, free_port  # noqa: E402


def iwer() -> str:
    import subprocess

    out = subprocess.run(["bash", str(SETUP_IWER)], capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise SystemExit(f"the emulated headset (iwer 2.5.0) is not available: {out.stderr.strip()}")
    return Path(out.stdout.strip().splitlines()[-1]).read_text()


def med(xs):
    return statistics.median(xs) if xs else float("nan")


def one_session(js: str, k: int, args, rec_dir: Path) -> dict:
    prefix = f"benchvr{os.getpid()}x{k}"
    server = None
    if args.server:
        zport = free_port()
        server = Server(zport, prefix, rec_dir, *TWIST2_ARGS)
        bus = VrBus(free_port(), M.Keys(prefix), server_port=zport)
        bridge = VrSource(free_port(), prefix, zport, bus.port)
    else:
        bus = VrBus(free_port(), M.Keys(prefix))
        bridge = VrSource(free_port(), prefix, bus.port)
    headset = Headset(js, bridge.url)
    windows = []
    try:
        headset.wait_el("ws", lambda e: e["state"] == "connected", 30, "the page connected to the bridge")
        headset.enter_vr()
        _start_pose(headset)
        bus.wait_frame(lambda f: True, 15, "a VR frame on the bus")
        if server is not None:
            _select_vr({"bus": bus, "server": server, "seq": 0})
        time.sleep(1.0)  # past the first frames
        for w in range(args.windows):
            sent0 = int(headset.el("sent")["count"])
            t0 = time.monotonic()
            time.sleep(args.secs)
            got = bus.frames_since(t0)
            sent = int(headset.el("sent")["count"]) - sent0
            span = got[-1][0] - got[0][0] if len(got) > 1 else float("nan")
            rate = (len(got) - 1) / span if len(got) > 1 else 0.0
            windows.append({"hz": rate, "published": len(got), "sent": sent,
                            "ratio": len(got) / sent if sent else float("nan"),
                            "load1": os.getloadavg()[0]})
            print(f"[bench-vr] session {k + 1} window {w + 1}: {rate:.1f} Hz at the subscriber, "
                  f"{len(got)} published of {sent} the page sent, load {os.getloadavg()[0]:.1f}", flush=True)
    finally:
        headset.quit()
        bridge.stop()
        bus.close()
        if server is not None:
            server.stop()
    ages = []
    if server is not None:
        (path,) = sorted(rec_dir.glob("*.exrec"), key=lambda p: p.stat().st_mtime)[-1:]
        rec = exrec.read(path)
        ages = [t["reference_age_ms"] for i, t in enumerate(rec.ticks)
                if t.get("reference_age_ms") is not None and rec.state(i).source == SOURCE]
        print(f"[bench-vr] session {k + 1}: {len(ages)} ticks on `{SOURCE}` with a reference age "
              f"(p50 {np.percentile(ages, 50) if ages else float('nan'):.1f} ms)", flush=True)
    return {"windows": windows, "ages": ages}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--secs", type=float, default=5.0)
    ap.add_argument("--no-server", dest="server", action="store_false",
                    help="the page and the bridge only (no reference age)")
    args = ap.parse_args(argv)
    if args.server and not TWIST2.exists():
        print(f"[bench-vr] no TWIST2 tracker at {TWIST2}: the page and the bridge only (no reference age)")
        args.server = False
    js = iwer()
    import tempfile

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.sessions):
            d = Path(tmp) / f"s{k}"
            d.mkdir()
            runs.append(one_session(js, k, args, d))
    ws = [w for r in runs for w in r["windows"]]
    hz = [w["hz"] for w in ws]
    ratio = [w["ratio"] for w in ws]
    loads = [w["load1"] for w in ws]
    host = f"{os.uname().sysname} {os.uname().release} {os.uname().machine}, {os.cpu_count()} cores"
    print()
    print(f"`tests/bench/vr_rate.py --sessions {args.sessions} --windows {args.windows} --secs {args.secs:g}`, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {host}; load average (1 min) during the windows "
          f"{min(loads):.1f}-{max(loads):.1f}; {'with' if args.server else 'without'} the server (TWIST2 tracker).")
    print()
    print("| measure | median | min-max | windows |")
    print("|---|---:|---|---:|")
    print(f"| VR frames at a zenoh subscriber, Hz (page to bridge to bus) | {med(hz):.1f} | {min(hz):.1f}-{max(hz):.1f} | {len(hz)} |")
    print(f"| frames published / frames the page sent | {med(ratio):.3f} | {min(ratio):.3f}-{max(ratio):.3f} | {len(ratio)} |")
    for k, r in enumerate(runs):
        if r["ages"]:
            a = np.asarray(r["ages"])
            print(f"| session {k + 1}: reference age at the tick, p50 / p95 / max ms | "
                  f"{np.percentile(a, 50):.1f} / {np.percentile(a, 95):.1f} / {a.max():.1f} | | {len(a)} ticks |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
