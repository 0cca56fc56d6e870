use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

use super::*;
use crate::canon::Canon;
use crate::test_support::{Rng, cut, fixture, fuzz_text, shared_text};

/// A test-only BVH writer: `m` (crate world frame) as a BVH in `up` / `unit`, root with 6
/// channels, every other non-leaf joint `Zrotation Yrotation Xrotation`, leaves as End Sites.
/// Returns the text and, for each written joint in file order, its index in `m.skeleton`.
pub(crate) fn write_bvh(m: &HumanMotion, up: UpAxis, unit: LengthUnit, rename: &dyn Fn(&str) -> String) -> (String, Vec<usize>) {
    let file_from_world = match up {
        UpAxis::Y => world_from_y_up().inverse(),
        UpAxis::Z => UnitQuaternion::identity(),
    };
    let to_file = |v: &Vector3<f64>| file_from_world * v / unit.metres_per_unit();
    let joints = &m.skeleton.joints;
    let children: Vec<Vec<usize>> =
        (0..joints.len()).map(|i| (0..joints.len()).filter(|c| joints[*c].parent == Some(i)).collect()).collect();
    let mut out = String::from("HIERARCHY\n");
    let mut order = Vec::new();
    let mut rotated = Vec::new(); // joints with rotation channels, in file order
    #[allow(clippy::too_many_arguments)]
    fn emit(
        j: usize,
        depth: usize,
        m: &HumanMotion,
        children: &[Vec<usize>],
        to_file: &dyn Fn(&Vector3<f64>) -> Vector3<f64>,
        rename: &dyn Fn(&str) -> String,
        out: &mut String,
        order: &mut Vec<usize>,
        rotated: &mut Vec<usize>,
    ) {
        let pad = "  ".repeat(depth);
        let joint = &m.skeleton.joints[j];
        let o = if depth == 0 { Vector3::zeros() } else { to_file(&joint.offset_m) };
        order.push(j);
        if depth > 0 && children[j].is_empty() {
            let _ = writeln!(out, "{pad}End Site\n{pad}{{\n{pad}  OFFSET {} {} {}\n{pad}}}", o.x, o.y, o.z);
            return;
        }
        let kw = if depth == 0 { "ROOT" } else { "JOINT" };
        let _ = writeln!(out, "{pad}{kw} {}\n{pad}{{\n{pad}  OFFSET {} {} {}", rename(&joint.name), o.x, o.y, o.z);
        if depth == 0 {
            let _ = writeln!(out, "{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation");
        } else {
            let _ = writeln!(out, "{pad}  CHANNELS 3 Zrotation Yrotation Xrotation");
        }
        rotated.push(j);
        for c in &children[j] {
            emit(*c, depth + 1, m, children, to_file, rename, out, order, rotated);
        }
        let _ = writeln!(out, "{pad}}}");
    }
    emit(0, 0, m, &children, &to_file, rename, &mut out, &mut order, &mut rotated);
    let _ = writeln!(out, "MOTION\nFrames: {}\nFrame Time: {}", m.frames.len(), 1.0 / m.fps);
    for f in &m.frames {
        let p = to_file(&f.root_pos_m);
        let _ = write!(out, "{} {} {}", p.x, p.y, p.z);
        for j in &rotated {
            let q = file_from_world * f.local_rot[*j] * file_from_world.inverse();
            // nalgebra: q = Rz(yaw) · Ry(pitch) · Rx(roll), i.e. channels Z Y X.
            let (roll, pitch, yaw) = q.euler_angles();
            let _ = write!(out, " {} {} {}", yaw.to_degrees(), pitch.to_degrees(), roll.to_degrees());
        }
        out.push('\n');
    }
    (out, order)
}

fn assert_positions_match(a: &HumanMotion, b: &HumanMotion, order: &[usize], tol_m: f64) {
    assert_eq!(a.frames.len(), b.frames.len());
    assert_eq!(b.skeleton.len(), order.len());
    let mut worst: f64 = 0.0;
    for f in 0..a.frames.len() {
        let pa = a.global_positions(f).expect("frame");
        let pb = b.global_positions(f).expect("frame");
        for (k, j) in order.iter().enumerate() {
            worst = worst.max((pa[*j] - pb[k]).norm());
        }
    }
    assert!(worst < tol_m, "worst joint position error {worst} m");
}

fn parse_fixture() -> BvhImport {
    parse_bvh(&fixture("two_legs.bvh"), "two_legs.bvh", &BvhOptions::default()).expect("fixture parses")
}

#[test]
fn fixture_has_the_hand_computed_forward_kinematics() {
    let b = parse_fixture();
    assert_eq!(b.up, UpAxis::Y);
    assert_eq!(b.units, LengthUnit::Centimetres);
    assert!(b.translated_joints.is_empty());
    let m = &b.motion;
    assert_eq!(m.name, "two_legs");
    assert!((m.fps - 25.0).abs() < 1e-9);
    let names: Vec<&str> = m.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "Hips", "Spine", "Head", "Head_end", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftFoot_end", "RightUpLeg",
            "RightLeg", "RightFoot", "RightFoot_end"
        ]
    );
    let expect0: [[f64; 3]; 12] = [
        [0.0, 0.0, 1.0],
        [0.0, 0.0, 1.1],
        [0.0, 0.0, 1.6],
        [0.0, 0.0, 1.8],
        [0.0, 0.1, 1.0],
        [0.0, 0.1, 0.55],
        [0.0, 0.1, 0.1],
        [0.12, 0.1, 0.05],
        [0.0, -0.1, 1.0],
        [0.0, -0.1, 0.55],
        [0.0, -0.1, 0.1],
        [0.12, -0.1, 0.05],
    ];
    // Frame 1: root turned +90° about Z (now facing +Y), head `Rz(90)·Rx(90)` in file axes,
    // left hip flexed 90° (thigh forward).
    let expect1: [[f64; 3]; 12] = [
        [0.0, 0.05, 1.0],
        [0.0, 0.05, 1.1],
        [0.0, 0.05, 1.6],
        [0.0, 0.25, 1.6],
        [-0.1, 0.05, 1.0],
        [-0.1, 0.5, 1.0],
        [-0.1, 0.95, 1.0],
        [-0.1, 1.0, 1.12],
        [0.1, 0.05, 1.0],
        [0.1, 0.05, 0.55],
        [0.1, 0.05, 0.1],
        [0.1, 0.17, 0.05],
    ];
    for (f, expect) in [expect0, expect1].iter().enumerate() {
        let p = m.global_positions(f).expect("frame");
        for (j, e) in expect.iter().enumerate() {
            assert!((p[j] - Vector3::from(*e)).norm() < 1e-9, "frame {f} {}: {:?} vs {e:?}", names[j], p[j]);
        }
    }
    let c = m.canonical();
    assert_eq!(c.get(Canon::Pelvis), Some(0));
    assert_eq!(c.get(Canon::Spine), Some(1));
    assert_eq!(c.get(Canon::Chest), Some(1));
    assert_eq!(c.get(Canon::Head), Some(2));
    assert_eq!(c.get(Canon::LeftKnee), Some(5));
    assert_eq!(c.get(Canon::RightAnkle), Some(10));
}

#[test]
fn overrides_replace_the_guesses() {
    let text = fixture("two_legs.bvh");
    let opts = BvhOptions { units: Some(LengthUnit::Millimetres), up: Some(UpAxis::Z) };
    let b = parse_bvh(&text, "two_legs.bvh", &opts).expect("parses");
    assert_eq!((b.up, b.units), (UpAxis::Z, LengthUnit::Millimetres));
    let p = b.motion.global_positions(0).expect("frame");
    // Taken as Z up in mm: the head end is at file (0, 180, 0) mm.
    assert!((p[3] - Vector3::new(0.0, 0.18, 0.0)).norm() < 1e-12);
}

fn random_motion(base: &HumanMotion, frames: usize, seed: u64) -> HumanMotion {
    let mut rng = Rng::new(seed);
    let mut m = base.clone();
    m.frames = (0..frames)
        .map(|_| HumanFrame {
            root_pos_m: Vector3::new(rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(0.5, 1.2)),
            local_rot: (0..m.skeleton.len())
                .map(|_| {
                    let axis = Vector3::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
                    UnitQuaternion::from_scaled_axis(axis * 3.0)
                })
                .collect(),
            joint_offset_m: vec![],
        })
        .collect();
    m
}

#[test]
fn writer_round_trip_of_random_poses_in_both_conventions() {
    let m = random_motion(&parse_fixture().motion, 50, 5);
    for (up, unit) in [(UpAxis::Y, LengthUnit::Centimetres), (UpAxis::Z, LengthUnit::Metres)] {
        let (text, order) = write_bvh(&m, up, unit, &|n: &str| n.to_owned());
        let b = parse_bvh(&text, "rt.bvh", &BvhOptions::default()).expect("re-import");
        assert_eq!((b.up, b.units), (up, unit));
        assert_positions_match(&m, &b.motion, &order, 1e-7);
    }
}

/// CMU bone → LAFAN1 / CMU-BVH style name.
fn lafan_name(cmu: &str) -> String {
    let side = |s: &str| match s {
        "l" => "Left",
        _ => "Right",
    };
    let (s, rest) = cmu.split_at(1.min(cmu.len()));
    let limb = match rest {
        "femur" => Some("UpLeg"),
        "tibia" => Some("Leg"),
        "foot" => Some("Foot"),
        "toes" => Some("ToeBase"),
        "clavicle" => Some("Shoulder"),
        "humerus" => Some("Arm"),
        "radius" => Some("ForeArm"),
        "wrist" => Some("Hand"),
        "hand" => Some("FingerBase"),
        "fingers" => Some("HandIndex1"),
        _ => None,
    };
    if let (Some(l), "l" | "r") = (limb, s) {
        return format!("{}{l}", side(s));
    }
    match cmu {
        "root" => "Hips".into(),
        "lowerback" => "LowerBack".into(),
        "upperback" => "Spine".into(),
        "thorax" => "Spine1".into(),
        "lowerneck" => "Neck".into(),
        "upperneck" => "Neck1".into(),
        "head" => "Head".into(),
        "lhipjoint" => "LHipJoint".into(),
        "rhipjoint" => "RHipJoint".into(),
        "lthumb" => "LThumb".into(),
        "rthumb" => "RThumb".into(),
        other => other.into(),
    }
}

#[test]
fn cmu_clip_exported_to_bvh_round_trips() {
    let (Some(asf), Some(amc)) = (
        shared_text("data/mocap/cmu/amc/02/02.asf", "CMU subject 02 skeleton"),
        shared_text("data/mocap/cmu/amc/02/02_01.amc", "CMU walk 02_01"),
    ) else {
        return;
    };
    let asf = crate::parse_asf(&asf, "02.asf").expect("asf");
    let m = crate::parse_amc(&amc, &asf, "02_01.amc", crate::CMU_FPS).expect("amc");
    let cmu_canon = m.canonical();
    for (up, unit) in [(UpAxis::Y, LengthUnit::Centimetres), (UpAxis::Z, LengthUnit::Metres)] {
        let (text, order) = write_bvh(&m, up, unit, &lafan_name);
        let b = parse_bvh(&text, "02_01.bvh", &BvhOptions::default()).expect("re-import");
        assert_eq!((b.up, b.units), (up, unit), "guessed conventions");
        assert_positions_match(&m, &b.motion, &order, 1e-6);
        // The generic BVH naming finds the same joints as the CMU table.
        let bvh_canon = b.motion.canonical();
        for c in Canon::ALL {
            let from_bvh = bvh_canon.get(c).map(|k| order[k]);
            assert_eq!(from_bvh, cmu_canon.get(c), "{}", c.as_str());
        }
    }
}

#[test]
fn malformed_bvh_is_refused_with_line_numbers() {
    let text = fixture("two_legs.bvh");
    let err = |t: &str| parse_bvh(t, "x.bvh", &BvhOptions::default()).expect_err("malformed").to_string();
    assert_eq!(err(""), "x.bvh: empty input");
    // A frame line with one value fewer than the channels declare.
    let short = text.replace("5 100 0 0 0 90  0 0 0", "5 100 0 0 0 90  0 0");
    assert_eq!(err(&short), "x.bvh line 63: frame 1 has 29 values, expected 30 (one per declared channel)");
    let nan = text.replace("5 100 0 0 0 90", "5 nan 0 0 0 90");
    assert_eq!(err(&nan), "x.bvh line 63: frame 1: value `nan` is not finite");
    let fewer_frames = text.replace("Frames: 2", "Frames: 3");
    assert_eq!(err(&fewer_frames), "x.bvh line 63: expected 3 frames, got 2 (truncated?)");
    let more_frames = text.replace("Frames: 2", "Frames: 1");
    assert_eq!(err(&more_frames), "x.bvh line 63: more frame lines than the declared 1");
    let bad_channel = text.replacen("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation", 1);
    assert_eq!(err(&bad_channel), "x.bvh line 5: expected channel 6 of 6 for Hips, got `Wrotation`");
    let no_offset = text.replacen("\t\tOFFSET 0.0 10.0 0.0\n", "", 1);
    assert!(err(&no_offset).contains("Spine has no OFFSET"), "{}", err(&no_offset));
    let zero_time = text.replace("Frame Time: 0.04", "Frame Time: 0");
    assert_eq!(err(&zero_time), "x.bvh line 61: frame time 0 is not positive");
    assert!(err("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n}\nROOT B\n").contains("second ROOT"));
    assert!(err(&text.replace("HIERARCHY", "HIERARCH")).contains("expected HIERARCHY"));
}

#[test]
fn truncated_bvh_never_parses_silently_short() {
    let text = fixture("two_legs.bvh");
    for k in 1..40 {
        let t = cut(&text, f64::from(k) / 40.0);
        if let Ok(b) = parse_bvh(t, "cut.bvh", &BvhOptions::default()) {
            // Only a cut inside the last number of the last line can still parse.
            assert_eq!(b.motion.frames.len(), 2, "cut at {k}/40");
        }
    }
}

#[test]
fn random_damage_never_panics() {
    let text = fixture("two_legs.bvh");
    let (ok, failed) = fuzz_text(&text, 400, 1, |t| parse_bvh(t, "f.bvh", &BvhOptions::default()).is_ok());
    assert!(failed > 0 && ok > 0, "ok {ok} failed {failed}");
}

/// The common exporter layout: a static `Root` above `Hips`, the motion's translation on
/// `Hips`. Its position channels are applied (they were ignored: walks were retargeted on the
/// spot), so the file's joints land where the same motion with `Hips` as root puts them.
#[test]
fn translation_on_a_joint_below_a_static_root_moves_the_body() {
    let base = parse_fixture().motion;
    let m = random_motion(&base, 25, 11);
    for (up, unit) in [(UpAxis::Y, LengthUnit::Centimetres), (UpAxis::Z, LengthUnit::Metres)] {
        let (text, order) = write_bvh(&m, up, unit, &|s| s.to_owned());
        let root_name = &m.skeleton.joints[0].name;
        let head = format!("ROOT {root_name}\n{{\n");
        assert!(text.starts_with(&format!("HIERARCHY\n{head}")), "{}", &text[..80]);
        let (hier, motion) = text.split_once("MOTION\n").expect("motion section");
        let mut wrapped = hier.replacen(
            &head,
            &format!("ROOT Root\n{{\n  OFFSET 0 0 0\n  CHANNELS 3 Zrotation Yrotation Xrotation\nJOINT {root_name}\n{{\n"),
            1,
        );
        wrapped.push_str("}\nMOTION\n");
        let mut lines = motion.lines();
        wrapped.push_str(&format!("{}\n{}\n", lines.next().expect("frames"), lines.next().expect("frame time")));
        for l in lines {
            wrapped.push_str(&format!("0 0 0 {l}\n"));
        }
        let b = parse_bvh(&wrapped, "wrapped.bvh", &BvhOptions { units: Some(unit), up: Some(up) }).expect("wrapped parses");
        assert_eq!(b.translated_joints, vec![root_name.clone()]);
        assert_eq!(b.motion.skeleton.len(), order.len() + 1);
        let mut worst: f64 = 0.0;
        let mut travelled: f64 = 0.0;
        for f in 0..m.frames.len() {
            let pa = m.global_positions(f).expect("frame");
            let pb = b.motion.global_positions(f).expect("frame");
            for (k, j) in order.iter().enumerate() {
                worst = worst.max((pa[*j] - pb[k + 1]).norm());
            }
            travelled = travelled.max((pb[1] - b.motion.global_positions(0).expect("frame 0")[1]).norm());
        }
        assert!(worst < 1e-6, "{up:?}: worst joint position error {worst} m");
        assert!(travelled > 0.5, "{up:?}: the hips moved only {travelled} m");
    }
}
