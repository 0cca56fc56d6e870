"""The human-relative retargeting measures (tests/bench/retarget_quality.py) can fail.

A synthetic G1 clip and a "human" made from that clip's own MuJoCo forward kinematics: a perfect
retarget, which must score (near) zero. Then the same clip spoiled one way at a time (root travel
scaled, joint angles scaled, arms pressed into the body, feet sunk into the floor, a one-frame
jump, a leg twisted about its hip yaw), each of which must move its measure. No ../shared needed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "bench"))

rq = pytest.importorskip("retarget_quality", reason="tests/bench/retarget_quality.py needs mujoco and holosoma (./dev setup)")

FPS = 50.0
N = 150


@pytest.fixture(scope="module")
def g1():
    return rq.G1()


def walking_clip() -> rq.RobotClip:
    t = np.arange(N) / FPS
    default = rq.default_pose()
    joints = {j: np.full(N, default.get(j, 0.0)) for j in rq.G1_URDF_JOINTS}
    ph = 2 * np.pi * 1.0 * t
    for side, sign in (("left", 1.0), ("right", -1.0)):
        joints[f"{side}_hip_pitch_joint"] = -0.3 + 0.35 * sign * np.sin(ph)
        joints[f"{side}_knee_joint"] = 0.6 + 0.3 * np.maximum(0.0, sign * np.sin(ph + 0.5))
        joints[f"{side}_ankle_pitch_joint"] = -0.3 - 0.1 * sign * np.sin(ph)
        joints[f"{side}_shoulder_pitch_joint"] = 0.2 - 0.3 * sign * np.sin(ph)
    root = np.stack([0.5 * t, 0.02 * np.sin(ph), 0.74 + 0.01 * np.cos(2 * ph)], axis=1)
    yaw = 0.2 * np.sin(0.5 * ph)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    return rq.RobotClip(fps=FPS, root_pos=root, root_quat=quat, joints=joints)


def human_of(g1, clip: rq.RobotClip) -> rq.Human:
    """The clip's own key points as a human (toes 12 cm ahead of the ankles; no spine or head)."""
    pts = np.full((len(clip.root_pos), len(rq.CANON), 3), np.nan)
    for k in range(len(clip.root_pos)):
        g1.set_pose(clip.root_pos[k], clip.root_quat[k], {j: v[k] for j, v in clip.joints.items()})
        p = g1.points()
        for c, v in p.items():
            pts[k, rq.CANON.index(c)] = v
        pts[k, rq.CANON.index("pelvis")] = 0.5 * (p["left_hip"] + p["right_hip"])
        for side in ("left", "right"):
            x = g1.foot_x_axis(side)
            pts[k, rq.CANON.index(f"{side}_foot")] = p[f"{side}_ankle"] + 0.12 * x
    return rq.Human(name="synthetic", fps=clip.fps, label="walk", points=pts)


def spoiled(clip: rq.RobotClip, **changes) -> rq.RobotClip:
    joints = {j: v.copy() for j, v in clip.joints.items()}
    root = clip.root_pos.copy()
    if "travel" in changes:
        root[:, :2] = root[0, :2] + changes["travel"] * (root[:, :2] - root[0, :2])
    if "angles" in changes:
        for j in joints:
            joints[j] = joints[j] * changes["angles"]
    if "sink" in changes:
        root[:, 2] -= changes["sink"]
    if "arms_in" in changes:
        joints["left_shoulder_roll_joint"][:] = -0.6
        joints["right_shoulder_roll_joint"][:] = 0.6
        joints["left_elbow_joint"][:] = 0.0
        joints["right_elbow_joint"][:] = 0.0
    if "jump" in changes:
        joints["left_knee_joint"][N // 2] += 1.0
    if "twist" in changes:
        joints["left_hip_yaw_joint"][:] = changes["twist"]
    if changes.get("straight"):
        joints["left_knee_joint"][:] = 0.0
    return rq.RobotClip(fps=clip.fps, root_pos=root, root_quat=clip.root_quat.copy(), joints=joints)


def on_the_floor(g1, clip: rq.RobotClip) -> rq.RobotClip:
    """Each frame's root raised or lowered so that its lower sole touches z = 0."""
    for k in range(len(clip.root_pos)):
        g1.set_pose(clip.root_pos[k], clip.root_quat[k], {j: v[k] for j, v in clip.joints.items()})
        clip.root_pos[k, 2] -= min(g1.sole_height("left"), g1.sole_height("right"))
    return clip


@pytest.fixture(scope="module")
def base(g1):
    clip = on_the_floor(g1, walking_clip())
    human = human_of(g1, clip)
    excluded = rq.excluded_in_default_pose(g1)
    return clip, human, excluded, rq.measure(g1, human, clip, excluded)


def test_a_perfect_retarget_scores_zero(base):
    _, _, _, m = base
    assert abs(m["scale"] - 1.0) < 0.01
    assert m["keybody_cm"] < 0.5
    assert m["limb_mean_deg"] < 0.5
    assert m["foot_yaw_deg"] < 1.0
    assert m["twisted_share"] == 0.0
    assert m["flipped_leg_share"] == 0.0
    assert abs(m["travel_ratio"] - 1.0) < 0.02
    assert m["root_cm"] < 0.5
    assert abs(m["bounce_ratio"] - 1.0) < 0.05
    assert m["speed_max_ratio"] < 1.0
    assert m["self_share"] == 0.0
    assert m["contact_foot_frames"] > 20


def test_root_travel_scaled_shows_in_travel_and_root_error(g1, base):
    clip, human, excluded, m0 = base
    m = rq.measure(g1, human, spoiled(clip, travel=1.5), excluded)
    assert 1.4 < m["travel_ratio"] < 1.6
    assert m["root_cm"] > 10 * max(m0["root_cm"], 0.1)
    assert m["skate_cmps"] > m0["skate_cmps"] + 5
    # The local key-body error does not see global translation: that is why root rows exist.
    assert m["keybody_cm"] < 0.5


def test_joint_angles_scaled_show_in_keybody_and_limb_errors(g1, base):
    clip, human, excluded, m0 = base
    m = rq.measure(g1, human, spoiled(clip, angles=1.3), excluded)
    assert m["keybody_cm"] > 2.0 > m0["keybody_cm"]
    assert m["limb_mean_deg"] > 3.0


def test_arms_pressed_into_the_body_show_as_self_penetration(g1, base):
    clip, human, excluded, _ = base
    m = rq.measure(g1, human, spoiled(clip, arms_in=True), excluded)
    assert m["self_share"] > 0.9
    assert m["self_max_cm"] > 1.0
    assert "collision" in m["self_worst_pair"]


def test_feet_sunk_show_as_penetration_and_sole_height(g1, base):
    clip, human, excluded, m0 = base
    m = rq.measure(g1, human, spoiled(clip, sink=0.03), excluded)
    assert m["penetration_share"] > 0.3 > m0["penetration_share"]
    assert m["contact_height_mm"] < m0["contact_height_mm"] - 25


def test_a_one_frame_jump_shows_in_joint_speed(g1, base):
    clip, human, excluded, _ = base
    m = rq.measure(g1, human, spoiled(clip, jump=True), excluded)
    assert m["speed_max_ratio"] > 1.5


def test_joint_acceleration_compares_on_a_common_grid(g1, base):
    """The same motion with the same jitter, output at 50 and at 30 Hz: the acceleration at the
    output rate differs with the rate (second differences of noise grow with its square); on
    the common grid it does not. And the grid still sees jitter (a clean motion is lower)."""
    clip, human, excluded, m0 = base
    rng = np.random.default_rng(3)

    def at(fps: float, noise: float) -> rq.RobotClip:
        t_out = np.arange(0.0, (N - 1) / FPS + 1e-9, 1.0 / fps)
        t_in = np.arange(N) / FPS
        joints = {j: np.interp(t_out, t_in, v) + noise * rng.standard_normal(len(t_out)) for j, v in clip.joints.items()}
        root = np.stack([np.interp(t_out, t_in, clip.root_pos[:, i]) for i in range(3)], axis=1)
        quat = np.stack([np.interp(t_out, t_in, clip.root_quat[:, i]) for i in range(4)], axis=1)
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        return rq.RobotClip(fps=fps, root_pos=root, root_quat=quat, joints=joints)

    fast, slow = (rq.measure(g1, human, at(fps, 0.01), excluded) for fps in (50.0, 30.0))
    assert fast["acc_p99"] > 2.0 * slow["acc_p99"], (fast["acc_p99"], slow["acc_p99"])
    assert 0.6 < fast["acc_p99_common"] / slow["acc_p99_common"] < 1.6, (fast["acc_p99_common"], slow["acc_p99_common"])
    clean = rq.measure(g1, human, at(30.0, 0.0), excluded)
    assert clean["acc_p99_common"] < 0.5 * slow["acc_p99_common"]


def test_a_leg_twisted_about_its_hip_yaw_shows_as_twisted_feet(g1, base):
    clip, human, excluded, _ = base
    m = rq.measure(g1, human, spoiled(clip, twist=2.0), excluded)
    assert m["twisted_share"] > 0.5
    assert m["flipped_leg_share"] == 0.0  # the knee still bends like the human's
    m = rq.measure(g1, human, spoiled(clip, twist=2.0, straight=True), excluded)
    assert m["flipped_leg_share"] > 0.3


def test_the_verdict_is_two_sided():
    assert rq.judge(1.0, 2.0, "low") == "first"
    assert rq.judge(2.0, 1.0, "low") == "second"
    assert rq.judge(1.0, 1.05, "low") == "within 10%"
    assert rq.judge(1.1, 1.5, "one") == "first"
    assert rq.judge(0.6, 1.2, "one") == "second"
    assert rq.judge(-3.0, 1.0, "zero") == "second"
    assert rq.judge(4667.0, 1.5, "high") == "first"
    assert rq.judge(0.75, 1.0, "high") == "second"
    assert rq.judge(0.95, 1.0, "high") == "within 10%"


def test_the_report_section_is_replaced_in_place(tmp_path, g1, base):
    clip, human, excluded, m0 = base
    m1 = rq.measure(g1, human, spoiled(clip, angles=1.3), excluded)
    report = {"retargeters": ["a", "b"], "excluded_pairs": [], "model": "test",
              "clips": [{"clip": "synthetic", "label": "walk", "human_secs": 3.0, "by": {"a": m0, "b": m1}}]}
    doc = tmp_path / "R.md"
    doc.write_text("# Title\n\nbefore\n")
    rq.write_section(doc, rq.render(report))
    first = doc.read_text()
    assert "| key-body error vs the scaled human (cm) | 0.0 |" in first
    assert "**a better on" in first
    rq.write_section(doc, rq.render(report))
    assert doc.read_text() == first
    assert first.startswith("# Title\n\nbefore\n")


def test_bad_inputs_are_refused_with_a_message(tmp_path, capsys):
    bad = tmp_path / "h"
    bad.mkdir()
    (bad / "x.human.json").write_text("{not json")
    assert rq.main(["measure", "--human", str(bad), "--robot", f"r={tmp_path}", "--json", str(tmp_path / "o.json")]) == 2
    assert "not a readable human export" in capsys.readouterr().err
    (bad / "x.human.json").write_text(json.dumps({"joints": ["pelvis"], "positions_m": [[[0, 0, 0]]] * 3, "fps": 30}))
    assert rq.main(["measure", "--human", str(bad), "--robot", f"r={tmp_path}", "--json", str(tmp_path / "o.json")]) == 2
    assert "canonical 19" in capsys.readouterr().err
    npz = tmp_path / "x.npz"
    np.savez(npz, joint_pos=np.zeros((5, 28)), root_pos=np.zeros((5, 3)), root_quat=np.ones((5, 4)), fps=30.0)
    with pytest.raises(rq.QualityError, match="shapes"):
        rq.load_robot(npz)
