#!/usr/bin/env python3
"""Throughput of the CPU training backend (`g1_mujoco.G1Batch`), policy steps per second.

For each batch size and thread count: `G1Batch.step` (one `mujoco.rollout` call per policy step,
10 physics steps of PD each) on standing G1s with targets jittered around the default pose, with
one shared model (no randomisation) and with a randomised model per environment (training's),
against the reference measured in the same run: the same model stepped by a plain Python loop
of `mujoco.mj_step` over the environments (one thread). Then, with `--dagger`, a whole DAgger
iteration (teacher ONNX + observations + student + physics, and the student's updates) read
from a run's `log.jsonl`.

Prints a markdown table (repeats, median and spread); results go to BENCHMARKS.md.

  $(policies/training/setup_venv.sh) policies/training/bench.py [--envs 16 64 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from g1_mujoco import G1Batch, Randomisation  # noqa: E402
from observations import TWIST2_MANIFEST, Manifest  # noqa: E402

sys.path.insert(0, str(HERE.parents[1] / "motion_sources"))
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402


def standing(sim: G1Batch, default: np.ndarray) -> None:
    n = sim.n
    sim.reset(np.arange(n), np.tile([0.0, 0.0, 0.79], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), np.tile(default, (n, 1)))


def rate_batch(sim: G1Batch, default: np.ndarray, steps: int, rng) -> float:
    standing(sim, default)
    t = time.perf_counter()
    for _ in range(steps):
        sim.step(default + rng.normal(0, 0.05, size=(sim.n, 23)))
    return sim.n * steps / (time.perf_counter() - t)


def rate_loop(sim: G1Batch, default: np.ndarray, steps: int, rng) -> float:
    """The reference: mj_step in a Python loop over the environments, one MjData each."""
    m = sim.base_model
    datas = [mujoco.MjData(m) for _ in range(sim.n)]
    standing(sim, default)
    for d, s in zip(datas, sim.state):
        mujoco.mj_setState(m, d, s, sim.spec)
    t = time.perf_counter()
    for _ in range(steps):
        targets = default + rng.normal(0, 0.05, size=(sim.n, 23))
        for d, tg in zip(datas, targets):
            d.ctrl[sim.act] = tg
            for _ in range(sim.decimation):
                mujoco.mj_step(m, d)
    return sim.n * steps / (time.perf_counter() - t)


def spread(xs: list[float]) -> str:
    return f"{statistics.median(xs):.0f} ({min(xs):.0f}-{max(xs):.0f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, nargs="+", default=[16, 64, 256])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dagger", type=Path, help="a dagger.py run folder: report its iteration timings")
    args = p.parse_args(argv)
    tm = Manifest.load(TWIST2_MANIFEST)
    body = tm.index_of(list(EXBODY2_JOINTS))
    default = tm.default[body]
    rng = np.random.default_rng(0)
    print(f"machine: {platform.machine()} / {platform.processor() or platform.platform()} / "
          f"mujoco {mujoco.__version__}; {args.repeats} repeats, median (min-max)\n")
    print("| envs | threads | G1Batch, one shared model (no randomisation) steps/s | G1Batch, a randomised model per env steps/s "
          "| reference: mj_step loop steps/s | ratio shared / reference | ratio per-env / reference |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.envs:
        steps = max(5, int(args.seconds * 50))
        ref = None
        for th in args.threads:
            sim = G1Batch(n, tm.kp[body], tm.kd[body], nthread=th)
            assert sim.shared_model
            if ref is None:
                ref = [rate_loop(sim, default, steps, rng) for _ in range(args.repeats)]
            got = [rate_batch(sim, default, steps, rng) for _ in range(args.repeats)]
            dr = G1Batch(n, tm.kp[body], tm.kd[body], nthread=th, randomisation=Randomisation.paper())
            got_dr = [rate_batch(dr, default, steps, rng) for _ in range(args.repeats)]
            r = statistics.median(ref)
            print(f"| {n} | {th} | {spread(got)} | {spread(got_dr)} | {spread(ref)} | {statistics.median(got) / r:.2f} | "
                  f"{statistics.median(got_dr) / r:.2f} |", flush=True)
    if args.dagger:
        rows = [json.loads(x) for x in (args.dagger / "log.jsonl").read_text().splitlines() if x.strip()]
        rows = [r for r in rows if r.get("loss") is not None]
        cfg = json.loads((args.dagger / "config.json").read_text())
        it = [r["collect_secs"] + r["train_secs"] for r in rows]
        col = [r["steps_per_sec_collect"] for r in rows]
        phy = [r["steps_per_sec_physics"] for r in rows]
        tr = [r["train_secs"] for r in rows]
        print(f"\nDAgger run {args.dagger} ({len(rows)} iterations; {cfg['envs']} envs x {cfg['steps']} steps, "
              f"{cfg['updates']} updates of {cfg['batch']}, student {cfg['hidden']}):\n")
        print("| measure | median (min-max) |")
        print("|---|---:|")
        print(f"| seconds per iteration | {statistics.median(it):.2f} ({min(it):.2f}-{max(it):.2f}) |")
        print(f"| collection steps/s (teacher + student + observations + physics) | {spread(col)} |")
        print(f"| physics steps/s within the collection | {spread(phy)} |")
        print(f"| student update seconds per iteration | {statistics.median(tr):.2f} ({min(tr):.2f}-{max(tr):.2f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
