"""Layouts of others' policies (issue 12), Rust runtime vs an independent numpy build.

A 12-leg policy (right leg first: an order that is not the twin's) whose other joints follow the
reference, observing the new command terms (`constant`, an offset `base_height_command`,
`stand_flag`, `walk_flag`, `skill_phase`) beside its own joints and last action: `exbody eval
--trace-obs` records what the network got at every tick, and every value is made again here in
numpy from the manifest and the recorded states alone. A deliberately wrong numpy layout (the
twin's leg order instead of the manifest's, or the skill clock one tick late) is caught, so the
comparison can fail. Needs only the binary: the model is written here (a constant-output ONNX)
and the clip is a standing G1 CSV made here.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "motion_sources"))
import exbody_msgs as M  # noqa: E402
from test_e2e_serve import exbody_bin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TWIN = list(M.EXBODY2_JOINTS)
LEGS = TWIN[6:12] + TWIN[:6]  # right leg first
UPPER = TWIN[12:]
HZ = 50.0
SKILL_SECS = 1.0
CONSTANT = [1.0, -0.5]
HEIGHT, OFFSET_FROM = 0.7, 0.75
OBS_SIZE = len(CONSTANT) + 4 + 2 * len(LEGS)


def manifest(model: Path) -> str:
    joint = lambda n, d: f'  {{ name = "{n}", kp = 100.0, kd = 2.0, default_rad = {d} }},\n'  # noqa: E731
    legs = "".join(joint(n, [-0.2, 0, 0, 0.4, -0.2, 0][i % 6]) for i, n in enumerate(LEGS))
    upper = "".join(joint(n, 0.0) for n in UPPER)
    obs = (
        f'[[obs]]\nterm = "constant"\nvalues = {CONSTANT}\n\n'
        '[[obs]]\nterm = "base_height_command"\n\n[[obs]]\nterm = "stand_flag"\n\n'
        '[[obs]]\nterm = "walk_flag"\n\n[[obs]]\nterm = "skill_phase"\n\n'
        '[[obs]]\nterm = "joint_pos"\n\n[[obs]]\nterm = "last_action"\n'
    )
    return (
        'name = "legs12_layout"\nkind = "custom"\nsource = "test"\nlicense = "Apache-2.0"\n'
        'control_rate_hz = 50.0\nhistory_order = "term_major"\n'
        f"joints = [\n{legs}]\n\n[other_joints]\nmode = \"reference\"\njoints = [\n{upper}]\n\n"
        f'[model]\npath = "{model}"\ninput = "obs"\ninput_size = {OBS_SIZE}\noutput = "actions"\noutput_size = 12\n\n'
        "[action]\nscale = 0.25\nclip = 10.0\n\n"
        f"[commands]\nbase_height_m = {HEIGHT}\nheight_offset_from_m = {OFFSET_FROM}\n\n"
        f"[skill]\nduration_secs = {SKILL_SECS}\n\n{obs}"
    )


def numpy_obs(line: dict, leg_names: list[str], skill_lag: int = 0) -> np.ndarray:
    """The observation from the manifest and one trace line, written from policies/README.md."""
    q = line["sensors"]["joint_pos_rad"]
    out = list(CONSTANT)
    out.append(HEIGHT - OFFSET_FROM)
    out += [1.0, 0.0]  # eval gives a zero velocity command: standing
    out.append(min(max(line["tick"] - skill_lag, 0) / (HZ * SKILL_SECS), 1.0))
    out += [q[TWIN.index(n)] for n in leg_names]
    out += line["last_action"] or [0.0] * 12
    return np.array(out)


@pytest.fixture(scope="module")
def trace(tmp_path_factory) -> list[dict]:
    pytest.importorskip("onnx")
    d = tmp_path_factory.mktemp("layouts")
    model = d / "const_legs12.onnx"
    bias = ",".join(f"{0.02 * (i + 1):.2f}" for i in range(12))
    subprocess.run([sys.executable, str(REPO / "policies/tools/make_mlp_onnx.py"), "const", str(model),
                    "--input", str(OBS_SIZE), "--output", "12", "--bias", bias], check=True, cwd=REPO)
    toml = d / "legs12.toml"
    toml.write_text(manifest(model))
    # A standing G1 for 3 s (LAFAN1-G1 CSV: root xyz, quat xyzw, 29 joints), arms moving.
    rows = []
    for k in range(90):
        q = [-0.2, 0, 0, 0.4, -0.2, 0] * 2 + [0.0] * 17
        q[15] = 0.5 * np.sin(k / 10)  # left shoulder pitch (29-DoF order: 15)
        rows.append([0.0, 0.0, 0.76, 0, 0, 0, 1] + q)
    clip = d / "stand.csv"
    np.savetxt(clip, np.array(rows), delimiter=",", fmt="%.6f")
    out = d / "trace.jsonl"
    p = subprocess.run([str(exbody_bin()), "eval", str(toml), str(clip), "--sims", "twin", "--loops", "1",
                        "--trace-obs", str(out), "--trace-ticks", "80", "--cache-dir", str(d / "cache")],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [json.loads(x) for x in out.read_text().splitlines() if x.strip()]
    assert len(lines) >= 60, len(lines)
    return lines


def test_the_rust_observation_is_the_numpy_one(trace):
    rust = np.array([x["obs"] for x in trace])
    ours = np.array([numpy_obs(x, LEGS) for x in trace])
    assert rust.shape == ours.shape == (len(trace), OBS_SIZE)
    diff = np.abs(rust - ours)
    t, i = np.unravel_index(int(np.argmax(diff)), diff.shape)
    assert diff.max() < 1e-5, f"max |rust - numpy| {diff.max():.3g} at tick {t} index {i}"
    # The skill clock reached 1 within the trace and stayed there.
    assert rust[-1, 5] == 1.0 and rust[0, 5] == 0.0


def test_a_wrong_numpy_layout_is_caught(trace):
    rust = np.array([x["obs"] for x in trace])
    twin_order = np.array([numpy_obs(x, TWIN[:12]) for x in trace])
    assert np.abs(rust - twin_order).max() > 1e-3, "the twin's leg order must not match the manifest's"
    late = np.array([numpy_obs(x, LEGS, skill_lag=1) for x in trace])
    assert np.abs(rust - late).max() > 1e-3, "a skill clock one tick late must not match"
