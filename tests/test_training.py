"""The training stack (`policies/training/`) against the server it trains for.

- clips: a synthetic `.exmotion` (written here from the format in `server/motion/src/library.rs`)
  reads back value for value, and the server's own decoder accepts it; truncated frame bytes,
  a wrong magic, a missing key, a wrong version and non-finite values are each refused with a
  `ClipError` naming the fault. `tabulate` of a 25 fps clip (root at 1 m/s along x, yaw 90°)
  interpolates joints and key bodies linearly at 50 Hz, gives the heading-frame velocity
  (0, -1, 0) (world (1, 0, 0) rotated by Rz(-90°)), ticks = floor(duration * 50), ticks + 2 rows,
  the final frame held at the end (also at 30 fps, where floor matters).
- sampler vs the server's player: CMU 02_01 retargeted by `exbody motion retarget`, played by
  `exbody eval --trace-obs` (TWIST2, which tracks the whole clip, so every tick is traced; and the
  same clip re-timed to 30 fps, so the interpolation and the slerp are exercised): row t of
  `clips.tabulate` equals the trace's reference at tick t (root position, quaternion up to sign,
  joints, key bodies, heading-frame velocities) within 1e-5, the trace has `ticks` lines, and
  the lookahead 0.02 s frame's pose is row t + 1; a table one row off is caught.
- student observation vs the server's observation engine: the trace of
  `policies/exbody2_student.toml` (random-weight fixture) on the same clip; every tick's 819
  values rebuilt by `observations.StudentObs` from the trace's sensors, last action and the
  table row equal the network's input within 1e-4 (worst tick / index / term reported); the
  history newest-first, qd unscaled, the wrong default pose or the reference one tick late are
  each caught.
- `Twist2Obs` vs the independent `tests/twist2_obs_reference.py` on synthetic trace lines
  (random sensors, wrists null, the lead frame = the table's next row): all 1432 values per
  tick, the float64 frame within 1e-9 and the float32 output within one float32 rounding; the
  reference at t instead of t + 1, or the last action in the ExBody2 order, are caught.
- DAgger smoke (the CI smoke; the training venv of `setup_venv.sh`, the TWIST2 ONNX, two
  retargeted CMU clips): 4 iterations write log.jsonl (finite losses after warm-up),
  checkpoint.pt, curves.png, the ONNX and manifest; `--resume` to 6 continues at iteration 4;
  the exported manifest loads in `exbody eval`, its trace's observation equals the Python
  rebuild, and the exported ONNX on the trace's observation gives the trace's next last action
  (clipped to ±10) within 1e-4: the server ran the trained network on the trained layout.
- curate.py on a hand-made report: e(s) = 0.1 MPKPE_lower + 0.9 MPJPE_lower by hand, the clip
  that fell in most loops has e = None and is in every exclude file, the D_tau counts, the PNG.
- G1Batch (MuJoCo): standing at the default pose with TWIST2's gains for 1 s keeps two
  identical envs upright and identical; a push changes the pushed env only; a delay of one
  policy step (10 substeps) lags env 0 by exactly one step's targets while env 1 (no delay)
  matches an undelayed batch; a base tilted 1.2 rad is fallen.

Tests needing ../shared, the TWIST2 ONNX or the training venv are skipped without them (failed
instead with EXBODY_REQUIRE_SHARED=1).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cbor2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TRAINING = REPO / "policies" / "training"
sys.path.insert(0, str(TRAINING))
sys.path.insert(0, str(REPO / "tests"))

import clips  # noqa: E402
import observations as obsmod  # noqa: E402
import rotations as rot  # noqa: E402
import twist2_obs_reference as ref  # noqa: E402
from exbody_msgs import EXBODY2_JOINTS  # noqa: E402
from training_support import run_bin, train_env, training_python  # noqa: E402
from test_e2e_serve import exbody_bin, free_port, require  # noqa: E402
from test_twist2_obs import block_report  # noqa: E402

SHARED = REPO.parent / "shared"
CMU = SHARED / "data" / "mocap" / "cmu" / "amc"
AMC_02_01 = CMU / "02" / "02_01.amc"
AMC_16_24 = CMU / "16" / "16_24.amc"
TWIST2_ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"
TWIST2_MANIFEST = REPO / "policies" / "twist2_g1_29dof_tracker.toml"
STUDENT_MANIFEST = REPO / "policies" / "exbody2_student.toml"
OBS_TOL = 1e-4
REF_TOL = 1e-5






def trace_eval(manifest: Path, clip: Path, out: Path, ticks: int, cache: Path | None = None) -> list[dict]:
    """`exbody eval --trace-obs` on one clip in the twin, one loop; the trace's lines."""
    args = ["eval", str(manifest), str(clip), "--sims", "twin", "--loops", "1", "--jobs", "1",
            "--trace-obs", str(out), "--trace-ticks", str(ticks), "--listen", f"tcp/127.0.0.1:{free_port()}"]
    if cache is not None:
        args += ["--cache-dir", str(cache)]
    run_bin(*args)
    assert out.is_file(), f"no trace written at {out}"
    lines = [json.loads(l) for l in out.read_text().splitlines() if l.strip()]
    assert lines and [l["tick"] for l in lines] == list(range(len(lines))), [l["tick"] for l in lines[:5]]
    return lines


# ---- synthetic .exmotion files -----------------------------------------------------------------


def clip_map(fps: float, root_pos, root_quat, joints, keypoints, name: str = "synthetic") -> dict:
    """The CBOR map of a clip, per the table at the top of server/motion/src/library.rs."""
    n = len(joints)
    floats = np.concatenate([root_pos, root_quat, joints, keypoints, np.zeros((n, 6))], axis=1)
    assert floats.shape == (n, clips.FRAME_FLOATS)
    rec = np.zeros((n, clips.FRAME_BYTES), dtype=np.uint8)
    rec[:, :-1] = floats.astype("<f4").view(np.uint8).reshape(n, -1)
    rec[:, -1] = 3  # both feet in contact
    return {
        "magic": "exbody-motion-clip", "format": 1, "name": name, "label": "walk",
        "source_file": "synthetic.amc", "source_fps": float(fps), "fps": float(fps), "retarget_version": 4,
        "num_frames": n,
        "frame_layout": "f32le root_pos_m[3] root_quat_wxyz[4] joint_pos_rad[23] keypoints_local_m[12][3] "
                        "root_lin_vel_local_mps[3] root_ang_vel_local_radps[3]; u8 contact(1=left,2=right)",
        "frames": rec.tobytes(),
    }


def quat_rpy(roll, pitch, yaw) -> np.ndarray:
    """wxyz of Rz(yaw) Ry(pitch) Rx(roll), by hand."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def walking_clip(fps: float, frames: int, seed: int = 0) -> dict:
    """Root at 1 m/s along world x, constant yaw 90°, random joints and key bodies."""
    rng = np.random.default_rng(seed)
    k = np.arange(frames)
    root_pos = np.stack([k / fps, np.full(frames, 0.3), np.full(frames, 0.75)], 1)
    root_quat = np.tile(quat_rpy(0.0, 0.0, math.pi / 2), (frames, 1))
    joints = rng.uniform(-1, 1, size=(frames, 23))
    keypoints = rng.uniform(-0.5, 0.5, size=(frames, 36))
    return clip_map(fps, root_pos, root_quat, joints, keypoints)


def frames_of(d: dict) -> np.ndarray:
    n = d["num_frames"]
    rec = np.frombuffer(d["frames"], dtype=np.uint8).reshape(n, clips.FRAME_BYTES)
    return rec[:, :-1].copy().view("<f4").astype(np.float64)


def test_clip_round_trip_and_strict_refusal(tmp_path):
    d = walking_clip(25.0, 11)
    x = frames_of(d)
    good = tmp_path / "good.exmotion"
    good.write_bytes(cbor2.dumps(d))
    c = clips.read_exmotion(good)
    assert (c.name, c.label, c.fps, c.path) == ("synthetic", "walk", 25.0, good)
    np.testing.assert_array_equal(c.root_pos, x[:, 0:3])
    np.testing.assert_allclose(c.root_quat, x[:, 3:7], atol=1e-7)  # re-normalised
    np.testing.assert_array_equal(c.joints, x[:, 7:30])
    np.testing.assert_array_equal(c.keypoints, x[:, 30:66])
    # the values really are the ones written (f32 of them), not e.g. a shifted slice
    np.testing.assert_allclose(c.joints, frames_of(d)[:, 7:30])
    assert np.abs(c.joints[:, 0] - x[:, 8]).max() > 0.1

    def bad(name: str, mutate) -> Path:
        e = dict(d)
        mutate(e)
        p = tmp_path / f"{name}.exmotion"
        p.write_bytes(cbor2.dumps(e))
        return p

    nan = x.copy()
    nan[4, 12] = np.nan
    cases = {
        "truncated": (lambda e: e.update(frames=e["frames"][:-1]), r"frame bytes for 11 frames"),
        "frame_count": (lambda e: e.update(num_frames=12), r"frame bytes for 12 frames"),
        "magic": (lambda e: e.update(magic="exbody-motion"), r"magic"),
        "missing_key": (lambda e: e.pop("source_fps"), r"keys differ.*source_fps"),
        "extra_key": (lambda e: e.update(extra=1), r"keys differ.*extra"),
        "version": (lambda e: e.update(format=2), r"format 2"),
        "fps": (lambda e: e.update(fps=0.0), r"frame rate"),
        "nan": (lambda e: e.update(frames=clip_map(25.0, nan[:, 0:3], nan[:, 3:7], nan[:, 7:30], nan[:, 30:66])["frames"]),
                r"non-finite"),
    }
    for name, (mutate, msg) in cases.items():
        p = bad(name, mutate)
        with pytest.raises(clips.ClipError, match=msg) as err:
            clips.read_exmotion(p)
        assert str(p) in str(err.value), (name, err.value)
    garbage = tmp_path / "garbage.exmotion"
    garbage.write_bytes(cbor2.dumps(d)[:200])
    with pytest.raises(clips.ClipError, match="not a readable CBOR clip"):
        clips.read_exmotion(garbage)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(clips.ClipError, match="no .exmotion clips"):
        clips.find_clips([empty])


def test_synthetic_clip_is_a_clip_the_server_reads(tmp_path):
    """The writer above is the real format: the server's strict decoder takes it (and, for the
    negative, refuses the truncated one too)."""
    require([], "")
    good = tmp_path / "good.exmotion"
    good.write_bytes(cbor2.dumps(walking_clip(25.0, 11)))
    out = run_bin("motion", "import", str(good)).stdout
    assert "format exmotion, 11 frames, 25.00 fps" in out, out
    d = walking_clip(25.0, 11)
    d["frames"] = d["frames"][:-1]
    bad = tmp_path / "bad.exmotion"
    bad.write_bytes(cbor2.dumps(d))
    p = subprocess.run([str(exbody_bin()), "motion", "import", str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0, p.stdout


def test_tabulate_interpolates_and_uses_the_heading_frame(tmp_path):
    d = walking_clip(25.0, 11)
    x = frames_of(d)
    p = tmp_path / "walk.exmotion"
    p.write_bytes(cbor2.dumps(d))
    t = clips.tabulate(clips.read_exmotion(p))
    duration = 10 / 25.0
    assert t.ticks == math.floor(duration * 50) == 20
    assert len(t.joints) == len(t.root_pos) == len(t.lin_vel_h) == t.ticks + 2
    for k in range(t.ticks + 2):
        # tick k is at clip frame k / 2: a frame, or the middle of two (past the end: the last)
        lo, hi = min(k // 2, 10), min((k + 1) // 2, 10)
        np.testing.assert_allclose(t.joints[k], 0.5 * (x[lo, 7:30] + x[hi, 7:30]), atol=1e-12, err_msg=f"tick {k}")
        np.testing.assert_allclose(t.keypoints[k], 0.5 * (x[lo, 30:66] + x[hi, 30:66]), atol=1e-12)
        np.testing.assert_allclose(t.root_pos[k], [min(k, 20) / 50.0, 0.3, 0.75], atol=1e-6)
    # the odd ticks really are between frames (the check above is not just frame lookups)
    assert np.abs(t.joints[1] - x[0, 7:30]).max() > 0.05 and np.abs(t.joints[1] - x[1, 7:30]).max() > 0.05
    np.testing.assert_allclose(t.lin_vel_h, np.tile([0.0, -1.0, 0.0], (22, 1)), atol=1e-5)
    np.testing.assert_allclose(t.ang_vel_h, 0.0, atol=1e-6)
    np.testing.assert_allclose(t.rpy[:, 2], math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(np.abs(t.root_quat @ quat_rpy(0, 0, math.pi / 2)), 1.0, atol=1e-7)
    for k in (t.ticks, t.ticks + 1):  # 20 * 0.02 = the duration exactly, then clamped
        np.testing.assert_array_equal(t.joints[k], x[10, 7:30])
    # 30 fps, 11 frames: duration 1/3 s, 16.67 ticks -> 16; only the extra row is past the end
    d30 = walking_clip(30.0, 11, seed=1)
    p30 = tmp_path / "walk30.exmotion"
    p30.write_bytes(cbor2.dumps(d30))
    t30 = clips.tabulate(clips.read_exmotion(p30))
    x30 = frames_of(d30)
    assert t30.ticks == 16 and len(t30.joints) == 18
    np.testing.assert_array_equal(t30.joints[17], x30[10, 7:30])
    a = 16 * 30 / 50 - 9  # tick 16 is 0.6 of the way from frame 9 to 10
    np.testing.assert_allclose(t30.joints[16], x30[9, 7:30] + a * (x30[10, 7:30] - x30[9, 7:30]), atol=1e-12)
    assert np.abs(t30.joints[16] - x30[10, 7:30]).max() > 0.01
    np.testing.assert_allclose(t30.lin_vel_h, np.tile([0.0, -1.0, 0.0], (18, 1)), atol=1e-5)
    # MotionSet: rows of both, ticks clamped per clip
    ms = clips.MotionSet([t, t30])
    assert list(ms.row(np.array([0, 1, 1, 0]), np.array([0, 0, 99, -3]))) == [0, 22, 22 + 17, 0]


# ---- the sampler and the student observation against the server -------------------------------


@pytest.fixture(scope="module")
def retargeted(tmp_path_factory) -> dict:
    require([AMC_02_01, AMC_16_24, AMC_02_01.with_name("02.asf"), AMC_16_24.with_name("16.asf")],
            "the ../shared CMU clips 02_01 and 16_24")
    tmp = tmp_path_factory.mktemp("clips")
    cache = tmp / "cache"
    run_bin("motion", "retarget", str(AMC_02_01), str(AMC_16_24), "--out", str(tmp / "lib"), "--cache-dir", str(cache),
            "--listen", f"tcp/127.0.0.1:{free_port()}")
    paths = {p.stem: p for p in (tmp / "lib").glob("*.exmotion")}
    assert set(paths) == {"02_01", "16_24"}, paths
    # the same clip re-timed to 30 fps (a valid clip: same frames, slower), so that ticks fall
    # between frames and the interpolation of the player is what is compared
    d = cbor2.loads(paths["02_01"].read_bytes())
    assert d["fps"] == 50.0, d["fps"]
    d.update(fps=30.0, name="02_01_30fps")
    paths["02_01_30fps"] = tmp / "02_01_30fps.exmotion"
    paths["02_01_30fps"].write_bytes(cbor2.dumps(d))
    return {"dir": tmp, "cache": cache, "clips": paths}


@pytest.fixture(scope="module")
def twist2_traces(retargeted) -> dict:
    """TWIST2 tracks 02_01 to the end, so its traces cover every tick of the clip."""
    require([TWIST2_ONNX], "the TWIST2 ONNX")
    tmp = retargeted["dir"]
    return {name: trace_eval(TWIST2_MANIFEST, retargeted["clips"][name], tmp / f"trace_twist2_{name}.jsonl", 300)
            for name in ("02_01", "02_01_30fps")}


@pytest.fixture(scope="module")
def student_trace(retargeted) -> list[dict]:
    """The random-weight student fixture on the .amc (through the retargeting cache made above);
    it falls after some 0.8 s, where the trace ends."""
    tmp = retargeted["dir"]
    return trace_eval(STUDENT_MANIFEST, AMC_02_01, tmp / "trace_student.jsonl", 100, cache=retargeted["cache"])


def reference_diffs(lines: list[dict], table: clips.ClipTable, shift: int = 0) -> dict[str, tuple[float, int]]:
    """Per MotionFrame field: the largest |trace - table row t + shift| and its tick."""
    fields = {"root_pos_m": table.root_pos, "joint_pos_rad": table.joints, "keypoints_m": table.keypoints,
              "root_lin_vel_mps": table.lin_vel_h, "root_ang_vel_radps": table.ang_vel_h}
    out: dict[str, tuple[float, int]] = {}

    def note(k, d, t):
        if d > out.get(k, (-1.0, 0))[0]:
            out[k] = (float(d), t)

    for t, l in enumerate(lines):
        r = l["reference"]
        row = t + shift
        for k, v in fields.items():
            note(k, np.abs(np.asarray(r[k], dtype=float) - v[row]).max(), t)
        q = np.asarray(r["root_quat_wxyz"], dtype=float)
        note("root_quat_wxyz", min(np.abs(q - table.root_quat[row]).max(), np.abs(q + table.root_quat[row]).max()), t)
        # the lead frame (0.02 s ahead, TWIST2's mimic) is the next row, velocities included
        lead = [f for f in r["lookahead"] if abs(f["dt_secs"] - 0.02) < 1e-9]
        assert len(lead) == 1, r["lookahead"]
        note("lead joint_pos_rad", np.abs(np.asarray(lead[0]["joint_pos_rad"]) - table.joints[row + 1]).max(), t)
        note("lead root_pos_m", np.abs(np.asarray(lead[0]["root_pos_m"]) - table.root_pos[row + 1]).max(), t)
        note("lead root_lin_vel_mps", np.abs(np.asarray(lead[0]["root_lin_vel_mps"]) - table.lin_vel_h[row + 1]).max(), t)
        note("lead root_ang_vel_radps", np.abs(np.asarray(lead[0]["root_ang_vel_radps"]) - table.ang_vel_h[row + 1]).max(), t)
    return out


@pytest.mark.parametrize("name", ["02_01", "02_01_30fps"])
def test_sampler_matches_the_player(retargeted, twist2_traces, name):
    """Row t of the table is the server's reference at tick t, and its 0.02 s lead frame row t + 1.

    Both the player and the table snap a frame position within 1e-9 of a frame onto it: the lead
    time `t * dt + 0.02` is not exact in binary ((6 * 0.02 + 0.02) * 50 = 6.999...), and before
    the snap the server's lead velocity at such ticks was the previous frame's (0.15 m/s off).
    """
    lines = twist2_traces[name]
    table = clips.tabulate(clips.read_exmotion(retargeted["clips"][name]))
    assert len(lines) == table.ticks, f"{len(lines)} traced ticks, the table has {table.ticks} (a fall?)"
    diffs = reference_diffs(lines, table)
    report = ", ".join(f"{k} {d:.2g} (tick {t})" for k, (d, t) in diffs.items())
    print(f"[sampler {name}] {len(lines)} ticks: {report}")
    assert max(d for d, _ in diffs.values()) < REF_TOL, report
    # the same comparison one row off fails (on poses and on velocities)
    off = reference_diffs(lines[:-1], table, shift=1)
    assert off["joint_pos_rad"][0] > 1e-3 and off["root_pos_m"][0] > 1e-3 and off["root_lin_vel_mps"][0] > 1e-3, off


def test_student_trace_reference_is_the_table(retargeted, student_trace):
    """Through the retargeting cache (the .amc, not the library file) the reference is the same."""
    table = clips.tabulate(clips.read_exmotion(retargeted["clips"]["02_01"]))
    assert len(student_trace) >= 2 * obsmod.StudentObs.HISTORY, len(student_trace)
    diffs = reference_diffs(student_trace, table)
    assert max(d for d, _ in diffs.values()) < REF_TOL, diffs


STUDENT_TERMS = [("joint_pos_rel", 23), ("joint_vel", 23), ("last_action", 23), ("base_ang_vel", 3), ("roll_pitch_yaw", 3)]
TARGET_TERMS = [("ref_joint_pos", 23), ("ref_keypoints_local", 36), ("ref_root_lin_vel", 3), ("ref_root_ang_vel", 3),
                ("ref_roll_pitch_yaw", 3), ("ref_height", 1)]


def student_term(index: int) -> str:
    P, H = obsmod.StudentObs.PROPRIO, obsmod.StudentObs.HISTORY
    if index < P * H:
        step, i = divmod(index, P)
        for name, n in STUDENT_TERMS:
            if i < n:
                return f"{name}[{i}] of history step {step}"
            i -= n
    i = index - P * H
    for name, n in TARGET_TERMS:
        if i < n:
            return f"{name}[{i}]"
        i -= n
    raise IndexError(index)


def rebuild_student_obs(lines: list[dict], manifest: obsmod.Manifest, motion: clips.MotionSet, *,
                        qd_scale: float = 1.0, newest_first: bool = False, row_shift: int = 0) -> np.ndarray:
    """[T, 819] from the trace's sensors and last actions and the table (clip 0). The keyword
    arguments are wrong variants, for the self-checks only."""
    so = obsmod.StudentObs(1, manifest)
    rows = []
    for l in lines:
        s = l["sensors"]
        st = obsmod.RobotState(base_quat=np.array([s["base_quat_wxyz"]], dtype=float),
                               ang_vel_body=np.array([s["base_ang_vel_radps"]], dtype=float),
                               q=np.array([s["joint_pos_rad"]], dtype=float),
                               qd=np.array([s["joint_vel_radps"]], dtype=float) * qd_scale)
        so.last_action = np.array([l["last_action"]], dtype=float)
        rows.append(so.build(st, motion, motion.row(np.array([0]), np.array([l["tick"] + row_shift])))[0])
    out = np.array(rows, dtype=float)
    if newest_first:
        P, H = obsmod.StudentObs.PROPRIO, obsmod.StudentObs.HISTORY
        out[:, :P * H] = out[:, :P * H].reshape(-1, H, P)[:, ::-1].reshape(-1, P * H)
    return out


def obs_report(rust: np.ndarray, mine: np.ndarray) -> tuple[float, str]:
    d = np.abs(rust - mine)
    t, i = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(d[t, i]), (f"max {d[t, i]:.3g} at tick {t} index {i} = {student_term(int(i))} "
                            f"(rust {rust[t, i]:.6g}, python {mine[t, i]:.6g})")


def check_student_obs_against_trace(lines: list[dict], manifest_path: Path, clip: Path, label: str) -> float:
    """The Python rebuild equals the trace's obs; each wrong variant does not. Returns the worst."""
    m = obsmod.Manifest.load(manifest_path)
    obsmod.check_student_layout(m)
    motion = clips.MotionSet([clips.tabulate(clips.read_exmotion(clip))])
    rust = np.array([l["obs"] for l in lines], dtype=float)
    assert rust.shape == (len(lines), obsmod.StudentObs.SIZE), rust.shape
    # the trace's last_action is what the obs holds (newest history step)
    P, H = obsmod.StudentObs.PROPRIO, obsmod.StudentObs.HISTORY
    np.testing.assert_allclose(rust[:, P * (H - 1) + 46:P * (H - 1) + 69], [l["last_action"] for l in lines], atol=1e-6)
    worst, msg = obs_report(rust, rebuild_student_obs(lines, m, motion))
    print(f"[student obs {label}] {len(lines)} ticks, rust vs python: {msg}")
    assert worst < OBS_TOL, f"{label}: {msg}"
    wrong_default = obsmod.Manifest(**{**m.__dict__, "default": m.default + 0.1})
    variants = {
        "history newest first": rebuild_student_obs(lines, m, motion, newest_first=True),
        "qd unscaled": rebuild_student_obs(lines, m, motion, qd_scale=20.0),
        "default pose off by 0.1": rebuild_student_obs(lines, wrong_default, motion),
        "reference one tick late": rebuild_student_obs(lines, m, motion, row_shift=-1),
    }
    for name, wrong in variants.items():
        w, wmsg = obs_report(rust, wrong)
        assert w > 10 * OBS_TOL, f"{label}: the wrong variant '{name}' still matches ({wmsg})"
    return worst


def test_student_obs_matches_the_server(retargeted, student_trace):
    check_student_obs_against_trace(student_trace, STUDENT_MANIFEST, retargeted["clips"]["02_01"], "fixture")


# ---- Twist2Obs against the independent reference ------------------------------------------------


def test_twist2_obs_matches_the_reference_implementation(tmp_path):
    rng = np.random.default_rng(7)
    frames = 40
    k = np.arange(frames)
    # a turning, swaying root: the heading -> root rotation of the velocities matters
    roll, pitch, yaw = 0.15 * np.sin(k / 5), 0.2 * np.cos(k / 7), 0.8 + 0.09 * k
    root_pos = np.stack([0.02 * k, 0.01 * k ** 1.5 / 10, 0.75 + 0.03 * np.sin(k / 3)], 1)
    d = clip_map(30.0, root_pos, quat_rpy(roll, pitch, yaw), rng.uniform(-1, 1, (frames, 23)),
                 rng.uniform(-0.5, 0.5, (frames, 36)))
    p = tmp_path / "sway.exmotion"
    p.write_bytes(cbor2.dumps(d))
    table = clips.tabulate(clips.read_exmotion(p))
    motion = clips.MotionSet([table])
    assert np.abs(table.lin_vel_h).max() > 0.3 and np.abs(table.ang_vel_h).max() > 0.3
    assert np.abs(table.rpy[:, :2]).max() > 0.1

    ticks = 14
    lines = []
    for t in range(ticks):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        r = t + 1
        lead = {"dt_secs": 0.02, "root_pos_m": table.root_pos[r].tolist(), "root_quat_wxyz": table.root_quat[r].tolist(),
                "joint_pos_rad": table.joints[r].tolist(), "wrist_pos_rad": None,
                "root_lin_vel_mps": table.lin_vel_h[r].tolist(), "root_ang_vel_radps": table.ang_vel_h[r].tolist()}
        decoy = dict(lead, dt_secs=0.1, joint_pos_rad=[9.0] * 23, root_pos_m=[0.0, 0.0, 9.0])
        lines.append({
            "tick": t,
            "sensors": {"base_quat_wxyz": quat.tolist(), "base_ang_vel_radps": rng.normal(0, 1, 3).tolist(),
                        "roll_pitch_yaw_rad": ref.matrix_to_rpy(ref.quat_to_matrix(quat)).tolist(),
                        "joint_pos_rad": rng.uniform(-1, 1, 23).tolist(), "joint_vel_radps": rng.normal(0, 3, 23).tolist(),
                        "wrist_pos_rad": None, "wrist_vel_radps": None},
            "reference": {"root_pos_m": table.root_pos[t].tolist(), "root_quat_wxyz": table.root_quat[t].tolist(),
                          "joint_pos_rad": table.joints[t].tolist(), "wrist_pos_rad": None,
                          "root_lin_vel_mps": table.lin_vel_h[t].tolist(), "root_ang_vel_radps": table.ang_vel_h[t].tolist(),
                          "lookahead": [decoy, lead]},
            "last_action": rng.uniform(-2, 2, 29).tolist(),
        })
    want = ref.observation_sequence(lines)
    assert want.shape == (ticks, 1432)

    m = obsmod.Manifest.load(TWIST2_MANIFEST)

    def build(shift: int = 1, last_action_order=None) -> tuple[np.ndarray, np.ndarray]:
        tobs = obsmod.Twist2Obs(1, m)
        outs, frames64 = [], []
        for l in lines:
            s = l["sensors"]
            st = obsmod.RobotState(base_quat=np.array([s["base_quat_wxyz"]]), ang_vel_body=np.array([s["base_ang_vel_radps"]]),
                                   q=np.array([s["joint_pos_rad"]]), qd=np.array([s["joint_vel_radps"]]))
            la = np.array([l["last_action"]])
            tobs.last_action = la if last_action_order is None else la[:, last_action_order]
            outs.append(tobs.build(st, motion, motion.row(np.array([0]), np.array([l["tick"] + shift])))[0])
            frames64.append(tobs.hist[0, -1].copy())  # this tick's frame, float64
        return np.array(outs, dtype=float), np.array(frames64)

    got, frames64 = build()
    d64 = np.abs(frames64 - want[:, :ref.FRAME])
    t, i = np.unravel_index(int(np.argmax(d64)), d64.shape)
    print(f"[twist2 obs] frame float64: max {d64[t, i]:.3g} at tick {t} index {i}; "
          f"float32 output: max {np.abs(got - want).max():.3g}")
    assert d64.max() < 1e-9, f"frame: max {d64[t, i]:.3g} at tick {t} index {i}"
    # the output is float32: within one float32 rounding of the float64 reference, everywhere
    np.testing.assert_allclose(got, want.astype(np.float32), rtol=1.2e-7, atol=1e-9)
    worst, msg = block_report(got, want)
    assert worst < 1e-6, msg
    # the comparison can fail
    late, _ = build(shift=0)
    assert block_report(late, want)[0] > 1e-3, "the reference at t still matches"
    exbody_order = np.array([ref.TWIST2_JOINTS.index(n) for n in EXBODY2_JOINTS] + list(range(6)))
    swapped, _ = build(last_action_order=exbody_order)
    assert block_report(swapped, want)[0] > 1e-3, "the last action in another order still matches"


# ---- DAgger end to end -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def train_python() -> Path:
    return training_python()




@pytest.fixture(scope="module")
def dagger_run(retargeted, train_python) -> dict:
    require([TWIST2_ONNX], "the TWIST2 ONNX")
    out = retargeted["dir"] / "run"
    base = [str(train_python), str(TRAINING / "dagger.py"), "--clips", str(retargeted["clips"]["02_01"]),
            str(retargeted["clips"]["16_24"]), "--holdout-every", "0", "--envs", "8", "--steps", "10", "--updates", "3",
            "--warmup-iters", "1", "--ckpt-every", "2", "--threads", "1", "--batch", "256", "--hidden", "64,64",
            "--out", str(out)]
    runs = {}
    for name, extra in (("first", ["--iters", "4"]), ("resumed", ["--iters", "6", "--resume"])):
        p = subprocess.run(base + extra, capture_output=True, text=True, timeout=300, cwd=REPO, env=train_env())
        assert p.returncode == 0, f"{name}: {' '.join(base + extra)}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        runs[name] = {"stdout": p.stdout, "log": [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]}
    return {"out": out, "runs": runs}


def test_dagger_smoke_writes_its_outputs_and_resumes(dagger_run):
    out, runs = dagger_run["out"], dagger_run["runs"]
    first = runs["first"]["log"]
    assert [r["iter"] for r in first] == [1, 2, 3, 4], first
    assert first[0]["loss"] is None, "the warm-up iteration collects only"
    for r in first[1:]:
        assert r["loss"] is not None and math.isfinite(r["loss"]) and r["loss"] > 0, r
    assert [r["steps"] for r in first] == [80, 160, 240, 320]
    for f in ("checkpoint.pt", "curves.png", "exbody2_generalist.onnx", "exbody2_generalist.toml", "config.json", "clips.txt"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "02_01" in (out / "clips.txt").read_text() and "held\t" not in (out / "clips.txt").read_text()
    resumed = runs["resumed"]
    assert "resumed from" in resumed["stdout"] and "at iteration 4" in resumed["stdout"], resumed["stdout"][-2000:]
    log = resumed["log"]
    assert [r["iter"] for r in log] == [1, 2, 3, 4, 5, 6], [r["iter"] for r in log]
    assert log[:4] == first
    assert [r["steps"] for r in log[4:]] == [400, 480], "the step count continues"
    assert all(math.isfinite(r["loss"]) for r in log[4:])
    # the exported manifest: the ExBody2 layout with TWIST2's values for its 23 body joints
    m = obsmod.Manifest.load(out / "exbody2_generalist.toml")
    obsmod.check_student_layout(m)
    t = obsmod.Manifest.load(TWIST2_MANIFEST)
    body = t.index_of(list(EXBODY2_JOINTS))
    assert m.names == list(EXBODY2_JOINTS)
    np.testing.assert_allclose(m.default, t.default[body])
    np.testing.assert_allclose(m.kp, t.kp[body])
    np.testing.assert_allclose(m.kd, t.kd[body])
    assert (m.action_scale, m.action_clip) == (t.action_scale, t.action_clip)
    assert Path(m.raw["model"]["path"]).resolve() == (out / "exbody2_generalist.onnx").resolve()


@pytest.fixture(scope="module")
def exported_trace(dagger_run, retargeted) -> list[dict]:
    out = dagger_run["out"]
    return trace_eval(out / "exbody2_generalist.toml", retargeted["clips"]["02_01"], out / "trace_exported.jsonl", 100)


def test_exported_policy_runs_in_the_server_on_the_same_layout(exported_trace, dagger_run, retargeted):
    assert len(exported_trace) >= 2 * obsmod.StudentObs.HISTORY, len(exported_trace)
    check_student_obs_against_trace(exported_trace, dagger_run["out"] / "exbody2_generalist.toml",
                                    retargeted["clips"]["02_01"], "exported")


ORT_SCRIPT = """
import sys, numpy as np, onnxruntime as ort
o = ort.SessionOptions(); o.intra_op_num_threads = 1; o.inter_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], o, providers=["CPUExecutionProvider"])
obs = np.load(sys.argv[2])
np.save(sys.argv[3], s.run(None, {s.get_inputs()[0].name: obs})[0])
"""


def test_exported_onnx_is_the_network_the_server_ran(exported_trace, dagger_run, train_python):
    out = dagger_run["out"]
    obs = np.array([l["obs"] for l in exported_trace], dtype=np.float32)
    np.save(out / "trace_obs.npy", obs)
    p = subprocess.run([str(train_python), "-c", ORT_SCRIPT, str(out / "exbody2_generalist.onnx"), str(out / "trace_obs.npy"),
                        str(out / "trace_act.npy")], capture_output=True, text=True, timeout=120, env=train_env())
    assert p.returncode == 0, p.stderr[-3000:]
    act = np.load(out / "trace_act.npy").astype(float)
    assert act.shape == (len(exported_trace), 23)
    nxt = np.array([l["last_action"] for l in exported_trace[1:]], dtype=float)
    d = np.abs(np.clip(act[:-1], -10, 10) - nxt)
    t, i = np.unravel_index(int(np.argmax(d)), d.shape)
    print(f"[exported onnx] {len(nxt)} ticks: max |onnx(obs_t) - last_action_(t+1)| = {d[t, i]:.3g} (tick {t}, joint {i})")
    assert d.max() < 1e-4, f"tick {t} joint {i}: onnx {act[t, i]:.6g}, the server's {nxt[t, i]:.6g}"
    # not vacuous: the actions move, and the same tick's last action (one step old) differs
    assert np.abs(nxt).max() > 1e-3
    assert np.abs(np.clip(act[1:-1], -10, 10) - nxt[:-1]).max() > 1e-3


# ---- curation ----------------------------------------------------------------------------------


def _result(clip: str, sim: str, loops: int, falls: int, steps: int, kp_lower: float, jp_lower: float) -> dict:
    """A report result whose per-step lower-body means are kp_lower (m) and jp_lower (rad)."""
    return {"clip": clip, "file": f"/x/{clip}.amc", "category": "cmu/walk", "sim": sim, "clip_secs": 4.0, "loops": loops,
            "falls_at_secs": [1.5] * falls,
            "errors": {"steps": steps, "sum": {"vel_mps": 0.3 * steps, "mpkpe_upper_m": 0.5 * steps,
                                                "mpkpe_lower_m": kp_lower * steps, "mpjpe_upper_rad": 0.7 * steps,
                                                "mpjpe_lower_rad": jp_lower * steps},
                       # whole body: the mean of upper and lower key bodies; 11 upper and 12 lower joints
                       "combined": {"mpkpe_m": 0.5 * (0.5 + kp_lower) * steps,
                                    "mpjpe_rad": (0.7 * 11 + jp_lower * 12) / 23 * steps}}}


def test_curate_scores_and_excludes(tmp_path):
    import curate

    report = {"policy": "twist2_g1_29dof_tracker", "command": "exbody eval ...", "results": [
        # mujoco: e = 0.1 * 0.06 + 0.9 * 0.05 = 0.051; 0.1 * 0.2 + 0.9 * 0.12 = 0.128 (fell in 1 of 4: kept);
        # 03 fell in 3 of 4 loops: inf (its small errors cover only the seconds before the falls)
        _result("01", "mujoco", 4, 0, 800, 0.06, 0.05),
        _result("02", "mujoco", 4, 1, 700, 0.2, 0.12),
        _result("03", "mujoco", 4, 3, 300, 0.01, 0.01),
        # twin: other numbers, must not leak into the mujoco scores
        _result("01", "twin", 4, 0, 800, 0.9, 0.9),
        _result("02", "twin", 4, 0, 800, 0.01, 0.01),
        _result("03", "twin", 4, 0, 800, 0.01, 0.01),
    ]}
    rp = tmp_path / "report.json"
    rp.write_text(json.dumps(report))
    out = tmp_path / "curation"
    assert curate.main([str(rp), "--sim", "mujoco", "--out", str(out)]) == 0
    cur = json.loads((out / "curation.json").read_text())
    e = {c["clip"]: c["e"] for c in cur["clips"]}
    # by hand from errors.sum / errors.steps
    s1 = report["results"][0]["errors"]
    want1 = 0.1 * s1["sum"]["mpkpe_lower_m"] / s1["steps"] + 0.9 * s1["sum"]["mpjpe_lower_rad"] / s1["steps"]
    assert want1 == pytest.approx(0.051)
    assert e["01"] == pytest.approx(0.051, abs=1e-12) and e["02"] == pytest.approx(0.128, abs=1e-12)
    assert e["03"] is None, cur["clips"]
    assert {c["clip"]: c["falls"] for c in cur["clips"]} == {"01": 0, "02": 1, "03": 3}

    def excluded(tau: str) -> set[str]:
        text = (out / f"exclude_tau_{tau}.txt").read_text().splitlines()
        return {ln.split("#")[0].strip() for ln in text} - {""}  # the way dagger.py --exclude reads it

    files = sorted(p.name for p in out.glob("exclude_tau_*.txt"))
    assert files == sorted(f"exclude_tau_{t}.txt" for t in ("0.075", "0.100", "0.125", "0.150", "0.175", "inf")), files
    assert excluded("0.075") == {"02", "03"} and excluded("0.100") == {"02", "03"}
    assert excluded("0.125") == {"02", "03"}
    assert excluded("0.150") == {"03"} and excluded("0.175") == {"03"} and excluded("inf") == {"03"}
    # D_tau counts: 1, 1, 1, 2, 2, 2 of 3
    md = (out / "curation.md").read_text()
    counts = [tuple(c.strip() for c in ln.split("|")[1:4]) for ln in md.splitlines() if ln.startswith("| ") and "tau" not in ln]
    assert counts == [("0.075", "1", "3"), ("0.100", "1", "3"), ("0.125", "1", "3"), ("0.150", "2", "3"),
                      ("0.175", "2", "3"), ("inf", "2", "3")], md
    assert (out / "curation_cdf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the other simulator gives other scores (the filter on sim is real)
    out_twin = tmp_path / "twin"
    curate.main([str(rp), "--sim", "twin", "--out", str(out_twin)])
    e_twin = {c["clip"]: c["e"] for c in json.loads((out_twin / "curation.json").read_text())["clips"]}
    assert e_twin["01"] == pytest.approx(0.9) and e_twin["03"] == pytest.approx(0.01)


# ---- the MuJoCo batch ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def g1():
    from g1_mujoco import G1Batch

    t = obsmod.Manifest.load(TWIST2_MANIFEST)
    body = t.index_of(list(EXBODY2_JOINTS))
    default = t.default[body]

    def make(n: int = 2):
        sim = G1Batch(n, t.kp[body], t.kd[body], nthread=1)
        sim.reset(np.arange(n), np.tile([0.0, 0.0, 0.8], (n, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.tile(default, (n, 1)))
        return sim

    return make, default


def test_g1_batch_stands_pushes_and_delays(g1):
    make, default = g1
    sim = make()
    assert sim.dt == pytest.approx(0.02) and sim.decimation == 10
    targets = np.tile(default, (2, 1))
    start = sim.state.copy()
    for _ in range(50):  # 1 s
        sim.step(targets)
        assert not sim.fallen().any(), sim.base_pos
    assert np.all(sim.base_pos[:, 2] > 0.6), sim.base_pos
    tilt = np.arccos(np.clip(rot.matrix(sim.base_quat)[:, 2, 2], -1, 1))
    assert np.all(tilt < 0.2), tilt
    # near the targets (the ankles, kp 40, give a little under the weight)
    np.testing.assert_allclose(sim.q, targets, atol=0.25)
    np.testing.assert_array_equal(sim.state[0], sim.state[1])
    assert np.abs(sim.state - start).max() > 1e-4, "the physics moved (it settled)"
    # a push of env 1 only
    v0 = sim.lin_vel_world.copy()
    sim.push(np.array([1]), np.array([[0.5, -0.2, 0.0]]))
    np.testing.assert_array_equal(sim.lin_vel_world[0], v0[0])
    np.testing.assert_allclose(sim.lin_vel_world[1] - v0[1], [0.5, -0.2, 0.0], atol=1e-12)
    sim.step(targets)
    assert np.abs(sim.state[0] - sim.state[1]).max() > 1e-3


def test_g1_batch_action_delay(g1):
    make, default = g1
    bend = default.copy()
    bend[[3, 9]] += 0.4  # knees
    bend[[15, 19]] -= 0.5  # shoulders
    stand = np.tile(default, (2, 1))
    change = np.tile(bend, (2, 1))

    a, b, plain = make(), make(), make()
    for s in (a, b, plain):
        s.step(stand)
    # delay 0 for both: identical to each other and to no delay at all
    a.step(change, np.array([0, 0]))
    plain.step(change)
    np.testing.assert_array_equal(a.state[0], a.state[1])
    np.testing.assert_array_equal(a.state, plain.state)
    # env 0 delayed by one policy step (10 substeps), env 1 not
    b.step(change, np.array([10, 0]))
    np.testing.assert_array_equal(b.state[1], plain.state[1])
    diff = np.abs(b.q[0] - b.q[1]).max()
    assert diff > 1e-3, f"a 10-substep delay left env 0 within {diff:.2g} of env 1"
    # ... and it is exactly one step late: it acted on the previous targets this step
    lag = make()
    lag.step(stand)
    lag.step(stand)
    np.testing.assert_array_equal(b.state[0], lag.state[0])
    b.step(change, np.array([10, 0]))
    lag.step(change)
    np.testing.assert_array_equal(b.state[0], lag.state[0])


def test_g1_batch_fallen(g1):
    make, default = g1
    sim = make()
    tilted = quat_rpy(1.2, 0.0, 0.0)
    sim.reset(np.array([1]), np.array([[0.0, 0.0, 0.8]]), tilted[None, :], default[None, :])
    assert list(sim.fallen()) == [False, True]
    low = sim.state.copy()
    sim.reset(np.array([1]), np.array([[0.0, 0.0, 0.8]]), quat_rpy(0.0, 0.9, 0.0)[None, :], default[None, :])
    assert list(sim.fallen()) == [False, False], "0.9 rad is within the twin's 1.0 rad"
    sim.state = low
    sim.state[0, sim.qpos0 + sim.fq + 2] = 0.3
    assert list(sim.fallen()) == [True, True]


def test_g1_batch_without_visual_meshes_is_the_same_physics():
    """The training model drops the visual meshes (76 MB per environment's model): masses,
    inertias and 0.4 s of pushed, noisy-target stepping are identical to the full model's."""
    from g1_mujoco import G1Batch

    tm = obsmod.Manifest.load(obsmod.TWIST2_MANIFEST)
    body = tm.index_of(list(EXBODY2_JOINTS))
    lean = G1Batch(2, tm.kp[body], tm.kd[body], nthread=1)
    full = G1Batch(2, tm.kp[body], tm.kd[body], nthread=1, visual_meshes=True)
    assert lean.base_model.nmesh == 0 and full.base_model.nmesh > 0
    assert lean.base_model.nbuffer < 0.2 * full.base_model.nbuffer
    assert np.array_equal(lean.base_model.body_mass, full.base_model.body_mass)
    assert np.array_equal(lean.base_model.body_inertia, full.base_model.body_inertia)
    rng = np.random.default_rng(3)
    for sim in (lean, full):
        sim.reset(np.arange(2), np.tile([0.0, 0.0, 0.79], (2, 1)), np.tile([1.0, 0, 0, 0], (2, 1)), np.tile(tm.default[body], (2, 1)))
    for k in range(20):
        targets = tm.default[body] + rng.normal(0, 0.1, size=(2, 23))
        if k == 5:
            for sim in (lean, full):
                sim.push(np.array([1]), np.array([[0.4, -0.2, 0.0]]))
        lean.step(targets)
        full.step(targets)
        assert np.array_equal(lean.qpos, full.qpos) and np.array_equal(lean.qvel, full.qvel), f"step {k}"


def test_compare_pools_steps_and_judges_against_the_baseline(tmp_path, capsys):
    """compare.py on hand-made reports: per-step means pooled over clips (not means of clip
    means), only the clips every report has, the no-fall share, the MPKPE ratio and the
    two-sided target verdict (a policy can fail on falls or on error)."""
    import compare

    base = {"results": [_result("01", "twin", 4, 0, 100, 0.02, 0.1), _result("02", "twin", 4, 0, 300, 0.06, 0.1),
                        _result("09", "twin", 4, 0, 100, 0.5, 0.5)]}  # 09: only here, left out
    good = {"results": [_result("01", "twin", 4, 0, 100, 0.03, 0.1), _result("02", "twin", 4, 0, 300, 0.07, 0.1)]}
    bad = {"results": [_result("01", "twin", 4, 2, 100, 0.02, 0.1), _result("02", "twin", 4, 0, 300, 0.06, 0.1)]}
    far = {"results": [_result("01", "twin", 4, 0, 100, 0.2, 0.1), _result("02", "twin", 4, 0, 300, 0.2, 0.1)]}
    paths = {}
    for name, rep in (("base", base), ("good", good), ("bad", bad), ("far", far)):
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(rep))
    compare.main([*(f"--report={n}={p}" for n, p in paths.items()), "--baseline", "base", "--sims", "twin"])
    rows = {ln.split("|")[2].strip(): [c.strip() for c in ln.split("|")[1:-1]]
            for ln in capsys.readouterr().out.splitlines() if ln.startswith("| all |")}
    # base MPKPE = 0.5 * (upper 0.5 + lower pooled (0.02 * 100 + 0.06 * 300) / 400 = 0.05) = 0.275
    assert rows["base"][2] == "2" and float(rows["base"][6]) == pytest.approx(0.275, abs=1e-4), rows["base"]
    assert rows["good"][9].startswith("pass"), rows["good"]
    assert rows["bad"][4] == "75.0%" and rows["bad"][9].startswith("fail"), rows["bad"]  # 2 of 8 loops fell
    # far: lower 0.2 -> MPKPE 0.35, ratio 1.27 < 1.5: passes; a tighter bound fails it
    assert float(rows["far"][8]) == pytest.approx(0.35 / 0.275, abs=0.01) and rows["far"][9].startswith("pass")
    compare.main([*(f"--report={n}={p}" for n, p in paths.items()), "--baseline", "base", "--sims", "twin",
                  "--max-mpkpe-ratio", "1.2"])
    far_tight = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| all | far |")][0]
    assert "fail" in far_tight, far_tight
    # A report from before the whole-body sums is refused with the command that rewrites it.
    old = {"results": [{**r, "errors": {k: v for k, v in r["errors"].items() if k != "combined"}} for r in base["results"]]}
    paths["old"] = tmp_path / "old.json"
    paths["old"].write_text(json.dumps(old))
    with pytest.raises(SystemExit, match="--report-from"):
        compare.main([f"--report=old={paths['old']}", f"--report=base={paths['base']}", "--sims", "twin"])
