use nalgebra::{UnitQuaternion, Vector3};

use super::*;
use crate::canon::Canon;
use crate::import::npy::tests::{npy_f8, npz};
use crate::test_support::{Rng, fuzz_bytes, temp_dir};

fn random_poses(n: usize, width: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Rng::new(seed);
    let poses: Vec<f64> = (0..n * width).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let trans: Vec<f64> = (0..n * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
    (poses, trans)
}

fn amass_bytes(n: usize, width: usize, poses: &[f64], trans: &[f64], rate_key: &str) -> Vec<u8> {
    npz(
        &[
            ("poses", npy_f8(&[n, width], poses)),
            ("trans", npy_f8(&[n, 3], trans)),
            (rate_key, npy_f8(&[], &[120.0])),
            ("betas", npy_f8(&[16], &[0.5; 16])),
        ],
        true,
    )
}

/// SMPL forward kinematics done directly in the body frame, the textbook way.
fn reference_fk(pose: &[f64], trans: &[f64]) -> Vec<Vector3<f64>> {
    let rest: Vec<Vector3<f64>> = SMPL_NEUTRAL_REST_M.iter().map(|p| Vector3::from(*p)).collect();
    let mut g: Vec<UnitQuaternion<f64>> = Vec::new();
    let mut p: Vec<Vector3<f64>> = Vec::new();
    for j in 0..SMPL_NUM_JOINTS {
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(pose[3 * j], pose[3 * j + 1], pose[3 * j + 2]));
        match SMPL_PARENTS[j] {
            None => {
                g.push(r);
                p.push(Vector3::new(trans[0], trans[1], trans[2]) + rest[0]);
            }
            Some(parent) => {
                p.push(p[parent] + g[parent] * (rest[j] - rest[parent]));
                g.push(g[parent] * r);
            }
        }
    }
    p
}

#[test]
fn amass_positions_match_textbook_smpl_kinematics() {
    let n = 20;
    let (poses, trans) = random_poses(n, 72, 8);
    let bytes = amass_bytes(n, 72, &poses, &trans, "mocap_framerate");
    // Written to and read back from a file, as a caller would.
    let path = temp_dir("smpl").join("random_amass.npz");
    std::fs::write(&path, &bytes).expect("write fixture");
    let bytes = std::fs::read(&path).expect("read fixture");
    let _ = std::fs::remove_file(&path);
    let m = parse_amass_npz(&bytes, "random_amass.npz", &SmplOptions::default()).expect("parses");
    assert_eq!(m.name, "random_amass");
    assert_eq!(m.fps, 120.0);
    assert_eq!(m.frames.len(), n);
    for f in 0..n {
        let expect = reference_fk(&poses[72 * f..72 * (f + 1)], &trans[3 * f..3 * (f + 1)]);
        let got = m.global_positions(f).expect("frame");
        for j in 0..SMPL_NUM_JOINTS {
            assert!((got[j] - expect[j]).norm() < 1e-12, "frame {f} {}", SMPL_JOINTS[j]);
        }
    }
    let c = m.canonical();
    assert!(c.missing().is_empty());
    assert_eq!(c.get(Canon::LeftShoulder), Some(16));
    assert_eq!(c.get(Canon::Chest), Some(9));
}

#[test]
fn amass_standing_pose_is_upright_z_up_and_rest_pose_faces_x() {
    let mut pose = vec![0.0; 72];
    pose[0] = std::f64::consts::FRAC_PI_2; // AMASS: Rx(+90°) stands the Y-up body up in Z.
    let bytes = amass_bytes(1, 72, &pose, &[0.0, 0.0, 0.0], "mocap_frame_rate");
    let m = parse_amass_npz(&bytes, "stand.npz", &SmplOptions::default()).expect("parses");
    let p = m.global_positions(0).expect("frame");
    let head_over_ankle = p[15].z - p[7].z;
    assert!((head_over_ankle - 1.457).abs() < 1e-9, "{head_over_ankle}");
    assert!(p[1].x > p[2].x, "AMASS: left hip at +X");
    // The rest skeleton itself stands in the crate convention: up Z, left +Y, toes +X.
    let rest = m.skeleton.rest_positions();
    assert!(rest[15].z - rest[7].z > 1.4);
    assert!(rest[1].y > rest[2].y);
    assert!(rest[10].x > rest[7].x);
}

#[test]
fn wide_poses_use_the_body_joints_only() {
    let n = 3;
    let (poses, trans) = random_poses(n, 156, 9);
    let m = parse_amass_npz(&amass_bytes(n, 156, &poses, &trans, "mocap_framerate"), "h.npz", &SmplOptions::default())
        .expect("SMPL-H width");
    for f in &m.frames {
        assert_eq!(f.local_rot[22], UnitQuaternion::identity());
        assert_eq!(f.local_rot[23], UnitQuaternion::identity());
    }
    // Positions only depend on the 22 body joints, so they match the textbook FK.
    let mut pose72 = poses[..72].to_vec();
    pose72[66..].fill(0.0);
    let expect = reference_fk(&pose72, &trans[..3]);
    let got = m.global_positions(0).expect("frame");
    assert!((got[23] - expect[23]).norm() < 1e-12);
}

#[test]
fn frames_and_rates() {
    let (poses, trans) = random_poses(2, 72, 10);
    let bytes = amass_bytes(2, 72, &poses, &trans, "mocap_framerate");
    let y_up = SmplOptions { frame: Some(SmplFrame::YUp), fps: Some(30.0) };
    let a = parse_amass_npz(&bytes, "a.npz", &SmplOptions::default()).expect("z up");
    let b = parse_amass_npz(&bytes, "a.npz", &y_up).expect("y up");
    assert_eq!(b.fps, 30.0);
    let (pa, pb) = (a.global_positions(1).expect("f"), b.global_positions(1).expect("f"));
    for j in 0..SMPL_NUM_JOINTS {
        assert!((world_from_y_up() * pa[j] - pb[j]).norm() < 1e-12);
    }
    let no_rate = npz(&[("poses", npy_f8(&[2, 72], &poses)), ("trans", npy_f8(&[2, 3], &trans))], false);
    let e = parse_amass_npz(&no_rate, "n.npz", &SmplOptions::default()).expect_err("no rate").to_string();
    assert!(e.starts_with("n.npz: no frame rate"), "{e}");
    assert!(parse_amass_npz(&no_rate, "n.npz", &SmplOptions { fps: Some(60.0), ..Default::default() }).is_ok());
}

fn hybrik_bytes(n: usize, joints: usize, root: bool) -> (Vec<u8>, Vec<f64>, Vec<f64>) {
    let mut rng = Rng::new(12);
    let pos: Vec<f64> = (0..n * joints * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let root_trans: Vec<f64> = (0..n * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut entries = vec![("joints3d", npy_f8(&[n, joints, 3], &pos))];
    if root {
        entries.push(("root_trans", npy_f8(&[n, 3], &root_trans)));
    }
    (npz(&entries, true), pos, root_trans)
}

#[test]
fn hybrik_positions_in_camera_frame() {
    let (bytes, pos, root) = hybrik_bytes(4, 29, true);
    let opts = SmplOptions { fps: Some(30.0), ..Default::default() };
    let p = parse_hybrik_npz(&bytes, "h.npz", &opts).expect("parses");
    assert_eq!(p.num_frames(), 4);
    assert_eq!(p.joint_names.len(), 24);
    let cam = |f: usize, j: usize| {
        let at = (f * 29 + j) * 3;
        Vector3::new(pos[at] + root[3 * f], pos[at + 1] + root[3 * f + 1], pos[at + 2] + root[3 * f + 2])
    };
    // Camera (x right, y down, z away) → world (x = -z, y = x, z = -y).
    for f in 0..4 {
        for j in 0..24 {
            let c = cam(f, j);
            let w = p.positions_m[f][j];
            assert!((w[0] + c.z).abs() < 1e-12 && (w[1] - c.x).abs() < 1e-12 && (w[2] + c.y).abs() < 1e-12);
        }
    }
    assert!(p.canonical().missing().is_empty());
    match parse_smpl_npz(&bytes, "h.npz", &opts).expect("dispatch") {
        SmplImport::Positions(q) => assert_eq!(q, p),
        SmplImport::Motion(_) => panic!("positions expected"),
    }
    let e = parse_hybrik_npz(&bytes, "h.npz", &SmplOptions::default()).expect_err("no rate").to_string();
    assert!(e.contains("give SmplOptions::fps"), "{e}");
    let (no_root, _, _) = hybrik_bytes(2, 24, false);
    assert!(parse_hybrik_npz(&no_root, "h.npz", &opts).is_ok());
}

#[test]
fn malformed_smpl_npz_is_refused_with_the_array_name() {
    let (mut poses, trans) = random_poses(5, 72, 13);
    let opts = SmplOptions::default();
    let err = |b: &[u8]| parse_smpl_npz(b, "bad.npz", &opts).expect_err("malformed").to_string();
    assert_eq!(err(&[]), "bad.npz: empty input");
    assert!(err(b"PK\x03\x04 not really").starts_with("bad.npz: not a readable .npz"));
    let good = amass_bytes(5, 72, &poses, &trans, "mocap_framerate");
    for k in 1..10 {
        let cut = &good[..good.len() * k / 10];
        assert!(parse_smpl_npz(cut, "bad.npz", &opts).is_err(), "cut at {k}/10");
    }
    let narrow = npz(&[("poses", npy_f8(&[5, 69], &poses[..5 * 69])), ("trans", npy_f8(&[5, 3], &trans))], false);
    assert_eq!(err(&narrow), "bad.npz array `poses`: shape [5, 69]: expected (N, 72) or wider");
    let mismatch = npz(
        &[("poses", npy_f8(&[5, 72], &poses)), ("trans", npy_f8(&[4, 3], &trans[..12])), ("mocap_framerate", npy_f8(&[], &[30.0]))],
        false,
    );
    assert_eq!(err(&mismatch), "bad.npz array `trans`: 4 frames, but `poses` has 5");
    poses[3 * 72 + 5] = f64::NAN;
    assert_eq!(
        err(&amass_bytes(5, 72, &poses, &trans, "mocap_framerate")),
        "bad.npz array `poses`: frame 3: value 5 is not finite (NaN)"
    );
    let neither = npz(&[("betas", npy_f8(&[10], &[0.0; 10]))], false);
    assert!(err(&neither).contains("neither `poses` nor joint positions"));
    let bad_fps = npz(
        &[("poses", npy_f8(&[1, 72], &[0.0; 72])), ("trans", npy_f8(&[1, 3], &[0.0; 3])), ("mocap_framerate", npy_f8(&[2], &[1.0, 2.0]))],
        false,
    );
    assert_eq!(err(&bad_fps), "bad.npz array `mocap_framerate`: shape [2]: expected a scalar");
}

#[test]
fn random_damage_of_npz_never_panics() {
    let (poses, trans) = random_poses(4, 72, 14);
    for deflate in [false, true] {
        let entries = [("poses", npy_f8(&[4, 72], &poses)), ("trans", npy_f8(&[4, 3], &trans)), ("mocap_framerate", npy_f8(&[], &[30.0]))];
        let bytes = npz(&entries, deflate);
        let (ok, failed) = fuzz_bytes(&bytes, 300, 15, |b| parse_smpl_npz(b, "f.npz", &SmplOptions::default()).is_ok());
        assert!(failed > 0, "ok {ok}");
    }
    let (bytes, _, _) = hybrik_bytes(3, 24, true);
    let opts = SmplOptions { fps: Some(30.0), ..Default::default() };
    fuzz_bytes(&bytes, 300, 16, |b| parse_smpl_npz(b, "f.npz", &opts).is_ok());
}
