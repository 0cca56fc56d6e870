#!/usr/bin/env python3
"""Two `exbody serve` builds side by side in real time, their memory (VmRSS) sampled together.

    .venv/bin/python tests/bench/rss_side_by_side.py A_BIN B_BIN --seconds 600 --out DIR [-- SERVE_ARGS...]
    .venv/bin/python tests/bench/rss_side_by_side.py --summary DIR/rss.tsv

Both servers run at once on the same machine with the same arguments (each on free loopback
ports and its own recordings folder), so whatever else the machine does happens to both. Every
10 s the kernel's VmRSS of each (/proc/PID/status) goes into DIR/rss.tsv. The summary (also
printed at the end of a run) is made from that table alone: for each build, the RSS at the
first sample after the first minute (start-up allocations done), at the last one, and the
least-squares slope over those samples in MB a minute.

Used on 2026-12-22 to check the cause of the soak's memory growth (rerun's in-memory `.rrd`
footer): A = a build that streams the `.rrd` with the footer, B = one without; BENCHMARKS.md
has the tables.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

SAMPLE_S = 10.0
SETTLE_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def summary(tsv: Path) -> str:
    lines = tsv.read_text().strip().splitlines()
    names = lines[0].split("\t")[1:]
    rows = [r.split("\t") for r in lines[1:]]
    rows = [r for r in rows if len(r) == len(names) + 1 and all(x.strip() for x in r)]
    t = [float(r[0]) for r in rows]
    keep = [i for i, x in enumerate(t) if x >= SETTLE_S]
    if len(keep) < 3:
        return f"{tsv}: fewer than 3 samples after the first {SETTLE_S:.0f} s"
    out = [f"| build | samples | from (s) | to (s) | RSS at first (MB) | RSS at last (MB) | slope (MB/min) |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    tm = [t[i] / 60.0 for i in keep]
    for k, name in enumerate(names):
        y = [float(rows[i][k + 1]) / 1024.0 for i in keep]
        mt, my = sum(tm) / len(tm), sum(y) / len(y)
        slope = sum((a - mt) * (b - my) for a, b in zip(tm, y)) / sum((a - mt) ** 2 for a in tm)
        out.append(f"| {name} | {len(y)} | {t[keep[0]]:.0f} | {t[keep[-1]]:.0f} | {y[0]:.1f} | {y[-1]:.1f} | {slope:.3f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bins", nargs="*", help="the two exbody binaries (A, B)")
    p.add_argument("--seconds", type=float, default=600.0)
    p.add_argument("--out", type=Path)
    p.add_argument("--summary", type=Path, help="only summarise this rss.tsv")
    p.add_argument("serve_args", nargs=argparse.REMAINDER, help="after --: arguments for both servers")
    a = p.parse_args(argv)
    if a.summary:
        print(summary(a.summary))
        return 0
    if len(a.bins) != 2 or not a.out:
        p.error("two binaries and --out are needed (or --summary FILE)")
    extra = [x for x in a.serve_args if x != "--"]
    a.out.mkdir(parents=True, exist_ok=True)
    procs = []
    for name, binary in zip("AB", a.bins):
        argv_ = [binary, "serve", "--listen", f"tcp/127.0.0.1:{free_port()}", "--prefix", f"rss{name}",
                 "--web-port", str(free_port()), "--grpc-port", str(free_port()),
                 "--recordings-dir", str(a.out / f"recordings_{name}"), *extra]
        log = open(a.out / f"server_{name}.log", "w")  # noqa: SIM115 - open for the run
        procs.append(subprocess.Popen(argv_, stdout=log, stderr=subprocess.STDOUT))
    tsv = a.out / "rss.tsv"
    t0 = time.monotonic()
    with tsv.open("w") as f:
        f.write("t_s\t" + "\t".join(f"{n}: {Path(b).name}" for n, b in zip("AB", a.bins)) + "\n")
        while time.monotonic() - t0 < a.seconds and all(pr.poll() is None for pr in procs):
            f.write(f"{time.monotonic() - t0:.0f}\t" + "\t".join(str(rss_kb(pr.pid) or "") for pr in procs) + "\n")
            f.flush()
            time.sleep(SAMPLE_S)
    for pr in procs:
        pr.send_signal(signal.SIGINT)
    for pr in procs:
        pr.wait(timeout=120)
    print(summary(tsv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
