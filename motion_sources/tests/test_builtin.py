"""The built-in motion program: the documented formula, checked by hand."""

import json
import math
import subprocess
import sys
import tomllib

import pytest

import builtin_motion as B
from exbody_msgs import EXBODY2_JOINTS

J = {name: i for i, name in enumerate(EXBODY2_JOINTS)}


@pytest.fixture(scope="module")
def program():
    return B.BuiltinProgram()


def test_defaults_come_from_the_twin_config(program):
    with open(B.DEFAULT_TWIN_CONFIG_PATH, "rb") as f:
        cfg = tomllib.load(f)
    assert program.default_pose == [cfg["joints"][j]["default_rad"] for j in EXBODY2_JOINTS]
    assert program.spawn_height_m == cfg["sim"]["spawn_height_m"] == 0.8
    assert len(program.default_pose) == 23


def test_program_layout(program):
    assert [c.name for c in program.clips] == ["idle", "wave", "arms", "squat", "sway"]
    assert [c.label for c in program.clips] == ["idle", "gesture", "dance", "squat", "balance"]
    assert program.starts == [0.0, 4.0, 10.0, 16.0, 24.0]
    assert program.total_secs == 30.0
    assert program.crossfade_secs == 1.0


def test_every_clip_starts_in_the_default_pose(program):
    for loop in range(3):
        for clip, start in zip(program.clips, program.starts):
            f = program.frame_at(start + loop * program.total_secs)
            assert f.clip == clip.name and f.label == clip.label
            assert f.joint_pos_rad == program.default_pose
            assert f.root_z == program.spawn_height_m


def test_clips_end_near_the_default_pose(program):
    for clip, start in zip(program.clips, program.starts):
        f = program.frame_at(start + clip.duration_secs - 1e-6)
        assert f.clip == clip.name
        for q, d in zip(f.joint_pos_rad, program.default_pose):
            assert abs(q - d) < 1e-9


def test_hand_computed_idle(program):
    # idle, t = 1.5 s: env = smoothstep(min(1, 1.5, 2.5)) = 1.
    f = program.frame_at(1.5)
    assert f.clip == "idle"
    # waist_yaw: 0 + 1 * (0 + 0.10 * sin(2 pi 0.25 1.5)) = 0.1 sin(3 pi / 4)
    assert f.joint_pos_rad[J["waist_yaw_joint"]] == pytest.approx(0.07071067811865477, abs=1e-12)
    # left_shoulder_pitch: 0.5 + 0.05 sin(2 pi 0.5 1.5) = 0.5 - 0.05
    assert f.joint_pos_rad[J["left_shoulder_pitch_joint"]] == pytest.approx(0.45, abs=1e-12)
    # A joint with no term keeps its default exactly.
    assert f.joint_pos_rad[J["left_knee_joint"]] == 0.8
    # In the crossfade, t = 0.5: env = smoothstep(0.5) = 0.5.
    f = program.frame_at(0.5)
    assert f.joint_pos_rad[J["waist_yaw_joint"]] == pytest.approx(
        0.5 * 0.10 * math.sin(2 * math.pi * 0.25 * 0.5), abs=1e-15
    )
    assert f.joint_pos_rad[J["waist_yaw_joint"]] == pytest.approx(0.035355339059327376, abs=1e-12)


def test_hand_computed_wave_crossfade(program):
    # wave starts at 4 s; local t = 0.25: env = smoothstep(0.25) = 0.15625.
    f = program.frame_at(4.25)
    assert f.clip == "wave" and f.label == "gesture"
    env = 0.25 * 0.25 * (3 - 2 * 0.25)
    assert env == 0.15625
    # right_shoulder_roll: 0 + env * (-1.3)
    assert f.joint_pos_rad[J["right_shoulder_roll_joint"]] == pytest.approx(-0.203125, abs=1e-12)
    # right_elbow: 0.3 + env * (0.4 + 0.45 sin(2 pi 1.2 0.25))
    expected = 0.3 + env * (0.4 + 0.45 * math.sin(2 * math.pi * 1.2 * 0.25))
    assert f.joint_pos_rad[J["right_elbow_joint"]] == pytest.approx(expected, abs=1e-12)
    # near the end: local t = 5.5 -> env = smoothstep(0.5) = 0.5
    f = program.frame_at(9.5)
    assert f.joint_pos_rad[J["waist_yaw_joint"]] == pytest.approx(0.5 * 0.15, abs=1e-12)


def test_hand_computed_squat_root(program):
    # squat starts at 16 s; local t = 4: env = 1, the deepest point of the second squat:
    # root_z = 0.8 + (-0.042 + 0.042 sin(2 pi 0.25 4 - 1.5708)) = 0.8 - 0.084 (to ~1e-10),
    # knee = 0.8 + 0.35 + 0.35 sin(2 pi + 1.5708) = 0.8 + 0.7
    f = program.frame_at(20.0)
    assert f.clip == "squat"
    assert f.root_z == pytest.approx(0.716, abs=1e-9)
    assert f.joint_pos_rad[J["left_knee_joint"]] == pytest.approx(0.8 + 0.35 + 0.35 * math.sin(2 * math.pi + 1.5708), abs=1e-12)
    assert f.joint_pos_rad[J["left_knee_joint"]] == pytest.approx(1.5, abs=1e-6)
    # Between the two dips (local t = 2): joints at the default pose, root at the spawn height.
    g = program.frame_at(18.0)
    assert g.root_z == pytest.approx(0.8, abs=1e-9)
    assert g.joint_pos_rad[J["left_knee_joint"]] == pytest.approx(0.8, abs=1e-6)


def test_program_loops(program):
    for t in [0.37, 5.11, 12.9, 20.02, 29.99]:
        a = program.frame_at(t)
        b = program.frame_at(t + 2 * program.total_secs)
        assert a.clip == b.clip
        for x, y in zip(a.joint_pos_rad, b.joint_pos_rad):
            assert abs(x - y) < 1e-9


def test_every_value_is_finite_and_in_range(program):
    for i in range(0, 3000):
        f = program.frame_at(i * 0.01)
        assert len(f.joint_pos_rad) == 23
        assert all(math.isfinite(q) and abs(q) < 3.2 for q in f.joint_pos_rad)
        assert 0.6 < f.root_z <= 0.8 + 1e-12


def _write_motions(tmp_path, joint):
    text = f"""
version = 1
crossfade_secs = 1.0
[[clip]]
name = "x"
label = "x"
duration_secs = 2.0
terms = [ {{ joint = "{joint}", amp = 0.1, freq_hz = 1.0, phase_rad = 0.0, offset = 0.0 }} ]
root_z = []
"""
    p = tmp_path / "motions.toml"
    p.write_text(text)
    return p


def test_unknown_joint_raises(tmp_path):
    with pytest.raises(B.MotionConfigError, match="left_wrist_roll_joint"):
        B.BuiltinProgram(motions_path=_write_motions(tmp_path, "left_wrist_roll_joint"))
    with pytest.raises(B.MotionConfigError, match="unknown joint"):
        B.BuiltinProgram(motions_path=_write_motions(tmp_path, "nose_joint"))
    p = B.BuiltinProgram(motions_path=_write_motions(tmp_path, "waist_yaw_joint"))
    assert p.total_secs == 2.0


def test_unknown_joint_in_twin_config_raises(tmp_path):
    text = B.DEFAULT_TWIN_CONFIG_PATH.read_text() + "\n[joints.tail_joint]\ndefault_rad = 0.0\n"
    p = tmp_path / "twin.toml"
    p.write_text(text)
    with pytest.raises(B.MotionConfigError, match="tail_joint"):
        B.BuiltinProgram(twin_config_path=p)


def test_dump_cli_matches_the_program(program):
    script = B.REPO_ROOT / "motion_sources" / "builtin_source.py"
    out = subprocess.run(
        [sys.executable, str(script), "--dump", "40", "--dt", "0.1"],
        capture_output=True, text=True, timeout=20, check=True,
    ).stdout
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 40
    for i, row in enumerate(lines):
        assert row["t"] == i * 0.1
        f = program.frame_at(row["t"])
        assert row["clip"] == f.clip and row["label"] == f.label
        assert row["joints"] == f.joint_pos_rad  # JSON floats round-trip exactly
        assert row["root_z"] == f.root_z
