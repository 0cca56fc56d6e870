"""End to end: the server killed with SIGKILL at moments drawn from a seeded generator (no
signal handler runs, no footer is written): the session recording stays readable, loses at
most its last second (it is written a CRC-checked block per second, each flushed), and replays
bit for bit up to where it ends; the `.rrd` stays readable too (without its footer; rows up
to its last written chunk).
"""

from __future__ import annotations

import random
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_e2e_serve import Server, exbody_bin  # noqa: E402

RERUN = Path(sys.executable).parent / "rerun"


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(exbody_bin()), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("k", range(3))
def test_a_killed_server_leaves_a_readable_recording_that_replays(tmp_path, k):
    alive_secs = random.Random(20261217 + k).uniform(2.5, 7.5)
    srv = Server(tmp_path, extra_args=["--no-viewer"])
    t0 = time.monotonic()
    time.sleep(alive_secs)
    srv.proc.kill()  # SIGKILL
    srv.proc.wait(timeout=30)
    lived = time.monotonic() - t0
    recs = list(srv.rec_dir.glob("*.exrec"))
    assert len(recs) == 1, recs
    info = run("recordings", "inspect", str(recs[0]))
    assert info.returncode == 0, info.stdout + info.stderr
    assert "abruptly" in info.stdout, info.stdout
    m = re.search(r"duration\s*:\s*([\d.]+) s, (\d+) ticks", info.stdout)
    assert m, info.stdout
    recorded = float(m.group(1))
    # Ticks start once the server is ready (before t0); the last second may be lost.
    assert recorded >= lived - 1.5, f"only {recorded:.2f} s of {lived:.2f} s recorded\n{info.stdout}"
    rep = run("replay", str(recs[0]), "--fast")
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "bit-identical" in rep.stdout, rep.stdout
    rrds = list(srv.rec_dir.glob("*.rrd"))
    assert len(rrds) == 1, rrds
    stats = subprocess.run([str(RERUN), "rrd", "stats", str(rrds[0])], capture_output=True, text=True, timeout=300)
    assert stats.returncode == 0, stats.stdout + stats.stderr
    lines = stats.stdout.splitlines()
    assert any(l.startswith("/world/g1/pelvis/visual_") for l in lines), stats.stdout  # the meshes
    if lived > 5.5:
        # The file stream writes a chunk every 4 s (server/exbody/src/viewer.rs FILE_FLUSH_SECS).
        assert any(l.startswith("/world/g1/pelvis:") for l in lines), stats.stdout
    print(f"killed after {lived:.2f} s: {recorded:.2f} s recorded and replayed; rrd readable")
