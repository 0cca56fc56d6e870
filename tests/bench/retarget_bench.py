#!/usr/bin/env python3
"""Our retargeter against a peer (holosoma-retargeting) on the same human clips, one run.

    .venv/bin/python tests/bench/retarget_bench.py --out /work/bench_peer [--clips 02_01,09_11,...]
        [--max-secs 6] [--loops 3] [--write motion_sources/RETARGETING.md]
    (./dev bench-retarget-peer does this with the defaults)

Steps, each into ``--out``:

1. ``human/``: the clips' canonical joints (``exbody motion export-human``), the input both get.
2. ``ours/``: ``exbody motion retarget`` on the clip files with a fresh cache, on one core
   (``taskset -c 0``), timed around the process (import and start-up included).
3. ``peer/``: ``tests/bench/retarget_peer/run_peer.py`` in its own venv, one process per core,
   each clip cut to ``--max-secs`` (the peer solves about 1-2 frames a second); its solve time
   per clip comes from the peer runner. Clips already in ``peer/`` are reused (``--rerun-peer``
   to solve again), so an interrupted run resumes.
4. Trackability: ``exbody eval`` with TWIST2 on both outputs (twin and MuJoCo, ``--loops``,
   cut to ``--max-secs``).
5. ``retarget_quality.py measure`` on both, over the first ``--max-secs`` of each clip, and the
   report section written into ``--write`` (RETARGETING.md's human-relative section).

Frames per second are output frames (ours at 50 Hz, the peer's at 30 Hz) over the wall time;
the two ran at different moments of the same run, each on one core, with the load average
recorded beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "bench"))

sys.path.insert(0, str(REPO / "motion_sources"))

import retarget_quality as rq  # noqa: E402
from builtin_motion import exbody_bin  # noqa: E402  (the one lookup of the server binary)

# One clip per CMU category, two where the category is large; 16_55 and 05_02 are where this
# project's retargeter turned a leg about its axis before (the twisted-feet row).
DEFAULT_CLIPS = ["02_01", "16_11", "09_11", "16_55", "05_02", "05_13", "06_13", "10_06", "13_11", "14_06",
                 "49_18", "105_46"]
TWIST2 = "policies/twist2_g1_29dof_tracker.toml"


def log(msg: str) -> None:
    print(f"[retarget-bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def clip_file(shared: Path, name: str) -> Path:
    subject = name.split("_")[0]
    p = shared / "data" / "mocap" / "cmu" / "amc" / subject / f"{name}.amc"
    if not p.exists():
        raise SystemExit(f"{p}: not found (the benchmark needs ../shared's CMU clips)")
    return p


def run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    log(" ".join(str(c) for c in cmd))
    return subprocess.run([str(c) for c in cmd], check=True, cwd=REPO, **kw)


def peer_python() -> str:
    return subprocess.run([str(REPO / "tests" / "bench" / "retarget_peer" / "setup_venv.sh")], check=True,
                          capture_output=True, text=True).stdout.strip()


def run_peer(py: str, humans: list[Path], out: Path, max_secs: float, rerun: bool) -> dict[str, dict]:
    done = {}
    ledger = out / "peer_runs.jsonl"
    if ledger.exists() and not rerun:
        for line in ledger.read_text().splitlines():
            r = json.loads(line)
            if (out / "peer" / f"{r['name']}.npz").exists():
                done[r["name"]] = r
    todo = [h for h in humans if h.name.removesuffix(".human.json") not in done]
    if todo:
        cores = os.cpu_count() or 1
        shares = [todo[i::cores] for i in range(cores) if todo[i::cores]]
        log(f"peer: {len(todo)} clips on {len(shares)} cores (about a second of solve per frame)")
        procs = []
        for core, share in enumerate(shares):
            cmd = ["taskset", "-c", str(core), py, REPO / "tests" / "bench" / "retarget_peer" / "run_peer.py",
                   *share, "--out", out / "peer", "--max-secs", str(max_secs)]
            procs.append(subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE,
                                          stderr=open(out / f"peer_core{core}.log", "w"), text=True))
        for p in procs:
            stdout, _ = p.communicate()
            for line in stdout.splitlines():
                if line.startswith("{"):
                    r = json.loads(line)
                    done[r["name"]] = r
                    with ledger.open("a") as f:
                        f.write(json.dumps(r) + "\n")
            if p.returncode != 0:
                log(f"a peer process exited {p.returncode} (its log is in {out})")
    return done


def trackability(files: list[Path], out_json: Path, loops: int, max_secs: float) -> dict[str, float]:
    run([exbody_bin(), "eval", TWIST2, *files, "--loops", loops, "--max-clip-secs", max_secs, "--json", out_json],
        stdout=subprocess.DEVNULL)
    d = json.loads(out_json.read_text())
    share = {}
    for sim in ("twin", "mujoco"):
        rows = [r for r in d["results"] if r["sim"] == sim]
        loops_all = sum(r["loops"] for r in rows)
        fell = sum(len(r["falls_at_secs"]) for r in rows)
        share[sim] = (loops_all - fell) / loops_all if loops_all else None
    return share


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--clips", default=",".join(DEFAULT_CLIPS))
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("EXBODY_SHARED_DIR", REPO.parent / "shared")))
    ap.add_argument("--max-secs", type=float, default=6.0)
    ap.add_argument("--loops", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of our retargeter")
    ap.add_argument("--rerun-peer", action="store_true")
    ap.add_argument("--write", type=Path)
    args = ap.parse_args(argv)
    names = [c for c in args.clips.split(",") if c]
    files = [clip_file(args.shared, n) for n in names]
    out = args.out
    for sub in ("human", "ours"):
        shutil.rmtree(out / sub, ignore_errors=True)
    (out / "peer").mkdir(parents=True, exist_ok=True)

    run([exbody_bin(), "motion", "export-human", *files, "--out", out / "human"], stdout=subprocess.DEVNULL)
    humans = [out / "human" / f"{n}.human.json" for n in names]

    walls = []
    for rep in range(args.repeats):
        shutil.rmtree(out / "ours" / ".fresh-cache", ignore_errors=True)
        t0 = time.perf_counter()
        run(["taskset", "-c", "0", exbody_bin(), "motion", "retarget", *files, "--out", out / "ours",
             "--cache-dir", out / "ours" / ".fresh-cache"], stdout=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t0)
    ours_frames = sum(len(rq.load_robot(out / "ours" / f"{n}.exmotion").root_pos) for n in names)
    ours_load = os.getloadavg()[0]
    ours_fps = sorted(ours_frames / w for w in walls)

    peer = run_peer(peer_python(), humans, out, args.max_secs, args.rerun_peer)
    missing = [n for n in names if n not in peer]
    if missing:
        raise SystemExit(f"the peer produced no output for {missing} (see {out}/peer_core*.log)")
    peer_frames = sum(peer[n]["frames"] for n in names)
    peer_wall = sum(peer[n]["wall_secs"] for n in names)

    track = {
        "ours": trackability([out / "ours" / f"{n}.exmotion" for n in names], out / "eval_ours.json", args.loops,
                             args.max_secs),
        "holosoma-retargeting": trackability([out / "peer" / f"{n}.npz" for n in names], out / "eval_peer.json",
                                             args.loops, args.max_secs),
    }

    report_json = out / "quality.json"
    rq.main(["measure", "--human", str(out / "human"), "--robot", f"ours={out / 'ours'}",
             "--robot", f"holosoma-retargeting={out / 'peer'}", "--max-secs", str(args.max_secs),
             "--json", str(report_json)])
    report = json.loads(report_json.read_text())
    peer_fps = sorted(peer[n]["frames"] / peer[n]["wall_secs"] for n in names)
    report["speed"] = {"ours": ours_fps[len(ours_fps) // 2], "holosoma-retargeting": peer_frames / peer_wall}
    report["speed_detail"] = {
        "ours": f"{ours_frames} frames (50 Hz, whole clips) per run, {args.repeats} runs: median "
                f"{ours_fps[len(ours_fps) // 2]:.0f} frames/s, range {ours_fps[0]:.0f}-{ours_fps[-1]:.0f}, wall time of "
                f"`exbody motion retarget` on one core (process start and import included), load average "
                f"{ours_load:.2f} after",
        "holosoma-retargeting": f"{peer_frames} frames (30 Hz, first {args.max_secs:g} s of each clip) in "
                                f"{peer_wall:.1f} s of solve (the peer runner's timer, import excluded), one process "
                                f"per core; per clip {peer_fps[0]:.2f}-{peer_fps[-1]:.2f} frames/s",
    }
    report["trackability"] = track
    report["loops"] = args.loops
    report["command"] = ("tests/bench/retarget_bench.py --out DIR --clips " + ",".join(names)
                         + f" --max-secs {args.max_secs:g} --loops {args.loops}")
    host = subprocess.run(["uname", "-srm"], capture_output=True, text=True).stdout.strip()
    report["machine"] = f"{host}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}"
    report_json.write_text(json.dumps(report, indent=1))
    if args.write:
        rq.main(["report", "--json", str(report_json), "--write", str(args.write)])
    print(rq.render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
