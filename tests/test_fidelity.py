"""`exbody fidelity` end to end: the real binary, the real MuJoCo peer, real third-party ONNX
policies.

- the peer answers bad requests with an error and keeps serving; a good reset follows;
- holosoma's locomotion policy (from the installed wheel) walks forward in both simulators,
  and the table is written into a markdown file between its markers;
- the Isaac Lab velocity policy from ../shared walks forward in both (skipped without
  ../shared, failed instead in CI).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_e2e_serve import exbody_bin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_POLICY = REPO.parent / "shared" / "data" / "policies" / "unitree_rl_lab_g1_29dof_velocity" / "policy.onnx"
PEER = REPO / "policies" / "tools" / "mujoco_peer.py"

ROW = re.compile(
    r"^\| (?P<scenario>[^|]*) \| (?P<sim>rapier|MuJoCo) \| (?P<survived>[\d.]+)(?P<fell> \(fell\))? \| "
    r"(?P<lin>[\d.]+) \| (?P<yaw>[\d.]+) \| (?P<vel>[\d.]+) \| \((?P<vx>[-+\d.]+), (?P<vy>[-+\d.]+), (?P<wz>[-+\d.]+)\) \|",
    re.M,
)


def peer_exchange(lines: list[str]) -> list[dict]:
    p = subprocess.run([sys.executable, str(PEER)], input="\n".join(lines) + "\n", capture_output=True,
                       text=True, timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stderr
    return [json.loads(line) for line in p.stdout.splitlines() if line.strip()]


def test_peer_refuses_bad_requests_and_keeps_serving():
    pytest.importorskip("mujoco")
    q = [0.0] * 23
    good = json.dumps({"op": "reset", "q": q, "base_pos": [0, 0, 0.8], "kp": [100.0] * 23, "kd": [2.0] * 23})
    replies = peer_exchange([
        "this is not json",
        json.dumps({"op": "reset", "q": [0.0] * 22, "base_pos": [0, 0, 0.8], "kp": [1.0] * 23, "kd": [1.0] * 23}),
        json.dumps({"op": "step", "targets": [float("nan")] * 23}),
        json.dumps({"op": "dance"}),
        good,
        json.dumps({"op": "step", "targets": q, "n": 5}),
        json.dumps({"op": "quit"}),
    ])
    hello, *answers = replies
    assert hello["ready"] is True and len(hello["joints"]) == 23
    assert "error" in answers[0]
    assert "23 finite numbers" in answers[1]["error"], answers[1]
    assert "finite" in answers[2]["error"], answers[2]
    assert "unknown op" in answers[3]["error"]
    assert answers[4]["base_pos"] == [0.0, 0.0, 0.8] and answers[4]["t"] == 0.0
    assert answers[5]["t"] == pytest.approx(5 * hello["dt"])
    assert len(answers) == 6, "quit ends the peer"


def run_fidelity(manifest: str, tmp_path: Path, *extra: str) -> tuple[str, str]:
    out = tmp_path / "FIDELITY.md"
    out.write_text("# notes kept by hand\n")
    p = subprocess.run([str(exbody_bin()), "fidelity", manifest, "--seconds", "6", "--scenario", "walk_forward",
                        "--write", str(out), *extra],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout, out.read_text()


def check_walks(stdout: str, written: str, name: str) -> None:
    rows = {m["sim"]: m for m in ROW.finditer(stdout)}
    assert set(rows) == {"rapier", "MuJoCo"}, stdout
    for sim, r in rows.items():
        assert not r["fell"] and float(r["survived"]) == pytest.approx(6.0), (sim, stdout)
        # Commanded 0.5 m/s forward: it really walks (not a stand-still table).
        assert float(r["vx"]) > 0.25, (sim, stdout)
        assert abs(float(r["vy"])) < 0.15, (sim, stdout)
    assert written.startswith("# notes kept by hand\n")
    assert f"<!-- fidelity:{name} -->" in written and f"<!-- /fidelity:{name} -->" in written
    assert ROW.search(written), written


@pytest.mark.parametrize("wrists", ["welded", "pd"])
def test_holosoma_locomotion_walks_in_both_simulators(tmp_path, wrists):
    """Welded wrists (23 DoF) and simulated wrists driven by the policy's 6 wrist actions."""
    pytest.importorskip("mujoco")
    extra = ("--wrists", "pd") if wrists == "pd" else ()
    stdout, written = run_fidelity("policies/holosoma_g1_29dof_loco_ppo.toml", tmp_path, *extra)
    name = "holosoma_g1_29dof_loco_ppo" + (" (wrists pd)" if wrists == "pd" else "")
    check_walks(stdout, written, name)
    assert ("wrists under PD" in stdout) == (wrists == "pd"), stdout[:600]


def test_isaaclab_velocity_policy_walks_in_both_simulators(tmp_path):
    if not SHARED_POLICY.exists():
        msg = f"../shared not found: {SHARED_POLICY}"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    stdout, written = run_fidelity("policies/unitree_rl_lab_g1_29dof_velocity.toml", tmp_path)
    check_walks(stdout, written, "unitree_rl_lab_g1_29dof_velocity")
    assert "pass" in stdout.split("Twin vs MuJoCo")[1], stdout


def test_the_fidelity_summary_is_made_from_its_sections(tmp_path):
    """FIDELITY.md's summary is what policies/tools/fidelity_summary.py makes of its sections,
    and a section whose verdict changes makes the check fail."""
    tool = REPO / "policies" / "tools" / "fidelity_summary.py"
    doc = REPO / "policies" / "FIDELITY.md"
    ok = subprocess.run([sys.executable, str(tool), str(doc), "--check"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    text = doc.read_text()
    i = text.index("<!-- fidelity:holosoma_g1_29dof_wbt_ppo -->")
    changed = text[:i] + text[i:].replace("**pass**", "**fail**", 1)
    copy = tmp_path / "FIDELITY.md"
    copy.write_text(changed)
    bad = subprocess.run([sys.executable, str(tool), str(copy), "--check"], capture_output=True, text=True)
    assert bad.returncode == 1, bad.stdout + bad.stderr


def test_a_nan_policy_is_reported_as_failed_and_a_zero_length_run_refused():
    """The harness says what happened: the broken fixture (NaN actions from its first tick in
    `stand`) is "policy failed: non-finite actions at tick N", not "fell" with 0.000 errors;
    `--seconds 0` is refused with a message."""
    p = subprocess.run([str(exbody_bin()), "fidelity", "policies/test_models/nan_policy.toml", "--no-mujoco",
                        "--seconds", "2", "--settle-secs", "1"],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    row = next(line for line in p.stdout.splitlines() if line.startswith("| stand"))
    assert re.search(r"policy failed: non-finite actions at tick \d+", row), p.stdout
    assert "0.000" not in row, row
    assert "--seconds 2 --settle-secs 1" in p.stdout and "--no-mujoco" in p.stdout, p.stdout[:400]
    z = subprocess.run([str(exbody_bin()), "fidelity", "policies/test_models/nan_policy.toml", "--no-mujoco",
                        "--seconds", "0"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert z.returncode != 0 and "--seconds 0" in z.stderr, z.stderr[-2000:]
