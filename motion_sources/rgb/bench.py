#!/usr/bin/env python3
"""Benchmark of the RGB source: frames per second at 640x480 and capture-to-publish latency, as
fast as the estimator goes (no pacing), with the estimator's share of the time.

    PY=$(motion_sources/rgb/setup_venv.sh)
    $PY motion_sources/rgb/bench.py [--video FILE] [--frames 150] [--repeats 5] [--model-complexity 1]
    $PY motion_sources/rgb/bench.py --server target/release/exbody [--camera-fps 30] ...

Without ``--video`` a 640x480 clip is made from the photos of ``../shared/data/images/people``
(the two of tests/test_e2e_rgb.py, alternating every 30 frames, with sensor-like noise). Per
frame: grab (decode) -> mediapipe -> SMPL-24 map -> One-Euro -> encode -> zenoh put (a local
session, nobody subscribed). Latency: from the grab's start to the put's end. Each repeat reopens
the video and a fresh estimator; the first 10 frames of each (warm-up) are left out.

With ``--server BIN``: camera frame to twin reference, end to end. The real server runs
(reference_pd, the RGB source selected) and the frames are played in real time at
``--camera-fps`` into it over zenoh on loopback; the latency is the loop's own record
(``reference_age_ms`` of the `.exrec`) at the first tick that uses each new frame: capture
stamp to that tick, so it includes the estimator, the bus, the live retargeter and the wait for
the next 50 Hz tick. Each repeat is a fresh server and a fresh estimator.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "tests"))

import rgb_source as R  # noqa: E402

PHOTOS = REPO.parent / "shared" / "data" / "images" / "people"
WARMUP = 10


def make_clip(path: Path, frames: int) -> None:
    from y4m import fit, with_noise, write_y4m

    stills = [fit(PHOTOS / "000000581357.jpg"), fit(PHOTOS / "000000581667.jpg")]
    rng = np.random.default_rng(0)
    write_y4m(path, (with_noise(stills[(k // 30) % 2], rng) for k in range(frames)), 30)


def one_repeat(video: str, frames: int, complexity: int, pub) -> dict:
    import cv2

    cap = cv2.VideoCapture(video)
    assert cap.isOpened(), video
    est = R.MediapipeEstimator(complexity)
    pipeline = R.Pipeline(source="bench", label=None, estimator=est, publish=pub.put)
    lat, total = [], []
    t_start = None
    for k in range(frames):
        t0 = time.monotonic()
        ok, frame = cap.read()
        if not ok:
            break
        if k == WARMUP:
            t_start = t0
            pipeline.stats.all_estimator_ms.clear()
        published = pipeline.stats.published
        pipeline.process(frame, time.time(), t0)
        if k >= WARMUP:
            total.append(1e3 * (time.monotonic() - t0))
            if pipeline.stats.published > published:
                lat.append(pipeline.stats.all_latency_ms[-1])
    wall = time.monotonic() - t_start
    est.close()
    cap.release()
    n = len(total)
    return {"fps": n / wall, "p50": statistics.median(lat), "p95": float(np.percentile(lat, 95)),
            "est_share": sum(pipeline.stats.all_estimator_ms) / sum(total), "published": len(lat), "frames": n,
            "est_p50": statistics.median(pipeline.stats.all_estimator_ms)}


def e2e_repeat(video: str, frames: int, complexity: int, server_bin: str, camera_fps: float, tmp: Path) -> dict:
    """One end-to-end repeat: a fresh server, the clip played in real time into it."""
    import signal
    import socket
    import subprocess

    import cv2
    import zenoh

    import exrec
    from builtin_source import zenoh_config

    with socket.socket() as s_:
        s_.bind(("127.0.0.1", 0))
        port = s_.getsockname()[1]
    rec_dir = Path(tempfile.mkdtemp(dir=tmp))
    srv = subprocess.Popen([server_bin, "serve", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", "benchrgb",
                            "--no-viewer", "--source", "rgb", "--recordings-dir", str(rec_dir),
                            "--source-timeout-secs", "1"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in srv.stdout:
            if "Ctrl-C to stop" in line:
                break
        session = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
        pub = session.declare_publisher(R.Keys("benchrgb").human("rgb"))
        est = R.MediapipeEstimator(complexity)
        pipeline = R.Pipeline(source="rgb", label=None, estimator=est, publish=pub.put)
        cap = cv2.VideoCapture(video)
        start = time.monotonic()
        for k in range(frames):
            due = start + k / camera_fps
            if due > time.monotonic():
                time.sleep(due - time.monotonic())
            t0 = time.monotonic()
            ok, frame = cap.read()
            if not ok:
                break
            pipeline.process(frame, time.time(), t0)
        cap.release()
        est.close()
        time.sleep(0.3)
        pub.undeclare()
        session.close()
    finally:
        srv.send_signal(signal.SIGINT)
        srv.wait(timeout=30)
    rec = exrec.read(next(rec_dir.glob("*.exrec")))
    ages = [t["reference_age_ms"] for t in rec.ticks
            if t.get("reference_changed") and t.get("reference_age_ms") is not None and t["state"]["source"] == "rgb"]
    ages = ages[WARMUP:]
    return {"frames": len(ages), "p50": statistics.median(ages), "p95": float(np.percentile(ages, 95)),
            "max": max(ages), "published": pipeline.stats.published}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--video", default=None)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--model-complexity", type=int, choices=[0, 1, 2], default=1,
                   help="1 is bundled with mediapipe; 0 and 2 are downloaded on first use")
    p.add_argument("--server", default=None, help="the exbody binary: measure camera frame to twin reference")
    p.add_argument("--camera-fps", type=float, default=30.0, help="with --server: the clip's real-time rate")
    args = p.parse_args(argv)
    if args.server is not None:
        with tempfile.TemporaryDirectory() as tmp:
            video = args.video
            if video is None:
                video = str(Path(tmp) / "bench.y4m")
                make_clip(Path(video), args.frames)
            rows = []
            for r in range(args.repeats):
                row = e2e_repeat(video, args.frames, args.model_complexity, args.server, args.camera_fps, Path(tmp))
                rows.append(row)
                print(f"repeat {r + 1}: camera frame to twin reference p50 {row['p50']:.0f} ms, p95 {row['p95']:.0f} ms, "
                      f"max {row['max']:.0f} ms over {row['frames']} frames ({row['published']} published)", flush=True)
        print(f"end to end at {args.camera_fps:g} fps, {len(rows)} repeats, cpus {os.cpu_count()}: p50 "
              f"{min(r['p50'] for r in rows):.0f}-{max(r['p50'] for r in rows):.0f} ms, p95 "
              f"{min(r['p95'] for r in rows):.0f}-{max(r['p95'] for r in rows):.0f} ms")
        return 0
    import zenoh

    from builtin_source import zenoh_config

    with tempfile.TemporaryDirectory() as tmp:
        video = args.video
        if video is None:
            video = str(Path(tmp) / "bench.y4m")
            make_clip(Path(video), args.frames)
        session = zenoh.open(zenoh_config("peer", [], [], False))
        pub = session.declare_publisher("bench/human/bench")
        rows = []
        for r in range(args.repeats):
            row = one_repeat(video, args.frames, args.model_complexity, pub)
            rows.append(row)
            print(f"repeat {r + 1}: {row['fps']:.1f} fps, latency p50 {row['p50']:.0f} ms p95 {row['p95']:.0f} ms, "
                  f"estimator p50 {row['est_p50']:.0f} ms ({100 * row['est_share']:.0f}% of the frame time), "
                  f"{row['published']}/{row['frames']} published", flush=True)
        pub.undeclare()
        session.close()
    fps = [r["fps"] for r in rows]
    print(f"model_complexity {args.model_complexity}, 640x480, {len(rows)} repeats, cpus {os.cpu_count()}: "
          f"fps {min(fps):.1f}-{max(fps):.1f} (median {statistics.median(fps):.1f}); latency p50 "
          f"{min(r['p50'] for r in rows):.0f}-{max(r['p50'] for r in rows):.0f} ms, p95 "
          f"{min(r['p95'] for r in rows):.0f}-{max(r['p95'] for r in rows):.0f} ms; estimator share "
          f"{100 * min(r['est_share'] for r in rows):.0f}-{100 * max(r['est_share'] for r in rows):.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
