#!/usr/bin/env python3
"""Loop tick time with and without browser viewers attached (issue 5).

    .venv/bin/python tests/bench/viewers.py [--seconds 30] [--viewers 5] [--pin] [--rate-hz 25]

Runs `exbody serve --no-viewer` (real time, built-in motion, reference PD) twice: once alone,
and once with the viser app (`python -m web.exbody_viser`) and N headless Chromium pages
(separate browser processes, WebGL through SwiftShader) open on it. The loop measures each
tick's compute time itself (`TickRecord.compute_us`: controls, reference, controller, 10
physics steps, record; not the sleep); this reads it back from the session's `.exrec` over
the same window length in both runs (the first `--warmup` seconds, and in the viewer run
everything before all pages show the twin, are left out) and prints p50/p99/max and the
ratio of the p99s, and likewise how late each tick started against its 50 Hz schedule
(`start_late_us`, the loop's wall clock after its sleep: jitter, what a viewer's load does to
a real-time loop). With `--repeats` (no-viewer and viewer runs alternated) it also prints the
noise band, the ratios between the no-viewer runs themselves, and a two-sided verdict per
measure: "within 10%" only when every repeat's ratio and the noise band are within 10%;
"higher"/"lower" only when every repeat's ratio is outside the noise band; otherwise "not
distinguishable from the noise". `--pin` puts the server on CPU 0 and everything else (the viewer, the
browsers, this script) on the other CPUs. `--rt` runs the whole server under `chrt -f 50`;
`--rt-loop` uses the server's own `--rt-priority 50` (only the loop thread; with `--pin`,
`--loop-cpu 0` instead of pinning the whole server). Nothing here is asserted: it is a
measurement.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

import exrec  # noqa: E402
from web_harness import M, BusWatch, Proc, Viewer, close_all, exbody_bin, free_port, hud, wait_until, zenoh_session  # noqa: E402


def serve(zport: int, prefix: str, rec_dir: Path, pin: bool, rt: bool = False, rt_loop: bool = False) -> Proc:
    argv = [str(exbody_bin()), "serve", "--listen", f"tcp/127.0.0.1:{zport}", "--prefix", prefix,
            "--recordings-dir", str(rec_dir), "--no-viewer"]
    if rt_loop:
        # The server's own flags: only the control loop's thread is real-time (and on CPU 0
        # with --pin); its zenoh, recorder and logger threads are scheduled normally.
        argv += ["--rt-priority", "50"] + (["--loop-cpu", "0"] if pin else [])
        pin = False
    if rt:
        # Real-time scheduling for the server (a control loop's usual deployment): the
        # browsers then only get the CPU time the loop leaves.
        argv = ["chrt", "-f", "50", *argv]
    if pin:
        argv = ["taskset", "-c", "0", *argv]
    p = Proc("exbody serve", argv)
    p.wait_line("Ctrl-C to stop", 60)
    if rt_loop and not any("control loop at real-time priority" in line for line in p.lines):
        raise SystemExit(f"--rt-loop: the server did not get real-time priority: {p.log(10)}")
    return p


def window_stats(rec_dir: Path, first_tick: int, n: int) -> dict:
    path = next(rec_dir.glob("*.exrec"))
    rec = exrec.read(path)
    c = np.array(rec.compute_us()[first_tick:first_tick + n])
    if len(c) < n:
        raise SystemExit(f"{path}: only {len(c)} of {n} ticks after tick {first_tick}")
    late = [v for v in rec.start_late_us()[first_tick:first_tick + n] if v is not None]
    if len(late) < n:
        raise SystemExit(f"{path}: {len(late)} of {n} ticks have a start lateness (a build before it?)")
    lt = np.array(late)
    return {"ticks": len(c), "p50": float(np.percentile(c, 50)), "p99": float(np.percentile(c, 99)),
            "max": float(c.max()), "mean": float(c.mean()),
            "late_p50": float(np.percentile(lt, 50)), "late_p99": float(np.percentile(lt, 99)),
            "late_max": float(lt.max()), "late_over_1ms": int((lt > 1000.0).sum())}


def verdict(ratios: list[float], noise: list[float]) -> str:
    """Two-sided: the viewer runs' ratios against the spread of the no-viewer runs' own."""
    lo, hi = min(noise), max(noise)
    band = f"noise band {lo:.2f}-{hi:.2f}"
    if all(abs(r - 1) <= 0.1 for r in ratios) and all(abs(r - 1) <= 0.1 for r in noise):
        return f"within 10% ({band})"
    if min(ratios) > hi:
        return f"higher with viewers, beyond the noise ({band})"
    if max(ratios) < lo:
        return f"lower with viewers, beyond the noise ({band})"
    return f"not distinguishable from the noise ({band})"


def run(args, viewers: int, tmp: Path) -> dict:
    zport, prefix = free_port(), f"bench{os.getpid()}v{viewers}"
    rec_dir = tmp / f"rec{viewers}"
    procs, drivers = [], []
    session = watch = None
    try:
        server = serve(zport, prefix, rec_dir, args.pin, args.rt, args.rt_loop)
        procs.append(server)
        session = zenoh_session(zport)
        watch = BusWatch(session, M.Keys(prefix))
        watch.wait_state(lambda s: s.tick > 0, 30, "the server's states")
        if viewers:
            from browser import open_browser
            from selenium.webdriver.common.by import By  # noqa: F401  (selenium present)

            viewer = Viewer(zport, prefix, free_port(), "--rate-hz", str(args.rate_hz))
            procs.append(viewer)
            for _ in range(viewers):
                d = open_browser(960, 700)
                drivers.append(d)
                d.set_page_load_timeout(120)
                d.get(viewer.url)
            for d in drivers:
                wait_until(lambda: hud(d, "server") == "connected", 120, "a page connected", period=0.5)
        t0 = watch.latest().tick + int(args.warmup * 50)
        end = t0 + int(args.seconds * 50)
        watch.wait_state(lambda s: s.tick >= end, args.seconds + args.warmup + 60, "the measured window")
        server.stop()
        line = next((l for l in server.lines if "late ticks" in l), "")
        stats = window_stats(rec_dir, t0, int(args.seconds * 50))
        stats["server"] = line.strip()
        return stats
    finally:
        close_all(drivers, watch, session, procs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="measured window per run (s)")
    ap.add_argument("--warmup", type=float, default=5.0, help="left out before the window (s)")
    ap.add_argument("--viewers", type=int, default=5, help="headless Chromium pages on the viser app")
    ap.add_argument("--rate-hz", type=float, default=25.0, help="the viser app's scene update rate")
    ap.add_argument("--pin", action="store_true", help="server on CPU 0, everything else elsewhere")
    ap.add_argument("--settle", type=float, default=20.0, help="idle seconds before each run (s)")
    ap.add_argument("--rt", action="store_true", help="run the server with SCHED_FIFO priority 50 (chrt)")
    ap.add_argument("--rt-loop", action="store_true",
                    help="only the server's loop thread at SCHED_FIFO 50 (exbody serve --rt-priority 50; "
                         "with --pin also --loop-cpu 0)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="alternate no-viewer / viewer runs this many times (host noise shows as spread)")
    args = ap.parse_args()
    if args.pin:
        others = set(range(os.cpu_count() or 1)) - {0}
        if not others:
            raise SystemExit("--pin needs two CPUs")
        os.sched_setaffinity(0, others)  # children (viewer, chromedriver, chromium) inherit it
    pairs = []
    with tempfile.TemporaryDirectory(prefix="exbody-bench-viewers-") as tmp:
        for k in range(max(1, args.repeats)):
            time.sleep(args.settle)
            base = run(args, 0, Path(tmp) / f"r{k}")
            time.sleep(args.settle)
            loaded = run(args, args.viewers, Path(tmp) / f"r{k}")
            pairs.append((base, loaded))
    setup = ", ".join(x for x in (
        ("loop thread pinned to CPU 0" if args.rt_loop else "server pinned to CPU 0") if args.pin else "",
        "server SCHED_FIFO 50" if args.rt else "",
        "loop thread SCHED_FIFO 50 (--rt-priority)" if args.rt_loop else "") if x)
    print(f"\nloop tick compute time, {args.seconds:g} s windows, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f} at the end{', ' + setup if setup else ''}:")
    print("| repeat | run | ticks | p50 µs | p99 µs | max µs | mean µs |")
    print("|---|---|---|---|---|---|---|")
    for k, (base, loaded) in enumerate(pairs):
        for name, st in (("no viewer", base), (f"{args.viewers} viser pages (headless Chromium)", loaded)):
            print(f"| {k + 1} | {name} | {st['ticks']} | {st['p50']:.0f} | {st['p99']:.0f} | {st['max']:.0f} | {st['mean']:.0f} |")
    print("\ntick start lateness against the 50 Hz schedule (the loop's wall clock after its sleep), same windows:")
    print("| repeat | run | p50 µs | p99 µs | max µs | ticks > 1 ms late |")
    print("|---|---|---|---|---|---|")
    for k, (base, loaded) in enumerate(pairs):
        for name, st in (("no viewer", base), (f"{args.viewers} viser pages (headless Chromium)", loaded)):
            print(f"| {k + 1} | {name} | {st['late_p50']:.0f} | {st['late_p99']:.0f} | {st['late_max']:.0f} | {st['late_over_1ms']} |")
    for k, (base, loaded) in enumerate(pairs):
        print(f"repeat {k + 1}: p99 ratio (viewers / none) {loaded['p99'] / base['p99']:.2f}; "
              f"p50 ratio {loaded['p50'] / base['p50']:.2f}; lateness p99 ratio {loaded['late_p99'] / base['late_p99']:.2f}")
        for name, st in (("no viewer", base), ("viewers", loaded)):
            print(f"  {name}: {st['server']}")
    if len(pairs) > 1:
        for key, what in (("p99", "compute p99"), ("late_p99", "start lateness p99")):
            ratios = sorted(lo[key] / b[key] for b, lo in pairs)
            bases = [b[key] for b, _ in pairs]
            noise = [x / y for i, x in enumerate(bases) for j, y in enumerate(bases) if i != j]
            print(f"{what}: ratio viewers / none, median of {len(pairs)} {ratios[len(ratios) // 2]:.2f} "
                  f"(range {ratios[0]:.2f}-{ratios[-1]:.2f}); verdict: {verdict(ratios, noise)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
