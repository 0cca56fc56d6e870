#!/usr/bin/env python3
"""A motion source that makes its motion up: the CVAE decoder (`policies/cvae/`) continues the
motion from the current pose, for a label, indefinitely, at 50 Hz.

    python motion_sources/cvae_source.py --connect tcp/127.0.0.1:7447 --label walk \\
        [--source cvae] [--prefix exbody] [--temperature 0.7 | --prior-mean] [--seed 0] \\
        [--start auto|twin|stand] [--duration-secs S]
    python motion_sources/cvae_source.py --label dance --out dance.npz --seconds 60   # a G1 clip file, no zenoh

Each decoder call (onnxruntime, one thread) takes the last K generated frames, the label's
one-hot and z ~ N(0, temperature^2 I) (`--prior-mean`: z = 0; z is the noise of the model's
learned prior p(latent | condition), so z = 0 is that prior's mean) and gives the next W frames;
the joints are clamped into the G1 URDF's limits (the manifest's), the tilt and root height kept
clear of the twin's fall rule, the root integrated from the generated heading-frame velocity and
yaw rate, with the feet that are on the floor pinned (the foot lock; `cvae_motion.Rollout`).
Where it starts: `--start twin` continues from the twin's current pose (the first `TwinState` on
`<prefix>/twin/state`: joints, base position and orientation, held still), `stand` from the
manifest's standing pose at the origin, `auto` (the default) from the twin when a state arrives
within `--start-timeout-secs`, else standing.

Frames go to `<prefix>/motion/<source>` as `MotionFrame`s on a steady clock (frame k due at
start + k / rate, `stamp_secs = k / rate`; skipped, never bunched, when the process falls
behind), with the heading-frame root velocity, the angular velocity, the label, and look-ahead
frames 0.02 s and 0.1 s ahead (it generates ahead anyway). The label changes at run time:
publish UTF-8 JSON `{"label": "dance"}` (optionally `"temperature": 0.8`) on
`<prefix>/source_cmd/<source>` (`cvae_source.py --send-label dance --connect <its --listen
endpoint>` does); the frames already generated (at most W + 5, 0.26 s) play out first. zenoh
peers that share only the server do not hear each other: send to the source's own `--listen`
endpoint (or run both on one zenoh router). An unknown label, or a payload that is not such
JSON, is refused with a logged line and the source keeps going. A status line a second (label, rate, generation speed); a
`SourceHealth` report a second on `<prefix>/health/<source>` where the schema has it.

`--out FILE.npz --seconds S` writes S seconds of generated motion as a G1 `.npz` (the server's
`parse_g1_npz`: joint_pos [N, 29] URDF order with the wrists at 0, root_pos, root_quat wxyz,
fps 50) from the standing pose, and prints the generation speed.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cvae_motion as cm  # noqa: E402
import exbody_msgs as M  # noqa: E402
from builtin_source import add_zenoh_arguments, zenoh_config  # noqa: E402

LOOKAHEAD_SECS = (0.02, 0.1)
AHEAD = max(int(round(s * cm.CONTROL_HZ)) for s in LOOKAHEAD_SECS) + 1


def source_cmd_key(prefix: str, source: str) -> str:
    return f"{prefix.rstrip('/')}/source_cmd/{source}"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_zenoh_arguments(p)
    p.add_argument("--prefix", default=M.DEFAULT_PREFIX)
    p.add_argument("--source", default="cvae")
    p.add_argument("--model", default=str(cm.DEFAULT_MODEL), help="the manifest (cvae.toml) or its folder")
    p.add_argument("--label", default="walk", help="the label to start with (the manifest's labels)")
    p.add_argument("--temperature", type=float, default=0.7, help="z ~ N(0, T^2 I) (the noise of the learned prior)")
    p.add_argument("--prior-mean", action="store_true", help="z = 0 (the prior's mean) at every call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate-hz", type=float, default=cm.CONTROL_HZ)
    p.add_argument("--duration-secs", type=float, default=None, help="stop after this much (default: run until stopped)")
    p.add_argument("--start", choices=["auto", "twin", "stand"], default="auto")
    p.add_argument("--start-timeout-secs", type=float, default=2.0)
    p.add_argument("--health-every", type=float, default=1.0, help="seconds between health reports (0: none)")
    p.add_argument("--send-label", default=None, metavar="LABEL",
                   help="do not generate: send {\"label\": LABEL} to a running source's source_cmd key and exit "
                        "(connect to the endpoint it listens on)")
    p.add_argument("--out", default=None, help="write a G1 .npz instead of publishing")
    p.add_argument("--seconds", type=float, default=60.0, help="length of --out")
    args = p.parse_args(argv)
    if not (math.isfinite(args.temperature) and args.temperature >= 0):
        p.error("--temperature must be >= 0")
    if not (args.rate_hz > 0 and math.isfinite(args.rate_hz)):
        p.error("--rate-hz must be > 0")
    if not args.source or "/" in args.source or any(c in args.source for c in "*$?#"):
        p.error("--source must be a non-empty key segment")
    if args.out and not args.out.endswith(".npz"):
        p.error("--out writes a G1 .npz (the importer reads CSV at 30 fps only; this source is 50 Hz)")
    return args


def load(args) -> tuple[cm.Manifest, cm.Rollout]:
    try:
        m = cm.load_manifest(args.model)
        ro = cm.Rollout(m, label=args.label, temperature=args.temperature, prior_mean=args.prior_mean, seed=args.seed)
    except (cm.ModelError, OSError) as e:
        raise SystemExit(f"cvae_source: {e}") from e
    return m, ro


def stand(m: cm.Manifest, ro: cm.Rollout) -> None:
    s = m.raw["start"]
    ro.start(s["joints_rad"], [0.0, 0.0, s["root_z_m"]], [1.0, 0.0, 0.0, 0.0])


def write_out(args) -> int:
    m, ro = load(args)
    stand(m, ro)
    n = int(round(args.seconds * cm.CONTROL_HZ))
    t0 = time.perf_counter()
    frames = ro.generate(n)
    secs = time.perf_counter() - t0
    cm.write_g1_npz(Path(args.out), np.stack([g.root_pos for g in frames]), np.stack([g.root_quat for g in frames]),
                    np.stack([g.features[cm.J] for g in frames]), label=args.label)
    c = ro.counters
    print(f"cvae_source: wrote {args.out}: {n} frames ({n / cm.CONTROL_HZ:.1f} s, label {args.label}) generated in "
          f"{secs:.3f} s: {n / cm.CONTROL_HZ / secs:.0f}x real time; {c.decoder_calls} decoder calls; joint values "
          f"outside the limits before clamping: {c.raw_joint_violations}", flush=True)
    return 0


class Commands:
    """source_cmd payloads, checked in the zenoh callback, applied by the publishing loop."""

    def __init__(self, labels: list[str]):
        self.labels = labels
        self.q: queue.Queue = queue.Queue()

    def on_sample(self, sample) -> None:
        raw = bytes(sample.payload.to_bytes())
        try:
            msg = json.loads(raw.decode("utf-8"))
            if not isinstance(msg, dict):
                raise ValueError("not a JSON object")
            change = {}
            if "label" in msg:
                if not isinstance(msg["label"], str) or msg["label"] not in self.labels:
                    raise ValueError(f"unknown label {msg['label']!r} (known: {', '.join(self.labels)})")
                change["label"] = msg["label"]
            if "temperature" in msg:
                t = msg["temperature"]
                if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and 0 <= t <= 10):
                    raise ValueError(f"temperature {t!r}: a number in [0, 10]")
                change["temperature"] = float(t)
            if not change:
                raise ValueError("neither label nor temperature")
        except (UnicodeDecodeError, ValueError) as e:
            print(f"cvae_source: refused source_cmd {raw[:120]!r}: {e}", flush=True)
            return
        self.q.put(change)

    def apply(self, ro: cm.Rollout) -> None:
        while True:
            try:
                change = self.q.get_nowait()
            except queue.Empty:
                return
            if "label" in change and change["label"] != ro.label:
                print(f"cvae_source: label {ro.label} -> {change['label']}", flush=True)
                ro.set_label(change["label"])
            if "temperature" in change:
                print(f"cvae_source: temperature {ro.temperature:g} -> {change['temperature']:g}", flush=True)
                ro.temperature = change["temperature"]


def twin_pose(session, keys: M.Keys, timeout: float):
    """The first TwinState's (joints, base position, base quaternion), or None."""
    got: queue.Queue = queue.Queue()

    def on_state(sample):
        try:
            got.put(M.decode(bytes(sample.payload.to_bytes()), M.TwinState))
        except M.SchemaError:
            pass

    sub = session.declare_subscriber(keys.twin_state(), on_state)
    try:
        st = got.get(timeout=timeout)
    except queue.Empty:
        st = None
    finally:
        sub.undeclare()
    if st is None or len(st.joint_pos_rad) != cm.NUM_JOINTS:
        return None
    return st.joint_pos_rad, st.base_pos_m, st.base_quat_wxyz


def _lookahead(g: cm.Generated, dt: float) -> M.LookaheadFrame:
    return M.LookaheadFrame(dt_secs=dt, root_pos_m=g.root_pos.tolist(), root_quat_wxyz=g.root_quat.tolist(),
                            joint_pos_rad=g.features[cm.J].tolist(), wrist_pos_rad=None,
                            root_lin_vel_mps=g.lin_vel_h.tolist(), root_ang_vel_radps=g.ang_vel_h.tolist())


def frame_message(ro: cm.Rollout, source: str, seq: int, t: float) -> M.MotionFrame:
    ro.ensure(AHEAD)
    g = ro.pending.pop(0)
    ahead = [_lookahead(ro.pending[int(round(dt * cm.CONTROL_HZ)) - 1], dt) for dt in LOOKAHEAD_SECS]
    return M.MotionFrame(source=source, seq=seq, stamp_secs=t, label=g.label, root_pos_m=g.root_pos.tolist(),
                         root_quat_wxyz=g.root_quat.tolist(), joint_pos_rad=g.features[cm.J].tolist(),
                         root_lin_vel_mps=g.lin_vel_h.tolist(), root_ang_vel_radps=g.ang_vel_h.tolist(),
                         keypoints_m=None, lookahead=ahead)


class Health:
    """A SourceHealth a period on `<prefix>/health/<source>`, where the schema has it."""

    def __init__(self, session, keys: M.Keys, source: str, every: float):
        self.ok = every > 0 and hasattr(M, "SourceHealth") and hasattr(keys, "health")
        self.pub = session.declare_publisher(keys.health(source)) if self.ok else None
        self.source, self.every = source, every
        self.seq, self.last, self.last_frames = 0, time.monotonic(), 0

    def tick(self, frames: int, detail: str) -> None:
        now = time.monotonic()
        if not self.ok or now - self.last < self.every:
            return
        fps = (frames - self.last_frames) / (now - self.last)
        msg = M.SourceHealth(source=self.source, seq=self.seq, stamp_secs=time.time(), state="running", fps=fps,
                             latency_ms=None, drops=0, detail=detail[: M.MAX_HEALTH_TEXT])
        self.pub.put(M.encode(msg))
        self.seq, self.last, self.last_frames = self.seq + 1, now, frames


def publish(args) -> int:
    import zenoh

    from steady_publisher import publish_on_grid

    m, ro = load(args)
    keys = M.Keys(args.prefix)
    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    pose = None
    if args.start in ("auto", "twin"):
        pose = twin_pose(session, keys, args.start_timeout_secs)
        if pose is None and args.start == "twin":
            session.close()
            print(f"cvae_source: no twin state on {keys.twin_state()} within {args.start_timeout_secs:g} s (--start twin)",
                  flush=True)
            return 2
    if pose is not None:
        ro.start(*pose)
        where = f"the twin's pose at ({pose[1][0]:.2f}, {pose[1][1]:.2f}, {pose[1][2]:.2f})"
    else:
        stand(m, ro)
        where = "the standing pose at the origin"
    cmds = Commands(m.labels)
    cmd_key = source_cmd_key(args.prefix, args.source)
    sub = session.declare_subscriber(cmd_key, cmds.on_sample)
    health = Health(session, keys, args.source, args.health_every)
    key = keys.motion(args.source)
    print(f"cvae_source: publishing `{key}` at {args.rate_hz:g} Hz from {where}, label {ro.label}, "
          f"{'z = 0' if args.prior_mean else f'temperature {ro.temperature:g}'}; label commands on `{cmd_key}` "
          f"(model {m.path}, K {m.k}, W {m.w})", flush=True)
    lock = threading.Lock()

    def payload(seq: int, _k: int, t: float) -> bytes:
        with lock:
            cmds.apply(ro)
            msg = frame_message(ro, args.source, seq, t)
        M.validate(msg)
        health.tick(seq, status(seq, t))
        return M.encode(msg)

    def status(_seq: int, _t: float) -> str:
        c = ro.counters
        speed = c.frames / cm.CONTROL_HZ / c.decoder_secs if c.decoder_secs > 0 else float("inf")
        return f"label={ro.label} generation={speed:.0f}x clamped_values={c.raw_joint_violations}"

    try:
        publish_on_grid(session, key, args.rate_hz, args.duration_secs, payload, name="cvae_source", status=status)
    finally:
        try:
            sub.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closed already
            pass
    return 0


def send_label(args) -> int:
    """Puts the command a few times over a second (a put before the route to the source exists
    is lost; the source applies a repeated label once)."""
    import zenoh

    session = zenoh.open(zenoh_config(args.mode, args.connect, args.listen, args.scouting, args.zenoh_config))
    key = source_cmd_key(args.prefix, args.source)
    payload = json.dumps({"label": args.send_label}).encode()
    try:
        for _ in range(4):
            time.sleep(0.25)
            session.put(key, payload)
    finally:
        session.close()
    print(f"cvae_source: sent {payload.decode()} on `{key}`", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.send_label:
        return send_label(args)
    if args.out:
        return write_out(args)
    return publish(args)


if __name__ == "__main__":
    sys.exit(main())
