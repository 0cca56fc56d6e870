//! Retargeting tests on the real G1 and real shared clips, plus a synthetic round trip where
//! the "human" is the G1 itself.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS, Message};

use super::*;
use crate::canon::{Canon, CanonicalMap};
use crate::human::{HumanPositions, SourceFormat};
use crate::import::cmu::{CMU_FPS, parse_amc, parse_asf};
use crate::import::deepmimic::{parse_deepmimic_character, parse_deepmimic_motion};
use crate::labels::Label;
use crate::test_support::{g1_model, g1_urdf, shared_text};

use super::model::{FkState, key};

fn cmu(subject: &str, clip: &str) -> Option<HumanPositions> {
    let asf = shared_text(&format!("data/mocap/cmu/amc/{subject}/{subject}.asf"), "CMU skeleton")?;
    let amc = shared_text(&format!("data/mocap/cmu/amc/{subject}/{clip}.amc"), "CMU clip")?;
    let asf = parse_asf(&asf, &format!("{subject}.asf")).expect("asf");
    Some(parse_amc(&amc, &asf, &format!("{clip}.amc"), CMU_FPS).expect("amc").to_positions())
}

fn deepmimic(name: &str) -> Option<HumanPositions> {
    let c = shared_text("data/mocap/deepmimic/character_humanoid3d.txt", "DeepMimic character")?;
    let m = shared_text(&format!("data/mocap/deepmimic/humanoid3d_{name}.txt"), "DeepMimic clip")?;
    let c = parse_deepmimic_character(&c, "character").expect("character");
    Some(parse_deepmimic_motion(&m, &c, &format!("humanoid3d_{name}.txt")).expect("motion").to_positions())
}

fn info(name: &str, label: Label) -> ClipInfo {
    ClipInfo { name: name.into(), label, source_file: format!("{name}.src") }
}

/// Checks every frame is finite and within the joint limits; returns the metrics.
fn check_clip(clip: &RetargetedClip, reference: &Reference) -> ClipMetrics {
    let model = g1_model();
    for (i, f) in clip.frames.iter().enumerate() {
        for v in f.value_groups().iter().flat_map(|(_, g)| g.iter()) {
            assert!(v.is_finite(), "{} frame {i}: {f:?}", clip.name);
        }
        for (q, (lo, hi)) in f.joint_pos_rad.iter().zip(model.limits()) {
            assert!(*q >= lo && *q <= hi, "{} frame {i}: {q} outside [{lo}, {hi}]", clip.name);
        }
        let msg = f.to_motion_frame("test", i as u64, i as f64 / clip.fps, Some(clip.label));
        msg.validate().unwrap_or_else(|e| panic!("{} frame {i}: {e}", clip.name));
    }
    // The robot starts at x = y = 0 facing +X.
    let f0 = &clip.frames[0];
    assert!(f0.root_pos_m[0].abs() < 1e-9 && f0.root_pos_m[1].abs() < 1e-9, "{:?}", f0.root_pos_m);
    let x = f0.root_pose().rotation * Vector3::x();
    assert!(x.y.atan2(x.x).abs() < 1e-9, "heading at frame 0: {x:?}");
    let m = metrics::evaluate(g1_model(), clip, reference);
    assert_eq!(m.joint_limit_violations, 0);
    m
}

#[test]
fn model_matches_the_twin_kinematics() {
    let twin_cfg = exbody_control::TwinConfig::from_toml(exbody_control::DEFAULT_CONFIG_TOML).expect("config");
    let twin_model = exbody_control::prepare_model(&g1_urdf(), &twin_cfg).expect("twin model");
    let model = g1_model();
    let p = &model.proportions;
    eprintln!("G1 proportions: {p:?}; sole {:?}", model.soles[0]);
    assert!((0.28..0.34).contains(&p.thigh_m) && (0.28..0.34).contains(&p.shank_m), "{p:?}");
    // The sole box bottom is 35 mm below the ankle roll joint (the foot cylinders' lowest point).
    assert!((p.ankle_height_m - 0.035).abs() < 1e-3, "{}", p.ankle_height_m);
    let mut rng = crate::test_support::Rng::new(5);
    let mut kin = exbody_control::Kinematics::new(&twin_model);
    let mut fk = FkState::default();
    for _ in 0..20 {
        let q: [f64; ACTION_DIM] =
            std::array::from_fn(|i| rng.uniform(model.joints[i].lower_rad, model.joints[i].upper_rad));
        let root = Isometry3::from_parts(
            Translation3::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(0.5, 1.0)),
            UnitQuaternion::from_euler_angles(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0)),
        );
        let mut q_twin = vec![0.0; twin_model.joints.len()];
        for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
            q_twin[twin_model.joint_index(name).expect("joint")] = q[i];
        }
        kin.update(&root, &q_twin);
        model.forward(&root, &q, &mut fk);
        for (k, name) in exbody_schema::KEY_BODIES.iter().enumerate() {
            let twin = kin.frame(name).expect("frame").translation.vector;
            assert!((twin - fk.key_position(model, k)).norm() < 1e-12, "{name}");
        }
    }
}

#[test]
fn cmu_walk_meets_the_targets() {
    let Some(h) = cmu("02", "02_01") else { return };
    let map = h.canonical();
    let (clip, reference, m) =
        metrics::retarget_and_evaluate(g1_model(), &h, &map, &info("02_01", Label::Walk), &RetargetConfig::default())
            .expect("retarget");
    eprintln!("02_01: {m:?}; leg scale {:.3}, height offset {:.3} m", reference.leg_scale, reference.height_offset_m);
    assert_eq!(clip.fps, 50.0);
    assert_eq!(clip.retarget_version, RETARGET_VERSION);
    let expected = ((h.num_frames() - 1) as f64 / h.fps * 50.0).floor() as usize + 1;
    assert_eq!(clip.frames.len(), expected);
    let m2 = check_clip(&clip, &reference);
    assert_eq!(m2.key_body_error_m, m.key_body_error_m);
    assert!(m.key_body_error_m < 0.05, "key-body error {} m", m.key_body_error_m);
    assert!(m.foot_height_error_m < 0.01, "foot height error {} m", m.foot_height_error_m);
    assert!(m.foot_penetration_max_m < 0.01, "penetration {} m", m.foot_penetration_max_m);
    assert!(m.foot_skating_mps < 0.05, "skating {} m/s", m.foot_skating_mps);
    // Both feet touch the ground during a walk, alternately.
    let left = clip.frames.iter().filter(|f| f.contact[0]).count();
    let right = clip.frames.iter().filter(|f| f.contact[1]).count();
    let flight = clip.frames.iter().filter(|f| !f.contact[0] && !f.contact[1]).count();
    eprintln!("contacts: left {left}, right {right}, neither {flight} of {}", clip.frames.len());
    assert!(left > clip.frames.len() / 4 && right > clip.frames.len() / 4);
    // It walks forward along +X, upright, at walking speed in the heading frame.
    let last = clip.frames.last().expect("frames");
    assert!(last.root_pos_m[0] > 1.0, "walked {:?}", last.root_pos_m);
    let mean_vx = clip.frames.iter().map(|f| f.root_lin_vel_local_mps[0]).sum::<f64>() / clip.frames.len() as f64;
    assert!((0.4..2.0).contains(&mean_vx), "forward speed {mean_vx}");
    for f in &clip.frames {
        let z = f.root_pose().rotation * Vector3::z();
        assert!(z.z > 0.85, "pelvis upright: {z:?}");
        assert!((0.6..0.85).contains(&f.root_pos_m[2]), "pelvis height {}", f.root_pos_m[2]);
    }
    if !cfg!(debug_assertions) {
        assert!(m.frames_per_sec > 1000.0, "{} frames/s", m.frames_per_sec);
    }
}

#[test]
fn deepmimic_walk_and_cartwheel_retarget() {
    let Some(walk) = deepmimic("walk") else { return };
    let cfg = RetargetConfig::default();
    let map = walk.canonical();
    assert!(map.get(Canon::LeftFoot).is_none() && map.get(Canon::Spine).is_none(), "no toes nor spine");
    let (clip, reference, m) =
        metrics::retarget_and_evaluate(g1_model(), &walk, &map, &info("walk", Label::Walk), &cfg).expect("walk");
    eprintln!("DeepMimic walk: {m:?}");
    check_clip(&clip, &reference);
    assert!(m.key_body_error_m < 0.05, "{}", m.key_body_error_m);
    assert!(m.foot_height_error_m < 0.01, "{}", m.foot_height_error_m);
    assert!(m.contact_foot_frames > clip.frames.len() / 2);

    let Some(cart) = deepmimic("cartwheel") else { return };
    let (clip, reference, m) = metrics::retarget_and_evaluate(
        g1_model(),
        &cart,
        &cart.canonical(),
        &info("cartwheel", Label::Acrobatic),
        &cfg,
    )
    .expect("cartwheel");
    eprintln!("DeepMimic cartwheel: {m:?}");
    check_clip(&clip, &reference);
    assert!(m.key_body_error_m < 0.1, "{}", m.key_body_error_m);
}

#[test]
fn live_retargeter_matches_the_batch_result() {
    let Some(h) = cmu("02", "02_01") else { return };
    let map = h.canonical();
    let cfg = RetargetConfig::default();
    let (batch, reference) =
        retarget_clip_with_reference(g1_model(), &h, &map, &info("02_01", Label::Walk), &cfg).expect("batch");
    let resampled = resample_positions(&h, cfg.out_fps).expect("resample");
    assert_eq!(resampled.num_frames(), batch.frames.len());
    let mut live = Retargeter::new(g1_model(), map, cfg.out_fps, cfg.clone()).expect("live");
    let mut live_reference = reference.clone();
    live_reference.keypoints_m.clear();
    let mut frames = Vec::new();
    for f in &resampled.positions_m {
        frames.push(live.push(f).expect("push"));
        live_reference.keypoints_m.push(live.reference_keypoints());
    }
    assert_eq!(live.frames(), frames.len());
    let n = frames.len() as f64;
    let (mut dq, mut dk, mut agree) = (0.0, 0.0, 0usize);
    for (a, b) in batch.frames.iter().zip(&frames) {
        dq += a.joint_pos_rad.iter().zip(&b.joint_pos_rad).map(|(x, y)| (x - y).abs()).sum::<f64>() / ACTION_DIM as f64;
        dk += a
            .keypoints_local_m
            .iter()
            .zip(&b.keypoints_local_m)
            .map(|(x, y)| (Vector3::from(*x) - Vector3::from(*y)).norm())
            .sum::<f64>()
            / 12.0;
        agree += (0..2).filter(|s| a.contact[*s] == b.contact[*s]).count();
    }
    let (dq, dk, agree) = (dq / n, dk / n, agree as f64 / (2.0 * n));

    let live_clip = RetargetedClip { frames, ..batch.clone() };
    let m = check_clip(&live_clip, &live_reference);
    eprintln!("live vs batch: mean |dq| {dq:.4} rad, key bodies {dk:.4} m, contacts agree {agree:.3}; live {m:?}");
    assert!(m.key_body_error_m < 0.05, "live key-body error {} m", m.key_body_error_m);
    assert!(dq < 0.08, "joints differ by {dq} rad on average");
    assert!(dk < 0.03, "local key bodies differ by {dk} m on average");
    assert!(agree > 0.85, "contacts agree on {agree}");
    assert!(m.foot_height_error_m < 0.01 && m.foot_skating_mps < 0.05, "{m:?}");
    // A reset starts over: the same first frame again.
    live.reset();
    let again = live.push(&resampled.positions_m[0]).expect("push");
    assert_eq!(again.joint_pos_rad, live_clip.frames[0].joint_pos_rad);
}

/// Joint trajectory of the synthetic test: smooth, in-range motions; ankle
/// roll stays 0 (a position-only foot, ankle + toe, cannot show it), elbows stay bent (a
/// straight arm hides the shoulder yaw).
fn synthetic_q(t: f64) -> [f64; ACTION_DIM] {
    let s = |f: f64, p: f64| (std::f64::consts::TAU * f * t + p).sin();
    let mut q = [0.0; ACTION_DIM];
    for (side, base) in [(0.0, 0usize), (1.0, 6)] {
        let ph = side * std::f64::consts::PI;
        // Hip pitch is the same on both sides: the G1's hip roll links swing about the pitch
        // axes, so unequal pitches would tilt the hip line that the pelvis frame is built from
        // (a human's hip joints are fixed to the pelvis; this "human" would not be).
        q[base] = -0.3 + 0.5 * s(0.7, 0.0);
        q[base + 1] = if side == 0.0 { 0.15 + 0.1 * s(0.4, 0.3) } else { -0.15 - 0.1 * s(0.4, 0.3) }; // hip roll (outward)
        q[base + 2] = 0.3 * s(0.3, ph + 1.0); // hip yaw
        q[base + 3] = 0.9 + 0.5 * s(0.7, ph + 0.5); // knee
        q[base + 4] = -0.2 + 0.25 * s(0.5, ph); // ankle pitch
    }
    q[12] = 0.4 * s(0.2, 0.0);
    q[13] = 0.15 * s(0.3, 1.0);
    q[14] = 0.2 * s(0.25, 2.0);
    for (side, base) in [(0.0, 15usize), (1.0, 19)] {
        let sign = if side == 0.0 { 1.0 } else { -1.0 };
        q[base] = -0.6 + 0.7 * s(0.35, side);
        q[base + 1] = sign * (0.4 + 0.3 * s(0.3, side + 0.5));
        q[base + 2] = sign * 0.5 * s(0.25, side);
        q[base + 3] = 0.4 + 0.4 * s(0.4, side + 1.0);
    }
    q
}

/// The G1 seen as a position-only "human": canonical points on its links.
fn synthetic_clip(
    seconds: f64,
    fps: f64,
) -> (HumanPositions, CanonicalMap, Vec<[f64; ACTION_DIM]>, Vec<Isometry3<f64>>) {
    let model = g1_model();
    let mut fk = FkState::default();
    let names = [
        (Canon::Pelvis, "pelvis"),
        (Canon::Spine, "spine"),
        (Canon::Chest, "chest"),
        (Canon::Neck, "neck"),
        (Canon::LeftHip, "left_hip"),
        (Canon::LeftKnee, "left_knee"),
        (Canon::LeftAnkle, "left_ankle"),
        (Canon::LeftFoot, "left_toe"),
        (Canon::RightHip, "right_hip"),
        (Canon::RightKnee, "right_knee"),
        (Canon::RightAnkle, "right_ankle"),
        (Canon::RightFoot, "right_toe"),
        (Canon::LeftShoulder, "left_shoulder"),
        (Canon::LeftElbow, "left_elbow"),
        (Canon::LeftWrist, "left_wrist"),
        (Canon::RightShoulder, "right_shoulder"),
        (Canon::RightElbow, "right_elbow"),
        (Canon::RightWrist, "right_wrist"),
    ];
    let mut map = CanonicalMap::default();
    for (i, (c, _)) in names.iter().enumerate() {
        map.set(*c, Some(i));
    }
    let n = (seconds * fps) as usize;
    let (mut frames, mut qs, mut roots) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let t = i as f64 / fps;
        let q = synthetic_q(t);
        let yaw = 0.3 + 0.4 * t;
        let root = Isometry3::from_parts(
            Translation3::new(2.0 + 0.5 * t, -1.0 + 0.1 * t, 0.7 + 0.03 * (3.0 * t).sin()),
            UnitQuaternion::from_euler_angles(0.05 * (2.0 * t).sin(), 0.1 + 0.05 * t.sin(), yaw),
        );
        model.forward(&root, &q, &mut fk);
        let on = |body: usize, p: Vector3<f64>| fk.world_from_body[body].transform_point(&Point3::from(p)).coords;
        let k = fk.key_positions(model);
        let ankle = |side: usize| model.key_bodies[key::ANKLES[side]].0;
        let points = [
            root.translation.vector,
            on(0, Vector3::new(0.0, 0.0, 0.1)),
            on(model.torso_body, Vector3::new(0.0, 0.0, 0.1)),
            on(model.torso_body, Vector3::new(0.0, 0.0, 0.35)),
            k[key::LEFT_HIP],
            k[key::LEFT_KNEE],
            k[key::LEFT_ANKLE],
            on(ankle(0), Vector3::new(0.12, 0.0, 0.0)),
            k[key::RIGHT_HIP],
            k[key::RIGHT_KNEE],
            k[key::RIGHT_ANKLE],
            on(ankle(1), Vector3::new(0.12, 0.0, 0.0)),
            k[key::LEFT_SHOULDER],
            k[key::LEFT_ELBOW],
            k[key::LEFT_HAND],
            k[key::RIGHT_SHOULDER],
            k[key::RIGHT_ELBOW],
            k[key::RIGHT_HAND],
        ];
        frames.push(points.iter().map(|p| [p.x, p.y, p.z]).collect());
        qs.push(q);
        roots.push(root);
    }
    let h = HumanPositions {
        name: "g1_synthetic".into(),
        fps,
        format: SourceFormat::Smpl,
        joint_names: names.iter().map(|(_, n)| (*n).to_owned()).collect(),
        parents: vec![None; names.len()],
        positions_m: frames,
    };
    (h, map, qs, roots)
}

#[test]
fn the_g1_as_its_own_human_recovers_its_joint_angles() {
    let (h, map, qs, roots) = synthetic_clip(4.0, 50.0);
    let cfg = RetargetConfig {
        ground: false,
        lock_contacts: false,
        smoothing_sigma_frames: 0.0,
        foot_rest_pitch_rad: Some(0.0),
        ..RetargetConfig::default()
    };
    let (clip, reference, m) =
        metrics::retarget_and_evaluate(g1_model(), &h, &map, &info("g1", Label::Other), &cfg).expect("retarget");
    eprintln!("synthetic: {m:?}; leg scale {}", reference.leg_scale);
    assert_eq!(clip.frames.len(), qs.len());
    assert!((reference.leg_scale - 1.0).abs() < 0.01, "{}", reference.leg_scale);
    assert!(m.key_body_error_m < 0.01, "key bodies {} m", m.key_body_error_m);
    let mut err = [0.0; ACTION_DIM];
    for (f, q) in clip.frames.iter().zip(&qs) {
        for j in 0..ACTION_DIM {
            err[j] += (f.joint_pos_rad[j] - q[j]).abs() / qs.len() as f64;
        }
    }
    for (j, e) in err.iter().enumerate() {
        eprintln!("{:28} mean |error| {e:.4} rad", EXBODY2_JOINTS[j]);
    }
    let mean = err.iter().sum::<f64>() / ACTION_DIM as f64;
    assert!(mean < 0.03, "mean joint error {mean} rad");
    let worst = err.iter().copied().fold(0.0, f64::max);
    assert!(worst < 0.1, "worst joint error {worst} rad");
    // The pelvis pose comes back too, up to the first-frame alignment.
    let align = roots[0];
    let yaw0 = (align.rotation * Vector3::x()).y.atan2((align.rotation * Vector3::x()).x);
    let undo = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw0);
    for (f, root) in clip.frames.iter().zip(&roots) {
        let expected = undo * root.rotation;
        let got = f.root_pose().rotation;
        assert!(got.angle_to(&expected) < 0.05, "pelvis orientation off by {} rad", got.angle_to(&expected));
        let height = f.root_pos_m[2];
        assert!((height - root.translation.z).abs() < 0.01, "pelvis height {height} vs {}", root.translation.z);
    }
}

/// Deepest overlap (m) of any arm sphere with any trunk or leg capsule of the model.
fn deepest_arm_overlap(model: &RobotModel, root: &Isometry3<f64>, q: &[f64; ACTION_DIM]) -> f64 {
    let mut fk = FkState::default();
    model.forward(root, q, &mut fk);
    let c = &model.clearance;
    model
        .clearance_pairs()
        .map(|(ai, ti)| {
            let (body, centre, r) = c.arm_spheres[ai];
            let cap = &c.trunk[ti];
            let p = fk.world_from_body[body].transform_point(&Point3::from(centre)).coords;
            let a = fk.world_from_body[cap.body].transform_point(&Point3::from(cap.a_m)).coords;
            let b = fk.world_from_body[cap.body].transform_point(&Point3::from(cap.b_m)).coords;
            let t = ((p - a).dot(&(b - a)) / (b - a).norm_squared().max(1e-12)).clamp(0.0, 1.0);
            r + cap.radius_m - (p - (a + (b - a) * t)).norm()
        })
        .fold(0.0, f64::max)
}

/// A "human" whose hands hang inside the G1's thighs (the G1's own pose with the arms pressed
/// in): the retargeter keeps the arms clear of the body, and only as far as it must (the
/// hands stay near their targets); without the term it reproduces the overlap.
#[test]
fn arms_against_the_body_are_kept_clear() {
    let model = g1_model();
    assert!(model.clearance.arm_spheres.len() >= 12 && model.clearance.trunk.len() >= 8, "{:?}", model.clearance);
    let (mut h, map, mut qs, roots) = synthetic_clip(2.0, 50.0);
    let mut fk = FkState::default();
    for (i, (q, root)) in qs.iter_mut().zip(&roots).enumerate() {
        q[16] = -0.4;
        q[20] = 0.4;
        q[15] = 0.0;
        q[19] = 0.0;
        q[18] = 0.05;
        q[22] = 0.05;
        model.forward(root, q, &mut fk);
        let k = fk.key_positions(model);
        for (slot, key_index) in [(12, key::LEFT_SHOULDER), (13, key::LEFT_ELBOW), (14, key::LEFT_HAND),
            (15, key::RIGHT_SHOULDER), (16, key::RIGHT_ELBOW), (17, key::RIGHT_HAND)]
        {
            h.positions_m[i][slot] = [k[key_index].x, k[key_index].y, k[key_index].z];
        }
    }
    let deepest_in = qs.iter().zip(&roots).map(|(q, r)| deepest_arm_overlap(model, r, q)).fold(0.0, f64::max);
    assert!(deepest_in > 0.03, "the test pose should overlap: {deepest_in} m");
    let base = RetargetConfig { smoothing_sigma_frames: 0.0, ..RetargetConfig::default() };
    let run = |cfg: &RetargetConfig| {
        let (clip, _, _) = metrics::retarget_and_evaluate(model, &h, &map, &info("arms", Label::Other), cfg).expect("retarget");
        let deepest = clip.frames.iter().map(|f| deepest_arm_overlap(model, &f.root_pose(), &f.joint_pos_rad)).fold(0.0, f64::max);
        (clip, deepest)
    };
    let (_, without) = run(&RetargetConfig { weights: IkWeights { self_clearance: 0.0, ..base.weights.clone() }, ..base.clone() });
    let (clip, with) = run(&base);
    eprintln!("deepest arm overlap: human pose {deepest_in:.3} m, without the term {without:.3} m, with it {with:.3} m");
    assert!(without > 0.02, "without the term the overlap is reproduced: {without} m");
    assert!(with < 0.005, "with the term the arms stay clear: {with} m");
    // Clear, but not flung out: the hands stay within 10 cm of the scaled targets.
    let mut fk = FkState::default();
    let frame = &clip.frames[clip.frames.len() / 2];
    model.forward(&frame.root_pose(), &frame.joint_pos_rad, &mut fk);
    let hand_spread = (fk.key_position(model, key::LEFT_HAND) - fk.key_position(model, key::RIGHT_HAND)).norm();
    let shoulder_spread = (fk.key_position(model, key::LEFT_SHOULDER) - fk.key_position(model, key::RIGHT_SHOULDER)).norm();
    assert!(hand_spread < shoulder_spread + 0.25, "hands {hand_spread} m apart, shoulders {shoulder_spread} m");
}

#[test]
fn bad_input_is_refused() {
    let (mut h, map, _, _) = synthetic_clip(0.2, 50.0);
    let model = g1_model();
    let cfg = RetargetConfig::default();
    let i = info("bad", Label::Other);
    let mut partial = map;
    partial.set(Canon::LeftElbow, None);
    assert_eq!(
        retarget_clip(model, &h, &partial, &i, &cfg).expect_err("no elbow"),
        RetargetError::MissingJoint("left_elbow")
    );
    assert!(Retargeter::new(model, partial, 50.0, cfg.clone()).is_err());
    let mut out_of_range = map;
    out_of_range.set(Canon::LeftElbow, Some(99));
    assert!(retarget_clip(model, &h, &out_of_range, &i, &cfg).is_err());
    assert!(Retargeter::new(model, map, 0.0, cfg.clone()).is_err());

    h.positions_m[3][5][1] = f64::NAN;
    let e = retarget_clip(model, &h, &map, &i, &cfg).expect_err("nan");
    assert_eq!(e, RetargetError::Frame { frame: 3, msg: "left_knee is not finite".into() });
    let mut live = Retargeter::new(model, map, 50.0, cfg.clone()).expect("live");
    assert!(live.push(&h.positions_m[0]).is_ok());
    assert!(live.push(&h.positions_m[3]).is_err());
    assert!(live.push(&h.positions_m[3][..4]).is_err(), "short frame");
    assert!(live.push(&h.positions_m[4]).is_ok(), "recovers after a bad frame");

    h.positions_m[3][5][1] = 0.0;
    let mut zero_fps = h.clone();
    zero_fps.fps = 0.0;
    assert_eq!(retarget_clip(model, &zero_fps, &map, &i, &cfg).expect_err("fps"), RetargetError::BadFps(0.0));
    let mut empty = h.clone();
    empty.positions_m.clear();
    assert_eq!(retarget_clip(model, &empty, &map, &i, &cfg).expect_err("empty"), RetargetError::Empty);
    let bad_cfg = RetargetConfig { out_fps: -1.0, ..cfg.clone() };
    assert!(matches!(retarget_clip(model, &h, &map, &i, &bad_cfg), Err(RetargetError::Config(_))));
    // One frame is enough.
    let mut one = h.clone();
    one.positions_m.truncate(1);
    let clip = retarget_clip(model, &one, &map, &i, &cfg).expect("one frame");
    assert_eq!(clip.frames.len(), 1);
    // A model without box feet is refused with a reason.
    assert!(RobotModel::from_urdf("<robot name='x'></robot>").is_err());
}

#[test]
fn library_round_trip_of_a_real_clip() {
    let Some(h) = deepmimic("walk") else { return };
    let clip = retarget_clip(g1_model(), &h, &h.canonical(), &info("walk", Label::Walk), &RetargetConfig::default())
        .expect("retarget");
    let bytes = crate::library::encode(&clip).expect("encode");
    let back = crate::library::decode(&bytes).expect("decode");
    assert_eq!(back.frames.len(), clip.frames.len());
    assert_eq!((back.label, back.fps, &back.name), (Label::Walk, 50.0, &clip.name));
    for (a, b) in clip.frames.iter().zip(&back.frames) {
        assert_eq!(a.contact, b.contact);
        for (x, y) in a.joint_pos_rad.iter().zip(&b.joint_pos_rad) {
            assert!((x - y).abs() < 1e-6);
        }
    }
    let f = back.motion_frame(3, "library").expect("frame 3");
    f.validate().expect("valid motion frame");
    assert_eq!(f.seq, 3);
    assert_eq!(f.label.as_deref(), Some("walk"));
    eprintln!("DeepMimic walk: {} frames, {} bytes", back.frames.len(), bytes.len());
}

/// Clips where the solver used to jump a shoulder by radians in one frame (CMU 49_17 dance:
/// 177 rad/s, 13_30 squat: 164 rad/s, DeepMimic spinkick: 152 rad/s, all against a 37 rad/s
/// URDF limit). With the per-frame bound every joint stays within its URDF velocity limit,
/// measured on the output frames; without it (`joint_speed_limit_scale = 0`) the same clips
/// jump again, and the bound costs little residual.
#[test]
fn retargeted_joints_stay_within_their_velocity_limits() {
    let mut clips = Vec::new();
    for (subject, clip) in [("49", "49_17"), ("13", "13_30")] {
        if let Some(p) = cmu(subject, clip) {
            clips.push((clip.to_owned(), p));
        }
    }
    if let Some(p) = deepmimic("spinkick") {
        clips.push(("spinkick".into(), p));
    }
    if clips.is_empty() {
        return;
    }
    let bounded = RetargetConfig::default();
    assert_eq!(bounded.ik.joint_speed_limit_scale, 1.0);
    let mut unbounded = RetargetConfig::default();
    unbounded.ik.joint_speed_limit_scale = 0.0;
    let mut worst_unbounded: f64 = 0.0;
    for (name, p) in &clips {
        let map = p.canonical();
        let run = |cfg: &RetargetConfig| {
            metrics::retarget_and_evaluate(g1_model(), p, &map, &info(name, Label::Dance), cfg).expect("retarget")
        };
        let (clip, reference, m) = run(&bounded);
        check_clip(&clip, &reference);
        let (_, _, u) = run(&unbounded);
        eprintln!(
            "{name}: max joint speed {:.1} rad/s (ratio {:.2}, {} frames over) vs unbounded {:.1} rad/s (ratio {:.2}, {} frames); \
             IK residual {:.2} vs {:.2} cm",
            m.max_joint_speed_radps, m.max_joint_speed_ratio, m.frames_over_speed_limit,
            u.max_joint_speed_radps, u.max_joint_speed_ratio, u.frames_over_speed_limit,
            m.key_body_error_m * 100.0, u.key_body_error_m * 100.0
        );
        assert_eq!(m.frames_over_speed_limit, 0, "{name}: {m:?}");
        assert!(m.max_joint_speed_ratio <= 1.0 + 1e-3, "{name}: {m:?}");
        assert!(m.key_body_error_m < u.key_body_error_m * 1.5 + 0.005, "{name}: the bound cost too much: {m:?} vs {u:?}");
        worst_unbounded = worst_unbounded.max(u.max_joint_speed_ratio);
    }
    assert!(worst_unbounded > 2.0, "the unbounded solver no longer jumps on these clips ({worst_unbounded:.2}): pick others");
}
