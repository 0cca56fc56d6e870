//! Retargeting human motion onto the G1 (29-DoF body with the wrists welded → the 23 ExBody2
//! joints).
//!
//! Input: global joint positions per frame ([`HumanPositions`], Z up, X forward, metres) plus
//! the [`CanonicalMap`] naming its pelvis, hips, knees, ankles, toes, spine/chest/neck,
//! shoulders, elbows and wrists. Output: G1 reference frames at 50 Hz ([`RefFrame`]).
//!
//! Pipeline (one code path for files and live streams; see `motion_sources/RETARGETING.md`):
//! 1. **Resample** to the output rate (batch; a live stream is retargeted at its own rate) and
//!    **smooth**: zero-phase Gaussian over the clip (batch), one-euro filter (live, causal).
//! 2. **Heading**: the whole motion is turned about Z and shifted so that at the first frame
//!    the pelvis faces +X with its hip centre at x = y = 0.
//! 3. **Scaling** ([`Scaling::PerSegment`], the default): the hip-centre trajectory is scaled
//!    by the leg-length ratio (G1 hip→knee→ankle over the human's, median over the clip); the
//!    pelvis and torso take the human's orientations with the G1's own hip/waist/shoulder
//!    geometry; every limb segment keeps the human's direction with the G1's length. The
//!    alternative [`Scaling::Global`] scales all human offsets by the one leg ratio.
//! 4. **Contacts** per foot from the human's ankle/toe height above the clip's floor and their
//!    horizontal speed; the clip height is fixed so contact ankles sit at the G1's flat-foot
//!    ankle height (sole box bottom on z = 0); during contact the ankle target is held still
//!    (batch: at the segment's mean; live: where contact began), the sole held flat, with a
//!    short blend in/out.
//! 5. **Whole-body IK** (`ik.rs`): damped least squares (Levenberg–Marquardt) on the floating
//!    base + 23 joints with an analytic Jacobian, targets = 12 key bodies, root position,
//!    pelvis and torso orientation, foot direction, flat contact soles and a one-sided ground
//!    penalty; warm-started from the previous frame; joint limits by projection (clamping
//!    after every step, so the output never violates them).
//! 6. **Output**: root pose, joints, key bodies in the heading frame, root linear/angular
//!    velocity in the heading frame (central differences in batch, backward live), contacts.

mod batch;
mod contact;
mod filter;
pub(crate) mod human;
mod ik;
mod live;
pub mod metrics;
pub mod model;
mod targets;

#[cfg(test)]
mod tests;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use serde::Serialize;

use exbody_schema::{ACTION_DIM, MotionFrame, NUM_KEY_BODIES};

use crate::labels::Label;

pub use batch::{Reference, resample_positions, retarget_clip, retarget_clip_with_reference};
pub use human::{HumanProportions, REQUIRED};
pub use live::Retargeter;
pub use metrics::{ClipMetrics, evaluate};
pub use model::{G1Proportions, RobotModel};

/// Version of the retargeting algorithm and its defaults; part of every cache key and stored
/// with every library clip. Bump it whenever the output for a given input changes.
/// 2: SMPL sources lose their rest pose's pelvis and torso tilt ([`crate::CanonicalMap::rest_tilt_rad`]).
/// 3: output joints move at most at their URDF velocity limits from one frame to the next.
/// 4: BVH position channels below the root are applied (they were ignored: walks on the spot).
/// 5: the arms keep clear of the trunk and legs (a self-clearance term on the URDF's shapes);
///    a contact blends in over 10 frames (was 4), and the toe heading is steadied where the
///    toes point nearly straight down (TWIST2 fell on fewer of the retargeted clips: 91.7% of
///    loops without a fall in the twin on the retargeting benchmark's 12 clips, was 77.8%).
/// 6: no arm restarts for a key body whose target lies inside the trunk or a thigh (the
///    clearance holds it off; restarts only moved the arm elsewhere): the live retargeter's p99
///    per frame 2.8 ms → 0.25 ms; on 40 CMU clips, 16 changed, the human-relative measures
///    within 10% (the deepest floor penetration 50 → 29 mm).
pub const RETARGET_VERSION: u32 = 6;

/// The output rate of retargeted clips.
pub const OUTPUT_FPS: f64 = 50.0;

/// Why retargeting refused its input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetargetError {
    #[error("G1 model: {0}")]
    Model(String),
    #[error("the source has no `{0}` joint (needed for retargeting)")]
    MissingJoint(&'static str),
    #[error("frame {frame}: {msg}")]
    Frame { frame: usize, msg: String },
    #[error("the clip has no frames")]
    Empty,
    #[error("frame rate {0} is not a positive number")]
    BadFps(f64),
    #[error("config: {0}")]
    Config(String),
}

/// How the human's proportions become the G1's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scaling {
    /// Hip trajectory scaled by the leg ratio; every segment keeps the human's direction and
    /// takes the G1's length; pelvis and torso use the G1's own geometry.
    PerSegment,
    /// Every offset from the hip centre scaled by the one leg ratio.
    Global,
}

/// Contact detection on the human feet and the contact hold.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ContactConfig {
    /// A foot joint (ankle or toe) is low when within this height of the clip's floor for that
    /// joint (human metres).
    pub height_m: f64,
    /// ... and still when its horizontal speed is below this (human m/s).
    pub speed_mps: f64,
    /// Contacts and gaps shorter than this many output frames are removed.
    pub min_frames: usize,
    /// Output frames over which a held foot blends in before and out after contact.
    pub blend_frames: usize,
}

/// The live stream's causal filter on the human joint positions (one-euro).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiveFilterConfig {
    pub min_cutoff_hz: f64,
    pub beta: f64,
    pub d_cutoff_hz: f64,
}

/// Iteration budget of the IK.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IkConfig {
    /// Levenberg–Marquardt iterations for the first frame (from the default pose).
    pub first_frame_iters: usize,
    /// Iterations per later frame (warm-started from the previous solution).
    pub iters: usize,
    /// Stop when a step moves no coordinate by more than this (m or rad).
    pub step_tolerance: f64,
    /// Initial damping λ (added to the diagonal of JᵀWJ).
    pub initial_damping: f64,
    /// An arm whose elbow or hand ends farther than this from its target is re-solved from a
    /// few seed poses (0 = never), unless every such target lies inside the trunk or a thigh,
    /// where the clearance holds the arm off by design.
    pub restart_error_m: f64,
    /// Iterations per restart.
    pub restart_iters: usize,
    /// The output joints move at most at this fraction of their URDF velocity limits from one
    /// frame to the next (0 = unlimited): the solver itself stays free to change branch (a
    /// restart, a gimbal-locked shoulder) but the change is spread over the frames the limits
    /// need, zero-phase in batch (`filter::slew_limit_zero_phase`), causally live. Without
    /// it a joint could jump by radians in one frame (177 rad/s against a 37 rad/s limit).
    pub joint_speed_limit_scale: f64,
    /// Gap the self-clearance term keeps between the arm and the trunk/leg collision shapes
    /// (m; the URDF's shapes, see [`model::ClearanceShapes`]).
    pub clearance_m: f64,
}

/// Weights of the IK's squared residuals (position residuals in metres, direction residuals
/// as unit-vector differences, ≈ radians).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IkWeights {
    pub key_body: f64,
    pub hand: f64,
    /// Ankle key body of a foot in contact.
    pub contact_ankle: f64,
    pub root_pos: f64,
    pub pelvis_rot: f64,
    pub torso_rot: f64,
    /// Foot forward axis towards the toes.
    pub foot_dir: f64,
    /// Sole normal up during contact.
    pub foot_flat: f64,
    /// One-sided: sole corners below the ground.
    pub ground: f64,
    /// Joint angles towards the previous frame's.
    pub temporal: f64,
    /// Joint angles towards the default pose.
    pub posture: f64,
    /// One-sided: arm collision shapes closer to the trunk and leg shapes than
    /// [`IkConfig::clearance_m`] (metres of overlap).
    pub self_clearance: f64,
}

/// Every choice of the retargeting; part of the cache key.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RetargetConfig {
    /// Output frame rate of [`retarget_clip`].
    pub out_fps: f64,
    pub scaling: Scaling,
    /// Zero-phase Gaussian σ (output frames) on the human joints, batch only; 0 = off.
    pub smoothing_sigma_frames: f64,
    pub live_filter: LiveFilterConfig,
    pub contact: ContactConfig,
    /// Fix the clip height from the contacts and keep soles above the ground.
    pub ground: bool,
    /// Hold contact feet still (anti-skating).
    pub lock_contacts: bool,
    /// The human foot's ankle→toe slope when the foot is flat (rad, positive = toes lower);
    /// `None` measures it from the clip's contact frames.
    pub foot_rest_pitch_rad: Option<f64>,
    pub ik: IkConfig,
    pub weights: IkWeights,
}

impl Default for RetargetConfig {
    fn default() -> Self {
        Self {
            out_fps: OUTPUT_FPS,
            scaling: Scaling::PerSegment,
            smoothing_sigma_frames: 1.0,
            live_filter: LiveFilterConfig { min_cutoff_hz: 8.0, beta: 1.0, d_cutoff_hz: 2.0 },
            contact: ContactConfig { height_m: 0.05, speed_mps: 0.4, min_frames: 3, blend_frames: 10 },
            ground: true,
            lock_contacts: true,
            foot_rest_pitch_rad: None,
            ik: IkConfig {
                first_frame_iters: 80,
                iters: 6,
                step_tolerance: 1e-5,
                initial_damping: 1e-3,
                restart_error_m: 0.05,
                restart_iters: 15,
                joint_speed_limit_scale: 1.0,
                clearance_m: 0.01,
            },
            weights: IkWeights {
                key_body: 1.0,
                hand: 1.0,
                contact_ankle: 20.0,
                root_pos: 1.0,
                pelvis_rot: 0.02,
                torso_rot: 0.02,
                foot_dir: 0.01,
                foot_flat: 0.5,
                ground: 200.0,
                temporal: 1e-4,
                posture: 1e-5,
                self_clearance: 50.0,
            },
        }
    }
}

impl RetargetConfig {
    /// Refuses rates, thresholds and weights that are not finite and positive where needed.
    pub fn validate(&self) -> Result<(), RetargetError> {
        let bad = |what: &str, v: f64| RetargetError::Config(format!("{what} = {v} is out of range"));
        if !(self.out_fps.is_finite() && self.out_fps > 0.0) {
            return Err(bad("out_fps", self.out_fps));
        }
        let nonneg = [
            ("smoothing_sigma_frames", self.smoothing_sigma_frames),
            ("contact.height_m", self.contact.height_m),
            ("contact.speed_mps", self.contact.speed_mps),
            ("ik.step_tolerance", self.ik.step_tolerance),
            ("ik.initial_damping", self.ik.initial_damping),
            ("ik.restart_error_m", self.ik.restart_error_m),
            ("ik.joint_speed_limit_scale", self.ik.joint_speed_limit_scale),
            ("ik.clearance_m", self.ik.clearance_m),
            ("weights.self_clearance", self.weights.self_clearance),
            ("weights.key_body", self.weights.key_body),
            ("weights.hand", self.weights.hand),
            ("weights.contact_ankle", self.weights.contact_ankle),
            ("weights.root_pos", self.weights.root_pos),
            ("weights.pelvis_rot", self.weights.pelvis_rot),
            ("weights.torso_rot", self.weights.torso_rot),
            ("weights.foot_dir", self.weights.foot_dir),
            ("weights.foot_flat", self.weights.foot_flat),
            ("weights.ground", self.weights.ground),
            ("weights.temporal", self.weights.temporal),
            ("weights.posture", self.weights.posture),
        ];
        for (what, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(what, v));
            }
        }
        let f = &self.live_filter;
        for (what, v) in [("live_filter.min_cutoff_hz", f.min_cutoff_hz), ("live_filter.d_cutoff_hz", f.d_cutoff_hz)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(what, v));
            }
        }
        if !(f.beta.is_finite() && f.beta >= 0.0) {
            return Err(bad("live_filter.beta", f.beta));
        }
        if let Some(p) = self.foot_rest_pitch_rad {
            if !p.is_finite() || p.abs() > 1.5 {
                return Err(bad("foot_rest_pitch_rad", p));
            }
        }
        Ok(())
    }

    /// A canonical text of every setting (for cache keys).
    pub fn fingerprint(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("unserialisable config: {e}"))
    }
}

/// One retargeted frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RefFrame {
    /// Pelvis position, world frame (Z up; ground at z = 0).
    pub root_pos_m: [f64; 3],
    /// World-from-pelvis rotation (w, x, y, z).
    pub root_quat_wxyz: [f64; 4],
    /// Joint targets in [`exbody_schema::EXBODY2_JOINTS`] order.
    pub joint_pos_rad: [f64; ACTION_DIM],
    /// Key bodies ([`exbody_schema::KEY_BODIES`]) in the heading frame: origin at the pelvis,
    /// rotated by the pelvis yaw only.
    pub keypoints_local_m: [[f64; 3]; NUM_KEY_BODIES],
    /// Pelvis linear velocity in the heading frame.
    pub root_lin_vel_local_mps: [f64; 3],
    /// Pelvis angular velocity in the heading frame.
    pub root_ang_vel_local_radps: [f64; 3],
    /// Foot contact (left, right).
    pub contact: [bool; 2],
}

impl RefFrame {
    /// Every number of the frame, by field, in the motion library's frame layout order.
    pub fn value_groups(&self) -> [(&'static str, &[f64]); 6] {
        [
            ("root_pos_m", &self.root_pos_m),
            ("root_quat_wxyz", &self.root_quat_wxyz),
            ("joint_pos_rad", &self.joint_pos_rad),
            ("keypoints_local_m", self.keypoints_local_m.as_flattened()),
            ("root_lin_vel_local_mps", &self.root_lin_vel_local_mps),
            ("root_ang_vel_local_radps", &self.root_ang_vel_local_radps),
        ]
    }

    /// The world-from-pelvis pose.
    pub fn root_pose(&self) -> Isometry3<f64> {
        let [w, x, y, z] = self.root_quat_wxyz;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        Isometry3::from_parts(Vector3::from(self.root_pos_m).into(), q)
    }

    /// The frame as a schema message.
    pub fn to_motion_frame(&self, source: &str, seq: u64, stamp_secs: f64, label: Option<Label>) -> MotionFrame {
        MotionFrame {
            source: source.to_owned(),
            seq,
            stamp_secs,
            label: label.map(|l| l.as_str().to_owned()),
            root_pos_m: self.root_pos_m,
            root_quat_wxyz: self.root_quat_wxyz,
            joint_pos_rad: self.joint_pos_rad.to_vec(),
            root_lin_vel_mps: Some(self.root_lin_vel_local_mps),
            root_ang_vel_radps: Some(self.root_ang_vel_local_radps),
            keypoints_m: Some(self.keypoints_local_m.iter().flatten().copied().collect()),
            wrist_pos_rad: None,
            foot_contact: Some(self.contact),
            lookahead: Vec::new(),
        }
    }
}

/// A retargeted clip at [`RetargetedClip::fps`] (50 Hz).
#[derive(Debug, Clone, PartialEq)]
pub struct RetargetedClip {
    pub name: String,
    pub label: Label,
    /// The file the human motion came from.
    pub source_file: String,
    /// Frame rate of the human source.
    pub source_fps: f64,
    pub fps: f64,
    /// [`RETARGET_VERSION`] of the code that produced it.
    pub retarget_version: u32,
    pub frames: Vec<RefFrame>,
}

impl RetargetedClip {
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    pub fn duration_secs(&self) -> f64 {
        if self.fps > 0.0 { self.frames.len() as f64 / self.fps } else { 0.0 }
    }

    /// Frame `index` as a schema message (`seq` = index, stamped at index / fps).
    pub fn motion_frame(&self, index: usize, source: &str) -> Option<MotionFrame> {
        let f = self.frames.get(index)?;
        Some(f.to_motion_frame(source, index as u64, index as f64 / self.fps, Some(self.label)))
    }
}

/// What [`retarget_clip`] needs to know about a clip besides its positions.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipInfo {
    pub name: String,
    pub label: Label,
    pub source_file: String,
}
