"""The PPO teacher stage (`policies/training/ppo_teacher.py`, `exbody2_env.py`, `rewards.py`,
`keybodies.py`) against hand-made states and against the server it trains for.

- rewards on hand-made states: a robot exactly on the reference (joints, key bodies, heading-
  frame velocity, roll, pitch, yaw) gets every tracking term at 1 (the weighted sum x dt =
  19 x 0.02); each tracking term drops by the amount its formula says when one thing is off
  (two joints by 0.3 and 0.4 rad, two key-body values by 0.2 and 0.1 m, the velocity by 0.5 m/s
  or reversed, the yaw by 0.4 rad, the roll by 0.2 rad); each regularisation term has its hand value (a joint 0.1 rad past
  its soft limit, a joint-velocity jump, the action rate, a touchdown after 0.8 s in the air, a
  foot force of 450 N, a stumbling foot, the waist and ankle terms), and the same state with
  no regularisation cause has them all 0.
- key bodies: `KeyBodyFk` equals `mujoco.mj_kinematics` on random poses (1e-9) and reproduces
  the keypoints the server's retargeter wrote into the clips from the clips' own root orientation
  and joints (1e-5: the clips store float32).
- the CI smoke (the training venv of setup_venv.sh; two CMU clips retargeted by `exbody motion
  retarget`): 2 iterations of 4 environments write log.jsonl (every reward term, finite), the
  rsl_rl checkpoints, curves.png, the ONNX and the manifest; `--resume` to 3 continues at
  iteration 2; the progress lines and the runner's per-term reward lines are printed.
- the export in the server: `exbody eval <run>/exbody2_teacher.toml 02_01.amc --trace-obs`
  (exit 0; the teacher layout manifest loads with the trained ONNX). Every traced tick's 206
  values rebuilt by `observations.TeacherObs` from the trace's sensors, last action and
  reference (and again from the clip table's rows) equal what the server fed the network within
  1e-4 for proprio + target (144) and dof_diff (23). keybody_diff: the trace has no robot key
  bodies, but its reference keypoints and the robot's base orientation and joints are enough:
  the robot part (reference - keybody_diff, the server's FK wired by `exbody eval` as by
  `serve`) is compared with this package's `KeyBodyFk` of the traced state. base_lin_vel (3): the trace
  carries no base linear velocity, not compared. The exported ONNX on the traced observations
  gives the trace's next last action (clipped) within 1e-4. A dof_diff of the wrong sign and the
  reference one tick late are each caught.

Tests needing ../shared or the training venv are skipped without them (failed instead with
EXBODY_REQUIRE_SHARED=1).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TRAINING = REPO / "policies" / "training"
sys.path.insert(0, str(TRAINING))
sys.path.insert(0, str(REPO / "tests"))

from training_support import missing_prerequisite, run_bin, train_env, training_python  # noqa: E402
from test_e2e_serve import free_port, require  # noqa: E402

SHARED = REPO.parent / "shared"
CMU_02 = SHARED / "data" / "mocap" / "cmu" / "amc" / "02"
AMC = [CMU_02 / "02_01.amc", CMU_02 / "02_02.amc"]
TEACHER_MANIFEST = REPO / "policies" / "exbody2_teacher.toml"
OBS_TOL = 1e-4
NAME = "exbody2_teacher"








# ---- rewards on hand-made states ------------------------------------------------------------


def on_reference_state(n: int = 3):
    """A robot exactly on a (random, moving) reference; regularisation causes all absent."""
    import rewards as rw
    import rotations as rot
    from observations import Manifest, Reference

    rng = np.random.default_rng(4)
    m = Manifest.load(TEACHER_MANIFEST)
    rpy = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), rng.uniform(-3, 3, n)], 1)
    cr, sr, cp, sp, cy, sy = (f(rpy[:, i] / 2) for i in range(3) for f in (np.cos, np.sin))
    quat = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], 1)
    np.testing.assert_allclose(rot.rpy(quat), rpy, atol=1e-12)
    ref = Reference(joints=m.default + rng.uniform(-0.2, 0.2, (n, 23)), keypoints=rng.uniform(-0.5, 0.5, (n, 36)),
                    lin_vel_h=np.stack([rng.uniform(0.5, 1.5, n), rng.uniform(-0.3, 0.3, n), np.zeros(n)], 1),
                    ang_vel_h=rng.uniform(-1, 1, (n, 3)), rpy=rpy, height=np.full(n, 0.75))
    limits = np.tile([-2.0, 2.0], (23, 1))
    state = rw.StepState(q=ref.joints.copy(), qd=np.ones((n, 23)), qd_prev=np.ones((n, 23)), action=np.zeros((n, 23)),
                         action_prev=np.zeros((n, 23)), base_quat=quat,
                         lin_vel_world=rot.rotate_z(rpy[:, 2], ref.lin_vel_h), keypoints=ref.keypoints.copy(), ref=ref,
                         foot_forces=np.tile([0.0, 0.0, 160.0], (n, 2, 1)), first_contact=np.zeros((n, 2), dtype=bool),
                         air_time=np.zeros((n, 2)), default=m.default, limits=limits, dt=0.02)
    return rw, state


def test_rewards_on_the_reference_are_at_their_maximum():
    pytest.importorskip("mujoco")
    import dataclasses

    rw, s = on_reference_state()
    t = rw.reward_terms(s)
    assert set(t) == set(rw.WEIGHTS), sorted(set(t) ^ set(rw.WEIGHTS))
    for k in rw.TRACKING:
        np.testing.assert_allclose(t[k], 1.0, atol=1e-9, err_msg=k)
    for k in rw.REGULARISATION:
        if k not in ("dof_error", "waist_roll_pitch"):  # these measure from the default pose, not the reference
            np.testing.assert_allclose(t[k], 0.0, atol=1e-12, err_msg=k)
    s0 = dataclasses.replace(s, q=np.tile(s.default, (len(s.q), 1)), ref=dataclasses.replace(s.ref, joints=np.tile(s.default, (len(s.q), 1))))
    t0 = rw.reward_terms(s0)
    assert all(np.all(t0[k] == 0.0) for k in rw.REGULARISATION), {k: t0[k] for k in rw.REGULARISATION}
    np.testing.assert_allclose(rw.total_reward(t0, 0.02), 0.02 * sum(rw.TRACKING.values()), atol=1e-12)
    assert sum(rw.TRACKING.values()) == 19.0


def test_each_tracking_term_drops_as_its_formula_says():
    pytest.importorskip("mujoco")
    import dataclasses

    import rotations as rot

    rw, s = on_reference_state(1)
    ref = s.ref

    def terms(**kw):
        return rw.reward_terms(dataclasses.replace(s, **kw))

    q = s.q.copy()
    q[0, 3] += 0.3
    q[0, 17] -= 0.4  # |dq| = 0.5 (the Euclidean norm over the joints)
    np.testing.assert_allclose(terms(q=q)["dof_pos"], math.exp(-0.7 * 0.5), atol=1e-12)
    kp = s.keypoints.copy()
    kp[0, 7] -= 0.2
    kp[0, 30] += 0.1  # two key bodies: |dp| = sqrt(0.05)
    np.testing.assert_allclose(terms(keypoints=kp)["keypoint"], math.exp(-math.sqrt(0.05)), atol=1e-12)
    yaw = ref.rpy[0, 2]
    faster = rot.rotate_z(np.array([yaw]), ref.lin_vel_h * (1 + 0.5 / np.linalg.norm(ref.lin_vel_h)))
    t = terms(lin_vel_world=faster)
    np.testing.assert_allclose(t["lin_vel"], math.exp(-4 * 0.5), atol=1e-9)
    np.testing.assert_allclose(t["vel_dir"], 1.0, atol=1e-9)  # same direction
    t = terms(lin_vel_world=-s.lin_vel_world)
    np.testing.assert_allclose(t["vel_dir"], math.exp(-8.0), atol=1e-9)  # reversed: cos = -1
    # a reference at rest has no direction to track
    still = dataclasses.replace(ref, lin_vel_h=np.zeros((1, 3)))
    np.testing.assert_allclose(terms(ref=still, lin_vel_world=-s.lin_vel_world)["vel_dir"], 1.0)

    def quat(roll, pitch, yaw):
        return rot.mul(rot.from_yaw(np.array([yaw])), rot.mul(
            np.array([[math.cos(pitch / 2), 0, math.sin(pitch / 2), 0]]), np.array([[math.cos(roll / 2), math.sin(roll / 2), 0, 0]])))

    r, p, y = ref.rpy[0]
    # the velocity re-expressed so that only the attitude term changes
    t = terms(base_quat=quat(r, p, y + 0.4), lin_vel_world=rot.rotate_z(np.array([y + 0.4]), ref.lin_vel_h))
    np.testing.assert_allclose(t["yaw"], math.exp(-0.4), atol=1e-9)
    np.testing.assert_allclose([t["roll_pitch"], t["lin_vel"], t["vel_dir"]], 1.0, atol=1e-9)
    t = terms(base_quat=quat(r + 0.2, p, y))
    np.testing.assert_allclose(t["roll_pitch"], math.exp(-0.2), atol=1e-9)
    np.testing.assert_allclose(t["yaw"], 1.0, atol=1e-9)


def test_each_regularisation_term_has_its_hand_value():
    pytest.importorskip("mujoco")
    import dataclasses

    rw, s = on_reference_state(1)

    def terms(**kw):
        return rw.reward_terms(dataclasses.replace(s, **kw))

    q = s.q.copy()
    q[0, 2] = 2.1  # the soft upper limit is 2.0
    np.testing.assert_allclose(terms(q=q)["dof_limits"], 0.1, atol=1e-12)
    qd = s.qd.copy()
    qd[0, 5] += 0.4  # 0.4 rad/s in 0.02 s: 20 rad/s^2
    np.testing.assert_allclose(terms(qd=qd)["dof_acc"], 400.0, atol=1e-9)
    a = np.zeros((1, 23))
    a[0, [0, 4, 13]] = [0.5, 2.0, -1.0]
    t = terms(action=a)
    np.testing.assert_allclose(t["action_rate"], 0.25 + 4.0 + 1.0, atol=1e-12)
    np.testing.assert_allclose(t["ankle_action"], 4.0, atol=1e-12)  # index 4: left ankle pitch
    t = terms(first_contact=np.array([[True, False]]), air_time=np.array([[0.8, 0.3]]))
    np.testing.assert_allclose(t["feet_air_time"], 0.8 - 0.5, atol=1e-12)
    f = s.foot_forces.copy()
    f[0, 1] = [0.0, 0.0, 450.0]
    np.testing.assert_allclose(terms(foot_forces=f)["feet_contact_force"], 100.0, atol=1e-9)
    assert terms(foot_forces=f)["stumble"][0] == 0.0
    f[0, 0] = [30.0, 40.0, 9.0]  # |F_xy| = 50 > 5 x 9
    assert terms(foot_forces=f)["stumble"][0] == 1.0
    q = np.tile(s.default, (1, 1))
    q[0, rw.WAIST_ROLL_PITCH] = [0.1, -0.2]
    np.testing.assert_allclose(terms(q=q)["waist_roll_pitch"], 0.01 + 0.04, atol=1e-12)
    np.testing.assert_allclose(terms(q=q)["dof_error"], 0.05, atol=1e-12)
    # the weighted sum: the signs and sizes of the paper's table
    w = rw.WEIGHTS
    assert w["dof_limits"] == -10 and w["dof_acc"] == -3e-7 and w["feet_air_time"] == 10 and w["stumble"] == -2


# ---- key bodies -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def retargeted(tmp_path_factory) -> dict:
    require([*AMC, CMU_02 / "02.asf"], "the ../shared CMU clips 02_01 and 02_02")
    tmp = tmp_path_factory.mktemp("ppo_clips")
    run_bin("motion", "retarget", *map(str, AMC), "--out", str(tmp / "lib"), "--cache-dir", str(tmp / "cache"),
            "--listen", f"tcp/127.0.0.1:{free_port()}")
    clips = sorted((tmp / "lib").glob("*.exmotion"))
    assert [c.stem for c in clips] == ["02_01", "02_02"], clips
    return {"dir": tmp, "cache": tmp / "cache", "clips": clips}


@pytest.fixture(scope="module")
def fk():
    pytest.importorskip("mujoco")
    import tomllib

    from g1_mujoco import TWIN_CONFIG, mujoco_g1
    from keybodies import KeyBodyFk

    cfg = tomllib.loads(TWIN_CONFIG.read_text())
    try:
        model, _, _ = mujoco_g1.build(cfg, twin_joint_params=False)
        urdf = mujoco_g1.holosoma_g1_dir() / "g1_29dof.urdf"
    except SystemExit as e:  # holosoma (the G1 files) not installed
        missing_prerequisite(str(e))
    return KeyBodyFk(model, urdf), model


def test_keybody_fk_is_mujoco_and_the_clips_convention(fk, retargeted):
    import mujoco

    import clips
    from exbody_msgs import EXBODY2_JOINTS

    kfk, m = fk
    d = mujoco.MjData(m)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(m.actuator_trnid[i, 0])) for i in range(m.nu)]
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in EXBODY2_JOINTS])
    assert sorted(names) == sorted(EXBODY2_JOINTS)
    rng = np.random.default_rng(1)
    for _ in range(20):
        d.qpos[:] = m.qpos0
        base = rng.normal(0, 1, 3)
        quat = rng.normal(0, 1, 4)
        quat /= np.linalg.norm(quat)
        d.qpos[0:3], d.qpos[3:7] = base, quat
        d.qpos[qadr] = rng.uniform(-1, 1, 23)
        mujoco.mj_kinematics(m, d)
        got = kfk.world(quat[None], d.qpos[qadr][None])[0]
        for k, (b, off) in enumerate(kfk.targets):
            want = d.xpos[b] + d.xmat[b].reshape(3, 3) @ off - base
            np.testing.assert_allclose(got[k], want, atol=1e-9)
    # the clips' keypoints (the server's retargeter, from the URDF) at the clips' own poses
    ms = clips.MotionSet.load(retargeted["clips"])
    mine = kfk.local(ms.root_quat, ms.joints)
    worst = float(np.abs(mine - ms.keypoints).max())
    print(f"[keybodies] {len(mine)} clip frames: max |FK - clip keypoints| = {worst:.2g} m")
    assert worst < 1e-5, worst
    # not vacuous: the world-axes positions (no heading rotation) differ
    assert np.abs(kfk.world(ms.root_quat, ms.joints).reshape(len(mine), -1) - ms.keypoints).max() > 0.05


# ---- the smoke: train, checkpoint, resume, export -----------------------------------------------


@pytest.fixture(scope="module")
def train_python() -> Path:
    return training_python()


@pytest.fixture(scope="module")
def ppo_run(retargeted, train_python) -> dict:
    out = retargeted["dir"] / "run"
    base = [str(train_python), str(TRAINING / "ppo_teacher.py"), "--clips", *map(str, retargeted["clips"]),
            "--holdout-every", "0", "--envs", "4", "--steps", "8", "--ckpt-every", "1", "--threads", "1",
            "--out", str(out)]
    runs = {}
    for name, extra in (("first", ["--iters", "2"]), ("resumed", ["--iters", "3", "--resume"])):
        p = subprocess.run(base + extra, capture_output=True, text=True, timeout=300, cwd=REPO, env=train_env())
        assert p.returncode == 0, f"{name}: {' '.join(base + extra)}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        runs[name] = {"stdout": p.stdout, "log": [json.loads(ln) for ln in (out / "log.jsonl").read_text().splitlines()]}
    return {"out": out, "runs": runs}


def test_ppo_smoke_writes_its_outputs_and_resumes(ppo_run):
    import rewards as rw
    from observations import Manifest, check_teacher_layout

    out, runs = ppo_run["out"], ppo_run["runs"]
    first = runs["first"]["log"]
    assert [r["iter"] for r in first] == [1, 2] and [r["steps"] for r in first] == [32, 64], first
    for r in first:
        assert set(r["terms"]) == set(rw.WEIGHTS), r["terms"].keys()
        assert all(math.isfinite(v) for v in r["terms"].values()), r["terms"]
        assert all(0.0 <= r["terms"][k] <= 1.0 for k in rw.TRACKING), r["terms"]
        assert math.isfinite(r["reward_per_step"]) and all(math.isfinite(v) for v in r["loss"].values()), r
        assert r["learning_rate"] == 1e-4
    stdout = runs["first"]["stdout"]
    assert "[ppo] it 1/2 steps 32" in stdout and "[ppo] it 2/2 steps 64" in stdout, stdout[-3000:]
    for term in ("/reward/dof_pos:", "/reward/keypoint:", "/reward/feet_air_time:", "/track/vel_dir:"):
        assert term in stdout, f"the runner did not print {term}"
    for f in ("model_0.pt", "model_1.pt", "model_2.pt", "log.jsonl", "rsl_rl.jsonl", "curves.png", f"{NAME}.onnx",
              f"{NAME}.toml", "config.json", "clips.txt"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    resumed = runs["resumed"]
    assert "resumed from" in resumed["stdout"] and "model_1.pt at iteration 2" in resumed["stdout"], resumed["stdout"][-2000:]
    log = resumed["log"]
    assert [r["iter"] for r in log] == [1, 2, 3] and log[:2] == first, [r["iter"] for r in log]
    assert log[2]["steps"] == 96, "the step count continues"
    rsl = [json.loads(ln) for ln in (out / "rsl_rl.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in rsl] == [1, 2, 3], [r["iter"] for r in rsl]
    # the manifest: the teacher layout with the ExBody2 values, pointing at the export
    m = Manifest.load(out / f"{NAME}.toml")
    check_teacher_layout(m)
    t = Manifest.load(TEACHER_MANIFEST)
    assert m.names == t.names and m.raw["obs"] == t.raw["obs"] and m.raw["action"] == t.raw["action"]
    np.testing.assert_array_equal(m.kp, t.kp)
    np.testing.assert_array_equal(m.kd, t.kd)
    np.testing.assert_array_equal(m.default, t.default)
    assert Path(m.raw["model"]["path"]).resolve() == (out / f"{NAME}.onnx").resolve()


# ---- the export in the server ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def teacher_trace(ppo_run, retargeted) -> list[dict]:
    out = ppo_run["out"]
    trace = out / "trace.jsonl"
    run_bin("eval", str(out / f"{NAME}.toml"), str(AMC[0]), "--sims", "twin", "--loops", "1", "--jobs", "1",
            "--trace-obs", str(trace), "--trace-ticks", "50", "--cache-dir", str(retargeted["cache"]),
            "--listen", f"tcp/127.0.0.1:{free_port()}")
    lines = [json.loads(ln) for ln in trace.read_text().splitlines() if ln.strip()]
    assert lines and [ln["tick"] for ln in lines] == list(range(len(lines))), [ln["tick"] for ln in lines[:5]]
    return lines


def rebuild_teacher_obs(lines: list[dict], reference, keypoints: np.ndarray, *, dof_sign: float = 1.0) -> np.ndarray:
    """[T, 206] from the trace's sensors and last actions, `reference` (an observations.Reference
    of T rows) and the robot's key bodies; base_lin_vel from a zero velocity (not traced)."""
    from observations import Manifest, RobotState, TeacherObs

    m = Manifest.load(TEACHER_MANIFEST)
    s = lambda k: np.array([ln["sensors"][k] for ln in lines], dtype=float)  # noqa: E731
    st = RobotState(base_quat=s("base_quat_wxyz"), ang_vel_body=s("base_ang_vel_radps"), q=s("joint_pos_rad"),
                    qd=s("joint_vel_radps"), lin_vel_world=np.zeros((len(lines), 3)))
    to = TeacherObs(len(lines), m)
    to.last_action = np.array([ln["last_action"] for ln in lines], dtype=float)
    out = to.build(st, reference, keypoints).astype(float)
    if dof_sign != 1.0:
        out[:, 144:167] *= dof_sign
    return out


def trace_reference(lines: list[dict]):
    import rotations as rot
    from observations import Reference

    r = lambda k: np.array([ln["reference"][k] for ln in lines], dtype=float)  # noqa: E731
    return Reference(joints=r("joint_pos_rad"), keypoints=r("keypoints_m"), lin_vel_h=r("root_lin_vel_mps"),
                     ang_vel_h=r("root_ang_vel_radps"), rpy=rot.rpy(r("root_quat_wxyz")), height=r("root_pos_m")[:, 2])


def test_exported_teacher_sees_the_trained_observation(teacher_trace, retargeted, fk):
    import clips
    from observations import TEACHER_TERMS, Reference

    lines = teacher_trace
    assert len(lines) >= 10, f"only {len(lines)} traced ticks"
    kfk, _ = fk
    rust = np.array([ln["obs"] for ln in lines], dtype=float)
    assert rust.shape == (len(lines), 206), rust.shape
    q = np.array([ln["sensors"]["joint_pos_rad"] for ln in lines], dtype=float)
    quat = np.array([ln["sensors"]["base_quat_wxyz"] for ln in lines], dtype=float)
    robot_kp = kfk.local(quat, q)
    ref = trace_reference(lines)
    motion = clips.MotionSet.load([retargeted["clips"][0]])
    table = Reference.of(motion, motion.row(np.zeros(len(lines), dtype=int), np.arange(len(lines))))
    compared = slice(0, 167)  # proprio 75 + target 69 + dof_diff 23
    names = [f"{t}[{i}]" for t, n in TEACHER_TERMS for i in range(n)]
    for label, r in (("trace reference", ref), ("clip table", table)):
        d = np.abs(rust - rebuild_teacher_obs(lines, r, robot_kp))[:, compared]
        t, i = np.unravel_index(int(np.argmax(d)), d.shape)
        print(f"[teacher obs, {label}] {len(lines)} ticks, proprio+target+dof_diff: max {d[t, i]:.3g} at tick {t} {names[i]}")
        assert d.max() < OBS_TOL, f"{label}: tick {t} {names[i]}: rust {rust[t, i]:.6g}"
    # the reference's key bodies: the clip's, and the FK of the reference pose reproduces them
    ref_quat = np.array([ln["reference"]["root_quat_wxyz"] for ln in lines], dtype=float)
    assert np.abs(kfk.local(ref_quat, ref.joints) - ref.keypoints).max() < 1e-5
    # keybody_diff: the server's robot key bodies (its FK, wired by `exbody eval` as by `serve`)
    # against this package's KeyBodyFk of the same traced state
    robot_part = ref.keypoints - rust[:, 167:203]
    assert np.abs(robot_part).max() > 1e-2, "keybody_diff carries no robot key bodies (reference - 0)"
    d = np.abs(robot_part - robot_kp).max()
    print(f"[teacher obs] keybody_diff robot part vs KeyBodyFk: max {d:.3g}")
    assert d < OBS_TOL, d
    # the comparison is not vacuous
    wrong = np.abs(rust - rebuild_teacher_obs(lines, ref, robot_kp, dof_sign=-1.0))[:, compared].max()
    late = Reference.of(motion, motion.row(np.zeros(len(lines), dtype=int), np.arange(len(lines)) - 1))
    assert np.abs(ref.joints - q).max() > 1e-3 and wrong > 1e-3, wrong
    assert np.abs(rust - rebuild_teacher_obs(lines, late, robot_kp))[:, compared].max() > 1e-3


ORT_SCRIPT = """
import sys, numpy as np, onnxruntime as ort
o = ort.SessionOptions(); o.intra_op_num_threads = 1; o.inter_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], o, providers=["CPUExecutionProvider"])
assert [i.name for i in s.get_inputs()] == ["obs"] and [x.name for x in s.get_outputs()] == ["actions"]
np.save(sys.argv[3], s.run(None, {"obs": np.load(sys.argv[2])})[0])
"""


def test_exported_onnx_is_the_network_the_server_ran(teacher_trace, ppo_run, train_python):
    out = ppo_run["out"]
    obs = np.array([ln["obs"] for ln in teacher_trace], dtype=np.float32)
    np.save(out / "trace_obs.npy", obs)
    p = subprocess.run([str(train_python), "-c", ORT_SCRIPT, str(out / f"{NAME}.onnx"), str(out / "trace_obs.npy"),
                        str(out / "trace_act.npy")], capture_output=True, text=True, timeout=120, env=train_env())
    assert p.returncode == 0, p.stderr[-3000:]
    act = np.load(out / "trace_act.npy").astype(float)
    assert act.shape == (len(teacher_trace), 23)
    nxt = np.array([ln["last_action"] for ln in teacher_trace[1:]], dtype=float)
    d = np.abs(np.clip(act[:-1], -10, 10) - nxt)
    print(f"[teacher onnx] {len(nxt)} ticks: max |onnx(obs_t) - last_action_(t+1)| = {d.max():.3g}")
    assert d.max() < 1e-4, d.max()
    assert np.abs(nxt).max() > 1e-3
