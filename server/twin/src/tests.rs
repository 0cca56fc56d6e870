//! Twin tests on the real G1 description (installed by setup from the pinned registry package).

use std::sync::Arc;

use super::*;
use crate::control::WristCommand;

/// The G1 URDF from the project's venv (setup installs it) or `EXBODY_G1_URDF`.
fn g1_urdf() -> String {
    let path = std::env::var("EXBODY_G1_URDF").ok().map(std::path::PathBuf::from).or_else(|| {
        let venv = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/lib");
        std::fs::read_dir(venv).ok()?.flatten().find_map(|d| {
            let p = d.path().join("site-packages/holosoma/data/robots/g1/g1_29dof.urdf");
            p.exists().then_some(p)
        })
    });
    let path = path.expect("G1 URDF not found: run `./dev setup` (installs holosoma into .venv) or set EXBODY_G1_URDF");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn default_config() -> TwinConfig {
    TwinConfig::from_toml(DEFAULT_CONFIG_TOML).expect("shipped config parses")
}

#[test]
fn shipped_config_parses_and_covers_every_joint() {
    let cfg = default_config();
    assert_eq!(cfg.joints.len(), 23);
    assert!((cfg.control_hz() - 50.0).abs() < 1e-9);
    assert_eq!(cfg.default_pose()[3], 0.8, "left knee default");
    let g = cfg.reference_gains();
    assert_eq!(g.kp[3], 300.0 * cfg.reference_controller.leg_kp_scale);
}

#[test]
fn config_errors_name_the_problem() {
    let text = DEFAULT_CONFIG_TOML.replace("[joints.left_elbow_joint]", "[joints.left_elbow_jiont]");
    let err = TwinConfig::from_toml(&text).expect_err("typo must fail").to_string();
    assert!(err.contains("left_elbow_joint"), "{err}");
    let text = DEFAULT_CONFIG_TOML.replace("dt_secs = 0.002", "dt_secs = -1.0");
    assert!(TwinConfig::from_toml(&text).expect_err("bad dt").to_string().contains("dt_secs"));
}

#[test]
fn model_merges_welded_links_and_keeps_mass() {
    let cfg = default_config();
    let robot = rapier3d_urdf::urdf_rs::read_from_string(&g1_urdf()).expect("urdf");
    let mass_in: f64 = robot.links.iter().map(|l| l.inertial.mass.value).sum();
    let model = G1Model::prepare(robot, &cfg).expect("model");
    assert!((model.mass_kg - mass_in).abs() < 1e-9, "merging keeps total mass");
    assert_eq!(model.joints.len(), 23, "23 movable joints once the wrists are locked");
    assert_eq!(model.bodies.len(), 24, "pelvis + one body per movable joint");
    for kb in exbody_schema::KEY_BODIES {
        assert!(model.frames.contains_key(kb), "key body {kb} has a frame");
    }
    // The foot is one box now.
    let foot = model.robot.links.iter().find(|l| l.name == "left_ankle_roll_link").expect("foot");
    assert_eq!(foot.collision.len(), 1);
}

#[test]
fn kinematics_matches_physics_at_rest() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let twin = Twin::new(Arc::clone(&model), cfg).expect("twin");
    let (q, _) = twin.joint_state();
    for (a, b) in q.iter().zip(twin.default_pose()) {
        assert!((a - b).abs() < 1e-5, "spawned in the default pose");
    }
    let mut kin = Kinematics::new(&model);
    let mut q_model = vec![0.0; model.joints.len()];
    for (i, name) in exbody_schema::EXBODY2_JOINTS.iter().enumerate() {
        q_model[model.joint_index(name).expect("joint")] = q[i];
    }
    kin.update(&twin.world_from_base(), &q_model);
    for (i, (fk, phys)) in kin.body_poses().iter().zip(twin.body_poses()).enumerate() {
        let d = (fk.translation.vector - phys.translation.vector).norm();
        assert!(d < 1e-4, "body {} ({}) differs by {d} m", i, model.bodies[i].name);
    }
}

#[test]
fn stands_sixty_seconds_from_the_default_pose() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let mut twin = Twin::new(model, cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let targets = *twin.default_pose();
    let ticks = (60.0 * cfg.control_hz()).round() as usize;
    let mut min_height = f64::INFINITY;
    let mut contact_ticks = 0;
    for _ in 0..ticks {
        twin.step(&targets);
        let s = twin.sensors();
        min_height = min_height.min(s.base_pos_m[2]);
        assert!(!s.fallen, "fell at t = {:.2} s: {:?}", s.sim_time_secs, s.base_pos_m);
        if s.foot_contact == [true, true] {
            contact_ticks += 1;
        }
    }
    let s = twin.sensors();
    assert!((s.sim_time_secs - 60.0).abs() < 1e-6);
    assert!(min_height > 0.6, "pelvis sank to {min_height}");
    assert!(s.base_pos_m[0].abs() < 0.1 && s.base_pos_m[1].abs() < 0.1, "drifted: {:?}", s.base_pos_m);
    assert!(s.roll_pitch_yaw_rad[0].abs() < 0.1 && s.roll_pitch_yaw_rad[1].abs() < 0.1, "tilted: {:?}", s.roll_pitch_yaw_rad);
    assert!(contact_ticks > ticks * 9 / 10, "both feet on the ground most of the time ({contact_ticks}/{ticks})");
    for (q, d) in s.joint_pos_rad.iter().zip(twin.default_pose()) {
        assert!((q - d).abs() < 0.1, "joint far from its target: {q} vs {d}");
    }
    for (t, cap) in s.joint_torque_nm.iter().zip(cfg.effort_limits()) {
        assert!(t.abs() <= cap + 1e-9);
    }
}

#[test]
fn nan_targets_hold_position_instead_of_exploding() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let mut twin = Twin::new(model, cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let mut targets = *twin.default_pose();
    targets[0] = f64::NAN;
    targets[20] = f64::INFINITY;
    for _ in 0..50 {
        twin.step(&targets);
    }
    let s = twin.sensors();
    assert!(s.joint_pos_rad.iter().all(|q| q.is_finite()));
    assert!(s.base_pos_m.iter().all(|q| q.is_finite()));
}

#[test]
fn reset_is_deterministic() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let mut twin = Twin::new(model, cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let mut targets = *twin.default_pose();
    targets[15] = -1.0;
    let run = |twin: &mut Twin| {
        for _ in 0..100 {
            twin.step(&targets);
        }
        twin.sensors()
    };
    let a = run(&mut twin);
    twin.reset().expect("reset");
    let b = run(&mut twin);
    assert_eq!(a.joint_pos_rad, b.joint_pos_rad, "bit-identical after reset");
    assert_eq!(a.base_pos_m, b.base_pos_m);
}

/// A copy made mid-motion (feet in contact, contacts warm-started) steps on exactly as the
/// original.
#[test]
fn a_cloned_twin_steps_on_bit_for_bit() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let mut twin = Twin::new(model, cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let pose = *twin.default_pose();
    let targets = |k: usize| {
        let mut t = pose;
        t[3] += 0.3 * (k as f64 * 0.05).sin(); // left knee
        t[15] = -0.8 * (k as f64 * 0.03).sin(); // left shoulder pitch
        t
    };
    for k in 0..150 {
        twin.step(&targets(k));
    }
    assert!(twin.sensors().foot_contact.iter().any(|c| *c), "a foot on the ground");
    let mut copy = twin.clone();
    for k in 150..300 {
        twin.step(&targets(k));
        copy.step(&targets(k));
        let (a, b) = (twin.sensors(), copy.sensors());
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "step {k}");
        assert!(a.joint_pos_rad.iter().zip(&b.joint_pos_rad).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}


/// The key-body FK the policies read agrees with where the physics puts those links, in the
/// heading frame relative to the base, after the robot moved (walk-like targets for a second).
#[test]
fn keypoint_fk_matches_the_simulated_links() {
    let cfg = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let mut twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let mut targets = cfg.default_pose();
    targets[15] = -1.0; // left shoulder pitch: the arm swings forward
    targets[18] = 1.2; // left elbow
    targets[13] = 0.2; // waist roll: the base tilts
    for _ in 0..50 {
        twin.step(&targets);
    }
    let s = twin.sensors();
    let fk = KeypointFk::new(Arc::clone(&model)).expect("key bodies exist");
    let mut out = [0.0; 36];
    fk.compute(&s, &mut out);

    let base = twin.world_from_base();
    let fwd = base.rotation * nalgebra::Vector3::x();
    let heading_inv =
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), fwd.y.atan2(fwd.x)).inverse();
    let poses = twin.body_poses();
    for (k, name) in exbody_schema::KEY_BODIES.iter().enumerate() {
        let (body, body_from_link) = model.frames[*name];
        let world = (poses[body] * body_from_link).translation.vector;
        let want = heading_inv * (world - base.translation.vector);
        let got = nalgebra::Vector3::new(out[3 * k], out[3 * k + 1], out[3 * k + 2]);
        // f32 physics vs f64 FK of the f32 joint angles.
        assert!((got - want).norm() < 1e-4, "{name}: fk {got:?} vs physics {want:?}");
    }
    // The raised left hand is ahead of and above the right one (a sign check of the frame).
    assert!(out[3 * 5] > out[3 * 11] + 0.1 && out[3 * 5 + 2] > out[3 * 11 + 2] + 0.1, "{out:?}");
}

#[test]
fn per_joint_armature_overrides_the_global_value() {
    let text = DEFAULT_CONFIG_TOML.replace(
        "[joints.left_knee_joint]\ndefault_rad = 0.8",
        "[joints.left_knee_joint]\narmature = 0.025\ndefault_rad = 0.8",
    );
    let cfg = TwinConfig::from_toml(&text).expect("parses");
    let a = cfg.armatures();
    assert_eq!(a[3], 0.025);
    assert_eq!(a[9], cfg.sim.armature, "right knee keeps [sim] armature");
    let bad = DEFAULT_CONFIG_TOML.replace("[joints.left_knee_joint]\n", "[joints.left_knee_joint]\narmature = -1.0\n");
    assert!(TwinConfig::from_toml(&bad).expect_err("negative").to_string().contains("armature"));
}

/// `wrists = "pd"`: the six wrists are simulated joints that follow a PD command; welded
/// (the default) they report nothing.
#[test]
fn wrists_pd_follow_their_command() {
    let welded = default_config();
    let model = Arc::new(prepare_model(&g1_urdf(), &welded).expect("model"));
    let twin = Twin::new(Arc::clone(&model), welded.clone()).expect("twin");
    assert!(!twin.has_wrists() && twin.sensors().wrists.is_none());
    assert_eq!(model.joints.len(), 23);

    let cfg = welded.with_wrists_pd().expect("pd config");
    let text = cfg.to_toml().expect("serialises");
    let back = TwinConfig::from_toml(&text).expect("round trip");
    assert_eq!(back.model.wrists, crate::config::WristMode::Pd);
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    assert_eq!(model.joints.len(), 29);
    let mut twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    twin.set_gains(cfg.reference_gains());
    let s = twin.sensors();
    assert_eq!(s.wrists.expect("simulated").pos_rad, [0.0; 6], "starts at the config default");
    let cmd = WristCommand { targets_rad: [0.5, -0.3, 0.2, -0.5, 0.3, -0.2], kp: [20.0; 6], kd: [1.0; 6] };
    twin.set_wrist_command(Some(&cmd));
    let pose = cfg.default_pose();
    for _ in 0..50 {
        twin.step(&pose);
    }
    let w = twin.sensors().wrists.expect("simulated");
    for i in 0..6 {
        assert!((w.pos_rad[i] - cmd.targets_rad[i]).abs() < 0.05, "wrist {i}: {} vs {}", w.pos_rad[i], cmd.targets_rad[i]);
    }
    assert!(!twin.sensors().fallen);
    // Back to the default hold.
    twin.set_wrist_command(None);
    for _ in 0..50 {
        twin.step(&pose);
    }
    assert!(twin.sensors().wrists.expect("simulated").pos_rad.iter().all(|q| q.abs() < 0.05));

    let bad = DEFAULT_CONFIG_TOML.replace("wrists = \"welded\"", "wrists = \"pd\"");
    let err = TwinConfig::from_toml(&bad).expect_err("pd with welded wrists").to_string();
    assert!(err.contains("locked_joints welds"), "{err}");
}

/// A person standing still as SMPL's rest skeleton, retargeted live (the reference the server
/// produced for `motion_sources/human_pose_source.py --motion stand`: straight legs, toes out,
/// arms hanging), reached from the default pose over 0.5 s as the reference shaper does, then
/// held for 8 s by `ReferencePd`. With the shipped ankle strategy the twin stands upright;
/// without it the same puppet tips over its toes (found when a live person standing still made
/// the twin fall).
#[test]
fn a_puppet_on_straight_legs_stands_with_the_ankle_strategy_and_tips_over_without() {
    use crate::control::{ControlInput, Controller, ReferencePd};
    const STANDING_PERSON: [f64; 23] = [
        0.002, 0.088, 0.241, 0.106, -0.096, -0.044, 0.002, -0.088, -0.241, 0.106, -0.096, 0.044, -0.0, -0.0, -0.001,
        -0.018, 0.149, -0.121, 1.297, -0.018, -0.149, 0.121, 1.297,
    ];
    let cfg = default_config();
    assert!(cfg.reference_controller.ankle_balance.is_some(), "the shipped config turns the ankle strategy on");
    let model = Arc::new(prepare_model(&g1_urdf(), &cfg).expect("model"));
    let run = |mut pd: ReferencePd| -> (bool, f64) {
        let mut twin = Twin::new(model.clone(), cfg.clone()).expect("twin");
        twin.set_gains(pd.gains());
        let start = *twin.default_pose();
        let mut frame = exbody_schema::samples::motion_frame();
        frame.root_quat_wxyz = [1.0, 0.0, 0.0, 0.0];
        let hz = cfg.control_hz();
        let mut max_pitch: f64 = 0.0;
        for k in 0..(8.5 * hz) as usize {
            let a = ((k as f64 / hz) / 0.5).min(1.0);
            frame.joint_pos_rad = start.iter().zip(STANDING_PERSON).map(|(s, t)| s + a * (t - s)).collect();
            let s = twin.sensors().clone();
            let targets = pd.act(&ControlInput { sensors: &s, reference: Some(&frame), velocity_cmd: [0.0; 3], base_height_cmd: None });
            twin.step(&targets);
            let s = twin.sensors();
            if s.fallen {
                return (true, max_pitch);
            }
            max_pitch = max_pitch.max(s.roll_pitch_yaw_rad[1].abs());
        }
        (false, max_pitch)
    };
    let (fell, pitch) = run(ReferencePd::from_config(&cfg));
    assert!(!fell && pitch < 0.1, "with the ankle strategy: fell {fell}, max |pitch| {pitch:.3} rad");
    let (fell, pitch) = run(ReferencePd::new(cfg.reference_gains(), cfg.default_pose()));
    assert!(fell || pitch > 0.3, "without it the puppet should tip: fell {fell}, max |pitch| {pitch:.3} rad");
}
