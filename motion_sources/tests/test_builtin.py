"""The built-in motion program: the documented formula (``builtin_motions.toml``), checked by
hand against its one implementation, the server's, as Python reads it
(``exbody motion builtin`` through :class:`builtin_motion.ProgramStream`)."""

import math
import subprocess
import sys
import tomllib
from types import SimpleNamespace

import pytest

import builtin_motion as B
from exbody_msgs import EXBODY2_JOINTS

J = {name: i for i, name in enumerate(EXBODY2_JOINTS)}
RATE = 100.0  # frames at t = k / 100 s: every time below is on this grid exactly
LABELS = ["idle", "gesture", "dance", "squat", "balance"]
STARTS = [0.0, 4.0, 10.0, 16.0, 24.0]
TOTAL = 30.0


class Program:
    """The program's frames, looked up by time on the grid (``frame_at(t)``)."""

    def __init__(self, seconds: float, **kw) -> None:
        with B.ProgramStream(rate_hz=RATE, frames=int(seconds * RATE) + 1, **kw) as s:
            self.frames = [s.frame(k) for k in range(int(seconds * RATE) + 1)]
        self.default_pose, self.spawn_height_m = B.load_twin_defaults()
        self.total_secs = TOTAL

    def frame_at(self, t: float):
        k = round(t * RATE)
        assert abs(k / RATE - t) < 1e-9, f"{t} is not on the {RATE:g} Hz grid"
        f = self.frames[k]
        assert f.seq == k and f.stamp_secs == k / RATE
        return SimpleNamespace(label=f.label, joint_pos_rad=f.joint_pos_rad, root_z=f.root_pos_m[2],
                               root_x=f.root_pos_m[0], root_vx=f.root_lin_vel_mps[0], lookahead=f.lookahead)


@pytest.fixture(scope="module")
def program():
    return Program(3 * TOTAL)


def test_defaults_come_from_the_twin_config(program):
    with open(B.DEFAULT_TWIN_CONFIG_PATH, "rb") as f:
        cfg = tomllib.load(f)
    assert program.default_pose == [cfg["joints"][j]["default_rad"] for j in EXBODY2_JOINTS]
    assert program.spawn_height_m == cfg["sim"]["spawn_height_m"] == 0.8
    assert len(program.default_pose) == 23
    assert program.frame_at(0.0).joint_pos_rad == program.default_pose


def test_program_layout(program):
    # The label changes exactly at each clip's start, and the program loops at 30 s.
    changes = [(0.0, program.frames[0].label)]
    for k in range(1, len(program.frames)):
        if program.frames[k].label != program.frames[k - 1].label:
            changes.append((k / RATE, program.frames[k].label))
    expected = [(start + loop * TOTAL, label) for loop in range(3) for start, label in zip(STARTS, LABELS)]
    expected.append((3 * TOTAL, "idle"))
    assert changes == expected


def test_every_clip_starts_in_the_default_pose(program):
    for loop in range(3):
        for label, start in zip(LABELS, STARTS):
            f = program.frame_at(start + loop * program.total_secs)
            assert f.label == label
            assert f.joint_pos_rad == program.default_pose
            assert f.root_z == program.spawn_height_m


def test_clips_end_near_the_default_pose(program):
    for label, start, end in zip(LABELS, STARTS, STARTS[1:] + [TOTAL]):
        f = program.frame_at(end - 0.01)
        assert f.label == label
        # smoothstep(0.01) = 3e-4 of the clip's terms is left one frame before the end.
        for q, d in zip(f.joint_pos_rad, program.default_pose):
            assert abs(q - d) < 1e-3


def test_hand_computed_idle(program):
    # idle, t = 1.5 s: env = smoothstep(min(1, 1.5, 2.5)) = 1.
    f = program.frame_at(1.5)
    assert f.label == "idle"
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
    assert f.label == "gesture"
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
    assert f.label == "squat"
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
        assert a.label == b.label
        for x, y in zip(a.joint_pos_rad, b.joint_pos_rad):
            assert abs(x - y) < 1e-9


def test_every_value_is_finite_and_in_range(program):
    for i in range(0, 3000):
        f = program.frame_at(i / RATE)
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
duration_secs = 3.0
terms = [ {{ joint = "{joint}", amp = 0.1, freq_hz = 1.0, phase_rad = 0.0, offset = 0.0 }} ]
root_z = []
"""
    p = tmp_path / "motions.toml"
    p.write_text(text)
    return p


def test_unknown_joint_raises(tmp_path):
    with pytest.raises(B.MotionConfigError, match="left_wrist_roll_joint"):
        B.ProgramStream(motions=_write_motions(tmp_path, "left_wrist_roll_joint"))
    with pytest.raises(B.MotionConfigError, match="unknown joint"):
        B.ProgramStream(motions=_write_motions(tmp_path, "nose_joint"))
    p = Program(4.0, motions=_write_motions(tmp_path, "waist_yaw_joint"))
    assert [f.label for f in p.frames] == ["x"] * 401  # a 3 s program, looped
    # t = 0.25: env = smoothstep(0.25) = 0.15625; the term 0.1 sin(2 pi 0.25) = 0.1.
    waist = J["waist_yaw_joint"]
    assert p.frame_at(0.25).joint_pos_rad[waist] == pytest.approx(p.default_pose[waist] + 0.015625, abs=1e-12)
    assert p.frame_at(3.25).joint_pos_rad[waist] == pytest.approx(p.default_pose[waist] + 0.015625, abs=1e-12)


def test_the_walk_travels_and_knows_its_future():
    walk = Program(2 * TOTAL + 12.0, walk=True)
    xs = [f.root_pos_m[0] for f in walk.frames]
    assert max(xs) > 4.0 and all(b >= a - 1e-12 for a, b in zip(xs, xs[1:])), "the walk goes forward only"
    for k in (0, 1234, 4321):
        f = walk.frames[k]
        assert [a.dt_secs for a in f.lookahead] == [0.02, 0.1]
        # The look-ahead one tick on is the frame two 100 Hz steps later.
        assert f.lookahead[0].joint_pos_rad == pytest.approx(walk.frames[k + 2].joint_pos_rad, abs=1e-12)
        assert f.lookahead[0].root_pos_m == pytest.approx(walk.frames[k + 2].root_pos_m, abs=1e-12)
    still = Program(TOTAL)
    assert all(f.root_pos_m[0] == 0.0 for f in still.frames), "without --walk it stands in place"


def test_a_bad_rate_or_source_is_refused():
    for kw, what in [({"rate_hz": 0.0}, "rate-hz"), ({"source": "a/b"}, "key segment")]:
        with pytest.raises(B.MotionConfigError, match=what):
            B.ProgramStream(**kw)


def test_the_source_says_why_it_cannot_start(tmp_path):
    script = B.REPO_ROOT / "motion_sources" / "builtin_source.py"
    out = subprocess.run([sys.executable, str(script), "--exbody", str(tmp_path / "nowhere")],
                         capture_output=True, text=True, timeout=20)
    assert out.returncode == 2 and "exbody binary" in out.stderr, out.stderr
