#!/usr/bin/env python3
"""Soak benchmark (issue "Reliability"): a long real-time session under churn, measured.

    .venv/bin/python tests/bench/soak.py --minutes 60 [--out DIR]      (./dev bench-soak [MINUTES])

Runs `exbody serve` in real time (50 Hz) on free loopback ports with the policy registry
(`--registry policies/registry.toml --builtin-walk`), its own recordings folder in the out dir
and the rerun viewer on (its web and gRPC ports free ones), so the .rrd, the .exrec and the
live rerun stream run for the whole soak as in a real session. Around it:

- Five viewers: five Python processes (this script with `--viewer-child`), each a zenoh peer
  connected to the server with the viser app's own bus (`web/exbody_viser/bus.py`
  `ViewerBus`), which decodes every TwinState, LinkPoses and SessionInfo. Each prints a JSON
  line every 10 s: states received, the ticks the server made meanwhile, the largest gap
  between two states, refused payloads. No browsers: on the 2-core machine this runs on,
  five headless Chromium pages cannot be carried for an hour beside the server
  (`tests/bench/viewers.py` measures what browsers cost the loop).
- Source churn: every 20 s a source process runs for 15 s, alternately the synthetic person
  (`motion_sources/human_pose_source.py`: HumanPoseFrames retargeted live in the server) and
  the built-in program over the bus (`motion_sources/builtin_source.py --walk`), under a name
  from a rotating set of eight (`churn0`..`churn7`; the server forgets a source silent for
  60 s only when it needs room past 64 names, so the set stays bounded either way). Once the
  server reports the source's health it is selected
  (`select_source`), back to `builtin` half a second before it stops; it is stopped by
  SIGTERM, every third one by SIGKILL (with its process group: the builtin source's
  `exbody motion builtin` child goes too).
- Policy switches: every 30 s a `select_policy`, cycling through the registry's policies
  (the server's `SessionInfo.controllers` that `policies/registry.toml` names; the PD
  puppet `reference_pd` is left out, it falls over the walk) and `""` (automatic selection).
- Every 10 s a sample: the server's VmRSS, VmHWM, threads (/proc/PID/status), open file
  descriptors (/proc/PID/fd), CPU time, the viewers' total RSS, the 1-minute load average,
  the latest TwinState's tick, fallen flag, source and controller.

At the end the server is stopped with SIGINT (it writes the recording's footer), then
`exbody recordings timing --json` gives the loop's own compute time per tick (p50, p99, max,
ticks over the 20 ms budget) per minute and per table row, and `exbody recordings inspect`
says whether the recording ended cleanly. A binary without `timing` (older builds): the same
windows are computed here from `exbody recordings dump` (tests/exrec.py), for runs of up to
15 minutes (the dump of an hour is too big to decode in Python here); the output says so.

Out dir (default a new /tmp/exbody-soak-<UTC stamp>/): `soak.json` (every sample, viewer
line, timing window, the churn and switch logs, the twin's source/controller/mode changes,
the machine), `soak.png` (server RSS, open fds, per-minute loop p99, viewers' state rate
against time), `recordings/` (the .exrec and .rrd), `logs/` (every process's output).
It prints a progress line a minute, then a markdown table (rows of 5 minutes; 1 minute for
runs under 15) and a verdict computed from the data. After a 2-minute warm-up it is "flat"
when (a) the last quarter's median RSS is within 10% of the first quarter's, (b) the open
fds' max minus min is at most 5, and (c) the last quarter's median per-minute p99 is at most
1.5x the first quarter's; otherwise "not flat", naming each failed criterion with its numbers.
Nothing here is asserted: it is a measurement. Every process it starts is stopped on any exit
(Ctrl-C included; they also get SIGTERM should this script die, through PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import datetime as dt
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
for _p in (REPO, REPO / "tests", REPO / "motion_sources"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

CHURN_NAMES = [f"churn{i}" for i in range(8)]
CHURN_PERIOD_S = 20.0  # a source starts every 20 s ...
CHURN_ON_S = 15.0  # ... and runs for 15 s
BACK_BEFORE_STOP_S = 0.5  # `select_source builtin` this long before the source stops
HEARD_TIMEOUT_S = 10.0  # a source the server has not reported by then is selected anyway
SWITCH_PERIOD_S = 30.0
SAMPLE_PERIOD_S = 10.0
VIEWER_PERIOD_S = 10.0
WARMUP_MIN = 2.0
FLAT_RSS_TOL = 0.10
FLAT_FDS_SPREAD = 5
FLAT_P99_RATIO = 1.5
FALLBACK_MAX_MIN = 15.0  # longest run whose timing is computed from a Python-decoded dump
SENDER = "soak"

ANSI = re.compile(r"\x1b\[[0-9;]*m")


# --------------------------------------------------------------------------------------------
# The viewers' bus: the viser app's ViewerBus, counting what it accepts
# --------------------------------------------------------------------------------------------

def counting_bus_class():
    """``ViewerBus`` with a hook on every accepted TwinState (the viser package is imported
    when this is called, not when this script loads)."""
    from web.exbody_viser.bus import ViewerBus

    class CountingBus(ViewerBus):
        """The viewer's bus as the app uses it; ``on_state(st, now, n)`` is called with every
        TwinState the bus accepted (decoded and validated), in arrival order (``n``: states
        accepted since the last call, 1 unless zenoh ran two callbacks at once)."""

        def __init__(self, session, prefix: str) -> None:
            self._seen_seq = 0
            super().__init__(session, prefix)

        def _on_state(self, sample) -> None:
            super()._on_state(sample)
            with self._lock:  # the bus's own lock: its state slot and counter
                st, seq = self._state, self._state_seq
            new, self._seen_seq = seq - self._seen_seq, seq
            if new > 0:  # 0: the bus refused this payload (counted in its stats)
                self.on_state(st, time.monotonic(), new)

        def on_state(self, st, now: float, n: int) -> None:  # overridden
            pass

    return CountingBus


def viewer_child(args) -> int:
    """One viewer process: prints a JSON line every ``VIEWER_PERIOD_S`` about the window."""
    import zenoh

    from web.exbody_viser.bus import zenoh_config

    parent = os.getppid()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    lock = threading.Lock()
    win = {"states": 0, "max_gap_ms": 0.0}
    last = {"at": None, "tick": None}

    class WindowBus(counting_bus_class()):
        def on_state(self, st, now, n):
            with lock:
                win["states"] += n
                if last["at"] is not None:
                    win["max_gap_ms"] = max(win["max_gap_ms"], 1e3 * (now - last["at"]))
                last["at"], last["tick"] = now, st.tick

    session = zenoh.open(zenoh_config([args.connect], []))
    bus = WindowBus(session, args.prefix)
    prev_tick = None
    announced = False
    t_win = time.monotonic()
    while not stop.is_set() and os.getppid() == parent:
        if not announced:
            if stop.wait(0.2):
                break
            if last["tick"] is not None:
                print(json.dumps({"event": "ready", "viewer": args.viewer_child, "tick": last["tick"]}), flush=True)
                announced = True
                with lock:
                    win.update(states=0, max_gap_ms=0.0)
                    prev_tick, t_win = last["tick"], time.monotonic()
            continue
        if stop.wait(max(0.0, t_win + VIEWER_PERIOD_S - time.monotonic())):
            break
        now = time.monotonic()
        snap = bus.snapshot()
        with lock:
            states, gap, tick = win["states"], win["max_gap_ms"], last["tick"]
            # A window in which nothing arrived still has a gap: the time since the last state.
            if last["at"] is not None:
                gap = max(gap, 1e3 * (now - last["at"]))
            win.update(states=0, max_gap_ms=0.0)
        print(json.dumps({
            "viewer": args.viewer_child, "unix": time.time(), "window_s": round(now - t_win, 3),
            "states": states,
            # The ticks the server made in the window, as this viewer saw them: the states it
            # could have received (one TwinState a tick).
            "ticks_span": None if tick is None or prev_tick is None else tick - prev_tick,
            "last_tick": tick, "max_gap_ms": round(gap, 1),
            "links": snap.stats[bus.keys.twin_links()].received,
            "infos": snap.stats[bus.keys.session_info()].received,
            "refused": snap.refused_total, "restarts": snap.restarts_seen,
        }), flush=True)
        prev_tick, t_win = tick, now
    bus.close()
    session.close()
    return 0


# --------------------------------------------------------------------------------------------
# Processes
# --------------------------------------------------------------------------------------------

_libc = ctypes.CDLL(None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:
    """In the child before exec: SIGTERM when this script dies (even by SIGKILL)."""
    _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def make_proc_class():
    from web_harness import Proc

    class Child(Proc):
        """web_harness's Proc (last lines kept, wait_line, stop) in its own session (a Ctrl-C
        at the terminal reaches only this script, which stops the children in order), with
        its whole output also written to ``log_path`` and each line handed to ``on_line``."""

        def __init__(self, name: str, argv: list[str], log_path: Path, on_line=None, env=None) -> None:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(log_path, "w")  # noqa: SIM115 - closed by the reader at EOF
            self._on_line = on_line
            super().__init__(name, argv, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                             start_new_session=True, preexec_fn=_child_setup)

        def _read(self) -> None:
            assert self.proc.stdout is not None
            try:
                for raw in self.proc.stdout:
                    line = ANSI.sub("", raw.rstrip())
                    self._log.write(line + "\n")
                    self._log.flush()
                    self.lines.append(line)
                    if len(self.lines) > 2000:
                        del self.lines[:1000]
                    if self._on_line is not None:
                        self._on_line(line)
            finally:
                self._log.close()

        @property
        def pid(self) -> int:
            return self.proc.pid

        def alive(self) -> bool:
            return self.proc.poll() is None

        def kill_group(self, sig: int = signal.SIGKILL) -> None:
            """``sig`` to the process and everything it started (its session's group)."""
            try:
                os.killpg(self.proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass

        def finish(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int | None:
            """Stops it (``sig``, then SIGKILL after ``timeout``), then anything left in its group."""
            if sig == signal.SIGKILL:
                self.kill_group(signal.SIGKILL)
            self.stop(sig, timeout)
            self.kill_group(signal.SIGKILL)
            return self.proc.poll()

    return Child


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (kB) and Threads of a process from /proc/PID/status."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, val = line.partition(":")
            if key in ("VmRSS", "VmHWM", "Threads"):
                out[key] = int(val.split()[0])
    return out


def proc_cpu_s(pid: int) -> float:
    """User + system CPU time of a process (s)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine() -> dict:
    cpuinfo, meminfo = Path("/proc/cpuinfo").read_text().splitlines(), Path("/proc/meminfo").read_text().splitlines()
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name")), platform.processor())
    mem_kb = next((int(line.split()[1]) for line in meminfo if line.startswith("MemTotal")), 0)
    return {"uname": subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
            "cpu_model": cpu, "cores": os.cpu_count(), "mem_gib": round(mem_kb / 2**20, 1),
            "date_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "python": platform.python_version()}


# --------------------------------------------------------------------------------------------
# The soak
# --------------------------------------------------------------------------------------------

class Soak:
    def __init__(self, args) -> None:
        from web_harness import M, exbody_bin, free_port

        self.M = M
        self.args = args
        self.out: Path = args.out
        self.bin = exbody_bin()
        self.Child = make_proc_class()
        self.free_port = free_port
        self.prefix = f"soak{os.getpid()}"
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.procs: list = []  # every process started, for the cleanup
        self.data: dict = {
            "complete": False, "args": {"minutes": args.minutes, "viewers": args.viewers},
            "machine": machine(), "samples": [], "viewer_lines": [], "churn": [], "switches": [],
            "transitions": [], "falls": [], "events": [], "timing": None, "server": {},
        }
        self.server = None
        self.viewers: list = []
        self.session = None
        self.bus = None
        self.hz = 50.0
        # What the monitor's bus saw, written by its callback: (source, mode) and controller
        # tallies over every state, the last state's key, falls.
        self.tally_source: collections.Counter = collections.Counter()
        self.tally_ctrl: collections.Counter = collections.Counter()
        self._last_key = None
        self._was_fallen = False
        self.latest = None

    # -- bookkeeping ---------------------------------------------------------------------

    def event(self, what: str, **kw) -> None:
        """Something odd or notable: kept in soak.json and printed at once."""
        tick = self.latest.tick if self.latest is not None else None
        with self.lock:
            self.data["events"].append({"unix": time.time(), "tick": tick, "what": what, **kw})
        print(f"[soak] {what}" + (f" ({', '.join(f'{k}={v}' for k, v in kw.items())})" if kw else ""), flush=True)

    def minutes_now(self) -> float:
        return (self.latest.tick / self.hz / 60.0) if self.latest is not None else 0.0

    def save(self, complete: bool = False) -> Path:
        self.data["complete"] = complete
        path = self.out / "soak.json"
        tmp = path.with_suffix(".json.tmp")
        with self.lock:
            text = json.dumps(self.data, indent=1, default=str)
        tmp.write_text(text)
        tmp.replace(path)
        return path

    # -- start ---------------------------------------------------------------------------

    def start_server(self) -> None:
        if not self.bin.exists():
            raise SystemExit(f"the exbody binary is not at {self.bin}: build it (./dev setup) or set EXBODY_BIN")
        zport, web, grpc = self.free_port(), self.free_port(), self.free_port()
        self.endpoint = f"tcp/127.0.0.1:{zport}"
        argv = [str(self.bin), "serve", "--listen", self.endpoint, "--prefix", self.prefix,
                "--web-port", str(web), "--grpc-port", str(grpc),
                "--recordings-dir", str(self.out / "recordings"),
                "--registry", "policies/registry.toml", "--builtin-walk"]
        self.data["server"]["argv"] = argv
        self.server = self.Child("exbody serve", argv, self.out / "logs" / "server.log")
        self.procs.append(self.server)
        self.server.wait_line("Ctrl-C to stop", 120)
        url = next((line.split(":", 1)[1].strip() for line in self.server.lines if "browser viewer:" in line), None)
        self.data["server"].update(pid=self.server.pid, viewer_url=url)
        print(f"[soak] server pid {self.server.pid} on {self.endpoint}, prefix {self.prefix}/; rerun viewer {url}", flush=True)

    def start_monitor(self) -> None:
        """This script's own bus (the viewer's class): the latest state and session info,
        every source/controller/mode change, falls, and the controls it sends."""
        import zenoh

        from web.exbody_viser.bus import zenoh_config

        soak = self

        class MonitorBus(counting_bus_class()):
            def on_state(self, st, now, n):
                soak.on_state(st)

        self.session = zenoh.open(zenoh_config([self.endpoint], []))
        self.bus = MonitorBus(self.session, self.prefix)
        from web_harness import wait_until

        wait_until(lambda: self.latest is not None and self.bus.snapshot().info is not None, 60,
                   "the server's first TwinState and SessionInfo", detail=lambda: self.server.log(20))
        self.hz = self.bus.snapshot().info.control_hz

    def on_state(self, st) -> None:
        key = (st.source, st.controller, st.reference_mode, st.fallen)
        with self.lock:
            self.latest = st
            self.tally_source[(st.source, st.reference_mode)] += 1
            self.tally_ctrl[st.controller] += 1
            if key != self._last_key:
                self._last_key = key
                self.data["transitions"].append({"tick": st.tick, "source": st.source, "controller": st.controller,
                                                 "mode": st.reference_mode, "fallen": st.fallen, "label": st.label})
            if st.fallen and not self._was_fallen:
                self.data["falls"].append({"tick": st.tick, "source": st.source, "controller": st.controller})
            self._was_fallen = st.fallen

    def start_viewers(self) -> None:
        ready: set[int] = set()

        def on_line(line: str) -> None:
            try:
                d = json.loads(line)
            except ValueError:
                return  # a log line
            if d.get("event") == "ready":
                ready.add(d["viewer"])
            elif "states" in d:
                with self.lock:
                    self.data["viewer_lines"].append(d)

        for i in range(self.args.viewers):
            v = self.Child(f"viewer {i}", [sys.executable, str(Path(__file__).resolve()), "--viewer-child", str(i),
                                           "--connect", self.endpoint, "--prefix", self.prefix],
                           self.out / "logs" / f"viewer{i}.log", on_line=on_line)
            self.procs.append(v)
            self.viewers.append(v)
        from web_harness import wait_until

        wait_until(lambda: len(ready) == len(self.viewers), 120, f"{len(self.viewers)} viewers receiving states",
                   period=0.5, detail=lambda: "\n".join(v.log(5) for v in self.viewers))

    # -- source churn and policy switches (one thread each) -------------------------------

    def control(self, command) -> None:
        self.bus.send_control(SENDER, command)

    def churn_loop(self, t0: float) -> None:
        k = 0
        while not self.stop.wait(max(0.0, t0 + k * CHURN_PERIOD_S - time.monotonic())):
            try:
                self.churn_one(k, t0 + k * CHURN_PERIOD_S)
            except Exception as e:  # noqa: BLE001 - logged; the soak goes on
                self.event("churn error", k=k, error=repr(e))
            k += 1

    def churn_one(self, k: int, t_start: float) -> None:
        M = self.M
        name = CHURN_NAMES[k % len(CHURN_NAMES)]
        human = k % 2 == 0
        sig = signal.SIGKILL if k % 3 == 2 else signal.SIGTERM
        if human:
            motion = ("wave", "squat")[(k // 2) % 2]
            script, argv = f"human_pose_source ({motion})", [
                sys.executable, "motion_sources/human_pose_source.py", "--rate", "30", "--motion", motion]
        else:
            script, argv = "builtin_source --walk", [sys.executable, "motion_sources/builtin_source.py", "--rate-hz", "50", "--walk"]
        argv += ["--connect", self.endpoint, "--prefix", self.prefix, "--source", name]
        entry = {"k": k, "name": name, "script": script, "stop_signal": sig.name, "start_tick": self.latest.tick}
        started_unix = time.time()
        src = self.Child(f"source {name}", argv, self.out / "logs" / "sources" / f"{k:04d}-{name}.log",
                         env={"EXBODY_BIN": str(self.bin)})
        with self.lock:
            self.procs.append(src)
        try:
            # Started: the server reports this process's health (a report a second, stamped
            # after the process started).
            def heard() -> bool:
                info = self.bus.snapshot().info
                return info is not None and any(h.health.source == name and h.health.stamp_secs >= started_unix
                                                for h in info.source_health)

            while not heard() and time.monotonic() < t_start + HEARD_TIMEOUT_S and src.alive() and not self.stop.is_set():
                time.sleep(0.1)
            entry["heard_after_s"] = round(time.monotonic() - t_start, 2) if heard() else None
            if entry["heard_after_s"] is None and not self.stop.is_set():
                self.event("source not reported by the server", name=name, script=script, alive=src.alive(),
                           log=" | ".join(src.lines[-3:]))
            if self.stop.is_set():
                entry["cut_short"] = True
                return
            before = dict(self.tally_source)
            self.control(M.ControlCommand.select_source(name))
            entry["select_tick"] = self.latest.tick
            if self.stop.wait(max(0.0, t_start + CHURN_ON_S - BACK_BEFORE_STOP_S - time.monotonic())):
                entry["cut_short"] = True  # the soak ended while it ran
                return
            self.control(M.ControlCommand.select_source("builtin"))
            entry["back_tick"] = self.latest.tick
            # What the twin followed meanwhile: states by reference mode with this source active.
            after = dict(self.tally_source)
            entry["states_by_mode"] = {str(mode): after.get((name, mode), 0) - before.get((name, mode), 0)
                                       for (s, mode) in after if s == name
                                       and after.get((name, mode), 0) > before.get((name, mode), 0)}
            if not entry["states_by_mode"].get("tracking"):
                self.event("churned source did not drive the twin", name=name, script=script,
                           modes=entry["states_by_mode"])
            self.stop.wait(max(0.0, t_start + CHURN_ON_S - time.monotonic()))
        finally:
            entry["alive_at_stop"] = src.alive()
            entry["exit_code"] = src.finish(sig, timeout=5.0)
            entry["stop_tick"] = self.latest.tick if self.latest is not None else None
            if not entry["alive_at_stop"]:
                self.event("source exited before its stop", name=name, code=entry["exit_code"], log=" | ".join(src.lines[-3:]))
            with self.lock:
                self.procs.remove(src)
                self.data["churn"].append(entry)

    def switch_loop(self, t0: float) -> None:
        M = self.M
        registry = {p["name"] for p in tomllib.loads((REPO / "policies" / "registry.toml").read_text())["policy"]}
        offered = self.bus.snapshot().info.controllers
        names = [c for c in offered if c in registry] + [""]
        with self.lock:
            self.data["switch_cycle"] = names
            self.data["controllers_offered"] = offered
        j = 0
        prev = None

        def close_period(partial: bool) -> None:
            """The states of the period that ends now, by controller."""
            entry, before = prev
            after = dict(self.tally_ctrl)
            entry["states_by_controller"] = {c: n - before.get(c, 0) for c, n in after.items() if n > before.get(c, 0)}
            entry["partial"] = partial
            want = entry["name"]
            if want and not partial and entry["states_by_controller"].get(want, 0) < 0.8 * sum(entry["states_by_controller"].values()):
                self.event("policy switch did not hold", policy=want, states=entry["states_by_controller"])
            with self.lock:
                self.data["switches"].append(entry)

        while not self.stop.wait(max(0.0, t0 + 10.0 + j * SWITCH_PERIOD_S - time.monotonic())):
            if prev is not None:
                close_period(partial=False)
            name = names[j % len(names)]
            prev = ({"j": j, "name": name, "tick": self.latest.tick}, dict(self.tally_ctrl))
            self.control(M.ControlCommand.select_policy(name))
            j += 1
        if prev is not None:
            close_period(partial=True)

    # -- sampling ------------------------------------------------------------------------

    def sample(self, t0: float) -> dict:
        pid = self.server.pid
        st = proc_status(pid)
        viewers_rss, viewers_cpu = 0, 0.0
        for v in self.viewers:
            try:
                viewers_rss += proc_status(v.pid)["VmRSS"]
                viewers_cpu += proc_cpu_s(v.pid)
            except (FileNotFoundError, ProcessLookupError, KeyError):
                pass  # a viewer that exited (reported by the main loop)
        s = self.latest
        with self.lock:
            falls = len(self.data["falls"])
        row = {"t_s": round(time.monotonic() - t0, 2), "unix": time.time(), "tick": s.tick,
               "rss_kb": st["VmRSS"], "hwm_kb": st["VmHWM"], "threads": st["Threads"],
               "fds": len(os.listdir(f"/proc/{pid}/fd")), "cpu_s": round(proc_cpu_s(pid), 2),
               "viewers_rss_kb": viewers_rss, "viewers_cpu_s": round(viewers_cpu, 2), "load1": os.getloadavg()[0],
               "fallen": s.fallen, "source": s.source, "controller": s.controller, "mode": s.reference_mode,
               "falls": falls, "rejected_msgs": s.rejected_msgs}
        with self.lock:
            self.data["samples"].append(row)
        return row

    def progress(self, row: dict, total_min: float) -> None:
        with self.lock:
            recent = [d for d in self.data["viewer_lines"] if d.get("last_tick") and d["last_tick"] > row["tick"] - 60 * self.hz]
            churns = len(self.data["churn"])
        per: dict[int, list] = collections.defaultdict(lambda: [0, 0.0])
        for d in recent:
            per[d["viewer"]][0] += d["states"]
            per[d["viewer"]][1] += d["window_s"]
        rates = [n / s for n, s in per.values() if s > 0]
        rate = f"{min(rates):.1f}-{max(rates):.1f}" if rates else "-"
        cpu = ""
        prev = [r for r in self.data["samples"] if r["t_s"] <= row["t_s"] - 55]
        if prev:
            p = prev[-1]
            cpu = f", server CPU {100 * (row['cpu_s'] - p['cpu_s']) / (row['t_s'] - p['t_s']):.0f}%"
        print(f"[soak {row['tick'] / self.hz / 60:5.1f}/{total_min:g} min] tick {row['tick']}, RSS {row['rss_kb'] / 1024:.0f} MB"
              f" (peak {row['hwm_kb'] / 1024:.0f}), fds {row['fds']}, threads {row['threads']}{cpu}, viewers"
              f" {rate} states/s ({len(rates)} reporting), {churns} sources churned, source {row['source']}, controller"
              f" {row['controller']}, falls {row['falls']}, load {row['load1']:.2f}", flush=True)

    # -- the run -------------------------------------------------------------------------

    def run(self) -> int:
        minutes = self.args.minutes
        self.start_server()
        self.start_monitor()
        self.start_viewers()
        t0 = time.monotonic()
        print(f"[soak] {len(self.viewers)} viewers receiving; soak of {minutes:g} min starts (out: {self.out})", flush=True)
        threads = [threading.Thread(target=self.churn_loop, args=(t0,), name="churn", daemon=True),
                   threading.Thread(target=self.switch_loop, args=(t0,), name="switch", daemon=True)]
        for t in threads:
            t.start()
        failed = None
        next_sample, next_progress, end = t0, t0 + 60.0, t0 + 60.0 * minutes
        try:
            while time.monotonic() < end:
                if not self.server.alive():
                    failed = f"the server exited with {self.server.proc.returncode} at {self.minutes_now():.1f} min"
                    break
                for i, v in enumerate(self.viewers):
                    if not v.alive() and not getattr(v, "reported", False):
                        v.reported = True
                        self.event("viewer exited", viewer=i, code=v.proc.returncode, log=" | ".join(v.lines[-3:]))
                now = time.monotonic()
                if now >= next_sample:
                    try:
                        row = self.sample(t0)
                    except (FileNotFoundError, ProcessLookupError):
                        continue  # the server just exited: the next turn says so
                    next_sample += SAMPLE_PERIOD_S
                    if now >= next_progress:
                        self.progress(row, minutes)
                        self.save()
                        next_progress += 60.0
                time.sleep(0.2)
            else:
                self.sample(t0)
        except KeyboardInterrupt:
            failed = f"interrupted (Ctrl-C) at {self.minutes_now():.1f} min"
        if failed:
            self.event(failed)
            self.data["ended_early"] = failed
        self.stop.set()
        for t in threads:
            t.join(timeout=30)
        self.stop_all(server_failed=failed is not None and not self.server.alive())
        self.finish()
        return 0 if not failed else 1

    def stop_all(self, server_failed: bool = False) -> None:
        """Sources, then viewers, then the monitor, then the server (SIGINT: its footer)."""
        with self.lock:
            rest = [p for p in self.procs if p is not self.server and p not in self.viewers]
        for p in rest:
            p.finish(signal.SIGKILL)
        for v in self.viewers:
            v.finish(signal.SIGTERM)
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.server is not None:
            if server_failed:
                print(f"[soak] THE SERVER FAILED; its last lines:\n{self.server.log(40)}", flush=True)
                self.data["server"]["failure_log"] = self.server.lines[-40:]
            self.server.finish(signal.SIGINT, timeout=60.0)
            ended = next((line for line in self.server.lines if line.startswith("session ") and " ended: " in line), None)
            self.data["server"].update(exit_code=self.server.proc.returncode, summary=ended,
                                       written=any(line.startswith("recording written:") for line in self.server.lines))

    def cleanup(self) -> None:
        """Whatever is still running, on any exit."""
        self.stop.set()
        for p in list(self.procs):
            try:
                p.finish(signal.SIGINT if p is self.server else signal.SIGTERM, timeout=20.0 if p is self.server else 5.0)
            except Exception:  # noqa: BLE001
                p.kill_group(signal.SIGKILL)

    # -- the end: timing, inspect, files, table, verdict ----------------------------------

    def has_timing_subcommand(self) -> bool:
        return subprocess.run([str(self.bin), "recordings", "timing", "--help"], capture_output=True).returncode == 0

    def timing(self, exrec: Path, window_s: float) -> tuple[list[dict], str]:
        """Loop compute time per window: `exbody recordings timing --json`, or the fallback."""
        if self.has_timing_subcommand():
            out = subprocess.run([str(self.bin), "recordings", "timing", str(exrec), "--window-secs", str(window_s), "--json"],
                                 capture_output=True, text=True, timeout=600)
            if out.returncode != 0:
                raise RuntimeError(f"recordings timing failed: {out.stderr.strip()}")
            return [json.loads(line) for line in out.stdout.splitlines() if line.strip()], "exbody recordings timing"
        if self.args.minutes > FALLBACK_MAX_MIN:
            raise RuntimeError(f"this exbody has no `recordings timing` (rebuild it); the dump fallback is for runs "
                               f"of up to {FALLBACK_MAX_MIN:g} min")
        import exrec as exrec_mod  # tests/exrec.py: `exbody recordings dump`

        rec = exrec_mod.read(exrec)
        hz = rec.header.get("control_hz", self.hz)
        per = max(1, round(window_s * hz))
        budget = 1e6 / hz
        windows = []
        for i in range(0, len(rec.ticks), per):
            chunk = rec.ticks[i:i + per]
            us = sorted(float(t["compute_us"]) for t in chunk)
            rank = lambda p: us[min(max(math.ceil(p * len(us)), 1), len(us)) - 1]  # noqa: E731 - nearest rank, as Rust's
            windows.append({"from_secs": chunk[0]["tick"] / hz, "ticks": len(chunk), "p50_us": rank(0.5),
                            "p99_us": rank(0.99), "max_us": us[-1], "over_budget": sum(u > budget for u in us)})
        return windows, "fallback: exbody recordings dump through tests/exrec.py (this binary has no `recordings timing`)"

    def finish(self) -> None:
        rec_dir = self.out / "recordings"
        exrecs, rrds = sorted(rec_dir.glob("*.exrec")), sorted(rec_dir.glob("*.rrd"))
        srv = self.data["server"]
        if exrecs:
            exrec = exrecs[0]
            srv["exrec"], srv["exrec_bytes"] = str(exrec), exrec.stat().st_size
            out = subprocess.run([str(self.bin), "recordings", "inspect", str(exrec)], capture_output=True, text=True, timeout=600)
            srv["inspect"] = (out.stdout + out.stderr).strip()
            srv["ended_cleanly"] = "ended       : cleanly" in out.stdout
            try:
                row_min = self.row_minutes()
                minute, how = self.timing(exrec, 60.0)
                rows, _ = self.timing(exrec, 60.0 * row_min)
                self.data["timing"] = {"how": how, "minute": minute, "rows": rows, "row_minutes": row_min}
            except Exception as e:  # noqa: BLE001 - reported; the rest is still written
                self.event("loop timing unavailable", error=str(e))
        if rrds:
            srv["rrd"], srv["rrd_bytes"] = str(rrds[0]), rrds[0].stat().st_size
        self.save(complete=True)
        try:
            self.plot()
        except Exception as e:  # noqa: BLE001
            self.event("plot failed", error=repr(e))
        self.report()
        self.save(complete=True)

    def row_minutes(self) -> float:
        return self.args.row_minutes or (5.0 if self.args.minutes >= 15 else 1.0)

    # -- report --------------------------------------------------------------------------

    def per_viewer_rates(self) -> dict[int, list[tuple[float, float]]]:
        """(minutes, states/s) per viewer."""
        out: dict[int, list] = collections.defaultdict(list)
        for d in self.data["viewer_lines"]:
            if d.get("last_tick") is not None and d["window_s"] > 0:
                out[d["viewer"]].append((d["last_tick"] / self.hz / 60, d["states"] / d["window_s"]))
        return out

    def plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        S = self.data["samples"]
        tm = [s["tick"] / self.hz / 60 for s in S]
        fig, ax = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
        ax[0].plot(tm, [s["rss_kb"] / 1024 for s in S], label="VmRSS")
        ax[0].plot(tm, [s["hwm_kb"] / 1024 for s in S], "--", label="VmHWM (peak)")
        ax[0].set_ylabel("server MB")
        ax[0].set_ylim(bottom=0)
        ax[0].legend(loc="lower right")
        ax[1].plot(tm, [s["fds"] for s in S], label="open fds")
        ax[1].plot(tm, [s["threads"] for s in S], label="threads")
        ax[1].set_ylabel("server: count")
        ax[1].set_ylim(bottom=0)
        ax[1].legend(loc="lower right")
        timing = self.data.get("timing") or {}
        W = timing.get("minute", [])
        if W:
            tw = [(w["from_secs"] + 0.5 * w["ticks"] / self.hz) / 60 for w in W]
            ax[2].plot(tw, [w["p99_us"] for w in W], "o-", label="p99")
            ax[2].plot(tw, [w["p50_us"] for w in W], "o-", label="p50")
            ax[2].legend(loc="lower right")
        ax[2].set_ylabel("loop compute µs / tick\n(per minute)")
        ax[2].set_ylim(bottom=0)
        for i, pts in sorted(self.per_viewer_rates().items()):
            ax[3].plot([p[0] for p in pts], [p[1] for p in pts], label=f"viewer {i}")
        ax[3].axhline(self.hz, color="grey", lw=0.5)
        ax[3].set_ylim(0, 1.1 * self.hz)
        ax[3].set_ylabel("states / s received")
        ax[3].set_xlabel("session time (min)")
        ax[3].legend(loc="lower right", ncol=5, fontsize="small")
        m = self.data["machine"]
        fig.suptitle(f"exbody soak: {self.args.minutes:g} min, {len(self.viewers)} viewers, churn + switches\n"
                     f"{m['cpu_model']}, {m['cores']} cores, {m['date_utc']}", fontsize=10)
        fig.tight_layout()
        fig.savefig(self.out / "soak.png", dpi=90)
        plt.close(fig)

    def table(self) -> list[str]:
        S, V, F = self.data["samples"], self.data["viewer_lines"], self.data["falls"]
        timing = self.data.get("timing") or {}
        rows_t = timing.get("rows", [])
        row_s = 60.0 * self.row_minutes()
        end_s = max([s["tick"] / self.hz for s in S] + [w["from_secs"] + w["ticks"] / self.hz for w in rows_t] + [0.0])
        lines = ["| minutes | RSS MB (median) | fds (min-max) | threads (max) | loop p50 µs | loop p99 µs | loop max µs "
                 "| ticks over budget | viewer states received / expected | falls |",
                 "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        a = 0.0
        while a < end_s - 1e-6:
            b = min(a + row_s, end_s)
            inrow = lambda tick: a <= tick / self.hz < b or (b == end_s and tick / self.hz == b)  # noqa: E731
            ss = [s for s in S if inrow(s["tick"])]
            vv = [d for d in V if d.get("last_tick") is not None and d.get("ticks_span") is not None and inrow(d["last_tick"])]
            tt = next((w for w in rows_t if abs(w["from_secs"] - a) < 1.0), None)
            med = lambda xs: sorted(xs)[len(xs) // 2] if xs else None  # noqa: E731
            rss = med([s["rss_kb"] for s in ss])
            fds = f"{min(s['fds'] for s in ss)}-{max(s['fds'] for s in ss)}" if ss else "-"
            thr = max((s["threads"] for s in ss), default="-")
            recv, exp = sum(d["states"] for d in vv), sum(d["ticks_span"] for d in vv)
            falls = sum(1 for f in F if inrow(f["tick"]))
            t = (f"{tt['p50_us']:.0f} | {tt['p99_us']:.0f} | {tt['max_us']:.0f} | {tt['over_budget']}" if tt else "- | - | - | -")
            share = f" ({100 * recv / exp:.1f}%)" if exp else ""
            lines.append(f"| {a / 60:g}-{b / 60:.4g} | {rss / 1024:.0f} | {fds} | {thr} | {t} | {recv} / {exp}{share} | {falls} |"
                         if rss is not None else f"| {a / 60:g}-{b / 60:.4g} | - | {fds} | {thr} | {t} | {recv} / {exp} | {falls} |")
            a = b
        return lines

    def verdict(self) -> tuple[str, list[str]]:
        """Flat or not, with each criterion's numbers (after the warm-up; quarters of the rest)."""
        w0 = WARMUP_MIN * 60.0
        S = [s for s in self.data["samples"] if s["tick"] / self.hz >= w0]
        timing = self.data.get("timing") or {}
        W = [w for w in timing.get("minute", []) if w["ticks"] >= 0.5 * 60 * self.hz]
        if not S:
            return "not judged", [f"no samples after the {WARMUP_MIN:g}-minute warm-up (run longer)"]
        t1 = max(s["tick"] for s in S) / self.hz
        q = (t1 - w0) / 4
        med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731

        def quarter(items, when, first: bool):
            """Items in the first (last) quarter; at least the first (last) one."""
            sel = [x for x in items if (when(x) <= w0 + q if first else when(x) >= t1 - q)]
            return sel or ([items[0]] if first else [items[-1]])

        notes, failed = [], []
        r1 = med([s["rss_kb"] for s in quarter(S, lambda s: s["tick"] / self.hz, True)]) / 1024
        r4 = med([s["rss_kb"] for s in quarter(S, lambda s: s["tick"] / self.hz, False)]) / 1024
        ok = abs(r4 / r1 - 1) <= FLAT_RSS_TOL
        notes.append(f"RSS: first quarter median {r1:.1f} MB, last quarter {r4:.1f} MB ({100 * (r4 / r1 - 1):+.1f}%, "
                     f"limit ±{100 * FLAT_RSS_TOL:.0f}%): {'ok' if ok else 'FAILED'}")
        if not ok:
            failed.append("RSS")
        fds = [s["fds"] for s in S]
        ok = max(fds) - min(fds) <= FLAT_FDS_SPREAD
        notes.append(f"open fds: {min(fds)}-{max(fds)} (spread {max(fds) - min(fds)}, limit {FLAT_FDS_SPREAD}): {'ok' if ok else 'FAILED'}")
        if not ok:
            failed.append("open fds")
        if W:
            # A minute window belongs to a quarter when it overlaps it.
            def quarter_w(first: bool):
                sel = [w for w in W if (w["from_secs"] < w0 + q if first else w["from_secs"] + w["ticks"] / self.hz > t1 - q)
                       and w["from_secs"] + w["ticks"] / self.hz > w0]
                return sel or ([W[0]] if first else [W[-1]])
            p1, p4 = med([w["p99_us"] for w in quarter_w(True)]), med([w["p99_us"] for w in quarter_w(False)])
            ok = p4 <= FLAT_P99_RATIO * p1
            notes.append(f"loop p99 (per minute): first quarter median {p1:.0f} µs, last quarter {p4:.0f} µs "
                         f"(x{p4 / p1:.2f}, limit x{FLAT_P99_RATIO:g}): {'ok' if ok else 'FAILED'}")
            if not ok:
                failed.append("loop p99")
        else:
            notes.append("loop p99: no timing windows (see above): FAILED (not measured)")
            failed.append("loop p99 (not measured)")
        span = (t1 - w0) / 60
        notes.append(f"judged over {span:.1f} min after the {WARMUP_MIN:g}-minute warm-up, {len(S)} samples, {len(W)} timing minutes"
                     + (" (too short for quarters to mean much)" if span < 8 else ""))
        return ("flat" if not failed else "not flat: " + ", ".join(failed)), notes

    def report(self) -> None:
        d, srv = self.data, self.data["server"]
        print()
        m = d["machine"]
        print(f"exbody soak, {self.args.minutes:g} min requested, {len(self.viewers)} viewers, source churn every "
              f"{CHURN_PERIOD_S:g} s, policy switch every {SWITCH_PERIOD_S:g} s; {m['cpu_model']}, {m['cores']} cores, {m['date_utc']}")
        if d.get("ended_early"):
            print(f"ENDED EARLY: {d['ended_early']}")
        timing = d.get("timing")
        if timing:
            print(f"loop timing from: {timing['how']}")
        print()
        for line in self.table():
            print(line)
        print()
        verdict, notes = self.verdict()
        d["verdict"] = {"verdict": verdict, "notes": notes}
        print(f"verdict: {verdict}")
        for n in notes:
            print(f"  - {n}")
        print()
        cut = sum(1 for c in d["churn"] if c.get("cut_short"))
        ch = [c for c in d["churn"] if not c.get("cut_short")]
        drove = [c for c in ch if c.get("states_by_mode", {}).get("tracking")]
        print(f"source churn: {len(ch)} sources{f' (+{cut} cut short by the end)' if cut else ''} ({sum(c['stop_signal'] == 'SIGKILL' for c in ch)} killed), "
              f"{len(drove)} drove the twin (tracking), names {', '.join(sorted({c['name'] for c in ch}))}; "
              f"heard after {', '.join(str(c.get('heard_after_s')) for c in ch[:12])}{' ...' if len(ch) > 12 else ''} s")
        sw = d["switches"]
        sw = [s for s in sw if not s.get("partial")]
        held = [s for s in sw if s["name"] and s.get("states_by_controller", {}).get(s["name"], 0)
                >= 0.8 * sum(s.get("states_by_controller", {}).values())]
        print(f"policy switches: {len(sw)} measured (cycle {d.get('switch_cycle')}), {len(held)} of "
              f"{sum(1 for s in sw if s['name'])} named ones held >= 80% of their period")
        ctrl_seen = sorted({t["controller"] for t in d["transitions"]})
        src_seen = sorted({t["source"] for t in d["transitions"]})
        print(f"twin states showed sources {src_seen} and controllers {ctrl_seen}")
        V = [x for x in d["viewer_lines"] if x.get("ticks_span")]
        if V:
            gap = max(V, key=lambda x: x["max_gap_ms"])
            print(f"viewers: {sum(x['states'] for x in V)} / {sum(x['ticks_span'] for x in V)} states received, largest gap "
                  f"{gap['max_gap_ms']:.0f} ms (viewer {gap['viewer']}), refused payloads "
                  f"{max((x['refused'] for x in V), default=0)} at most per viewer")
        if srv.get("summary"):
            print(f"server: {srv['summary']}")
        print(f"recording ended cleanly: {srv.get('ended_cleanly')} (exbody recordings inspect)")
        hours = max(s["tick"] for s in d["samples"]) / self.hz / 3600 if d["samples"] else 0
        for kind in ("exrec", "rrd"):
            if srv.get(f"{kind}_bytes") is not None and hours > 0:
                mb = srv[f"{kind}_bytes"] / 1e6
                print(f".{kind}: {mb:.1f} MB, {mb / hours:.0f} MB per hour ({srv[kind]})")
        print(f"data: {self.out / 'soak.json'}, plot: {self.out / 'soak.png'}, logs: {self.out / 'logs'}")


def _interrupt(*_) -> None:
    raise KeyboardInterrupt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the soak (min; default 60)")
    ap.add_argument("--out", type=Path, default=None, help="out dir (default: a new /tmp/exbody-soak-<UTC stamp>/)")
    ap.add_argument("--viewers", type=int, default=5, help="viewer processes (default 5)")
    ap.add_argument("--row-minutes", type=float, default=None, help="table row length (default 5; 1 for runs under 15 min)")
    ap.add_argument("--viewer-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--connect", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--prefix", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer_child is not None:
        return viewer_child(args)
    if not args.minutes > 0:
        ap.error("--minutes must be > 0")
    if args.out is None:
        args.out = Path(f"/tmp/exbody-soak-{dt.datetime.now(dt.timezone.utc).strftime('%Y%m%dT%H%M%SZ')}")
    args.out.mkdir(parents=True, exist_ok=True)
    soak = Soak(args)
    # SIGTERM ends the run as Ctrl-C does: the data so far is written, every process stopped.
    # (SIGINT too, explicitly: a shell starts a background job with SIGINT ignored.)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    try:
        return soak.run()
    except KeyboardInterrupt:
        print("[soak] interrupted while starting or finishing", flush=True)
        return 130
    except Exception as e:  # noqa: BLE001 - e.g. the server did not start: say so, with its log
        print(f"[soak] failed: {e}", flush=True)
        if soak.server is not None:
            print(soak.server.log(30), flush=True)
        soak.data["error"] = repr(e)
        soak.save()
        return 1
    finally:
        soak.cleanup()


if __name__ == "__main__":
    sys.exit(main())
