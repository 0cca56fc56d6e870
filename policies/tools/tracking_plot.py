#!/usr/bin/env python3
"""Per-clip tracking-error CDFs from an `exbody eval --json` report: twin vs MuJoCo.

    tracking_plot.py report.json out.png

Three panels (MPKPE, MPJPE, E_vel): for each simulator, the fraction of clips whose mean
error (over every step of every loop) is at most x. A fourth panel shows the fraction of
loops survived per clip. Everything is read from the report's per-clip results.
"""

from __future__ import annotations

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

UPPER, LOWER = 11, 12  # body joints of the upper body (waist, arms) and the legs


def clip_means(results: list[dict], sim: str) -> dict[str, np.ndarray]:
    rows = [r for r in results if r["sim"] == sim]
    out: dict[str, list[float]] = {"mpkpe": [], "mpjpe": [], "vel": [], "survival": []}
    for r in rows:
        n = max(r["errors"]["steps"], 1)
        s = r["errors"]["sum"]
        out["mpkpe"].append(0.5 * (s["mpkpe_upper_m"] + s["mpkpe_lower_m"]) / n)
        out["mpjpe"].append((s["mpjpe_upper_rad"] * UPPER + s["mpjpe_lower_rad"] * LOWER) / (UPPER + LOWER) / n)
        out["vel"].append(s["vel_mps"] / n)
        out["survival"].append(1.0 - len(r["falls_at_secs"]) / max(r["loops"], 1))
    return {k: np.sort(np.array(v)) for k, v in out.items()}


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    report = json.load(open(sys.argv[1]))
    sims = sorted({r["sim"] for r in report["results"]}, key=lambda s: s != "twin")
    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    panels = [("mpkpe", "MPKPE (m)"), ("mpjpe", "MPJPE (rad)"), ("vel", "E_vel (m/s)"), ("survival", "loops survived")]
    for sim in sims:
        data = clip_means(report["results"], sim)
        label = "rapier twin" if sim == "twin" else "MuJoCo"
        for ax, (key, title) in zip(axes, panels):
            x = data[key]
            if len(x) == 0:
                continue
            y = np.arange(1, len(x) + 1) / len(x)
            ax.step(x, y, where="post", label=f"{label} ({len(x)} clips)")
            ax.set_xlabel(title)
            ax.set_ylabel("fraction of clips ≤ x")
            ax.grid(alpha=0.3)
    for ax in axes:
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{report['policy']}: per-clip mean tracking error, CDF")
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
