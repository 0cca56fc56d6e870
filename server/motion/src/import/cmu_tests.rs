use std::collections::HashMap;
use std::time::Instant;

use nalgebra::Vector3;

use super::*;
use crate::canon::Canon;
use crate::labels::parse_cmu_clips_csv;
use crate::test_support::{cut, fuzz_text, shared_path, shared_text};

const ASF: &str = "# a three-bone test skeleton
:version 1.10
:name test
:units
  mass 1.0
  length 1.0
  angle deg
:documentation
  free text is skipped
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 0 1 0
     length 10
     axis 0 0 0 XYZ
     dof rx ry rz
     limits (-180.0 180.0)
            (-180.0 180.0)
            (-inf inf)
  end
  begin
     id 2
     name b
     direction 1 0 0
     length 10
     axis 0 0 90 XYZ
     dof rx
     limits (-180 180)
  end
  begin
     id 3
     name c
     direction 1 0 0
     length 5
     axis 0 0 0 XYZ
  end
:hierarchy
  begin
    root a c
    a b
  end
";

const AMC: &str = ":FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
a 0 0 90
b 0
2
root 0 0 0 0 0 0
a 0 0 0
b 90
";

fn test_asf() -> Asf {
    parse_asf(ASF, "t.asf").expect("test ASF parses")
}

#[test]
fn small_skeleton_has_the_expected_layout() {
    let asf = test_asf();
    assert_eq!(asf.name, "test");
    let names: Vec<&str> = asf.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["root", "a", "b", "b_end", "c", "c_end"]);
    let s = INCH_M;
    // Y-up ASF → Z-up world: a's vector (0, 10, 0) becomes (0, 0, 10).
    assert!((asf.skeleton.joints[2].offset_m - Vector3::new(0.0, 0.0, 10.0 * s)).norm() < 1e-12);
    assert!((asf.skeleton.joints[5].offset_m - Vector3::new(0.0, 5.0 * s, 0.0)).norm() < 1e-12);
    assert_eq!(asf.bones[0].limits_rad[2], (f64::NEG_INFINITY, f64::INFINITY));
    assert!((asf.units.metres_per_unit() - s).abs() < 1e-15);
}

#[test]
fn small_motion_has_the_hand_computed_forward_kinematics() {
    let m = parse_amc(AMC, &test_asf(), "dir/t.amc", 60.0).expect("test AMC parses");
    assert_eq!(m.name, "t");
    assert_eq!(m.frames.len(), 2);
    let s = INCH_M;
    // Frame 1: a turned Rz(90) (ASF axes) so b points along -X (ASF); b's own axis frame is
    // Rz(90), so its `rx` is a rotation about ASF Y.
    let expect1 = [[3.0, 1.0, 2.0], [3.0, 1.0, 2.0], [3.0, -9.0, 2.0], [3.0, -9.0, 12.0], [3.0, 1.0, 2.0], [3.0, 6.0, 2.0]];
    let expect2 = [[0.0; 3], [0.0; 3], [0.0, 0.0, 10.0], [-10.0, 0.0, 10.0], [0.0; 3], [0.0, 5.0, 0.0]];
    for (f, expect) in [expect1, expect2].iter().enumerate() {
        let p = m.global_positions(f).expect("frame");
        for (j, e) in expect.iter().enumerate() {
            let e = Vector3::from(*e) * s;
            assert!((p[j] - e).norm() < 1e-12, "frame {f} joint {j}: {:?} vs {e:?}", p[j]);
        }
    }
}

#[test]
fn amc_errors_name_file_line_and_bone() {
    let asf = test_asf();
    let err = |text: &str| parse_amc(text, &asf, "t.amc", CMU_FPS).expect_err("malformed").to_string();
    assert_eq!(err(&AMC.replace("b 90", "b 90 1")), "t.amc line 10: expected 1 values for bone b, got 2");
    assert_eq!(err(&AMC.replace("a 0 0 90", "a 0 90")), "t.amc line 5: expected 3 values for bone a, got 2");
    assert_eq!(err(&AMC.replace("a 0 0 90", "zz 0 0 90")), "t.amc line 5: unknown bone `zz` (not in the ASF)");
    assert_eq!(err(&AMC.replace("a 0 0 90", "a 0 NaN 90")), "t.amc line 5: bone a: value `NaN` is not finite");
    assert_eq!(err(&AMC.replace("a 0 0 90", "a 0 x 90")), "t.amc line 5: bone a: `x` is not a number");
    assert_eq!(err(&AMC.replace("root 1 2 3 0 0 0", "root 1 2 3 0 0")), "t.amc line 4: expected 6 values for root, got 5");
    assert_eq!(err(&AMC.replace("\nb 90\n", "\n")), "t.amc line 7: frame 2 is missing b (truncated?)");
    assert_eq!(err(&AMC.replace("\n2\n", "\n3\n")), "t.amc line 7: frame number 3 does not follow 1");
    assert_eq!(err(&AMC.replace("b 0\n", "b 0\nb 0\n")), "t.amc line 7: bone b appears twice in one frame");
    assert_eq!(err(":DEGREES\nroot 0 0 0 0 0 0\n"), "t.amc line 2: expected a frame number, got `root`");
    assert_eq!(err(""), "t.amc: empty input");
    assert_eq!(err(":DEGREES\n"), "t.amc: no frames");
    assert!(parse_amc(AMC, &asf, "t.amc", 0.0).is_err());
}

#[test]
fn asf_errors_name_file_and_line() {
    let err = |text: &str| parse_asf(text, "t.asf").expect_err("malformed").to_string();
    assert_eq!(err(&ASF.replace("    a b\n", "    a q\n")), "t.asf line 46: unknown bone `q` in :hierarchy");
    assert_eq!(err(&ASF.replace("dof rx\n", "dof tx\n")), "t.asf line 33: dof `tx` is not supported (bones may have rx, ry, rz)");
    assert_eq!(err(&ASF.replace("direction 1 0 0\n     length 10", "direction 1 0\n     length 10")), "t.asf line 30: expected 3 values for direction, got 2");
    assert_eq!(err(&ASF.replace("axis 0 0 90 XYZ", "axis 0 0 90 XYX")), "t.asf line 32: axis order `XYX` is not a permutation of XYZ");
    assert_eq!(err(&ASF.replace("length 10\n     axis 0 0 90", "length nan\n     axis 0 0 90")), "t.asf line 31: value `nan` is not finite");
    assert_eq!(err(&ASF.replace("    a b\n", "")), "t.asf: bone b is not connected to the root in :hierarchy");
    assert_eq!(err(&ASF.replace("    a b\n", "    a b\n    c b\n")), "t.asf line 47: bone b has two parents");
    assert_eq!(err(&ASF.replace("  length 1.0\n", "  length 0\n")), "t.asf line 6: length unit 0 is not positive");
    assert_eq!(err(""), "t.asf: empty input");
    assert!(err(cut(ASF, 0.5)).contains("truncated"), "{}", err(cut(ASF, 0.5)));
    assert!(err(&ASF.replace("  end\n:hierarchy", ":hierarchy")).contains("missing `end`"));
}

#[test]
fn random_damage_of_the_small_files_never_panics() {
    let asf = test_asf();
    fuzz_text(ASF, 300, 2, |t| parse_asf(t, "f.asf").is_ok());
    fuzz_text(AMC, 300, 3, |t| parse_amc(t, &asf, "f.amc", CMU_FPS).is_ok());
}

fn load_walk() -> Option<(Asf, HumanMotion)> {
    let asf_text = shared_text("data/mocap/cmu/amc/02/02.asf", "CMU subject 02 skeleton")?;
    let amc_text = shared_text("data/mocap/cmu/amc/02/02_01.amc", "CMU walk 02_01")?;
    let asf = parse_asf(&asf_text, "02.asf").expect("02.asf");
    let m = parse_amc(&amc_text, &asf, "02_01.amc", CMU_FPS).expect("02_01.amc");
    Some((asf, m))
}

#[test]
fn real_walk_has_human_proportions_and_handedness() {
    let Some((_, m)) = load_walk() else { return };
    assert_eq!(m.frames.len(), 343);
    let c = m.canonical();
    assert!(c.missing().is_empty(), "{:?}", c.missing());
    let j = |k: Canon| c.get(k).expect("canonical joint");
    let p0 = m.global_positions(0).expect("frame 0");
    let (lo, hi) = p0.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.z), hi.max(p.z)));
    let height = hi - lo;
    eprintln!("02_01 frame 0: joints span {height:.3} m in z, from {lo:.3} m");
    assert!((1.5..1.95).contains(&height), "height {height}");
    let head_over_ankle = p0[j(Canon::Head)].z - p0[j(Canon::LeftAnkle)].z;
    assert!((1.3..1.8).contains(&head_over_ankle), "{head_over_ankle}");

    let n = m.frames.len();
    let root = |f: usize| m.frames[f].root_pos_m;
    let mut walk = root(n - 1) - root(0);
    walk.z = 0.0;
    assert!(walk.norm() > 1.0, "walks {} m", walk.norm());
    let walk = walk.normalize();
    let left = Vector3::z().cross(&walk);
    let (mut hips_left, mut feet_left, mut facing, mut knees_forward) = (0.0, 0.0, 0.0, 0.0);
    let mut lowest_foot = Vec::with_capacity(n);
    for f in 0..n {
        let p = m.global_positions(f).expect("frame");
        let across = p[j(Canon::LeftHip)] - p[j(Canon::RightHip)];
        hips_left += across.dot(&left) / n as f64;
        feet_left += (p[j(Canon::LeftAnkle)] - p[j(Canon::RightAnkle)]).dot(&left) / n as f64;
        let mut body_forward = across.cross(&Vector3::z());
        body_forward.z = 0.0;
        let body_forward = body_forward.normalize();
        facing += body_forward.dot(&walk) / n as f64;
        for (hip, knee, ankle) in [
            (Canon::LeftHip, Canon::LeftKnee, Canon::LeftAnkle),
            (Canon::RightHip, Canon::RightKnee, Canon::RightAnkle),
        ] {
            let mid = (p[j(hip)] + p[j(ankle)]) / 2.0;
            knees_forward += (p[j(knee)] - mid).dot(&body_forward) / (2 * n) as f64;
        }
        let feet = [Canon::LeftAnkle, Canon::RightAnkle, Canon::LeftFoot, Canon::RightFoot];
        lowest_foot.push(feet.iter().map(|k| p[j(*k)].z).fold(f64::INFINITY, f64::min));
    }
    eprintln!(
        "02_01: hips {hips_left:.3} m and ankles {feet_left:.3} m to the left, facing {facing:.3}, knees {knees_forward:.3} m forward"
    );
    assert!(hips_left > 0.1, "left hip is on the left: {hips_left}");
    assert!(feet_left > 0.05, "left foot is on the left: {feet_left}");
    assert!(facing > 0.9, "faces the walking direction: {facing}");
    assert!(knees_forward > 0.01, "knees bend forward: {knees_forward}");
    let (min, max) = lowest_foot.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), z| (a.min(*z), b.max(*z)));
    eprintln!("02_01: lowest foot joint per frame in [{min:.3}, {max:.3}] m");
    assert!(min > -0.1 && max < 0.2, "a foot stays near the ground: [{min}, {max}]");
}

/// The skeleton used for a subject whose ASF is missing from shared/ (subject 35).
const FALLBACK_SUBJECT: &str = "16";

#[test]
fn all_cmu_clips_import_with_the_listed_frame_counts() {
    let Some(csv) = shared_text("data/mocap/cmu/clips.csv", "CMU clip list") else { return };
    let Some(dir) = shared_path("data/mocap/cmu", "CMU clips") else { return };
    let clips = parse_cmu_clips_csv(&csv, "clips.csv").expect("clips.csv");
    assert_eq!(clips.len(), 151);
    let mut texts = Vec::with_capacity(clips.len());
    let mut asf_texts: HashMap<String, String> = HashMap::new();
    for c in &clips {
        let amc_path = dir.join(&c.file);
        let mut asf_path = amc_path.with_file_name(format!("{}.asf", c.subject));
        if !asf_path.exists() {
            // shared/ has no skeleton for subject 35 (its clips come from CMU's "Testing"
            // set). Every CMU ASF has the same bones and dofs, so another subject's skeleton
            // imports the motion (with that subject's bone lengths).
            eprintln!("NOTE: {} missing; using {FALLBACK_SUBJECT}.asf for {}", asf_path.display(), c.clip);
            asf_path = dir.join(format!("amc/{FALLBACK_SUBJECT}/{FALLBACK_SUBJECT}.asf"));
        }
        asf_texts.entry(c.subject.clone()).or_insert_with(|| {
            std::fs::read_to_string(&asf_path).unwrap_or_else(|e| panic!("{}: {e}", asf_path.display()))
        });
        texts.push(std::fs::read_to_string(&amc_path).unwrap_or_else(|e| panic!("{}: {e}", amc_path.display())));
    }
    let bytes: usize = texts.iter().map(String::len).sum();

    let start = Instant::now();
    let mut skeletons: HashMap<&str, Asf> = HashMap::new();
    let mut motions = Vec::with_capacity(clips.len());
    for (c, text) in clips.iter().zip(&texts) {
        let asf = skeletons.entry(&c.subject).or_insert_with(|| {
            parse_asf(&asf_texts[&c.subject], &format!("{}.asf", c.subject)).unwrap_or_else(|e| panic!("{e}"))
        });
        let m = parse_amc(text, asf, &c.file, CMU_FPS).unwrap_or_else(|e| panic!("{e}"));
        motions.push(m);
    }
    let import_secs = start.elapsed().as_secs_f64();

    let start = Instant::now();
    let mut frames = 0;
    for (c, m) in clips.iter().zip(&motions) {
        assert_eq!(m.frames.len(), c.frames, "{}", c.clip);
        assert_eq!(m.name, c.clip);
        for f in 0..m.frames.len() {
            let p = m.global_positions(f).expect("frame");
            assert!(p.iter().all(|v| v.iter().all(|x| x.is_finite())), "{} frame {f}", c.clip);
            assert!(m.frames[f].local_rot.iter().all(|q| q.coords.iter().all(|x| x.is_finite())));
        }
        frames += m.frames.len();
    }
    let fk_secs = start.elapsed().as_secs_f64();
    eprintln!(
        "TIMING: imported {} CMU clips ({frames} frames, {:.1} MB of AMC) in {import_secs:.2} s; forward kinematics of every frame {fk_secs:.2} s",
        clips.len(),
        bytes as f64 / 1e6
    );
    if !cfg!(debug_assertions) {
        assert!(import_secs < 30.0, "importing took {import_secs} s");
    }
}

#[test]
fn real_files_cut_anywhere_fail_cleanly_or_lose_frames() {
    let Some((asf, full)) = load_walk() else { return };
    let Some(asf_text) = shared_text("data/mocap/cmu/amc/02/02.asf", "CMU subject 02 skeleton") else { return };
    let Some(amc_text) = shared_text("data/mocap/cmu/amc/02/02_01.amc", "CMU walk 02_01") else { return };
    for k in 0..20 {
        let t = cut(&asf_text, f64::from(k) / 20.0);
        assert!(parse_asf(t, "02.asf").is_err(), "ASF cut at {k}/20 parsed");
    }
    for k in 0..40 {
        let t = cut(&amc_text, f64::from(k) / 40.0);
        match parse_amc(t, &asf, "02_01.amc", CMU_FPS) {
            Ok(m) => assert!(m.frames.len() < full.frames.len(), "cut at {k}/40"),
            Err(e) => {
                let e = e.to_string();
                assert!(e.starts_with("02_01.amc"), "{e}");
            }
        }
    }
    // A cut inside a frame names the missing bones.
    let t = cut(&amc_text, 0.5);
    let e = parse_amc(t, &asf, "02_01.amc", CMU_FPS).expect_err("cut mid-frame").to_string();
    eprintln!("cut at 1/2: {e}");
    // Random damage of the real skeleton and of the first frames of the motion.
    fuzz_text(&asf_text, 200, 4, |t| parse_asf(t, "02.asf").is_ok());
    let head: String = amc_text.lines().take(100).collect::<Vec<_>>().join("\n");
    fuzz_text(&head, 300, 5, |t| parse_amc(t, &asf, "02_01.amc", CMU_FPS).is_ok());
}
