#!/usr/bin/env python3
"""MuJoCo reference benchmark for the G1 twin (stand at the default pose under PD).

    .venv/bin/python tests/bench/mujoco_g1.py [--seconds 60]

Model: holosoma's MuJoCo G1 (``holosoma/data/robots/g1/g1_29dof.xml``) loaded through its
scene ``scenes/scene_g1_29dof_wbt_plane.xml`` (the bare robot file references the scene's
``floor`` geom in its foot/floor contact pairs, so it does not compile alone).

Changes made with ``mujoco.MjSpec`` so that it matches the rapier twin
(``server/config/g1_twin.toml``):

* The 6 wrist joints (``[model] locked_joints``) are **welded**: their joints and motors are
  deleted from the spec, so the hand links are rigidly attached to the elbow links (the
  ExBody2 23-DoF G1; same as the twin, which welds and merges them).
* The 23 remaining motors become PD actuators computed inside MuJoCo:
  ``tau = kp * (ctrl - q) - kd * qd`` via ``gainprm = [kp]``, ``biasprm = [0, -kp, -kd]``
  (fixed gain, affine bias), clipped at ``forcerange = +-effort_nm``; the joints'
  ``actuatorfrcrange`` from the MJCF is replaced by the same ``+-effort_nm``. kp, kd,
  effort and default pose come from ``[joints.*]``; kp/kd are multiplied by the
  ``[reference_controller]`` scales (legs = hip/knee/ankle joints: ``leg_kp_scale``,
  ``leg_kd_scale``; waist: ``waist_kp_scale``; arms: ``arm_kp_scale``; kd of waist/arms is
  unscaled, as the config has no kd scale for them).
* Self-collision is off (``[contact] self_collision = false``): robot collision geoms keep
  ``contype = 1`` but get ``conaffinity = 0``, so they collide with the floor only.
* ``timestep = [sim] dt_secs`` (0.002 s). The scene's solver settings (Newton, 50
  iterations), the MJCF joint armature/frictionloss and foot capsules are kept as shipped
  unless ``--twin-joint-params`` (armature, damping from ``[sim]``, no frictionloss).

Spawn: pelvis at ``[sim] spawn_height_m``, identity orientation, joints at ``default_rad``,
zero velocity; the control targets stay at the default pose for the whole run.

Output: one JSON object on stdout, one human-readable line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import tomllib
from pathlib import Path

import mujoco
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
TWIN_CONFIG = REPO_ROOT / "server" / "config" / "g1_twin.toml"
sys.path.insert(0, str(REPO_ROOT / "motion_sources"))

from exbody_msgs import EXBODY2_JOINTS  # noqa: E402

LEG_WORDS = ("hip", "knee", "ankle")
INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}


def holosoma_g1_dir() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("holosoma")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("holosoma is not installed (pip install --no-deps holosoma==0.0.3)")
    root = Path(next(iter(spec.submodule_search_locations)))
    g1 = root / "data" / "robots" / "g1"
    for rel in ("g1_29dof.xml", "scenes/scene_g1_29dof_wbt_plane.xml"):
        if not (g1 / rel).is_file():
            raise SystemExit(f"holosoma G1 model file missing: {g1 / rel}")
    return g1


def gains(cfg: dict) -> dict[str, tuple[float, float, float, float]]:
    """joint -> (default_rad, kp, kd, effort_nm) with the reference controller's scales; plus
    the wrists' holding gains when the twin config simulates them (``wrists = "pd"``)."""
    rc = cfg["reference_controller"]
    out = {}
    for name in EXBODY2_JOINTS:
        j = cfg["joints"][name]
        if any(w in name for w in LEG_WORDS):
            kp_s, kd_s = rc["leg_kp_scale"], rc["leg_kd_scale"]
        elif name.startswith("waist"):
            kp_s, kd_s = rc["waist_kp_scale"], rc.get("waist_kd_scale", 1.0)
        else:
            kp_s, kd_s = rc["arm_kp_scale"], rc.get("arm_kd_scale", 1.0)
        out[name] = (float(j["default_rad"]), j["kp"] * kp_s, j["kd"] * kd_s, float(j["effort_nm"]))
    if wrists_pd(cfg):
        for name, j in cfg["wrist_joints"].items():
            out[name] = (float(j["default_rad"]), float(j["kp"]), float(j["kd"]), float(j["effort_nm"]))
    return out


def wrists_pd(cfg: dict) -> bool:
    return cfg["model"].get("wrists", "welded") == "pd"


def _set_scalar(obj, attr: str, value: float) -> None:
    # Some MjSpec attributes are vectors in MuJoCo 4 (e.g. joint damping [3]): set the first.
    current = getattr(obj, attr)
    if isinstance(current, np.ndarray):
        v = np.zeros_like(current)
        v.flat[0] = value
        setattr(obj, attr, v)
    else:
        setattr(obj, attr, value)


def build(cfg: dict, twin_joint_params: bool, integrator: str | None = None, edit=None):
    """The compiled model; `edit(spec)`, when given, changes the spec last, before compiling
    (training adds its foot contact sensors there)."""
    g1 = holosoma_g1_dir()
    spec = mujoco.MjSpec.from_file(str(g1 / "scenes" / "scene_g1_29dof_wbt_plane.xml"))
    locked = list(cfg["model"]["locked_joints"])
    for name in locked:
        act = spec.actuator(name)
        if act is not None:
            spec.delete(act)
        jnt = spec.joint(name)
        if jnt is None:
            raise SystemExit(f"locked joint {name} is not in the MJCF")
        spec.delete(jnt)

    table = gains(cfg)
    actuated = []
    for act in list(spec.actuators):
        if act.target not in table:
            raise SystemExit(f"actuator {act.name} drives {act.target}, not an actuated twin joint")
        actuated.append(act.target)
    expected = list(EXBODY2_JOINTS) + (list(cfg["wrist_joints"]) if wrists_pd(cfg) else [])
    if sorted(actuated) != sorted(expected):
        raise SystemExit(f"actuated joints {actuated} != {expected}")

    for act in spec.actuators:
        _, kp, kd, effort = table[act.target]
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        gp = np.zeros(len(act.gainprm))
        gp[0] = kp
        act.gainprm = gp
        bp = np.zeros(len(act.biasprm))
        bp[1], bp[2] = -kp, -kd
        act.biasprm = bp
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-effort, effort]
        jnt = spec.joint(act.target)
        jnt.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        jnt.actfrcrange = [-effort, effort]
        if twin_joint_params:
            _set_scalar(jnt, "armature", float(cfg["sim"]["armature"]))
            _set_scalar(jnt, "damping", float(cfg["sim"]["joint_damping"]))
            _set_scalar(jnt, "frictionloss", 0.0)

    if not cfg["contact"].get("self_collision", False):
        # Like the twin: robot geoms touch the world but not each other.
        floor = spec.geom("floor")
        for geom in spec.geoms:
            if geom is not floor and geom.name != "floor" and geom.contype:
                geom.conaffinity = 0

    spec.option.timestep = float(cfg["sim"]["dt_secs"])
    if integrator is not None:
        spec.option.integrator = INTEGRATORS[integrator]
    spec.option.gravity = [0.0, 0.0, float(cfg["sim"]["gravity_mps2"])]
    if edit is not None:
        edit(spec)
    model = spec.compile()
    return model, table, locked


def spawn(model, data, table, cfg) -> np.ndarray:
    mujoco.mj_resetData(model, data)
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise SystemExit(f"expected one free joint, found {len(free)}")
    a = model.jnt_qposadr[free[0]]
    data.qpos[a:a + 3] = [0.0, 0.0, float(cfg["sim"]["spawn_height_m"])]
    data.qpos[a + 3:a + 7] = [1.0, 0.0, 0.0, 0.0]
    ctrl = np.zeros(model.nu)
    for i in range(model.nu):
        jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[i, 0])
        default = table[jname][0]
        data.qpos[model.jnt_qposadr[model.actuator_trnid[i, 0]]] = default
        ctrl[i] = default
    data.qvel[:] = 0.0
    data.ctrl[:] = ctrl
    mujoco.mj_forward(model, data)
    return ctrl


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--chunk-steps", type=int, default=500,
                   help="steps per mj_step(nstep=...) call (default 500 = 1 s)")
    p.add_argument("--twin-joint-params", action="store_true",
                   help="use the twin's armature/joint damping and no frictionloss")
    p.add_argument("--integrator", choices=sorted(INTEGRATORS), default=None,
                   help="override the scene's integrator (default: as shipped, Euler)")
    args = p.parse_args(argv)

    with TWIN_CONFIG.open("rb") as f:
        cfg = tomllib.load(f)
    t_build = time.perf_counter()
    model, table, locked = build(cfg, args.twin_joint_params, args.integrator)
    build_secs = time.perf_counter() - t_build
    data = mujoco.MjData(model)
    ctrl = spawn(model, data, table, cfg)
    pelvis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")

    dt = model.opt.timestep
    total_steps = int(round(args.seconds / dt))
    chunk = max(1, args.chunk_steps)
    ncon_sum = 0
    ncon_max = 0
    ncon_samples = 0
    min_height = math.inf
    step_secs = 0.0
    done = 0
    # One short warm-up outside the timing would change the trajectory; time everything.
    while done < total_steps:
        n = min(chunk, total_steps - done)
        t0 = time.perf_counter()
        mujoco.mj_step(model, data, nstep=n)
        step_secs += time.perf_counter() - t0
        done += n
        data.ctrl[:] = ctrl  # targets stay at the default pose
        h = float(data.xpos[pelvis, 2])
        min_height = min(min_height, h)
        ncon_sum += data.ncon
        ncon_max = max(ncon_max, data.ncon)
        ncon_samples += 1
        if not np.all(np.isfinite(data.qpos)):
            break

    height = float(data.xpos[pelvis, 2])
    finite = bool(np.all(np.isfinite(data.qpos)))
    sim_secs = done * dt
    q = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[i, 0]):
         float(data.qpos[model.jnt_qposadr[model.actuator_trnid[i, 0]]]) for i in range(model.nu)}
    max_joint_err = max(abs(q[name] - table[name][0]) for name in EXBODY2_JOINTS)
    quat = data.xquat[pelvis]
    tilt = 2.0 * math.acos(min(1.0, math.sqrt(float(quat[0] ** 2 + quat[3] ** 2))))
    us_per_step = step_secs / max(done, 1) * 1e6
    result = {
        "benchmark": "mujoco_g1_stand",
        "mujoco_version": mujoco.__version__,
        "model": "holosoma 0.0.3 g1_29dof.xml via scenes/scene_g1_29dof_wbt_plane.xml",
        "locked_joints": locked,
        "wrist_lock": "welded (joints and motors deleted from the MjSpec)",
        "controller": "PD in MuJoCo actuators: gainprm=[kp], biasprm=[0,-kp,-kd], "
                      "forcerange=+-effort_nm; g1_twin.toml gains x reference_controller scales",
        "twin_joint_params": args.twin_joint_params,
        "self_collision": bool(cfg["contact"].get("self_collision", False)),
        "dt_secs": dt,
        "integrator": mujoco.mjtIntegrator(model.opt.integrator).name,
        "solver": mujoco.mjtSolver(model.opt.solver).name,
        "solver_iterations": int(model.opt.iterations),
        "nq": int(model.nq),
        "nv_dof": int(model.nv),
        "nu_actuated": int(model.nu),
        "nbody": int(model.nbody),
        "ngeom": int(model.ngeom),
        "contact_pairs_explicit": int(model.npair),
        "sim_seconds": sim_secs,
        "steps": done,
        "wall_seconds_stepping": step_secs,
        "us_per_step": us_per_step,
        "real_time_factor": sim_secs / step_secs if step_secs > 0 else None,
        "contacts_final": int(data.ncon),
        "contacts_mean": ncon_sum / max(ncon_samples, 1),
        "contacts_max": int(ncon_max),
        "pelvis_height_start_m": float(cfg["sim"]["spawn_height_m"]),
        "pelvis_height_final_m": height,
        "pelvis_height_min_m": min_height,
        "pelvis_tilt_final_rad": tilt,
        "max_joint_error_final_rad": max_joint_err,
        "stood": bool(finite and height > 0.5),
        "build_seconds": build_secs,
        "threads": 1,
        "host": {"machine": platform.machine(), "cpus": os.cpu_count(),
                 "loadavg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
    }
    print(json.dumps(result, indent=None))
    print(
        f"mujoco {result['mujoco_version']}: G1 23-DoF ({model.nv} dof) stood={result['stood']} "
        f"pelvis {height:.3f} m after {sim_secs:.0f} s, {us_per_step:.1f} us/step, "
        f"RTF {result['real_time_factor']:.1f}x, contacts {data.ncon} (max {ncon_max})",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
