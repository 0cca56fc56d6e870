"""The TWIST2 tracker's 1432-value observation, Rust runtime vs an independent numpy build.

- synthetic (no binary, no ../shared): hand-made trace lines land in the README's positions;
- end to end: `exbody eval ... --sims twin --trace-obs` on CMU 02_01 (up to 150 ticks); every
  observation the network got matches ``twist2_obs_reference`` (written from the README alone)
  within 1e-4, reported per block; the history starts at zero and fills; a deliberately wrong
  numpy layout (reference at t, or q and qd swapped) is caught, so the comparison can fail.
  Skipped without the TWIST2 ONNX or the clip (failed instead with EXBODY_REQUIRE_SHARED=1).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import twist2_obs_reference as ref  # noqa: E402
from test_e2e_serve import exbody_bin, require  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
CLIP = SHARED / "data" / "mocap" / "cmu" / "amc" / "02" / "02_01.amc"
POLICY = "policies/twist2_g1_29dof_tracker.toml"
TICKS = 150
# 02_01 retargets to 143 frames: one pass is 142 ticks at 50 Hz, so the trace ends with the clip
# (142 lines), a little before the 150-tick cap.
MIN_LINES = 140
TOL = 1e-4


def block_report(rust: np.ndarray, numpy_obs: np.ndarray) -> tuple[float, str]:
    """Largest |rust - numpy| overall, and a per-block line naming the worst (tick, index)."""
    diff = np.abs(rust - numpy_obs)
    parts = []
    for name, (a, b) in ref.BLOCKS.items():
        d = diff[:, a:b]
        t, i = np.unravel_index(int(np.argmax(d)), d.shape)
        parts.append(f"{name}: max {d[t, i]:.3g} at tick {t} index {a + i} "
                     f"(rust {rust[t, a + i]:.6g}, numpy {numpy_obs[t, a + i]:.6g})")
    return float(diff.max()), "; ".join(parts)


# ---- synthetic: no binary needed -------------------------------------------------------------


def _quat_pitch(theta: float) -> list[float]:
    return [math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0]


def _quat_yaw(psi: float) -> list[float]:
    return [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]


def _fake_line(tick: int) -> dict:
    k = tick + 1
    joints_now = [0.01 * k + 0.001 * j for j in range(23)]
    joints_ahead = [0.1 * k + 0.01 * j for j in range(23)]
    wrists_ahead = [0.5 + 0.1 * w for w in range(6)]
    ahead = {
        "dt_secs": 0.02,
        "root_pos_m": [1.0, 2.0, 0.75 + 0.01 * k],
        # tick 0: identity; tick 1: pitched 0.3 rad; tick 2: yawed 1 rad (heading == root frame)
        "root_quat_wxyz": [[1.0, 0.0, 0.0, 0.0], _quat_pitch(0.3), _quat_yaw(1.0)][tick],
        "joint_pos_rad": joints_ahead,
        "wrist_pos_rad": wrists_ahead if tick != 2 else None,
        "root_lin_vel_mps": [1.0, 0.2, 0.0],
        "root_ang_vel_radps": [0.0, 0.0, 0.7],
    }
    later = dict(ahead, dt_secs=0.1, joint_pos_rad=[9.0] * 23, root_pos_m=[0.0, 0.0, 9.0])
    return {
        "tick": tick,
        "sensors": {
            "base_quat_wxyz": [1.0, 0.0, 0.0, 0.0],
            "base_ang_vel_radps": [0.4, -0.8, 1.2],
            "roll_pitch_yaw_rad": [0.05, -0.03, 0.9],
            "joint_pos_rad": joints_now,
            "joint_vel_radps": [float(j + 1) for j in range(23)],
            "wrist_pos_rad": [0.2] * 6 if tick != 1 else None,
            "wrist_vel_radps": [2.0] * 6 if tick != 1 else None,
        },
        "reference": {
            "root_pos_m": [0.0, 0.0, 0.7],
            "root_quat_wxyz": [1.0, 0.0, 0.0, 0.0],
            "joint_pos_rad": [-1.0] * 23,
            "wrist_pos_rad": [-1.0] * 6,
            "root_lin_vel_mps": [-3.0, -3.0, 0.0],
            "root_ang_vel_radps": [0.0, 0.0, -3.0],
            "lookahead": [later, ahead],
        },
        "last_action": [0.1 * tick + 0.001 * i for i in range(29)],
        "obs": [0.0] * 1432,
    }


def test_synthetic_lines_land_where_the_readme_says():
    lines = [_fake_line(t) for t in range(3)]
    obs = ref.observation_sequence(lines)
    assert obs.shape == (3, 1432)
    names = ref.TWIST2_JOINTS
    assert names[:6] == ("left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint",
                         "left_knee_joint", "left_ankle_pitch_joint", "left_ankle_roll_joint")
    assert names[19:22] == ("left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint")
    assert names[22] == "right_shoulder_pitch_joint" and names[28] == "right_wrist_yaw_joint"
    d = dict(zip(names, ref.DEFAULT_POSE))
    assert d["left_hip_pitch_joint"] == -0.2 and d["right_knee_joint"] == 0.4
    assert d["right_ankle_pitch_joint"] == -0.2 and d["left_ankle_roll_joint"] == 0.0
    assert d["left_shoulder_roll_joint"] == 0.4 and d["right_shoulder_roll_joint"] == -0.4
    assert d["left_elbow_joint"] == 1.2 and d["right_elbow_joint"] == 1.2 and d["waist_yaw_joint"] == 0.0

    for t, line in enumerate(lines):
        o = obs[t]
        ahead = line["reference"]["lookahead"][1]
        ex = ahead["joint_pos_rad"]
        wr = ahead["wrist_pos_rad"] or [0.0] * 6
        # mimic: the 0.02 s lookahead, never the reference at t (-1 / -3) nor the 0.1 s frame (9)
        twist_ahead = ex[0:19] + wr[0:3] + ex[19:23] + wr[3:6]
        np.testing.assert_allclose(o[6:35], twist_ahead, atol=1e-12)
        assert o[2] == pytest.approx(ahead["root_pos_m"][2])
        # future block = a copy of the current mimic
        np.testing.assert_array_equal(o[1397:1432], o[0:35])
        # proprio
        s = line["sensors"]
        np.testing.assert_allclose(o[35:38], [0.1, -0.2, 0.3], atol=1e-12)
        np.testing.assert_allclose(o[38:40], [0.05, -0.03], atol=1e-12)
        sw = s["wrist_pos_rad"] or [0.0] * 6
        q = np.array(s["joint_pos_rad"][0:19] + sw[0:3] + s["joint_pos_rad"][19:23] + sw[3:6])
        np.testing.assert_allclose(o[40:69], q - ref.DEFAULT_POSE, atol=1e-12)
        qd = o[69:98]
        np.testing.assert_array_equal(qd[[4, 5, 10, 11]], 0.0)
        assert qd[0] == pytest.approx(0.05 * 1) and qd[3] == pytest.approx(0.05 * 4)
        assert qd[6] == pytest.approx(0.05 * 7) and qd[18] == pytest.approx(0.05 * 19)
        assert qd[19] == pytest.approx(0.05 * 2.0 if s["wrist_vel_radps"] else 0.0)
        np.testing.assert_allclose(o[98:127], line["last_action"], atol=1e-12)

    # root velocities: identity -> as given; pitched 0.3 -> x cos 0.3; yawed -> heading == root
    assert obs[0, 0:2] == pytest.approx([1.0, 0.2]) and obs[0, 5] == pytest.approx(0.7)
    assert obs[0, 3:5] == pytest.approx([0.0, 0.0])
    assert obs[1, 0:2] == pytest.approx([math.cos(0.3), 0.2])
    assert obs[1, 3:5] == pytest.approx([0.0, 0.3])
    assert obs[1, 5] == pytest.approx(0.7 * math.cos(0.3))  # body z of a pitched root sees cos
    assert obs[2, 0:2] == pytest.approx([1.0, 0.2]) and obs[2, 5] == pytest.approx(0.7)
    assert obs[2, 3:5] == pytest.approx([0.0, 0.0], abs=1e-12)

    # history: zeros at tick 0; then the previous frames, oldest first, newest last
    np.testing.assert_array_equal(obs[0, 127:1397], 0.0)
    np.testing.assert_array_equal(obs[1, 127:127 + 9 * 127], 0.0)
    np.testing.assert_array_equal(obs[1, 127 + 9 * 127:1397], obs[0, 0:127])
    np.testing.assert_array_equal(obs[2, 127 + 8 * 127:127 + 9 * 127], obs[0, 0:127])
    np.testing.assert_array_equal(obs[2, 127 + 9 * 127:1397], obs[1, 0:127])

    # the perturbations the end-to-end self-check relies on really change the vector
    assert np.abs(ref.observation_sequence(lines, lead=0.0) - obs).max() > 1.0
    assert np.abs(ref.observation_sequence(lines, _swap_proprio=True) - obs).max() > 0.1
    # block_report names the block and the index
    bumped = obs.copy()
    bumped[2, 50] += 1.0
    worst, msg = block_report(bumped, obs)
    assert worst == pytest.approx(1.0) and "proprio: max 1 at tick 2 index 50" in msg


def test_missing_lookahead_is_an_error():
    line = _fake_line(0)
    line["reference"]["lookahead"] = line["reference"]["lookahead"][:1]
    with pytest.raises(KeyError, match="dt 0.02"):
        ref.observation_sequence([line])


# ---- end to end against the Rust runtime -----------------------------------------------------


@pytest.fixture(scope="module")
def trace(tmp_path_factory) -> list[dict]:
    require([ONNX, CLIP], "the TWIST2 ONNX or the ../shared clip")
    out = tmp_path_factory.mktemp("twist2_obs") / "trace.jsonl"
    cmd = [str(exbody_bin()), "eval", POLICY, str(CLIP), "--sims", "twin", "--loops", "1",
           "--max-clip-secs", "4", "--trace-obs", str(out), "--trace-ticks", str(TICKS)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert p.returncode == 0, f"{' '.join(cmd)}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    assert out.is_file(), p.stdout[-3000:] + p.stderr[-3000:]
    return [json.loads(l) for l in out.read_text().splitlines() if l.strip()]


@pytest.fixture(scope="module")
def rust_obs(trace) -> np.ndarray:
    assert MIN_LINES <= len(trace) <= TICKS, len(trace)
    assert [l["tick"] for l in trace] == list(range(len(trace))), [l["tick"] for l in trace[:5]]
    for l in trace:
        assert len(l["obs"]) == ref.OBS, (l["tick"], len(l["obs"]))
    return np.array([l["obs"] for l in trace], dtype=float)


def test_trace_has_the_lead_frame(trace):
    for l in trace:
        dts = [f["dt_secs"] for f in l["reference"]["lookahead"]]
        assert any(abs(d - 0.02) < 1e-6 for d in dts), (l["tick"], dts)


def test_rust_observation_matches_numpy(rust_obs, trace):
    mine = ref.observation_sequence(trace)
    assert mine.shape == rust_obs.shape == (len(trace), ref.OBS)
    worst, msg = block_report(rust_obs, mine)
    assert worst < TOL, f"max |rust - numpy| = {worst:.3g} >= {TOL}: {msg}"


def test_history_starts_empty_then_fills(rust_obs):
    h0, h1 = ref.BLOCKS["history"]
    assert np.all(rust_obs[0, h0:h1] == 0.0), np.flatnonzero(rust_obs[0, h0:h1])[:10] + h0
    for t in range(ref.HISTORY + 1, len(rust_obs)):
        frames = rust_obs[t, h0:h1].reshape(ref.HISTORY, ref.FRAME)
        empty = [k for k in range(ref.HISTORY) if not np.any(frames[k])]
        assert not empty, f"tick {t}: history frames {empty} are all zero"


@pytest.mark.parametrize("perturbation", ["reference_at_t", "swap_q_qd"])
def test_the_comparison_can_fail(rust_obs, trace, perturbation):
    kwargs = {"lead": 0.0} if perturbation == "reference_at_t" else {"_swap_proprio": True}
    wrong = ref.observation_sequence(trace, **kwargs)
    worst, msg = block_report(rust_obs, wrong)
    assert worst > 1e-3, f"{perturbation}: a wrong layout still matches (max {worst:.3g}): {msg}"
