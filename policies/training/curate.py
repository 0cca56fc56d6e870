#!/usr/bin/env python3
"""Data curation by tracking error (ExBody2 §IV-B): score every clip with a base policy, keep the
clips it tracks well.

Input: an `exbody eval --json` report of the base policy (TWIST2's is `policies/tracking_twist2.json`).
Per clip, in one simulator (default MuJoCo, the training simulator):

    e(s) = 0.1 * E_key + 0.9 * E_dof     (lower body: MPKPE_lower in m, MPJPE_lower in rad)

the paper's weights, its errors over every step of every loop. A clip on which the base policy
fell in more than `--max-fall-fraction` of its loops gets e = inf: its errors cover only the
seconds before the falls, so they would understate it (a choice of this tool; the paper scores
errors only). For each tau in `--taus` (the paper's 0.075 ... 0.175) D_tau = {s : e(s) <= tau}.

Writes into `--out`: `curation.md` (the table of D_tau sizes, generated from `curation.json`),
`curation.json` (every clip's e(s) and falls), `curation_cdf.png` (the CDF of e(s) with the
thresholds), and `exclude_tau_<tau>.txt` per tau (the clips D_tau leaves out, for
`dagger.py --exclude`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

TAUS = [0.075, 0.1, 0.125, 0.15, 0.175, math.inf]


def scores(report: dict, sim: str, max_fall_fraction: float) -> list[dict]:
    out = []
    for r in report["results"]:
        if r["sim"] != sim:
            continue
        steps = r["errors"]["steps"]
        s = r["errors"]["sum"]
        falls = len(r["falls_at_secs"])
        if steps == 0:
            e = math.inf
        else:
            e = 0.1 * s["mpkpe_lower_m"] / steps + 0.9 * s["mpjpe_lower_rad"] / steps
        if falls > max_fall_fraction * r["loops"]:
            e = math.inf
        out.append({"clip": r["clip"], "category": r["category"], "secs": r["clip_secs"], "falls": falls,
                    "loops": r["loops"], "e": e})
    if not out:
        raise SystemExit(f"the report has no results for the simulator {sim!r}")
    return sorted(out, key=lambda x: x["e"])


def kept_in(r: dict, tau: float) -> bool:
    """In D_tau: a finite score within tau (tau = inf keeps every clip without falls)."""
    return math.isfinite(r["e"]) and r["e"] <= tau


def table(rows: list[dict], taus: list[float]) -> str:
    total_secs = sum(r["secs"] for r in rows)
    lines = ["| tau | clips in D_tau | of | minutes evaluated | share of the evaluated motion |", "|---:|---:|---:|---:|---:|"]
    for t in taus:
        kept = [r for r in rows if kept_in(r, t)]
        secs = sum(r["secs"] for r in kept)
        lines.append(f"| {t:.3f} | {len(kept)} | {len(rows)} | {secs / 60:.1f} | {100 * secs / max(total_secs, 1e-9):.0f}% |")
    return "\n".join(lines)


def plot(rows: list[dict], taus: list[float], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = sorted(r["e"] for r in rows if math.isfinite(r["e"]))
    n = len(rows)
    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.step(finite, [(i + 1) / n for i in range(len(finite))], where="post")
    for t in (t for t in taus if math.isfinite(t)):
        ax.axvline(t, color="grey", lw=0.8, ls="--")
        ax.text(t, 0.02, f"{t:g}", rotation=90, fontsize=8, va="bottom", ha="right")
    inf = n - len(finite)
    ax.set(xlabel="e(s) = 0.1 MPKPE_lower + 0.9 MPJPE_lower", ylabel="fraction of clips", ylim=(0, 1),
           title=f"{title} ({inf} of {n} clips fell: e = inf)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("report", type=Path, help="exbody eval --json report of the base policy")
    p.add_argument("--sim", default="mujoco", choices=["mujoco", "twin"])
    p.add_argument("--taus", type=float, nargs="+", default=TAUS)
    p.add_argument("--max-fall-fraction", type=float, default=0.5)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    report = json.loads(args.report.read_text())
    rows = scores(report, args.sim, args.max_fall_fraction)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "curation.json").write_text(json.dumps(
        {"report": str(args.report), "policy": report.get("policy"), "sim": args.sim, "taus": args.taus,
         "max_fall_fraction": args.max_fall_fraction,
         "clips": [{**r, "e": r["e"] if math.isfinite(r["e"]) else None} for r in rows]}, indent=1))
    for t in args.taus:
        (args.out / f"exclude_tau_{t:.3f}.txt").write_text(
            f"# clips outside D_tau, tau = {t} (e(s) of {report.get('policy')} in {args.sim}; inf = fell)\n"
            + "".join(f"{r['clip']}  # e = {r['e']:.4f}\n" for r in rows if not kept_in(r, t)))
    md = (f"# Curation of the training clips by {report.get('policy')}'s tracking error ({args.sim})\n\n"
          f"Made by `policies/training/curate.py {args.report} --sim {args.sim} --out {args.out}` from "
          f"`curation.json` beside this file. e(s) = 0.1 MPKPE_lower + 0.9 MPJPE_lower per clip over every "
          f"step of every loop; a clip with falls in more than {args.max_fall_fraction:.0%} of its loops "
          f"has e = inf.\n\n![CDF](curation_cdf.png)\n\n" + table(rows, args.taus) + "\n")
    (args.out / "curation.md").write_text(md)
    plot(rows, args.taus, args.out / "curation_cdf.png", f"{report.get('policy')} in {args.sim}")
    print(table(rows, args.taus))
    return 0


if __name__ == "__main__":
    sys.exit(main())
