#!/usr/bin/env python3
"""Policies side by side on the same clips, from their `exbody eval --json` reports.

Each report holds, per clip and simulator, the error sums over every step of every loop and the
falls. For each clip group (`--group NAME=SPEC`: `all`, `category:cmu/walk,deepmimic/walk`,
`clips:<file of names>` such as a run's held-out list, `trained-clips:<run's clips.txt>`,
`not-clips:<file>`, and `A+B` for both)
and simulator this
prints one row per policy: clips, loops without a fall, E_vel, MPKPE, MPJPE (the paper's
per-step averages over every loop), and, against the policy named by `--baseline`, the MPKPE
ratio and the verdict of `--target` (no fall in >= 90 % of loops and MPKPE within 1.5x of the
baseline's: the training issue's target for the generalist). Only clips present in every report
count, so the rows compare the same motion. The markdown is generated from the reports alone.

  compare.py --report twist2=policies/tracking_twist2.json --report student=run/eval.json \\
      --baseline twist2 --group easy=category:cmu/walk,deepmimic/walk --group all=all
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# The whole-body MPKPE and MPJPE sums come from the report (`errors.combined`, summed per step
# by exbody eval): how upper and lower combine is the server's alone.
COMBINED = ("mpkpe_m", "mpjpe_rad")


def load(spec: str) -> tuple[str, dict]:
    name, _, path = spec.partition("=")
    if not path:
        raise SystemExit(f"--report wants NAME=PATH, got {spec!r}")
    return name, json.loads(Path(path).read_text())


def names_in(path: str) -> set[str]:
    """Clip names, one per line (`#` comments); of a dagger run's clips.txt, its held-out ones."""
    text = Path(path).read_text().splitlines()
    if any(ln.startswith("held\t") for ln in text):
        return {ln.split("\t")[1] for ln in text if ln.startswith("held\t")}
    out = set()
    for ln in text:
        ln = ln.split("#")[0].strip()
        if not ln:
            continue
        out.add(ln.split("\t")[0].split()[0])
    return out


def group_filter(spec: str):
    """A clip filter; `A+B` keeps the clips both A and B keep."""
    if "+" in spec:
        parts = [group_filter(p) for p in spec.split("+")]
        return lambda r: all(f(r) for f in parts)
    kind, _, arg = spec.partition(":")
    if kind == "all":
        return lambda r: True
    if kind == "category":
        cats = set(arg.split(","))
        return lambda r: r["category"] in cats
    if kind == "clips":
        names = names_in(arg)
        return lambda r: r["clip"] in names
    if kind == "trained-clips":
        # a dagger run's clips.txt: its training clips (the lines that are not "held")
        names = {ln.split("\t")[0] for ln in Path(arg).read_text().splitlines()
                 if ln and not ln.startswith("#") and not ln.startswith("held\t")}
        return lambda r: r["clip"] in names
    if kind == "not-clips":
        names = names_in(arg)
        return lambda r: r["clip"] not in names
    raise SystemExit(f"unknown group {spec!r} (all, category:..., clips:FILE, trained-clips:FILE, not-clips:FILE)")


def summarise(results: list[dict]) -> dict:
    steps = sum(r["errors"]["steps"] for r in results)
    loops = sum(r["loops"] for r in results)
    fell = sum(len(r["falls_at_secs"]) for r in results)
    for r in results:
        if not r["errors"].get("combined"):
            raise SystemExit(f"{r['clip']} ({r['sim']}): the report has no whole-body sums (errors.combined); "
                             "rewrite it with `exbody eval --report-from REPORT --json REPORT`")
    mean = lambda total: total / steps if steps else float("nan")  # noqa: E731
    return {
        "clips": len(results), "loops": loops, "no_fall": 1.0 - fell / loops if loops else float("nan"),
        "e_vel": mean(sum(r["errors"]["sum"]["vel_mps"] for r in results)),
        **{k.split("_")[0]: mean(sum(r["errors"]["combined"][k] for r in results)) for k in COMBINED},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", action="append", required=True, help="NAME=PATH of an exbody eval --json report")
    p.add_argument("--group", action="append", default=[], help="NAME=SPEC (see above); default all=all")
    p.add_argument("--baseline", help="the policy the MPKPE ratio and the target compare against")
    p.add_argument("--sims", default="twin,mujoco")
    p.add_argument("--min-no-fall", type=float, default=0.9)
    p.add_argument("--max-mpkpe-ratio", type=float, default=1.5)
    args = p.parse_args(argv)
    reports = [load(s) for s in args.report]
    groups = [g.partition("=")[::2] for g in (args.group or ["all=all"])]
    lines = []
    for sim in args.sims.split(","):
        # The clips every report has in this simulator.
        common = set.intersection(*[{r["clip"] for r in rep["results"] if r["sim"] == sim} for _, rep in reports])
        lines += [f"### {sim}", "",
                  "| group | policy | clips | loops | loops without a fall | E_vel (m/s) | MPKPE (m) | MPJPE (rad) | MPKPE / baseline | target |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
        for gname, gspec in groups:
            keep = group_filter(gspec)
            rows = {}
            for name, rep in reports:
                res = [r for r in rep["results"] if r["sim"] == sim and r["clip"] in common and keep(r)]
                rows[name] = summarise(res) if res else None
            base = rows.get(args.baseline) if args.baseline else None
            for name, _ in reports:
                r = rows[name]
                if r is None:
                    lines.append(f"| {gname} | {name} | 0 | | | | | | | |")
                    continue
                ratio = r["mpkpe"] / base["mpkpe"] if base and base["mpkpe"] > 0 else None
                verdict = ""
                if base and name != args.baseline:
                    ok = r["no_fall"] >= args.min_no_fall and ratio is not None and ratio <= args.max_mpkpe_ratio
                    verdict = ("pass" if ok else "fail") + f" (>= {args.min_no_fall:.0%}, <= {args.max_mpkpe_ratio}x)"
                lines.append(f"| {gname} | {name} | {r['clips']} | {r['loops']} | {100 * r['no_fall']:.1f}% | {r['e_vel']:.4f} | "
                             f"{r['mpkpe']:.4f} | {r['mpjpe']:.4f} | {'' if ratio is None else f'{ratio:.2f}'} | {verdict} |")
        lines.append("")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
