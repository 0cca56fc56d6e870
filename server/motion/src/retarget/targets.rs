//! Scaled G1 targets from one human pose: root position and orientation, torso orientation,
//! the 12 key bodies and the foot directions.

use nalgebra::{UnitQuaternion, Vector3};

use exbody_schema::NUM_KEY_BODIES;

use crate::canon::Canon;

use super::Scaling;
use super::human::{self, CanonPose, HumanProportions};
use super::model::{RobotModel, key};

/// Clip-level (batch) or running (live) quantities the per-frame targets depend on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ClipParams {
    /// G1 leg length over the human's: scales the hip-centre trajectory (and, in
    /// [`Scaling::Global`], every offset).
    pub leg_scale: f64,
    /// Added to the z of every target: puts contact ankles at the G1's flat-foot height.
    pub height_offset_m: f64,
    /// The human foot's ankle→toe slope when flat (rad, positive = toes lower).
    pub foot_pitch_rad: f64,
    /// The pelvis and torso frames' pitch in the format's rest pose, removed from every frame
    /// ([`crate::CanonicalMap::rest_tilt_rad`]).
    pub rest_tilt_rad: [f64; 2],
}

impl ClipParams {
    pub(crate) fn leg_scale(model: &RobotModel, human: &HumanProportions) -> f64 {
        let g1 = model.proportions.thigh_m + model.proportions.shank_m;
        let h = human.leg_m();
        if h > 1e-3 { g1 / h } else { 1.0 }
    }
}

/// The IK's targets for one frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FrameTargets {
    pub root_pos: Vector3<f64>,
    pub pelvis_rot: UnitQuaternion<f64>,
    pub torso_rot: UnitQuaternion<f64>,
    /// Key bodies, [`exbody_schema::KEY_BODIES`] order.
    pub key: [Vector3<f64>; NUM_KEY_BODIES],
    /// Desired world direction of each foot's x axis (toward the toes).
    pub foot_dir: [Option<Vector3<f64>>; 2],
    /// Contact flags of the human feet.
    pub contact: [bool; 2],
    /// 0..1: how firmly each foot is held (1 during contact, ramping around it).
    pub stance: [f64; 2],
}

impl FrameTargets {
    /// Shifts every target up by `dz`.
    pub(crate) fn raise(&mut self, dz: f64) {
        let up = Vector3::new(0.0, 0.0, dz);
        self.root_pos += up;
        for k in &mut self.key {
            *k += up;
        }
    }
}

fn dir(to: Vector3<f64>, from: Vector3<f64>, fallback: Vector3<f64>) -> Vector3<f64> {
    (to - from).try_normalize(1e-9).unwrap_or(fallback)
}

/// Builds the targets of one (heading-aligned, filtered) human pose; contacts are left off.
pub(crate) fn build(model: &RobotModel, pose: &CanonPose, params: &ClipParams, scaling: Scaling) -> FrameTargets {
    let g = &model.proportions;
    let s = params.leg_scale;
    let hip_mid_h = pose.hip_mid();
    let mut hip_mid_t = hip_mid_h * s;
    hip_mid_t.z += params.height_offset_m;

    let untilt = |k: usize| UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -params.rest_tilt_rad[k]);
    let pelvis_rot = human::pelvis_frame(pose) * untilt(0);
    let torso_rot = human::torso_frame(pose) * untilt(1);
    let hip_mid_g1 = 0.5 * (g.hip_in_pelvis_m[0] + g.hip_in_pelvis_m[1]);
    let root_pos = hip_mid_t + pelvis_rot * (-hip_mid_g1);

    let mut key = [Vector3::zeros(); NUM_KEY_BODIES];
    match scaling {
        Scaling::PerSegment => {
            let waist = root_pos + pelvis_rot * g.waist_in_pelvis_m;
            let down = -Vector3::z();
            for side in 0..2 {
                let (hip, knee, ankle, shoulder, elbow, wrist) = limb(side);
                let base = if side == 0 { 0 } else { 6 };
                // The hip and shoulder key bodies swing about the hip/shoulder pitch axes: place
                // them for the pitch the limb's direction implies.
                let thigh = dir(pose.at(knee), pose.at(hip), down);
                let hip_t = root_pos + pelvis_rot * g.hip_swing[side].key_position(&(pelvis_rot.inverse() * thigh));
                let knee_t = hip_t + thigh * g.thigh_m;
                let ankle_t = knee_t + dir(pose.at(ankle), pose.at(knee), down) * g.shank_m;
                let upper_arm = dir(pose.at(elbow), pose.at(shoulder), down);
                let shoulder_t =
                    waist + torso_rot * g.shoulder_swing[side].key_position(&(torso_rot.inverse() * upper_arm));
                let elbow_t = shoulder_t + upper_arm * g.upper_arm_m;
                let hand_t = elbow_t + dir(pose.at(wrist), pose.at(elbow), down) * g.forearm_m;
                key[base + key::LEFT_HIP] = hip_t;
                key[base + key::LEFT_KNEE] = knee_t;
                key[base + key::LEFT_ANKLE] = ankle_t;
                key[base + key::LEFT_SHOULDER] = shoulder_t;
                key[base + key::LEFT_ELBOW] = elbow_t;
                key[base + key::LEFT_HAND] = hand_t;
            }
        }
        Scaling::Global => {
            for side in 0..2 {
                let (hip, knee, ankle, shoulder, elbow, wrist) = limb(side);
                let base = if side == 0 { 0 } else { 6 };
                for (k, c) in [hip, knee, ankle, shoulder, elbow, wrist].into_iter().enumerate() {
                    key[base + k] = hip_mid_t + (pose.at(c) - hip_mid_h) * s;
                }
            }
        }
    }

    let forward = flat(&(pelvis_rot * Vector3::x()));
    let foot_dir = std::array::from_fn(|side| {
        let d = human::toe_vector(pose, side)?;
        let h = steady_heading(&d, forward)?;
        let e = human::elevation(&d) + params.foot_pitch_rad;
        Some(h * e.cos() + Vector3::z() * e.sin())
    });

    FrameTargets { root_pos, pelvis_rot, torso_rot, key, foot_dir, contact: [false; 2], stance: [0.0; 2] }
}

/// The heading of a toe vector `d`, steadied where the toes point nearly straight down or up:
/// there its horizontal part (the cosine of the elevation) shrinks and turns at random, and a
/// toe passing under the ankle at push-off turns it half a turn, which made the G1's ankle
/// flip by a radian within three frames. Below half its length the pelvis heading `forward`
/// is mixed in, fully at vertical.
pub(crate) fn steady_heading(d: &Vector3<f64>, forward: Option<Vector3<f64>>) -> Option<Vector3<f64>> {
    let u = d.try_normalize(1e-9)?;
    let horizontal = Vector3::new(u.x, u.y, 0.0);
    match forward {
        Some(f) if horizontal.norm() < 0.5 => (horizontal + f * (0.5 - horizontal.norm())).try_normalize(1e-6),
        _ => flat(&horizontal),
    }
}

/// The canonical joints of one side: hip, knee, ankle, shoulder, elbow, wrist.
fn limb(side: usize) -> (Canon, Canon, Canon, Canon, Canon, Canon) {
    if side == 0 {
        (Canon::LeftHip, Canon::LeftKnee, Canon::LeftAnkle, Canon::LeftShoulder, Canon::LeftElbow, Canon::LeftWrist)
    } else {
        (
            Canon::RightHip,
            Canon::RightKnee,
            Canon::RightAnkle,
            Canon::RightShoulder,
            Canon::RightElbow,
            Canon::RightWrist,
        )
    }
}

/// The horizontal part of `d`, normalised (`None` when `d` is vertical).
pub(crate) fn flat(d: &Vector3<f64>) -> Option<Vector3<f64>> {
    Vector3::new(d.x, d.y, 0.0).try_normalize(1e-6)
}
