use nalgebra::Vector3;

use super::*;
use crate::canon::Canon;
use crate::labels::{Label, label_from_metadata};
use crate::test_support::{cut, fuzz_text, shared_path, shared_text};

/// Root, a spherical chest, a revolute knee under the root, a fixed wrist under the knee.
const CHARACTER: &str = r#"{"Skeleton": {"Joints": [
 {"ID": 0, "Name": "root", "Type": "none", "Parent": -1, "AttachX": 0, "AttachY": 0, "AttachZ": 0},
 {"ID": 1, "Name": "chest", "Type": "spherical", "Parent": 0, "AttachX": 0, "AttachY": 0.2, "AttachZ": 0},
 {"ID": 2, "Name": "right_knee", "Type": "revolute", "Parent": 0, "AttachX": 0, "AttachY": -0.4, "AttachZ": 0.1},
 {"ID": 3, "Name": "right_ankle", "Type": "fixed", "Parent": 2, "AttachX": 0, "AttachY": -0.4, "AttachZ": 0}
]}}"#;

fn motion_text(frames: &[&str]) -> String {
    format!("{{\"Loop\": \"wrap\", \"Frames\": [{}]}}", frames.join(",\n"))
}

#[test]
fn small_character_converts_frames() {
    let c = parse_deepmimic_character(CHARACTER, "c.txt").expect("character");
    assert_eq!(c.frame_len(), 1 + 3 + 4 + 4 + 1);
    // Y up, Z right → Z up, Y left: the knee attach (0, -0.4, 0.1) is (0, -0.1, -0.4).
    assert!((c.skeleton.joints[2].offset_m - Vector3::new(0.0, -0.1, -0.4)).norm() < 1e-12);
    let half = std::f64::consts::FRAC_1_SQRT_2;
    // Frame 1: root turned 90° about DeepMimic Y (= world Z), knee bent -90° about its Z (right).
    let text = motion_text(&[
        "[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0]",
        &format!("[0.5, 1, 0.9, 2, {half}, 0, {half}, 0, 1, 0, 0, 0, -1.5707963267948966]"),
        "[0, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0]",
    ]);
    let m = parse_deepmimic_motion(&text, &c, "dir/humanoid3d_test.txt").expect("motion");
    assert_eq!(m.name, "humanoid3d_test");
    assert!((m.fps - 2.0).abs() < 1e-12);
    let p0 = m.global_positions(0).expect("frame");
    assert!((p0[0] - Vector3::new(1.0, -2.0, 0.9)).norm() < 1e-12, "{:?}", p0[0]);
    assert!((p0[3] - Vector3::new(1.0, -2.1, 0.1)).norm() < 1e-12, "{:?}", p0[3]);
    let p1 = m.global_positions(1).expect("frame");
    // The knee bends the shin backwards (-X) before the root turn; the turn maps -X to -Y
    // and the knee's right offset (0, -0.1, 0) to (0.1, 0, 0).
    let knee = Vector3::new(1.0 + 0.1, -2.0, 0.9 - 0.4);
    assert!((p1[2] - knee).norm() < 1e-12, "{:?}", p1[2]);
    assert!((p1[3] - (knee + Vector3::new(0.0, -0.4, 0.0))).norm() < 1e-12, "{:?}", p1[3]);
}

#[test]
fn malformed_deepmimic_is_refused() {
    let c = parse_deepmimic_character(CHARACTER, "c.txt").expect("character");
    let err = |t: &str| parse_deepmimic_motion(t, &c, "m.txt").expect_err("malformed").to_string();
    assert_eq!(err(""), "m.txt: empty input");
    assert_eq!(
        err(&motion_text(&["[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0]", "[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0]"])),
        "m.txt frame 1: expected 13 values, got 12"
    );
    assert_eq!(
        err(&motion_text(&["[0.5, 1, 0.9, 2, 1, 0, 0, 0, 2, 0, 0, 0, 0]"])),
        "m.txt frame 0: chest: quaternion [2.0, 0.0, 0.0, 0.0] is not of unit norm"
    );
    assert!(err(&motion_text(&["[0.5, 1, NaN, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0]"])).starts_with("m.txt line 1:"));
    assert_eq!(err(&motion_text(&[])), "m.txt: no frames");
    assert!(err(cut(&motion_text(&["[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0]"]), 0.7)).contains("EOF"));
    let bad_parent = CHARACTER.replace(r#""Parent": 2"#, r#""Parent": 3"#);
    let e = parse_deepmimic_character(&bad_parent, "c.txt").expect_err("bad parent").to_string();
    assert_eq!(e, "c.txt: Skeleton.Joints[3]: parent 3 does not precede joint right_ankle");
    assert_eq!(parse_deepmimic_character(" \n", "c.txt").expect_err("empty").to_string(), "c.txt: empty input");
    assert!(parse_deepmimic_character("{}", "c.txt").expect_err("no skeleton").to_string().contains("Skeleton"));
    let bad_type = CHARACTER.replace("revolute", "prismatic");
    assert!(parse_deepmimic_character(&bad_type, "c.txt").is_err());
}

#[test]
fn all_deepmimic_clips_import_with_plausible_height() {
    let Some(char_text) = shared_text("data/mocap/deepmimic/character_humanoid3d.txt", "DeepMimic character") else {
        return;
    };
    let Some(dir) = shared_path("data/mocap/deepmimic", "DeepMimic clips") else { return };
    let c = parse_deepmimic_character(&char_text, "character_humanoid3d.txt").expect("character");
    assert_eq!(c.frame_len(), 44);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("list")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("humanoid3d_")))
        .collect();
    files.sort();
    assert_eq!(files.len(), 15);
    for path in &files {
        let file = path.file_name().and_then(|n| n.to_str()).expect("name");
        let text = std::fs::read_to_string(path).expect("read");
        let m = parse_deepmimic_motion(&text, &c, file).unwrap_or_else(|e| panic!("{e}"));
        // 16 fps (backflip) to 60 fps.
        assert!((15.0..=65.0).contains(&m.fps), "{file}: {} fps", m.fps);
        for f in 0..m.frames.len() {
            let p = m.global_positions(f).expect("frame");
            assert!(p.iter().all(|v| v.iter().all(|x| x.is_finite())), "{file} frame {f}");
        }
        assert_ne!(label_from_metadata(None, None, file), Label::Other, "{file}");
    }
    let walk = std::fs::read_to_string(dir.join("humanoid3d_walk.txt")).expect("walk");
    let m = parse_deepmimic_motion(&walk, &c, "humanoid3d_walk.txt").expect("walk");
    let map = m.canonical();
    let j = |k: Canon| map.get(k).expect("canonical joint");
    let p = m.global_positions(0).expect("frame 0");
    let neck_over_ankle = p[j(Canon::Neck)].z - p[j(Canon::LeftAnkle)].z;
    eprintln!("DeepMimic walk frame 0: neck {neck_over_ankle:.3} m above the ankle, pelvis at {:.3} m", p[0].z);
    assert!((1.15..1.45).contains(&neck_over_ankle), "{neck_over_ankle}");
    assert!(p[j(Canon::LeftAnkle)].z < 0.2 && p[j(Canon::RightAnkle)].z < 0.2);
    // The walk goes along +X with the left side at +Y.
    let last = m.global_positions(m.frames.len() - 1).expect("last");
    assert!(last[0].x - p[0].x > 0.5, "walks forward along +X");
    assert!(p[j(Canon::LeftHip)].y > p[j(Canon::RightHip)].y, "left hip on the left");
    assert!(map.get(Canon::Head).is_none() && map.get(Canon::RightWrist).is_some());

    fuzz_text(&char_text, 100, 6, |t| parse_deepmimic_character(t, "c.txt").is_ok());
    fuzz_text(&walk, 300, 7, |t| parse_deepmimic_motion(t, &c, "w.txt").is_ok());
    for k in 0..20 {
        assert!(parse_deepmimic_motion(cut(&walk, f64::from(k) / 20.0), &c, "w.txt").is_err(), "cut {k}/20");
    }
}
