//! The fidelity harness: the twin against MuJoCo on the same scenarios.

use super::*;

use exbody::fidelity::{self, MujocoSim, RapierSim, RunMetrics, Sim};

#[test]
fn fidelity_command_clip_section_and_verdict() {
    let text = std::fs::read_to_string(repo_root().join("policies/unitree_rl_lab_g1_29dof_velocity.toml")).expect("manifest");
    let m = exbody_policy::Manifest::from_toml(&text).expect("parses");
    // deploy.yaml's joystick ranges: vx [-0.5, 1], vy ±0.3, wz ±0.2.
    assert_eq!(fidelity::effective_command(&m, [0.0, 0.0, 0.5]), [0.0, 0.0, 0.2]);
    assert_eq!(fidelity::effective_command(&m, [2.0, -1.0, -0.1]), [1.0, -0.3, -0.1]);

    let run = |fell: bool, lin: f64, r: Option<f64>| RunMetrics {
        survived_secs: if fell { 3.0 } else { 20.0 },
        fell,
        lin_vel_err: lin,
        ref_joint_err: r,
        samples: 100,
        ..Default::default()
    };
    assert!(fidelity::verdict(&run(false, 0.12, None), &run(false, 0.10, None)).0);
    assert!(!fidelity::verdict(&run(false, 0.16, None), &run(false, 0.10, None)).0, "1.6x is beyond 1.5x");
    assert!(!fidelity::verdict(&run(false, 0.06, None), &run(false, 0.10, None)).0, "0.6x is below 1/1.5: two-sided");
    assert!(fidelity::verdict(&run(false, 0.07, None), &run(false, 0.10, None)).0, "0.7x is within");
    assert!(!fidelity::verdict(&run(true, 0.05, None), &run(false, 0.10, None)).0, "falls where MuJoCo survives");
    assert!(!fidelity::verdict(&run(false, 0.05, None), &run(true, 0.10, None)).0, "survives where MuJoCo falls");
    assert!(!fidelity::verdict(&run(true, 0.50, None), &run(true, 0.40, None)).0, "both fall: shows nothing");
    assert!(fidelity::verdict(&run(false, 0.001, None), &run(false, 0.0001, None)).0, "both near zero: absolute");
    assert!(fidelity::verdict(&run(false, 0.000, None), &run(false, 0.011, None)).0, "0.000 vs 0.011: within 0.02");
    assert!(!fidelity::verdict(&run(false, 0.019, None), &run(false, 0.0, None)).1.contains("= "), "no ratio of near-zero errors");
    // Tracking policies are judged on the reference joint error, not the velocity.
    assert!(fidelity::verdict(&run(false, 0.9, Some(0.08)), &run(false, 0.1, Some(0.07))).0);
    assert!(!fidelity::verdict(&run(false, 0.1, Some(0.2)), &run(false, 0.1, Some(0.1))).0);

    let dir = std::env::temp_dir().join(format!("exbody-fid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let md = dir.join("F.md");
    std::fs::write(&md, "# Title\n\nhand-written notes\n").expect("write");
    let section = |body: &str| format!("<!-- fidelity:p -->\n{body}\n<!-- /fidelity:p -->\n");
    fidelity::write_section(&md, "p", &section("first")).expect("append");
    fidelity::write_section(&md, "q", "<!-- fidelity:q -->\nother\n<!-- /fidelity:q -->\n").expect("append q");
    fidelity::write_section(&md, "p", &section("second")).expect("replace");
    let text = std::fs::read_to_string(&md).expect("read");
    assert!(text.starts_with("# Title\n\nhand-written notes\n"), "{text}");
    assert!(text.contains("second") && !text.contains("first"), "{text}");
    assert!(text.find("fidelity:p").unwrap() < text.find("fidelity:q").unwrap(), "replaced in place: {text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The same stand scenario in the twin and in MuJoCo: both stand with the stiff reference PD,
/// the harness measures what it should (no motion: tiny velocity error; samples after the
/// settle time only).
#[test]
fn fidelity_scenario_runs_in_both_simulators() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let mut pd = ReferencePd::from_config(&cfg);
    let initial = cfg.default_pose();
    let mut rapier = RapierSim::new(Arc::clone(&model), cfg.clone());
    let r = fidelity::run_scenario(&mut rapier, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("rapier");
    assert!(!r.fell, "{r:?}");
    assert_eq!(r.samples, 100, "3 s at 50 Hz minus the 1 s settle time");
    assert!(r.lin_vel_err < 0.05 && r.yaw_rate_err < 0.05, "standing still: {r:?}");
    assert!(r.tau_mean > 1.0 && r.tau_peak >= r.tau_mean, "PD holds the robot up: {r:?}");

    let mut mj = MujocoSim::spawn(&python(), Some("implicitfast"), cfg.clone()).expect("the MuJoCo peer starts");
    let m = fidelity::run_scenario(&mut mj, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("mujoco");
    assert!(!m.fell, "{m:?}");
    assert!(m.lin_vel_err < 0.05, "{m:?}");
    // Same robot, same PD: the mean torques agree within a factor 2.
    assert!((0.5..2.0).contains(&(r.tau_mean / m.tau_mean)), "rapier {} vs MuJoCo {}", r.tau_mean, m.tau_mean);
    // A second scenario on the same peer starts from a fresh reset.
    let m2 = fidelity::run_scenario(&mut mj, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("mujoco again");
    assert_eq!(m2.samples, m.samples);
    assert!((m2.tau_mean - m.tau_mean).abs() < 1e-9, "MuJoCo is deterministic from a reset");
    assert_eq!(mj.label(), "MuJoCo");
}

/// The ExBody2 teacher observes `keybody_diff`: the server wires the twin's key-body FK into
/// it, so no observation is built without robot keypoints (the student has no such term).
#[test]
fn teacher_policy_gets_robot_keypoints_from_the_twin() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let s = twin.sensors();
    let input = exbody_twin::ControlInput { sensors: &s, reference: None, velocity_cmd: [0.0; 3], base_height_cmd: None };

    let teacher = repo_root().join("policies/exbody2_teacher.toml");
    let mut bare = exbody::assets::load_policy(&teacher).expect("teacher");
    bare.act(&input);
    assert_eq!(bare.observation_stats().missing_robot_keypoints, 1, "unwired: keypoints missing");

    let mut wired = exbody::assets::load_policy(&teacher).expect("teacher");
    assert!(exbody::session::wire_keypoints(&mut wired, &model, &cfg).expect("wires"));
    for _ in 0..3 {
        wired.act(&input);
    }
    assert_eq!(wired.observation_stats().missing_robot_keypoints, 0);
    // The keybody_diff block differs from the unwired one (robot keypoints are not zeros).
    assert_ne!(wired.last_observation(), bare.last_observation());

    // The student reads the reference's key bodies: a frame without them (the built-in
    // program's) gets the forward kinematics of its own pose, not zeros.
    let student_manifest = repo_root().join("policies/exbody2_student.toml");
    let mut unwired = exbody::assets::load_policy(&student_manifest).expect("student");
    let mut student = exbody::assets::load_policy(&student_manifest).expect("student");
    assert!(exbody::session::wire_keypoints(&mut student, &model, &cfg).expect("wires"), "the student reads reference key bodies");
    let mut frame = samples::motion_frame();
    frame.keypoints_m = None;
    let input = exbody_twin::ControlInput { sensors: &s, reference: Some(&frame), velocity_cmd: [0.0; 3], base_height_cmd: None };
    student.act(&input);
    unwired.act(&input);
    let mut want = [0.0; 36];
    exbody_twin::KeypointFk::new(Arc::clone(&model)).expect("fk").compute(&exbody::eval::reference_sensors(&frame, &cfg), &mut want);
    // ref_keypoints_local: after 10 x 75 proprio and 23 reference joints
    let block = |p: &exbody_policy::OnnxPolicy| p.last_observation()[773..809].to_vec();
    let got = block(&student);
    assert!(want.iter().any(|v| v.abs() > 0.05), "a real pose has key bodies away from the pelvis");
    for (g, w) in got.iter().zip(want) {
        assert!((f64::from(*g) - w).abs() < 1e-5, "student ref key bodies {got:?} vs FK {want:?}");
    }
    assert!(block(&unwired).iter().all(|v| *v == 0.0), "unwired, a frame without key bodies reads zeros");
}

/// Observation layouts built by the engine on a state recorded by the demo
/// (`recordings/samples/demo.exrec`), against vectors computed here by hand from the same
/// recorded numbers: the Isaac Lab velocity layout (480, term-major, 5-step history) and the
/// ExBody2 student's proprioception (10 × 75, step-major) plus its reference joint block.
#[test]
fn observations_on_a_recorded_state_match_hand_computed_vectors() {
    use exbody_policy::{Manifest, ObservationBuilder, ObservationInput, ReferenceInput};
    use exbody_schema::{EXBODY2_JOINTS, G1_JOINTS_29};
    let rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    let cfg = TwinConfig::from_toml(&rec.header.twin_config_toml).expect("recorded config");
    let entry = &rec.ticks[200];
    let st = &entry.state;
    let arr = |v: &[f64]| -> [f64; 23] { std::array::from_fn(|i| v[i]) };
    let raw = exbody_twin::RawState {
        sim_time_secs: st.sim_time_secs,
        base_pos_m: st.base_pos_m,
        base_quat_wxyz: st.base_quat_wxyz,
        base_lin_vel_world_mps: st.base_lin_vel_mps,
        base_ang_vel_body_radps: st.base_ang_vel_radps,
        joint_pos_rad: arr(&st.joint_pos_rad),
        joint_vel_radps: arr(&st.joint_vel_radps),
        joint_torque_nm: arr(&st.joint_torque_nm),
        foot_contact: st.foot_contact,
        wrists: None,
    };
    let s = exbody_twin::Sensors::from_state(&raw, &cfg);
    // Gravity in the base frame by hand: -(third row of R)ᵀ for q = (w, x, y, z).
    let [w, x, y, z] = st.base_quat_wxyz;
    let g = [-2.0 * (x * z - w * y), -2.0 * (y * z + w * x), -(1.0 - 2.0 * (x * x + y * y))];
    let close = |a: &[f32], b: &[f64], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}: length");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((f64::from(*x) - y).abs() < 1e-5, "{what}[{i}]: engine {x} vs hand {y}");
        }
    };

    // Isaac Lab: policy joint i is URDF joint joint_ids_map[i] (deploy.yaml).
    let text = std::fs::read_to_string(repo_root().join("policies/unitree_rl_lab_g1_29dof_velocity.toml")).expect("manifest");
    let m = Manifest::from_toml(&text).expect("parses");
    const MAP: [usize; 29] = [0, 6, 12, 1, 7, 13, 2, 8, 14, 3, 9, 15, 22, 4, 10, 16, 23, 5, 11, 17, 24, 18, 25, 19, 26, 20, 27, 21, 28];
    let twin = |name: &str| EXBODY2_JOINTS.iter().position(|n| *n == name);
    let cmd = [entry.velocity_cmd[0].clamp(-0.5, 1.0), entry.velocity_cmd[1].clamp(-0.3, 0.3), entry.velocity_cmd[2].clamp(-0.2, 0.2)];
    let mut want = Vec::new();
    let mut push5 = |v: Vec<f64>| (0..5).for_each(|_| want.extend_from_slice(&v));
    push5(st.base_ang_vel_radps.iter().map(|v| 0.2 * v).collect());
    push5(g.to_vec());
    push5(cmd.to_vec());
    push5(MAP.iter().zip(&m.joints).map(|(u, j)| twin(G1_JOINTS_29[*u]).map_or(0.0, |t| st.joint_pos_rad[t] - j.default_rad)).collect());
    push5(MAP.iter().map(|u| twin(G1_JOINTS_29[*u]).map_or(0.0, |t| 0.05 * st.joint_vel_radps[t])).collect());
    push5(vec![0.0; 29]);
    let mut b = ObservationBuilder::new(&m);
    let a = vec![0.0f32; 29];
    let input = ObservationInput { sensors: &s, reference: ReferenceInput::None, velocity_cmd: entry.velocity_cmd, base_height_cmd: None, last_action: &a, robot_keypoints_local_m: None };
    close(b.build(&input), &want, "isaaclab on the recorded state");

    // ExBody2 student: 10 identical proprio steps (first build), then the reference joints.
    let text = std::fs::read_to_string(repo_root().join("policies/exbody2_student.toml")).expect("manifest");
    let m = Manifest::from_toml(&text).expect("parses");
    let reference = rec.ticks[..=200].iter().rev().find_map(|t| t.reference.clone()).expect("a reference by tick 200");
    let (roll, pitch, yaw) = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)).euler_angles();
    let mut step: Vec<f64> = (0..23).map(|i| st.joint_pos_rad[i] - m.joints[i].default_rad).collect();
    step.extend((0..23).map(|i| 0.05 * st.joint_vel_radps[i]));
    step.extend([0.0; 23]);
    step.extend(st.base_ang_vel_radps.iter().map(|v| 0.25 * v));
    step.extend([roll, pitch, yaw]);
    let want: Vec<f64> = (0..10).flat_map(|_| step.clone()).chain(reference.joint_pos_rad.iter().copied()).collect();
    let mut b = ObservationBuilder::new(&m);
    let a = vec![0.0f32; 23];
    let input = ObservationInput { sensors: &s, reference: ReferenceInput::Motion(&reference), velocity_cmd: [0.0; 3], base_height_cmd: None, last_action: &a, robot_keypoints_local_m: None };
    let obs = b.build(&input);
    assert_eq!(obs.len(), 819);
    close(&obs[..750 + 23], &want, "exbody2 student on the recorded state");
}

/// A controller with no stiffness: the twin collapses within about a second.
struct Limp(ReferencePd);

impl exbody_twin::Controller for Limp {
    fn name(&self) -> &str {
        "limp"
    }
    fn gains(&self) -> exbody_twin::Gains {
        exbody_twin::Gains { kp: [0.0; exbody_schema::ACTION_DIM], kd: [0.5; exbody_schema::ACTION_DIM] }
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.0.act(input)
    }
}

/// The harness says what happened: a policy that fails (NaN actions) is reported as failed at
/// its tick, not as a fall; a run that falls before the settle time has no error means; the
/// verdict fails both; nonsense durations are refused; the printed command has every flag.
#[test]
fn fidelity_reports_a_failed_policy_and_an_early_fall_as_such() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let mut nan = exbody::assets::load_policy(&repo_root().join("policies/test_models/nan_policy.toml")).expect("nan policy");
    let initial = nan.fallback_targets();
    let mut rapier = RapierSim::new(Arc::clone(&model), cfg.clone());
    // Its first input is the forward command: 0 in `stand`, so NaN from the first tick.
    let r = fidelity::run_scenario(&mut rapier, &mut nan, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("runs");
    let f = r.failure.clone().expect("reported as failed");
    assert!(f.starts_with("policy failed: non-finite actions at tick "), "{f}");
    assert!(!r.fell && r.samples == 0, "{r:?}");
    let ok = RunMetrics { survived_secs: 3.0, samples: 100, lin_vel_err: 0.1, ..Default::default() };
    let (pass, why) = fidelity::verdict(&r, &ok);
    assert!(!pass && why.contains("policy failed"), "{why}");

    let mut limp = Limp(ReferencePd::from_config(&cfg));
    let l = fidelity::run_scenario(&mut rapier, &mut limp, &cfg.default_pose(), [0.0; 3], [0.0; 3], 5.0, 3.0, cfg.control_hz()).expect("runs");
    assert!(l.fell && l.survived_secs < 3.0 && l.samples == 0, "falls before the settle time: {l:?}");
    let (pass, why) = fidelity::verdict(&l, &ok);
    assert!(!pass && why.contains("before the settle time"), "{why}");

    let args = |extra: &[&str]| {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            f: fidelity::FidelityArgs,
        }
        let mut argv = vec!["fidelity", "p.toml"];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).expect("parses").f
    };
    assert!(fidelity::check_args(&args(&["--seconds", "0"])).unwrap_err().to_string().contains("--seconds 0"));
    assert!(fidelity::check_args(&args(&["--seconds", "2", "--settle-secs", "2"])).is_err(), "no samples left");
    let a = args(&["--seconds", "4", "--scenario", "stand", "--wrists", "pd", "--no-mujoco", "--raw-commands"]);
    fidelity::check_args(&a).expect("fine");
    let line = fidelity::command_line(&a);
    for flag in ["p.toml", "--seconds 4", "--settle-secs 2", "--scenario stand", "--wrists pd", "--no-mujoco", "--raw-commands", "--mujoco-integrator implicitfast"] {
        assert!(line.contains(flag), "`{flag}` missing from `{line}`");
    }
}

/// A phase-based skill is checked by the skill scenario: chosen by its manifest's `[skill]`,
/// run for the skill's duration from standing (whatever `--seconds` says), ended when the
/// skill says its phase is over and reported so; the verdict passes a skill both simulators
/// complete without a fall, fails one that completes in one only.
#[test]
fn fidelity_runs_a_skill_to_the_end_of_its_phase() {
    let text = std::fs::read_to_string(repo_root().join("policies/unitree_rl_lab_g1_29dof_velocity.toml")).expect("manifest");
    let plain = exbody_policy::Manifest::from_toml(&text).expect("parses");
    let skill = exbody_policy::Manifest::from_toml(&format!("{text}\n[skill]\nduration_secs = 2.0\n")).expect("parses with a skill");
    let names = |m: &exbody_policy::Manifest| fidelity::default_scenarios(m).iter().map(|s| s.name).collect::<Vec<_>>();
    assert_eq!(names(&skill), ["skill"]);
    assert!(!names(&plain).contains(&"skill"));
    let sc = fidelity::SCENARIOS.iter().find(|s| s.name == "skill").expect("a skill scenario");
    assert_eq!(fidelity::scenario_secs(sc, &skill, 20.0), 3.0, "the skill's duration (and a second of margin), not --seconds");
    assert_eq!(fidelity::scenario_secs(sc, &plain, 20.0), 20.0);

    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let mut rapier = RapierSim::new(Arc::clone(&model), cfg.clone());
    let mut timed = Skill { inner: ReferencePd::from_config(&cfg), ticks: 0, length: 100 };
    let r = fidelity::run_scenario(&mut rapier, &mut timed, &cfg.default_pose(), [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("runs");
    assert_eq!(r.finished_secs, Some(2.0), "{r:?}");
    assert!(!r.fell && r.survived_secs == 2.0 && r.samples == 50, "{r:?}");
    // Over before the settle time: ends there too.
    let mut short = Skill { inner: ReferencePd::from_config(&cfg), ticks: 0, length: 10 };
    let r2 = fidelity::run_scenario(&mut rapier, &mut short, &cfg.default_pose(), [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("runs");
    assert_eq!((r2.finished_secs, r2.samples), (Some(0.2), 0));
    let (pass, why) = fidelity::verdict(&r, &r.clone());
    assert!(pass && why.contains("completes in both"), "{why}");
    let cut = RunMetrics { finished_secs: None, ..r.clone() };
    let (pass, why) = fidelity::verdict(&r, &cut);
    assert!(!pass && why.contains("one simulator only"), "{why}");
}

/// The direct comparison of two runs can fail: holosoma's walking policy at 0.5 m/s for 6 s in
/// the twin and in MuJoCo, once with the shipped twin and once with its feet made slippery
/// (friction 0.05, where it falls, and 0.3, where it walks). The slippery twin's trajectory
/// parts from MuJoCo's: its base ends more than twice as far from MuJoCo's as the shipped
/// twin's (3.4 cm, measured: 9.7 cm at 0.3), or it falls, which fails the verdict on its own.
#[test]
fn slippery_feet_in_the_twin_break_the_trajectory_agreement() {
    let manifest = repo_root().join("policies/holosoma_g1_29dof_loco_ppo.toml");
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let mut slippery = cfg.clone();
    let run = |sim: &mut dyn fidelity::Sim| {
        let mut policy = exbody::assets::load_policy(&manifest).expect("policy");
        let eff = fidelity::effective_command(policy.manifest(), [0.5, 0.0, 0.0]);
        let initial = policy.fallback_targets();
        fidelity::run_scenario(sim, &mut policy, &initial, [0.5, 0.0, 0.0], eff, 6.0, 1.0, cfg.control_hz()).expect("run")
    };
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let shipped = run(&mut RapierSim::new(Arc::clone(&model), cfg.clone()));
    let mut mj = MujocoSim::spawn(&python(), Some("implicitfast"), cfg.clone()).expect("the MuJoCo peer starts");
    let reference = run(&mut mj);
    assert!(!shipped.fell && !reference.fell, "the shipped twin and MuJoCo walk: {} / {}", shipped.survived_secs, reference.survived_secs);
    let good = fidelity::agreement(&shipped, &reference, cfg.control_hz()).expect("common ticks");
    eprintln!("shipped twin vs MuJoCo: {good:?}");
    assert!(good.secs > 5.9 && good.base_apart_end_m < 0.5, "{good:?}");
    for friction in [SLIPPERY, SLICK] {
        slippery.contact.friction = friction;
        let (slip_model, _, _) = exbody::session::load_model(&slippery, None).expect("model");
        let slip = run(&mut RapierSim::new(slip_model, slippery.clone()));
        let bad = fidelity::agreement(&slip, &reference, cfg.control_hz()).expect("common ticks");
        eprintln!("twin with friction {friction} vs MuJoCo: {bad:?} (fell: {})", slip.fell);
        if slip.fell {
            assert!(!fidelity::verdict(&slip, &reference).0, "a fall in the twin only must fail the verdict");
        } else {
            assert!(bad.base_apart_end_m > 2.0 * good.base_apart_end_m.max(0.025), "friction {friction}: {bad:?} vs shipped {good:?}");
        }
    }
}

/// Feet friction for the agreement test: one that takes the walk down, one it walks on.
const SLIPPERY: f64 = 0.05;
const SLICK: f64 = 0.3;
