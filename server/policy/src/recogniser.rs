//! The action recogniser: a small ONNX classifier over a sliding window of the retargeted
//! reference, so that sources without a label (a webcam, VR) still select a specialist.
//!
//! Trained by `policies/training/recogniser.py` on the labelled clips; the manifest
//! (`policies/recogniser/recogniser.toml`) names the labels in output order, the window and
//! a confidence threshold. The features ("exbody-recogniser-v1", the same as the Python
//! `window_features`), per 50 Hz tick `u` of the reference (root position `p`, root
//! quaternion `q`, the 23 joints `j`; ticks before the first clamp to it):
//!
//! - `j_u` (23), `p_u.z` (1);
//! - `v = (p_u − p_{u−s}) / (s dt)` in the heading frame of `u` (3), with `s` the stride
//!   (5 ticks) and the heading `ψ = atan2(2(wz + xy), 1 − 2(y² + z²))`;
//! - the yaw rate `wrap(ψ_u − ψ_{u−s}) / (s dt)` (1);
//! - gravity in the root frame `R(q_u)ᵀ (0, 0, −1)` (3);
//!
//! 31 values a sample; the window at tick `t` is the samples `u = t − (n−1)s, …, t − s, t`,
//! oldest first (n = 20: 2 s), 620 values, normalised inside the model. The model runs every
//! `stride` ticks (10 Hz); between runs the last output holds.
//!
//! [`Recogniser`] is the model (shared, stateless); [`RecogniserState`] the window and the
//! last output, plain state the loop keeps in its checkpoints so replays decide the same.

use std::collections::VecDeque;
use std::sync::Arc;

use serde::Deserialize;
use tract_onnx::prelude::*;

use crate::PolicyError;
use crate::math;
use exbody_schema::ACTION_DIM;

/// The feature layout this runtime implements.
pub const FEATURES_V1: &str = "exbody-recogniser-v1";
/// Values a sample.
pub const SAMPLE_DIM: usize = ACTION_DIM + 1 + 3 + 1 + 3;

/// `recogniser.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RecogniserManifest {
    /// The feature layout (only [`FEATURES_V1`]).
    pub format: String,
    /// Class names in the model's output order.
    pub labels: Vec<String>,
    /// Ticks between samples of the window and between runs.
    pub stride_ticks: u32,
    /// Ticks the velocity and yaw rate are taken over (default: the stride).
    #[serde(default)]
    pub lag_ticks: Option<u32>,
    /// Values a sample (checked against [`SAMPLE_DIM`] when given).
    #[serde(default)]
    pub sample_features: Option<usize>,
    /// Samples in the window.
    pub samples: u32,
    /// The control rate the features assume.
    pub control_hz: f64,
    /// A label counts when its probability reaches this.
    pub threshold: f64,
    /// The ONNX file, relative to the manifest.
    #[serde(default = "default_model", alias = "onnx")]
    pub model: String,
    /// Input and output tensor names.
    #[serde(default = "default_input")]
    pub input: String,
    #[serde(default = "default_output")]
    pub output: String,
}

fn default_model() -> String {
    "recogniser.onnx".into()
}
fn default_input() -> String {
    "window".into()
}
fn default_output() -> String {
    "probs".into()
}

impl RecogniserManifest {
    pub fn parse(text: &str) -> Result<Self, PolicyError> {
        let m: Self = toml::from_str(text).map_err(|e| PolicyError::ManifestSyntax(format!("recogniser: {e}")))?;
        let bad = |reason: String| PolicyError::Manifest { name: "recogniser".into(), reason };
        if m.format != FEATURES_V1 {
            return Err(bad(format!("format `{}` is not `{FEATURES_V1}`, the only one this server computes", m.format)));
        }
        if m.labels.is_empty() {
            return Err(bad("no labels".into()));
        }
        if m.stride_ticks == 0 || m.samples == 0 || m.samples > 1000 || m.stride_ticks > 1000 {
            return Err(bad(format!("stride_ticks {} / samples {} out of range", m.stride_ticks, m.samples)));
        }
        if m.lag_ticks.is_some_and(|l| l == 0 || l > 1000) {
            return Err(bad(format!("lag_ticks {:?} out of range", m.lag_ticks)));
        }
        if let Some(n) = m.sample_features
            && n != SAMPLE_DIM
        {
            return Err(bad(format!("{n} values a sample; {FEATURES_V1} has {SAMPLE_DIM}")));
        }
        if !(m.control_hz.is_finite() && m.control_hz > 0.0) {
            return Err(bad(format!("control_hz {}", m.control_hz)));
        }
        if !(0.0..=1.0).contains(&m.threshold) {
            return Err(bad(format!("threshold {} is not in [0, 1]", m.threshold)));
        }
        Ok(m)
    }

    pub fn window_len(&self) -> usize {
        self.samples as usize * SAMPLE_DIM
    }

    pub fn lag(&self) -> usize {
        self.lag_ticks.unwrap_or(self.stride_ticks) as usize
    }
}

/// One reference pose as the recogniser reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub root_pos_m: [f64; 3],
    pub root_quat_wxyz: [f64; 4],
    pub joint_pos_rad: [f64; ACTION_DIM],
}

/// What the recogniser said at its last run.
#[derive(Debug, Clone, PartialEq)]
pub struct Recognition {
    /// The most probable class and its probability.
    pub label: String,
    pub confidence: f64,
    /// Every class's probability, the manifest's order.
    pub probs: Vec<f32>,
    /// The tick it ran at.
    pub tick: u64,
}

impl Recognition {
    /// The label when it is confident enough.
    pub fn confident(&self, threshold: f64) -> Option<&str> {
        (self.confidence >= threshold).then_some(self.label.as_str())
    }
}

/// The model (cheap to clone: shared).
#[derive(Clone)]
pub struct Recogniser {
    manifest: Arc<RecogniserManifest>,
    plan: Arc<TypedSimplePlan>,
    hash: String,
}

impl std::fmt::Debug for Recogniser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recogniser").field("manifest", &self.manifest).field("hash", &self.hash).finish()
    }
}

impl Recogniser {
    /// Loads the model and checks it against the manifest (input size, one output per label).
    pub fn load(onnx_bytes: &[u8], manifest: RecogniserManifest) -> Result<Self, PolicyError> {
        let onnx_err = |e: TractError| PolicyError::Onnx { name: "recogniser".into(), reason: format!("{e:#}") };
        let mismatch = |reason: String| PolicyError::Mismatch { name: "recogniser".into(), reason };
        let mut model = tract_onnx::onnx().model_for_read(&mut &onnx_bytes[..]).map_err(onnx_err)?;
        let inputs: Vec<String> =
            model.input_outlets().map_err(onnx_err)?.iter().map(|o| model.node(o.node).name.clone()).collect();
        if inputs != [manifest.input.clone()] {
            return Err(mismatch(format!("inputs {inputs:?}, the manifest says [{:?}]", manifest.input)));
        }
        let n = manifest.window_len();
        model.set_input_fact(0, InferenceFact::dt_shape(DatumType::F32, tvec![1, n])).map_err(onnx_err)?;
        model.select_outputs_by_name([manifest.output.as_str()]).map_err(|e| {
            mismatch(format!("no output `{}`: {e:#}", manifest.output))
        })?;
        let typed = model
            .into_optimized()
            .map_err(|e| mismatch(format!("the model rejects a window of shape [1, {n}]: {e:#}")))?;
        let out = typed.output_fact(0).map_err(onnx_err)?;
        let classes: Option<usize> = out.shape.as_concrete().map(|s| s.iter().product());
        if classes != Some(manifest.labels.len()) {
            return Err(mismatch(format!(
                "the model gives {classes:?} classes, the manifest lists {} labels",
                manifest.labels.len()
            )));
        }
        let plan = typed.into_runnable().map_err(onnx_err)?;
        let hash = format!("onnx:{:016x}", fnv1a(onnx_bytes));
        Ok(Self { manifest: Arc::new(manifest), plan, hash })
    }

    pub fn manifest(&self) -> &RecogniserManifest {
        &self.manifest
    }

    /// Identifies the model bytes (recorded, checked at replay).
    pub fn content_hash(&self) -> &str {
        &self.hash
    }

    /// The class probabilities of one window ([`window_features`]).
    pub fn classify(&self, window: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let err = |e: TractError| PolicyError::Onnx { name: "recogniser".into(), reason: format!("{e:#}") };
        let input = Tensor::from_shape(&[1, window.len()], window).map_err(err)?;
        let out = self.plan.run(tvec![input.into_tvalue()]).map_err(err)?;
        let view = out[0].try_as_plain_ram().map_err(err)?;
        Ok(view.as_slice::<f32>().map_err(err)?.to_vec())
    }

    /// A fresh window for this model.
    pub fn state(&self) -> RecogniserState {
        RecogniserState::new(&self.manifest)
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3))
}

fn wrap_pi(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + two_pi } else { r }
}

/// The sample of tick `u` given the pose `lag` ticks before (see the module doc).
fn sample(now: &Pose, before: &Pose, lag_secs: f64, out: &mut Vec<f32>) {
    let q = math::normalize(now.root_quat_wxyz);
    let yaw = math::yaw(q);
    let yaw_before = math::yaw(math::normalize(before.root_quat_wxyz));
    let v: [f64; 3] = std::array::from_fn(|i| (now.root_pos_m[i] - before.root_pos_m[i]) / lag_secs);
    let (s, c) = yaw.sin_cos();
    let g = math::rotate_inv(q, [0.0, 0.0, -1.0]);
    out.extend(now.joint_pos_rad.iter().map(|v| *v as f32));
    out.push(now.root_pos_m[2] as f32);
    out.extend([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]].map(|x| x as f32));
    out.push((wrap_pi(yaw - yaw_before) / lag_secs) as f32);
    out.extend(g.map(|x| x as f32));
}

/// The window ending at the last of `history` (oldest first, one pose a tick; earlier ticks
/// clamp to the first): `samples` samples `stride` ticks apart, velocities over `lag` ticks.
pub fn window_features(history: &[Pose], stride: usize, samples: usize, lag: usize, control_hz: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(samples * SAMPLE_DIM);
    let Some(last) = history.len().checked_sub(1) else {
        return out;
    };
    let at = |k: isize| &history[k.clamp(0, last as isize) as usize];
    let lag_secs = lag as f64 / control_hz;
    for i in (0..samples).rev() {
        let u = last as isize - (i * stride) as isize;
        sample(at(u), at(u - lag as isize), lag_secs, &mut out);
    }
    out
}

/// The recogniser's window over the reference and its last output.
#[derive(Debug, Clone, PartialEq)]
pub struct RecogniserState {
    history: VecDeque<Pose>,
    capacity: usize,
    stride: usize,
    lag: usize,
    samples: usize,
    control_hz: f64,
    /// Ticks seen since the window was cleared.
    seen: u64,
    last: Option<Recognition>,
}

impl RecogniserState {
    fn new(m: &RecogniserManifest) -> Self {
        let (stride, samples, lag) = (m.stride_ticks as usize, m.samples as usize, m.lag());
        let capacity = (samples - 1) * stride + lag + 1;
        Self { history: VecDeque::with_capacity(capacity), capacity, stride, lag, samples, control_hz: m.control_hz, seen: 0, last: None }
    }

    /// Forgets the window (a new source, a stale one): the next pose starts it again.
    pub fn clear(&mut self) {
        self.history.clear();
        self.seen = 0;
        self.last = None;
    }

    pub fn last(&self) -> Option<&Recognition> {
        self.last.as_ref()
    }

    /// One tick's pose; every `stride` ticks (the first at once) the model runs on the
    /// window. Returns the new recognition when it ran.
    pub fn push(&mut self, model: &Recogniser, tick: u64, pose: Pose) -> Result<Option<&Recognition>, PolicyError> {
        if !(pose.root_pos_m.iter().chain(&pose.root_quat_wxyz).chain(&pose.joint_pos_rad).all(|v| v.is_finite())) {
            return Err(PolicyError::Manifest { name: "recogniser".into(), reason: "a non-finite reference pose".into() });
        }
        if self.history.len() == self.capacity {
            self.history.pop_front();
        }
        self.history.push_back(pose);
        let due = self.seen % self.stride as u64 == 0;
        self.seen += 1;
        if !due {
            return Ok(None);
        }
        // The ring in one slice, in place: no copy of the history in the tick.
        let hist = self.history.make_contiguous();
        let window = window_features(hist, self.stride, self.samples, self.lag, self.control_hz);
        let probs = model.classify(&window)?;
        let (best, p) = probs
            .iter()
            .enumerate()
            .fold((0, f32::NEG_INFINITY), |(bi, bp), (i, p)| if *p > bp { (i, *p) } else { (bi, bp) });
        let label = model.manifest.labels.get(best).cloned().unwrap_or_default();
        self.last = Some(Recognition { label, confidence: f64::from(p), probs, tick });
        Ok(self.last.as_ref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, yaw: f64) -> Pose {
        Pose { root_pos_m: [x, y, 0.8], root_quat_wxyz: math::from_yaw(yaw), joint_pos_rad: [0.1; ACTION_DIM] }
    }

    #[test]
    fn a_root_walking_sideways_in_its_heading_reads_as_sideways() {
        // Heading 90 degrees, moving +y in the world at 1 m/s: forward in the heading frame.
        let hist: Vec<Pose> = (0..200).map(|t| pose(0.0, t as f64 * 0.02, std::f64::consts::FRAC_PI_2)).collect();
        let w = window_features(&hist, 5, 20, 5, 50.0);
        assert_eq!(w.len(), 20 * SAMPLE_DIM);
        let last = &w[19 * SAMPLE_DIM..];
        assert!((last[23] - 0.8).abs() < 1e-6);
        assert!((last[24] - 1.0).abs() < 1e-5 && last[25].abs() < 1e-5 && last[26].abs() < 1e-6, "{:?}", &last[24..27]);
        assert!(last[27].abs() < 1e-6);
        assert!((last[30] + 1.0).abs() < 1e-6 && last[28].abs() < 1e-6);
    }

    #[test]
    fn a_turn_through_pi_gives_its_yaw_rate_and_early_ticks_clamp_to_the_first() {
        // 2 rad/s, through the ±pi seam.
        let hist: Vec<Pose> = (0..150).map(|t| pose(0.0, 0.0, 3.0 + t as f64 * 0.04)).collect();
        let w = window_features(&hist, 5, 20, 5, 50.0);
        for k in 0..20 {
            let s = &w[k * SAMPLE_DIM..(k + 1) * SAMPLE_DIM];
            assert!((s[27] - 2.0).abs() < 1e-4, "sample {k}: {}", s[27]);
        }
        // Three ticks: every sample but the last clamps to the first pose (no motion).
        let w = window_features(&hist[..3], 5, 20, 5, 50.0);
        assert_eq!(w[27], 0.0);
        let last = &w[19 * SAMPLE_DIM..];
        assert!((last[27] - 0.04 * 2.0 / 0.1).abs() < 1e-4, "{}", last[27]);
    }

    #[test]
    fn bad_manifests_are_refused_with_the_reason() {
        let ok = "format = \"exbody-recogniser-v1\"\nlabels = [\"walk\", \"dance\"]\nstride_ticks = 5\nsamples = 20\ncontrol_hz = 50.0\nthreshold = 0.6\n";
        assert!(RecogniserManifest::parse(ok).is_ok());
        for (text, want) in [
            (ok.replace("v1", "v9"), "format"),
            (ok.replace("[\"walk\", \"dance\"]", "[]"), "no labels"),
            (ok.replace("stride_ticks = 5", "stride_ticks = 0"), "out of range"),
            (ok.replace("0.6", "1.5"), "threshold"),
        ] {
            let e = RecogniserManifest::parse(&text).expect_err(want).to_string();
            assert!(e.contains(want), "{e}");
        }
    }
}
