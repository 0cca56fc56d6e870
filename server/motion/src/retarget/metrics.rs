//! Quality of a retargeted clip, from the clip itself (forward kinematics of its root poses
//! and joints) against what it aimed at ([`Reference`]).

use std::time::Instant;

use nalgebra::Vector3;
use serde::Serialize;


use exbody_schema::NUM_KEY_BODIES;

use crate::canon::CanonicalMap;
use crate::human::HumanPositions;

use super::model::{FkState, RobotModel, key};
use super::{ClipInfo, Reference, RetargetConfig, RetargetError, RetargetedClip, retarget_clip_with_reference};

/// Key bodies of the lower body (hips, knees, ankles).
const LOWER: [usize; 6] =
    [key::LEFT_HIP, key::LEFT_KNEE, key::LEFT_ANKLE, key::RIGHT_HIP, key::RIGHT_KNEE, key::RIGHT_ANKLE];

/// Per-clip metrics.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ClipMetrics {
    pub frames: usize,
    /// Mean over frames and the 12 key bodies of |G1 key body − scaled human key body| (world).
    pub key_body_error_m: f64,
    /// The same over the hips, knees and ankles, and over the shoulders, elbows and hands.
    pub lower_key_body_error_m: f64,
    pub upper_key_body_error_m: f64,
    /// Frame × joint values outside the joint's limits.
    pub joint_limit_violations: usize,
    /// Foot-frames in contact.
    pub contact_foot_frames: usize,
    /// Mean and largest depth of the sole below z = 0 during contact (0 when above).
    pub foot_penetration_m: f64,
    pub foot_penetration_max_m: f64,
    /// Mean |lowest sole point − 0| during contact.
    pub foot_height_error_m: f64,
    /// Mean horizontal speed of the ankle between consecutive contact frames.
    pub foot_skating_mps: f64,
    /// Largest |Δq|/dt of any joint between consecutive frames (rad/s), and the largest ratio
    /// of a joint's speed to its URDF velocity limit. The solver bounds each frame's step by
    /// the limits (`ik.joint_speed_limit_scale`), so a ratio above 1 means that bound failed.
    pub max_joint_speed_radps: f64,
    pub max_joint_speed_ratio: f64,
    /// Frames in which some joint moves faster than its URDF velocity limit.
    pub frames_over_speed_limit: usize,
    /// Output frames retargeted per second of wall time (0 when not timed).
    pub frames_per_sec: f64,
}

/// Metrics of `clip` against `reference` (from [`retarget_clip_with_reference`]).
pub fn evaluate(model: &RobotModel, clip: &RetargetedClip, reference: &Reference) -> ClipMetrics {
    let limits = model.limits();
    let mut fk = FkState::default();
    let mut m = ClipMetrics { frames: clip.frames.len(), ..ClipMetrics::default() };
    let (mut err_all, mut err_lower, mut err_upper) = (0.0, 0.0, 0.0);
    let (mut pen_sum, mut height_sum, mut skate_sum, mut skate_n) = (0.0, 0.0, 0.0, 0usize);
    let mut prev_ankles: Option<([Vector3<f64>; 2], [bool; 2])> = None;
    let dt = if clip.fps > 0.0 { 1.0 / clip.fps } else { 0.0 };
    let speed_limits: Vec<f64> = model.joints.iter().map(|j| j.velocity_radps).collect();
    for (i, f) in clip.frames.iter().enumerate() {
        if let (Some(p), true) = (i.checked_sub(1).map(|k| &clip.frames[k]), dt > 0.0) {
            let mut over = false;
            for ((q, q0), lim) in f.joint_pos_rad.iter().zip(&p.joint_pos_rad).zip(&speed_limits) {
                let v = (q - q0).abs() / dt;
                m.max_joint_speed_radps = m.max_joint_speed_radps.max(v);
                if *lim > 0.0 {
                    m.max_joint_speed_ratio = m.max_joint_speed_ratio.max(v / lim);
                    // 1e-6: f32 storage of the frames rounds a step at the bound.
                    over |= v > lim * (1.0 + 1e-6) + 1e-6;
                }
            }
            m.frames_over_speed_limit += usize::from(over);
        }
        m.joint_limit_violations +=
            f.joint_pos_rad.iter().zip(&limits).filter(|(q, (lo, hi))| !(**q >= *lo && **q <= *hi)).count();
        model.forward(&f.root_pose(), &f.joint_pos_rad, &mut fk);
        let keys = fk.key_positions(model);
        if let Some(r) = reference.keypoints_m.get(i) {
            let e: [f64; NUM_KEY_BODIES] = std::array::from_fn(|k| (keys[k] - Vector3::from(r[k])).norm());
            err_all += e.iter().sum::<f64>() / NUM_KEY_BODIES as f64;
            let lower: f64 = LOWER.iter().map(|k| e[*k]).sum();
            err_lower += lower / LOWER.len() as f64;
            err_upper += (e.iter().sum::<f64>() - lower) / (NUM_KEY_BODIES - LOWER.len()) as f64;
        }
        let ankles = [keys[key::LEFT_ANKLE], keys[key::RIGHT_ANKLE]];
        for side in 0..2 {
            if !f.contact[side] {
                continue;
            }
            m.contact_foot_frames += 1;
            let z = fk.sole_min_z(model, side);
            let depth = (-z).max(0.0);
            pen_sum += depth;
            m.foot_penetration_max_m = m.foot_penetration_max_m.max(depth);
            height_sum += z.abs();
            if let Some((prev, was)) = prev_ankles {
                if was[side] && dt > 0.0 {
                    skate_sum += (ankles[side] - prev[side]).xy().norm() / dt;
                    skate_n += 1;
                }
            }
        }
        prev_ankles = Some((ankles, f.contact));
    }
    let n = clip.frames.len().max(1) as f64;
    m.key_body_error_m = err_all / n;
    m.lower_key_body_error_m = err_lower / n;
    m.upper_key_body_error_m = err_upper / n;
    if m.contact_foot_frames > 0 {
        m.foot_penetration_m = pen_sum / m.contact_foot_frames as f64;
        m.foot_height_error_m = height_sum / m.contact_foot_frames as f64;
    }
    if skate_n > 0 {
        m.foot_skating_mps = skate_sum / skate_n as f64;
    }
    m
}

/// Retargets a clip, timing it (one thread), and evaluates the result.
pub fn retarget_and_evaluate(
    model: &RobotModel,
    positions: &HumanPositions,
    map: &CanonicalMap,
    info: &ClipInfo,
    config: &RetargetConfig,
) -> Result<(RetargetedClip, Reference, ClipMetrics), RetargetError> {
    let start = Instant::now();
    let (clip, reference) = retarget_clip_with_reference(model, positions, map, info, config)?;
    let secs = start.elapsed().as_secs_f64();
    let mut m = evaluate(model, &clip, &reference);
    m.frames_per_sec = if secs > 0.0 { clip.frames.len() as f64 / secs } else { 0.0 };
    Ok((clip, reference, m))
}

/// Frame-weighted mean of metrics over clips (counts summed, maxima kept).
pub fn aggregate(all: &[ClipMetrics]) -> ClipMetrics {
    let frames: usize = all.iter().map(|m| m.frames).sum();
    let contact: usize = all.iter().map(|m| m.contact_foot_frames).sum();
    let by_frames = |f: fn(&ClipMetrics) -> f64| -> f64 {
        if frames == 0 { 0.0 } else { all.iter().map(|m| f(m) * m.frames as f64).sum::<f64>() / frames as f64 }
    };
    let by_contact = |f: fn(&ClipMetrics) -> f64| -> f64 {
        if contact == 0 {
            0.0
        } else {
            all.iter().map(|m| f(m) * m.contact_foot_frames as f64).sum::<f64>() / contact as f64
        }
    };
    ClipMetrics {
        frames,
        key_body_error_m: by_frames(|m| m.key_body_error_m),
        lower_key_body_error_m: by_frames(|m| m.lower_key_body_error_m),
        upper_key_body_error_m: by_frames(|m| m.upper_key_body_error_m),
        joint_limit_violations: all.iter().map(|m| m.joint_limit_violations).sum(),
        contact_foot_frames: contact,
        foot_penetration_m: by_contact(|m| m.foot_penetration_m),
        foot_penetration_max_m: all.iter().map(|m| m.foot_penetration_max_m).fold(0.0, f64::max),
        foot_height_error_m: by_contact(|m| m.foot_height_error_m),
        foot_skating_mps: by_contact(|m| m.foot_skating_mps),
        max_joint_speed_radps: all.iter().map(|m| m.max_joint_speed_radps).fold(0.0, f64::max),
        max_joint_speed_ratio: all.iter().map(|m| m.max_joint_speed_ratio).fold(0.0, f64::max),
        frames_over_speed_limit: all.iter().map(|m| m.frames_over_speed_limit).sum(),
        frames_per_sec: {
            let secs: f64 =
                all.iter().filter(|m| m.frames_per_sec > 0.0).map(|m| m.frames as f64 / m.frames_per_sec).sum();
            if secs > 0.0 { frames as f64 / secs } else { 0.0 }
        },
    }
}
