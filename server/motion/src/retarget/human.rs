//! The human side: canonical joint positions per frame, the body frames built from them
//! (pelvis from the hips and spine, torso from the shoulders and neck, foot direction from the
//! toes), and the proportions measured over a clip.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::canon::{Canon, CanonicalMap};

use super::RetargetError;

/// The canonical joints every source must provide.
pub const REQUIRED: [Canon; 13] = [
    Canon::Pelvis,
    Canon::LeftHip,
    Canon::LeftKnee,
    Canon::LeftAnkle,
    Canon::RightHip,
    Canon::RightKnee,
    Canon::RightAnkle,
    Canon::LeftShoulder,
    Canon::LeftElbow,
    Canon::LeftWrist,
    Canon::RightShoulder,
    Canon::RightElbow,
    Canon::RightWrist,
];

/// One frame's canonical joint positions (world, metres), indexed by `Canon as usize`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CanonPose(pub [Option<Vector3<f64>>; Canon::COUNT]);

impl CanonPose {
    /// A required joint (checked present by [`check_map`]).
    pub(crate) fn at(&self, c: Canon) -> Vector3<f64> {
        self.0[c as usize].unwrap_or_else(Vector3::zeros)
    }

    pub(crate) fn get(&self, c: Canon) -> Option<Vector3<f64>> {
        self.0[c as usize]
    }

    pub(crate) fn hip_mid(&self) -> Vector3<f64> {
        0.5 * (self.at(Canon::LeftHip) + self.at(Canon::RightHip))
    }

    pub(crate) fn shoulder_mid(&self) -> Vector3<f64> {
        0.5 * (self.at(Canon::LeftShoulder) + self.at(Canon::RightShoulder))
    }

    /// Every present joint mapped by `f`.
    pub(crate) fn map(&self, f: impl Fn(Vector3<f64>) -> Vector3<f64>) -> Self {
        Self(self.0.map(|p| p.map(&f)))
    }
}

/// Refuses a map that lacks a required joint or points outside the skeleton.
pub(crate) fn check_map(map: &CanonicalMap, num_joints: usize) -> Result<(), RetargetError> {
    for c in REQUIRED {
        match map.get(c) {
            None => return Err(RetargetError::MissingJoint(c.as_str())),
            Some(i) if i >= num_joints => return Err(RetargetError::MissingJoint(c.as_str())),
            Some(_) => {}
        }
    }
    Ok(())
}

/// Extracts the canonical joints of one frame; refuses a short or non-finite frame.
pub(crate) fn extract(frame: &[[f64; 3]], map: &CanonicalMap, frame_index: usize) -> Result<CanonPose, RetargetError> {
    let mut pose = CanonPose([None; Canon::COUNT]);
    for (c, i) in map.iter() {
        let Some(p) = frame.get(i) else {
            return Err(RetargetError::Frame {
                frame: frame_index,
                msg: format!("{} joints, {} expected", frame.len(), i + 1),
            });
        };
        if !p.iter().all(|v| v.is_finite()) {
            return Err(RetargetError::Frame { frame: frame_index, msg: format!("{} is not finite", c.as_str()) });
        }
        pose.0[c as usize] = Some(Vector3::new(p[0], p[1], p[2]));
    }
    for c in REQUIRED {
        if pose.get(c).is_none() {
            return Err(RetargetError::MissingJoint(c.as_str()));
        }
    }
    Ok(pose)
}

/// A right-handed frame with `y` along `lateral` and `z` as close to `up` as that allows.
/// Falls back to world up when `up` is parallel to `lateral`.
pub(crate) fn frame_from_lateral_up(lateral: &Vector3<f64>, up: &Vector3<f64>) -> UnitQuaternion<f64> {
    let y = lateral.try_normalize(1e-9).unwrap_or_else(Vector3::y);
    let x = y
        .cross(up)
        .try_normalize(1e-6)
        .or_else(|| y.cross(&Vector3::z()).try_normalize(1e-6))
        .unwrap_or_else(Vector3::x);
    let z = x.cross(&y);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])))
}

/// Pelvis orientation: lateral axis through the hips, up towards the spine (or chest, or the
/// shoulders).
pub(crate) fn pelvis_frame(p: &CanonPose) -> UnitQuaternion<f64> {
    let lateral = p.at(Canon::LeftHip) - p.at(Canon::RightHip);
    let base = p.at(Canon::Pelvis);
    let up = p
        .get(Canon::Spine)
        .or(p.get(Canon::Chest))
        .map(|s| s - base)
        .filter(|v| v.norm() > 0.02)
        .unwrap_or_else(|| p.shoulder_mid() - p.hip_mid());
    frame_from_lateral_up(&lateral, &up)
}

/// Torso orientation: lateral axis through the shoulders, up along the upper spine (chest →
/// neck, or spine → neck, or hips → shoulders).
pub(crate) fn torso_frame(p: &CanonPose) -> UnitQuaternion<f64> {
    let lateral = p.at(Canon::LeftShoulder) - p.at(Canon::RightShoulder);
    let up = match (p.get(Canon::Chest), p.get(Canon::Spine), p.get(Canon::Neck)) {
        (Some(c), _, Some(n)) if (n - c).norm() > 0.03 => n - c,
        (_, Some(s), Some(n)) if (n - s).norm() > 0.03 => n - s,
        _ => p.shoulder_mid() - p.hip_mid(),
    };
    frame_from_lateral_up(&lateral, &up)
}

/// Yaw of a frame's x axis (heading), radians: the twin's definition, so reference and robot
/// keypoints share one heading frame.
pub(crate) use exbody_control::kinematics::heading_yaw;

/// The toe direction of foot `side` (0 left, 1 right): ankle → toe, when the source has toes.
pub(crate) fn toe_vector(p: &CanonPose, side: usize) -> Option<Vector3<f64>> {
    let (ankle, toe) =
        if side == 0 { (Canon::LeftAnkle, Canon::LeftFoot) } else { (Canon::RightAnkle, Canon::RightFoot) };
    let d = p.get(toe)? - p.get(ankle)?;
    (d.norm() > 0.02).then_some(d)
}

/// Elevation of a vector above the horizontal plane, radians.
pub(crate) fn elevation(d: &Vector3<f64>) -> f64 {
    d.z.atan2(d.x.hypot(d.y))
}

/// Segment lengths of a human body (metres).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct HumanProportions {
    /// Hip → knee, knee → ankle, shoulder → elbow, elbow → wrist (mean of both sides).
    pub thigh_m: f64,
    pub shank_m: f64,
    pub upper_arm_m: f64,
    pub forearm_m: f64,
    /// Hip centre → shoulder centre.
    pub trunk_m: f64,
    /// Distance between the hip joints and between the shoulder joints.
    pub hip_width_m: f64,
    pub shoulder_width_m: f64,
}

impl HumanProportions {
    /// The proportions of one frame.
    pub(crate) fn of(p: &CanonPose) -> Self {
        let d = |a: Canon, b: Canon| (p.at(a) - p.at(b)).norm();
        Self {
            thigh_m: 0.5 * (d(Canon::LeftHip, Canon::LeftKnee) + d(Canon::RightHip, Canon::RightKnee)),
            shank_m: 0.5 * (d(Canon::LeftKnee, Canon::LeftAnkle) + d(Canon::RightKnee, Canon::RightAnkle)),
            upper_arm_m: 0.5 * (d(Canon::LeftShoulder, Canon::LeftElbow) + d(Canon::RightShoulder, Canon::RightElbow)),
            forearm_m: 0.5 * (d(Canon::LeftElbow, Canon::LeftWrist) + d(Canon::RightElbow, Canon::RightWrist)),
            trunk_m: (p.shoulder_mid() - p.hip_mid()).norm(),
            hip_width_m: d(Canon::LeftHip, Canon::RightHip),
            shoulder_width_m: d(Canon::LeftShoulder, Canon::RightShoulder),
        }
    }

    /// Per-field median over frames.
    pub(crate) fn median(poses: &[CanonPose]) -> Self {
        let all: Vec<Self> = poses.iter().map(Self::of).collect();
        let med = |f: fn(&Self) -> f64| {
            let mut v: Vec<f64> = all.iter().map(f).collect();
            median_in_place(&mut v)
        };
        Self {
            thigh_m: med(|p| p.thigh_m),
            shank_m: med(|p| p.shank_m),
            upper_arm_m: med(|p| p.upper_arm_m),
            forearm_m: med(|p| p.forearm_m),
            trunk_m: med(|p| p.trunk_m),
            hip_width_m: med(|p| p.hip_width_m),
            shoulder_width_m: med(|p| p.shoulder_width_m),
        }
    }

    /// Hip → ankle along the leg.
    pub fn leg_m(&self) -> f64 {
        self.thigh_m + self.shank_m
    }

    /// Shoulder → wrist along the arm.
    pub fn arm_m(&self) -> f64 {
        self.upper_arm_m + self.forearm_m
    }

    /// Running mean update with the `n`-th sample (1-based).
    pub(crate) fn mean_update(&mut self, sample: &Self, n: usize) {
        let a = 1.0 / n.max(1) as f64;
        let up = |m: &mut f64, s: f64| *m += (s - *m) * a;
        up(&mut self.thigh_m, sample.thigh_m);
        up(&mut self.shank_m, sample.shank_m);
        up(&mut self.upper_arm_m, sample.upper_arm_m);
        up(&mut self.forearm_m, sample.forearm_m);
        up(&mut self.trunk_m, sample.trunk_m);
        up(&mut self.hip_width_m, sample.hip_width_m);
        up(&mut self.shoulder_width_m, sample.shoulder_width_m);
    }
}

/// Median of a slice (sorted in place); 0 for an empty slice.
pub(crate) fn median_in_place(v: &mut [f64]) -> f64 {
    quantile_in_place(v, 0.5)
}

/// The `q` quantile (nearest rank after sorting, in place); 0 for an empty slice.
pub(crate) fn quantile_in_place(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let at = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    v[at]
}
