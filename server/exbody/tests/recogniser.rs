//! The action recogniser in Rust against its Python twin: `tests/golden/recogniser_v1.json`
//! holds poses (a walk stitched into a dance, turned so the heading crosses ±π), the windows
//! `policies/training/recogniser.py` computed from them with numpy, and what onnxruntime made
//! of each with the committed model. The server's features (`exbody_policy::recogniser`) and
//! tract must give the same, so what the loop recognises is what the evaluation measured.

use std::path::PathBuf;

use exbody_policy::recogniser::{self, Pose, SAMPLE_DIM};

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn golden() -> serde_json::Value {
    let text = std::fs::read_to_string(repo_root().join("tests/golden/recogniser_v1.json")).expect("golden file");
    serde_json::from_str(&text).expect("json")
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect()
}

fn poses(g: &serde_json::Value) -> Vec<Pose> {
    let (pos, quat, joints) = (&g["root_pos"], &g["root_quat"], &g["joints"]);
    (0..pos.as_array().expect("rows").len())
        .map(|i| Pose {
            root_pos_m: floats(&pos[i]).try_into().expect("3"),
            root_quat_wxyz: floats(&quat[i]).try_into().expect("4"),
            joint_pos_rad: floats(&joints[i]).try_into().expect("23"),
        })
        .collect()
}

#[test]
fn the_servers_windows_and_probabilities_are_the_pythons() {
    let g = golden();
    let poses = poses(&g);
    let manifest_path = repo_root().join("policies/recogniser/recogniser.toml");
    let model = exbody::assets::load_recogniser(&manifest_path).expect("the committed recogniser loads");
    let m = model.manifest().clone();
    assert_eq!(m.labels, g["labels"].as_array().expect("labels").iter().map(|l| l.as_str().expect("str").to_owned()).collect::<Vec<_>>());
    let (mut worst_feature, mut worst_prob) = (0.0f64, 0.0f64);
    for (k, t) in g["ticks"].as_array().expect("ticks").iter().enumerate() {
        let t = t.as_u64().expect("tick") as usize;
        let ours = recogniser::window_features(&poses[..=t], m.stride_ticks as usize, m.samples as usize, m.lag(), m.control_hz);
        let theirs = floats(&g["windows"][k]);
        assert_eq!(ours.len(), theirs.len());
        for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            let d = (f64::from(*a) - b).abs();
            worst_feature = worst_feature.max(d);
            assert!(d <= 1e-5 * (1.0 + b.abs()), "tick {t}: value {i} (sample {}, feature {}): {a} vs {b}", i / SAMPLE_DIM, i % SAMPLE_DIM);
        }
        let probs = model.classify(&ours).expect("classify");
        for (i, (p, q)) in probs.iter().zip(floats(&g["probs"][k])).enumerate() {
            let d = (f64::from(*p) - q).abs();
            worst_prob = worst_prob.max(d);
            assert!(d <= 1e-4, "tick {t}: {} {p} vs {q}", m.labels[i]);
        }
    }
    eprintln!("largest differences: feature {worst_feature:.2e}, probability {worst_prob:.2e}");
}

/// The loop's incremental window (a ring fed one pose a tick, run every stride) is the batch
/// window of the same poses.
#[test]
fn the_running_window_is_the_batch_window() {
    let g = golden();
    let poses = poses(&g);
    let model = exbody::assets::load_recogniser(&repo_root().join("policies/recogniser/recogniser.toml")).expect("recogniser");
    let m = model.manifest().clone();
    let mut state = model.state();
    for (t, p) in poses.iter().enumerate() {
        let Some(r) = state.push(&model, t as u64, *p).expect("push") else {
            assert!(t % m.stride_ticks as usize != 0, "no run at tick {t}");
            continue;
        };
        let batch = recogniser::window_features(&poses[..=t], m.stride_ticks as usize, m.samples as usize, m.lag(), m.control_hz);
        assert_eq!(r.probs, model.classify(&batch).expect("classify"), "tick {t}");
    }
}
