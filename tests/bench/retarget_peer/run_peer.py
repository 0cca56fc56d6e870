#!/usr/bin/env python3
"""Runs the peer retargeter (holosoma-retargeting 0.1.0) on our human clips, G1 29-DoF out.

    PY=$(tests/bench/retarget_peer/setup_venv.sh)
    exbody motion export-human ../shared/data/mocap/cmu/amc/02/02_01.amc --out /tmp/human
    taskset -c 1 $PY tests/bench/retarget_peer/run_peer.py /tmp/human/02_01.human.json --out /tmp/peer [--max-secs 3]

Input: ``<name>.human.json`` from ``exbody motion export-human`` (our 19 canonical joints per
frame, metres, Z up, X forward, Y left, at the source's rate; a joint absent from the source is
``null`` in every frame).

For each clip, as the peer's own ``examples/robot_retarget.py`` does for ``--task-type
robot_only --data-format smplx`` (its functions are called in-process, in the same order):

1. **Resample** to 30 fps (the peer's rate: its foot-sticking test is a per-frame velocity
   threshold) by linear interpolation of positions; ``--max-secs S`` keeps the first S seconds.
2. **SMPL-X's 22 joints** from our 19 (the peer reads ``global_joint_positions`` (T, 22, 3) and
   ``height`` from ``<name>.npz``; a copy is left in ``DIR/peer_input/``):
   Pelvis, hips, knees, ankles, shoulders, elbows, wrists, Neck, Head = the same joints;
   L/R_Foot = left/right_foot (ball of the foot); Spine1 = spine, Spine2 = midpoint(spine, chest),
   Spine3 = chest; L/R_Collar = 0.27 neck + 0.33 chest + 0.40 shoulder (weights that put the
   collar where the neutral SMPL body's rest pose has it, from its neck, Spine3 and shoulder).
   The peer tracks only 15 of them (pelvis, hips, knees, ankles, feet, shoulders, elbows, wrists:
   its ``JOINTS_MAPPING[("smplx", "g1")]``); spine, collars, neck and head are carried for
   completeness. Missing joints: pelvis, neck, hips, knees, ankles, shoulders, elbows and wrists
   are required (a clip without one is refused). Spine, chest and head are derived when missing
   (SMPL rest proportions: spine = pelvis + 0.36 (chest - pelvis), chest = pelvis + 0.58 (neck -
   pelvis), head = neck + 0.31 (neck - chest)). The feet are tracked by the peer (targets and
   foot-sticking), so a clip without them (DeepMimic) is refused unless ``--derive-feet``: then
   foot = ankle + 0.12 m along the pelvis heading - 0.057 m down (SMPL rest offsets; a flat
   foot that never pitches).
3. **Height** (the peer scales the human by 1.32 m / height): a pose-independent chain of
   median (over frames) segment lengths: 0.07 m (ankle above the floor) + thigh + shank (hip ->
   knee -> ankle, mean of both legs) + |pelvis - midpoint of the hips| + |neck - pelvis| +
   (|head - neck| + 0.17 m from the head joint to the crown, or 0.25 m from the neck to the crown
   when the clip has no head). It gives ~1.71 m for CMU subject 02, ~1.61 m for DeepMimic's
   humanoid (whose geometry is ~1.62 m) and ~1.73 m for the neutral SMPL rest pose. Written as
   ``human_height_m``.
4. **Offset**: the peer faces the robot's first frame from the human pelvis towards the world
   origin (and divides by zero when the pelvis starts at x = y = 0), so the clip is shifted
   horizontally to put its first pelvis 0.5 m (human scale) behind the origin along the
   human's heading (from the hips); the robot then starts facing the way the human does. The
   shift (times the peer's scale) is taken off the robot's root afterwards. The peer also lifts
   the clip so that the lowest foot sample is at z = 0 and scales everything (x, y too) by
   1.32 / height: the robot's root travels that fraction of the human pelvis's travel.
5. **Solve**: the peer's ``InteractionMeshRetargeter.retarget_motion`` with its defaults for
   the G1 (``g1_29dof.xml``, ground points on a 2 x 2 m grid around the origin, foot sticking,
   joint limits, 50 SQP iterations on the first frame, up to 10 after). ``wall_secs`` is that
   call alone (no venv start, imports, model load or file I/O).

Output ``DIR/<name>.npz`` (what ``exbody motion import`` reads as a G1 npz): ``joint_pos``
(N, 29) radians in URDF order (found by joint name in the peer's MuJoCo model), ``root_pos``
(N, 3) pelvis, ``root_quat`` (N, 4) w x y z, ``fps`` 30.0, ``frames``, ``wall_secs``,
``human_height_m``, ``peer_scale``. One JSON line per clip on stdout: name, frames, wall_secs,
fps_solved, out, human_height_m, derived_joints. Progress and the peer's own prints go to stderr.

BLAS/OpenMP threads default to 1 (``OMP_NUM_THREADS`` etc. set before numpy loads); pin the
process to one core with ``taskset -c N`` for a one-core speed. Exit 2: a bad input (unreadable
file, missing joint, NaN, too short), before any solve; exit 1: the peer failed on a clip (the
other clips still run).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

PEER_FPS = 30.0
ROBOT = "g1"

CANON_JOINTS = [
    "pelvis", "spine", "chest", "neck", "head",
    "left_hip", "left_knee", "left_ankle", "left_foot",
    "right_hip", "right_knee", "right_ankle", "right_foot",
    "left_shoulder", "left_elbow", "left_wrist",
    "right_shoulder", "right_elbow", "right_wrist",
]  # fmt: skip
REQUIRED_JOINTS = [
    "pelvis", "neck", "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle",
    "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
]  # fmt: skip

# The peer's SMPL-X joint order (holosoma_retargeting/config_types/data_type.py, SMPLX_DEMO_JOINTS).
SMPLX_JOINTS = [
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle",
    "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head",
    "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist",
]  # fmt: skip
# SMPL-X joints that are one canonical joint each.
SMPLX_FROM_CANON = {
    "Pelvis": "pelvis", "L_Hip": "left_hip", "R_Hip": "right_hip", "Spine1": "spine",
    "L_Knee": "left_knee", "R_Knee": "right_knee", "L_Ankle": "left_ankle", "R_Ankle": "right_ankle",
    "Spine3": "chest", "L_Foot": "left_foot", "R_Foot": "right_foot", "Neck": "neck", "Head": "head",
    "L_Shoulder": "left_shoulder", "R_Shoulder": "right_shoulder", "L_Elbow": "left_elbow",
    "R_Elbow": "right_elbow", "L_Wrist": "left_wrist", "R_Wrist": "right_wrist",
}  # fmt: skip

# Our G1's 29 joints, URDF order (exbody_schema::G1_JOINTS_29).
G1_JOINTS = [
    "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint",
    "left_ankle_pitch_joint", "left_ankle_roll_joint",
    "right_hip_pitch_joint", "right_hip_roll_joint", "right_hip_yaw_joint", "right_knee_joint",
    "right_ankle_pitch_joint", "right_ankle_roll_joint",
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    "left_shoulder_pitch_joint", "left_shoulder_roll_joint", "left_shoulder_yaw_joint", "left_elbow_joint",
    "left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint", "right_elbow_joint",
    "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint",
]  # fmt: skip

# Collar = these weights of (neck, chest, shoulder): they reproduce the neutral SMPL rest pose's
# collar from its neck, Spine3 and shoulder (lateral 0.077 of 0.195 m, height 0.194 m).
COLLAR_WEIGHTS = (0.27, 0.33, 0.40)
# Derivations of missing trunk joints, from SMPL rest proportions.
SPINE_ALONG_PELVIS_CHEST = 0.36
CHEST_ALONG_PELVIS_NECK = 0.58
HEAD_BEYOND_NECK_FROM_CHEST = 0.31
# --derive-feet: ball of the foot from the ankle (SMPL rest: 0.12 m forward, 0.057 m down).
FOOT_FORWARD_M = 0.12
FOOT_DOWN_M = 0.057
# Height chain constants.
ANKLE_HEIGHT_M = 0.07
HEAD_JOINT_TO_CROWN_M = 0.17
NECK_TO_CROWN_M = 0.25
# The first pelvis sits this far (human metres) behind the origin along the human's heading.
START_BEHIND_ORIGIN_M = 0.5


class UserError(Exception):
    """A bad input: reported in one line, exit code 2."""


@dataclass
class HumanClip:
    name: str
    path: Path
    fps: float
    joints: dict[str, np.ndarray | None]  # canonical name -> (N, 3), None when absent


@dataclass
class PeerInput:
    name: str
    smplx_positions: np.ndarray  # (T, 22, 3) at PEER_FPS, offset applied
    offset_xy_m: np.ndarray  # (2,) added to the human's x, y
    human_height_m: float
    derived_joints: list[str]
    pelvis_travel_xy_m: np.ndarray  # (2,) human pelvis, last minus first frame


def clip_name(path: Path) -> str:
    name = path.name
    for suffix in (".human.json", ".json"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def load_human(path: Path) -> HumanClip:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object (exbody motion export-human)")
    for key in ("fps", "joints", "positions_m"):
        if key not in doc:
            raise UserError(f"{path}: no `{key}` (expected exbody motion export-human's format)")
    fps = doc["fps"]
    if not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise UserError(f"{path}: fps {fps!r} is not a positive number")
    names = doc["joints"]
    frames = doc["positions_m"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise UserError(f"{path}: `joints` must be a list of names")
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{path}: `positions_m` has no frames")
    index = {n: i for i, n in enumerate(names)}
    joints: dict[str, np.ndarray | None] = {}
    for joint in CANON_JOINTS:
        i = index.get(joint)
        if i is None:
            joints[joint] = None
            continue
        column = []
        for f, frame in enumerate(frames):
            if not isinstance(frame, list) or len(frame) != len(names):
                raise UserError(f"{path}: frame {f} has {len(frame) if isinstance(frame, list) else '?'} joints, `joints` names {len(names)}")
            column.append(frame[i])
        present = [p is not None for p in column]
        if not any(present):
            joints[joint] = None
            continue
        if not all(present):
            missing = [f for f, p in enumerate(present) if not p]
            raise UserError(f"{path}: joint {joint} is null in {len(missing)} of {len(frames)} frames (first: frame {missing[0]}); a joint must be present in every frame or in none")
        try:
            a = np.asarray(column, dtype=float)
        except (TypeError, ValueError):
            raise UserError(f"{path}: joint {joint} has positions that are not numbers") from None
        if a.shape != (len(frames), 3):
            raise UserError(f"{path}: joint {joint} positions have shape {a.shape}, expected ({len(frames)}, 3)")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise UserError(f"{path}: joint {joint} is NaN or infinite in frame {int(np.argmax(bad))}")
        joints[joint] = a
    return HumanClip(name=clip_name(path), path=path, fps=float(fps), joints=joints)


def resample(a: np.ndarray, fps_in: float, max_secs: float | None) -> np.ndarray:
    """(N, ...) at fps_in -> (T, ...) at PEER_FPS, linear; t = k / PEER_FPS within the clip (and < max_secs)."""
    n = a.shape[0]
    duration = (n - 1) / fps_in
    count = int(math.floor(duration * PEER_FPS + 0.01)) + 1  # a rate a hair over 30 keeps its last frame
    if max_secs is not None:
        count = min(count, int(math.ceil(max_secs * PEER_FPS - 1e-9)))
    s = np.arange(count) / PEER_FPS * fps_in  # fractional source frame
    i0 = np.clip(np.floor(s).astype(int), 0, n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (s - i0).reshape((-1,) + (1,) * (a.ndim - 1))
    return (1.0 - w) * a[i0] + w * a[i1]


def horizontal_heading(left_hip: np.ndarray, right_hip: np.ndarray) -> np.ndarray:
    """Unit forward (x, y, 0) per frame from the hips (forward = left x up)."""
    left = left_hip - right_hip
    fwd = np.stack([left[..., 1], -left[..., 0], np.zeros_like(left[..., 0])], axis=-1)
    norm = np.linalg.norm(fwd, axis=-1, keepdims=True)
    return fwd / np.maximum(norm, 1e-9)


def complete_joints(clip: HumanClip, derive_feet: bool) -> tuple[dict[str, np.ndarray], list[str]]:
    j = dict(clip.joints)
    missing = [n for n in REQUIRED_JOINTS if j[n] is None]
    if missing:
        raise UserError(f"{clip.path}: the clip has no {', '.join(missing)}, which the peer needs")
    derived = []
    if j["chest"] is None:
        j["chest"] = j["pelvis"] + CHEST_ALONG_PELVIS_NECK * (j["neck"] - j["pelvis"])
        derived.append("chest")
    if j["spine"] is None:
        j["spine"] = j["pelvis"] + SPINE_ALONG_PELVIS_CHEST * (j["chest"] - j["pelvis"])
        derived.append("spine")
    if j["head"] is None:
        j["head"] = j["neck"] + HEAD_BEYOND_NECK_FROM_CHEST * (j["neck"] - j["chest"])
        derived.append("head")
    feet = [side for side in ("left_foot", "right_foot") if j[side] is None]
    if feet and not derive_feet:
        raise UserError(f"{clip.path}: the clip has no {' or '.join(feet)} (ball of the foot), which the peer tracks and uses for foot contact; --derive-feet puts a flat foot ahead of the ankle instead")
    if feet:
        fwd = horizontal_heading(j["left_hip"], j["right_hip"])
        for side in feet:
            ankle = j[side.replace("foot", "ankle")]
            j[side] = ankle + FOOT_FORWARD_M * fwd - np.array([0.0, 0.0, FOOT_DOWN_M])
            derived.append(side)
    return j, derived


def median_len(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(a - b, axis=-1)))


def estimate_height_m(clip: HumanClip) -> float:
    """Pose-independent stature from median segment lengths (see the module docstring)."""
    j = clip.joints
    leg = 0.5 * (
        median_len(j["left_hip"], j["left_knee"]) + median_len(j["left_knee"], j["left_ankle"])
        + median_len(j["right_hip"], j["right_knee"]) + median_len(j["right_knee"], j["right_ankle"])
    )  # fmt: skip
    pelvis_above_hips = median_len(j["pelvis"], 0.5 * (j["left_hip"] + j["right_hip"]))
    trunk = median_len(j["neck"], j["pelvis"])
    if j["head"] is not None:
        top = median_len(j["head"], j["neck"]) + HEAD_JOINT_TO_CROWN_M
    else:
        top = NECK_TO_CROWN_M
    return ANKLE_HEIGHT_M + leg + pelvis_above_hips + trunk + top


def prepare(clip: HumanClip, max_secs: float | None, derive_feet: bool) -> PeerInput:
    full, derived = complete_joints(clip, derive_feet)
    height = estimate_height_m(clip)
    if not 0.5 < height < 2.5:
        raise UserError(f"{clip.path}: estimated height {height:.2f} m is implausible (are positions in metres?)")
    canon = np.stack([full[n] for n in CANON_JOINTS], axis=1)  # (N, 19, 3)
    canon = resample(canon, clip.fps, max_secs)
    if canon.shape[0] < 2:
        raise UserError(f"{clip.path}: only {canon.shape[0]} frame at {PEER_FPS:g} fps; the peer needs at least 2")
    c = {n: canon[:, i] for i, n in enumerate(CANON_JOINTS)}
    smplx = np.empty((canon.shape[0], len(SMPLX_JOINTS), 3))
    for k, name in enumerate(SMPLX_JOINTS):
        if name in SMPLX_FROM_CANON:
            smplx[:, k] = c[SMPLX_FROM_CANON[name]]
        elif name == "Spine2":
            smplx[:, k] = 0.5 * (c["spine"] + c["chest"])
        else:  # L_Collar, R_Collar
            shoulder = c["left_shoulder" if name == "L_Collar" else "right_shoulder"]
            wn, wc, ws = COLLAR_WEIGHTS
            smplx[:, k] = wn * c["neck"] + wc * c["chest"] + ws * shoulder
    fwd0 = horizontal_heading(c["left_hip"][0], c["right_hip"][0])
    if not np.isfinite(fwd0).all() or np.linalg.norm(fwd0) < 0.5:
        raise UserError(f"{clip.path}: the hips coincide in the first frame; no heading")
    pelvis0 = c["pelvis"][0]
    offset_xy = -pelvis0[:2] - START_BEHIND_ORIGIN_M * fwd0[:2]
    smplx[:, :, :2] += offset_xy
    return PeerInput(
        name=clip.name,
        smplx_positions=smplx,
        offset_xy_m=offset_xy,
        human_height_m=height,
        derived_joints=derived,
        pelvis_travel_xy_m=c["pelvis"][-1, :2] - c["pelvis"][0, :2],
    )


class PeerFailure(Exception):
    """The peer failed on a clip: reported, the clip skipped, exit code 1."""


def check_hinges_move(retargeter) -> None:
    """The peer's qdot -> qvel map must carry every hinge: with MuJoCo >= 3.12 it silently drops
    them all (its `jt in (mjJNT_HINGE, mjJNT_SLIDE)` is False for numpy ints) and the robot's
    joints stay at zero."""
    import mujoco

    m = retargeter.robot_model
    t = retargeter._build_transform_qdot_to_qvel_fast()
    for j in range(m.njnt):
        if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE) and t[m.jnt_dofadr[j], m.jnt_qposadr[j]] != 1.0:
            raise PeerFailure(
                f"the peer ignores joint {m.joint(j).name} under mujoco {mujoco.__version__} "
                "(its robot would not move; requirements.txt pins mujoco==3.11.0)"
            )


def run_peer(inp: PeerInput, input_dir: Path, out_path: Path) -> dict:
    """The peer's robot_only / smplx pipeline (examples/robot_retarget.py main()), in-process."""
    import holosoma_retargeting
    from holosoma_retargeting.config_types.data_type import MotionDataConfig
    from holosoma_retargeting.config_types.retargeter import RetargeterConfig
    from holosoma_retargeting.config_types.robot import RobotConfig
    from holosoma_retargeting.config_types.task import TaskConfig
    from holosoma_retargeting.examples import robot_retarget as peer
    from holosoma_retargeting.src.interaction_mesh_retargeter import InteractionMeshRetargeter

    package_dir = Path(holosoma_retargeting.__file__).resolve().parent
    task_type, data_format = "robot_only", "smplx"
    default_robot = RobotConfig(robot_type=ROBOT)
    # The peer's model paths are relative to its package folder; make them absolute.
    robot_config = RobotConfig(robot_type=ROBOT, robot_urdf_file=str(package_dir / default_robot.ROBOT_URDF_FILE))
    motion_config = MotionDataConfig(data_format=data_format, robot_type=ROBOT)
    task_config = TaskConfig()
    retargeter_config = RetargeterConfig()

    np.savez(input_dir / f"{inp.name}.npz", global_joint_positions=inp.smplx_positions, height=np.float64(inp.human_height_m))
    with contextlib.redirect_stdout(sys.stderr):
        constants = peer.create_task_constants(robot_config, motion_config, task_config, task_type)
        human_joints, object_poses, smpl_scale = peer.load_motion_data(
            task_type, data_format, input_dir, inp.name, constants, motion_config
        )
        toe_names = motion_config.toe_names
        obj_pts, obj_pts_demo, object_urdf = peer.setup_object_data(
            task_type, constants, None, smpl_scale, task_config, False
        )
        retargeter = InteractionMeshRetargeter(
            **peer.build_retargeter_kwargs_from_config(retargeter_config, constants, object_urdf, task_type)
        )
        check_hinges_move(retargeter)
        human_joints = peer.preprocess_motion_data(human_joints, retargeter, toe_names, smpl_scale)
        q_init, q_nominal, poses_aug, human_joints, object_poses = peer.initialize_robot_pose(
            task_type, data_format, human_joints, object_poses, constants, retargeter, task_config,
            False, input_dir, inp.name,
        )  # fmt: skip
        sticking = peer.extract_foot_sticking_sequence_velocity(human_joints, retargeter.demo_joints, toe_names)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            try:
                qpos, _, _, _ = retargeter.retarget_motion(
                    human_joint_motions=human_joints,
                    object_poses=object_poses,
                    object_poses_augmented=poses_aug,
                    object_points_local_demo=obj_pts_demo,
                    object_points_local=obj_pts,
                    foot_sticking_sequences=sticking,
                    q_a_init=q_init,
                    q_nominal_list=q_nominal,
                    original=True,
                    dest_res_path=str(Path(tmp) / "peer.npz"),
                )
            except RuntimeError as e:  # the peer's "CVXPY solve failed: ..."
                raise PeerFailure(str(e)) from None
            wall_secs = time.perf_counter() - start

    model = retargeter.robot_model
    qpos = np.asarray(qpos, dtype=float)
    if not np.isfinite(qpos).all():
        raise PeerFailure(f"the peer's solution has NaN or infinite values (frame {int(np.argmax(~np.isfinite(qpos).all(axis=1)))})")
    columns = []
    for name in G1_JOINTS:
        try:
            columns.append(int(model.joint(name).qposadr[0]))
        except KeyError:
            raise PeerFailure(f"the peer's G1 model has no joint {name}") from None
    if model.jnt_type[0] != 0 or int(model.jnt_qposadr[0]) != 0:  # mjJNT_FREE first: qpos[0:7] is the root
        raise PeerFailure("the peer's G1 model does not start with its floating base")
    scale = float(smpl_scale)
    root_pos = qpos[:, 0:3].copy()
    root_pos[:, :2] -= scale * inp.offset_xy_m
    root_quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    frames = qpos.shape[0]
    np.savez(
        out_path,
        joint_pos=qpos[:, columns],
        root_pos=root_pos,
        root_quat=root_quat,
        fps=np.float64(PEER_FPS),
        frames=np.int64(frames),
        wall_secs=np.float64(wall_secs),
        human_height_m=np.float64(inp.human_height_m),
        peer_scale=np.float64(scale),
    )
    travel = root_pos[-1, :2] - root_pos[0, :2]
    log(
        f"{inp.name}: root travel x {travel[0]:+.2f} y {travel[1]:+.2f} m "
        f"(human pelvis x {inp.pelvis_travel_xy_m[0]:+.2f} y {inp.pelvis_travel_xy_m[1]:+.2f} m, x scale {scale:.3f})"
    )
    return {
        "name": inp.name,
        "frames": frames,
        "wall_secs": round(wall_secs, 3),
        "fps_solved": round(frames / wall_secs, 4),
        "out": str(out_path),
        "human_height_m": round(inp.human_height_m, 4),
        "derived_joints": inp.derived_joints,
    }


def log(msg: str) -> None:
    print(f"[run_peer] {msg}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="<name>.human.json files (exbody motion export-human)")
    ap.add_argument("--out", required=True, type=Path, help="output folder: <name>.npz, peer_input/<name>.npz")
    ap.add_argument("--max-secs", type=float, default=None, help="keep only the first S seconds of each clip")
    ap.add_argument("--derive-feet", action="store_true", help="derive missing feet from the ankles instead of refusing")
    args = ap.parse_args(argv)
    try:
        if args.max_secs is not None and not (math.isfinite(args.max_secs) and args.max_secs > 0):
            raise UserError(f"--max-secs {args.max_secs}: expected a positive number of seconds")
        names = [clip_name(p) for p in args.files]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise UserError(f"two inputs share the clip name {dupes[0]} (outputs would collide)")
        inputs = [prepare(load_human(p), args.max_secs, args.derive_feet) for p in args.files]
        input_dir = args.out / "peer_input"
        try:
            input_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--out {args.out}: cannot create it ({e})") from None
    except UserError as e:
        print(f"run_peer: {e}", file=sys.stderr)
        return 2

    failed = 0
    for inp in inputs:
        derived = f", derived: {', '.join(inp.derived_joints)}" if inp.derived_joints else ""
        log(f"{inp.name}: {inp.smplx_positions.shape[0]} frames at {PEER_FPS:g} fps, height {inp.human_height_m:.3f} m{derived}; solving")
        try:
            result = run_peer(inp, input_dir, args.out / f"{inp.name}.npz")
        except PeerFailure as e:
            print(f"run_peer: {inp.name}: the peer failed: {e}", file=sys.stderr)
            failed += 1
            continue
        print(json.dumps(result), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
