use super::*;
use crate::import::npy::tests::{npy_f8, npz};
use crate::test_support::{Rng, cut, fuzz_bytes, fuzz_text, shared_text, temp_dir};

fn csv_row(q_xyzw: [f64; 4], joint: f64) -> String {
    let mut v = vec![0.1, -0.2, 0.78];
    v.extend(q_xyzw);
    v.extend([joint; G1_NUM_JOINTS]);
    v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",")
}

#[test]
fn small_csv_converts_quaternion_order() {
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let text = format!("{}\n{}\n\n", csv_row([0.0, 0.0, 0.0, 1.0], 0.5), csv_row([0.0, 0.0, h, h], -0.25));
    let m = parse_g1_csv(&text, "dir/clip.csv", LAFAN1_G1_FPS).expect("parses");
    assert_eq!(m.name, "clip");
    assert_eq!(m.num_frames(), 2);
    assert_eq!(m.root_pos_m[0], [0.1, -0.2, 0.78]);
    assert_eq!(m.root_quat_wxyz[0], [1.0, 0.0, 0.0, 0.0]);
    let q = m.root_quat_wxyz[1];
    assert!((q[0] - h).abs() < 1e-12 && (q[3] - h).abs() < 1e-12);
    assert_eq!(m.joint_pos_rad[1], [-0.25; G1_NUM_JOINTS]);
    assert_eq!(m.exbody_joint_pos_rad()[0], [0.5; 23]);
}

#[test]
fn malformed_csv_is_refused_with_line_numbers() {
    let good = csv_row([0.0, 0.0, 0.0, 1.0], 0.0);
    let err = |t: &str| parse_g1_csv(t, "g.csv", LAFAN1_G1_FPS).expect_err("malformed").to_string();
    assert_eq!(err(""), "g.csv: empty input");
    assert_eq!(
        err(&format!("{good}\n{good},1\n")),
        "g.csv line 2: expected 36 values (x y z qx qy qz qw + 29 joints), got 37"
    );
    assert_eq!(err(&format!("{good}\n0.1,nan{}\n", &good[3..])), "g.csv line 2: column 2: value `nan` is not finite");
    let zero_q = csv_row([0.0, 0.0, 0.0, 0.0], 0.0);
    assert!(err(&zero_q).starts_with("g.csv line 1: root quaternion (x y z w) [0.0, 0.0, 0.0, 0.0] is not of unit norm"));
    assert!(err(&format!("x,y\n{good}\n")).starts_with("g.csv line 1: column 1"));
    assert!(parse_g1_csv(&good, "g.csv", -1.0).is_err());
}

#[test]
fn real_lafan1_g1_csv_imports() {
    let Some(text) = shared_text("data/g1_motions/lafan1_g1_csv/dance1_subject2_rev.csv", "LAFAN1 G1 dance clip") else {
        return;
    };
    let m = parse_g1_csv(&text, "dance1_subject2_rev.csv", LAFAN1_G1_FPS).expect("parses");
    let lines = text.lines().filter(|l| !l.trim().is_empty()).count();
    assert_eq!(m.num_frames(), lines);
    assert_eq!(m.num_frames(), 7001);
    assert!((m.duration_secs() - 7001.0 / 30.0).abs() < 1e-9);
    for q in &m.root_quat_wxyz {
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-12);
    }
    let z: Vec<f64> = m.root_pos_m.iter().map(|p| p[2]).collect();
    assert!(z.iter().all(|z| (0.2..1.2).contains(z)), "pelvis height stays plausible");
    assert!(m.joint_pos_rad.iter().flatten().all(|q| q.abs() < 4.0));
    assert_eq!(m.exbody_joint_pos_rad().len(), 7001);

    for k in 0..20 {
        match parse_g1_csv(cut(&text, f64::from(k) / 20.0), "c.csv", LAFAN1_G1_FPS) {
            Ok(c) => assert!(c.num_frames() <= m.num_frames()),
            Err(e) => assert!(e.to_string().starts_with("c.csv"), "{e}"),
        }
    }
    let head: String = text.lines().take(40).collect::<Vec<_>>().join("\n");
    fuzz_text(&head, 300, 17, |t| parse_g1_csv(t, "f.csv", LAFAN1_G1_FPS).is_ok());
}

fn beyondmimic(n: usize, bodies: usize, fps: bool) -> (Vec<u8>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut rng = Rng::new(18);
    let joints: Vec<f64> = (0..n * G1_NUM_JOINTS).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let pos: Vec<f64> = (0..n * bodies * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut quat = Vec::new();
    for _ in 0..n * bodies {
        let q: [f64; 4] = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        quat.extend(q.map(|v| v / norm));
    }
    let mut entries = vec![
        ("joint_pos", npy_f8(&[n, G1_NUM_JOINTS], &joints)),
        ("joint_vel", npy_f8(&[n, G1_NUM_JOINTS], &joints)),
        ("body_pos_w", npy_f8(&[n, bodies, 3], &pos)),
        ("body_quat_w", npy_f8(&[n, bodies, 4], &quat)),
    ];
    if fps {
        entries.push(("fps", npy_f8(&[1], &[50.0])));
    }
    (npz(&entries, true), joints, pos, quat)
}

#[test]
fn beyondmimic_npz_takes_the_root_from_body_zero() {
    let (n, bodies) = (6, 3);
    let (bytes, joints, pos, quat) = beyondmimic(n, bodies, true);
    let path = temp_dir("g1").join("motion.npz");
    std::fs::write(&path, &bytes).expect("write fixture");
    let bytes = std::fs::read(&path).expect("read fixture");
    let _ = std::fs::remove_file(&path);
    let m = parse_g1_npz(&bytes, "motion.npz", None).expect("parses");
    assert_eq!(m.name, "motion");
    assert_eq!(m.fps, 50.0);
    assert_eq!(m.num_frames(), n);
    for f in 0..n {
        assert_eq!(m.joint_pos_rad[f].to_vec(), joints[f * 29..(f + 1) * 29].to_vec());
        assert_eq!(m.root_pos_m[f].to_vec(), pos[f * bodies * 3..f * bodies * 3 + 3].to_vec());
        for k in 0..4 {
            assert!((m.root_quat_wxyz[f][k] - quat[f * bodies * 4 + k]).abs() < 1e-12);
        }
    }
    let (no_fps, _, _, _) = beyondmimic(2, 1, false);
    assert!(parse_g1_npz(&no_fps, "m.npz", None).expect_err("no fps").to_string().contains("no `fps`"));
    assert_eq!(parse_g1_npz(&no_fps, "m.npz", Some(30.0)).expect("fps given").fps, 30.0);
}

#[test]
fn root_arrays_and_errors() {
    let n = 2;
    let joints = npy_f8(&[n, 29], &[0.0; 58]);
    let root_pos = npy_f8(&[n, 3], &[0.0, 0.0, 0.8, 0.0, 0.0, 0.8]);
    let root_quat = npy_f8(&[n, 4], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
    let fps = npy_f8(&[], &[30.0]);
    let ok = npz(&[("joint_pos", joints.clone()), ("root_pos", root_pos.clone()), ("root_quat", root_quat.clone()), ("fps", fps.clone())], false);
    let m = parse_g1_npz(&ok, "r.npz", None).expect("root arrays");
    assert_eq!(m.root_pos_m[1], [0.0, 0.0, 0.8]);
    let err = |b: &[u8]| parse_g1_npz(b, "r.npz", Some(30.0)).expect_err("malformed").to_string();
    let no_root = npz(&[("joint_pos", joints.clone())], false);
    assert!(err(&no_root).starts_with("r.npz: no root pose"), "{}", err(&no_root));
    let narrow = npz(&[("joint_pos", npy_f8(&[n, 23], &[0.0; 46])), ("root_pos", root_pos.clone()), ("root_quat", root_quat.clone())], false);
    assert_eq!(err(&narrow), "r.npz array `joint_pos`: shape [2, 23]: expected 29 values per frame");
    let bad_q = npz(&[("joint_pos", joints.clone()), ("root_pos", root_pos.clone()), ("root_quat", npy_f8(&[n, 4], &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))], false);
    assert_eq!(err(&bad_q), "r.npz array `root_quat`: frame 1: quaternion [0.0, 0.0, 0.0, 0.0] is not of unit norm");
    let short = npz(&[("joint_pos", joints), ("root_pos", npy_f8(&[1, 3], &[0.0; 3])), ("root_quat", root_quat)], false);
    assert_eq!(err(&short), "r.npz array `root_pos`: 1 frames, but `joint_pos` has 2");
    assert_eq!(err(&[]), "r.npz: empty input");
    for k in 0..10 {
        assert!(parse_g1_npz(&ok[..ok.len() * k / 10], "r.npz", None).is_err(), "cut {k}/10");
    }
}

#[test]
fn random_damage_of_g1_npz_never_panics() {
    let (bytes, _, _, _) = beyondmimic(3, 2, true);
    let (ok, failed) = fuzz_bytes(&bytes, 400, 19, |b| parse_g1_npz(b, "f.npz", None).is_ok());
    assert!(failed > 0, "ok {ok}");
}
