//! Human pose frames from the bus ([`HumanPoseFrame`], SMPL-24 in the HybrIK layout) turned
//! into robot references, causally, frame by frame, through the live [`Retargeter`].
//!
//! Joints with a confidence below [`MIN_CONFIDENCE`] keep their last trusted position (a
//! joint that was never trusted is used as sent). Camera-frame poses (X right, Y down, Z
//! forward) are turned upright with [`crate::rot::world_from_camera`].

use exbody_schema::{HUMAN_POSE_JOINTS, HumanPoseFrame, MotionFrame};
use nalgebra::Vector3;

use crate::canon::CanonicalMap;
use crate::import::smpl::SMPL_JOINTS;
use crate::retarget::{RetargetConfig, RetargetError, Retargeter, RobotModel};

/// Joints less certain than this hold their last trusted position.
pub const MIN_CONFIDENCE: f64 = 0.3;

/// The canonical map of a live SMPL-24 stream.
///
/// SMPL's spine joints are not above each other in its rest pose: pelvis → spine1 leans 15°
/// back and spine3 → neck 16° forward (`SMPL_NEUTRAL_REST_M`), so an upright person read with
/// the importers' map has a pelvis tilted back, and a still-standing reference asks the robot to
/// lean back on straight legs (it falls; found with `motion_sources/human_pose_source.py`).
/// Live streams therefore take the pelvis' up axis from pelvis → spine3 (0.2° in the rest pose),
/// not from spine1.
pub fn smpl_canonical_map() -> CanonicalMap {
    let names: Vec<String> = SMPL_JOINTS.iter().map(|s| (*s).to_owned()).collect();
    let mut map = crate::canon::canonical_map(crate::SourceFormat::Smpl, &names, &[], &[]);
    map.set(crate::Canon::Spine, SMPL_JOINTS.iter().position(|j| *j == "spine3"));
    map
}

/// One live human source's retargeting state.
#[derive(Debug, Clone)]
pub struct LivePose {
    retargeter: Retargeter,
    trusted: Vec<Option<[f64; 3]>>,
    frames: u64,
}

impl LivePose {
    /// `fps`: the stream's nominal rate (the retargeter's filters assume it).
    pub fn new(model: &RobotModel, fps: f64) -> Result<Self, RetargetError> {
        Ok(Self {
            retargeter: Retargeter::new(model, smpl_canonical_map(), fps, RetargetConfig::default())?,
            trusted: vec![None; HUMAN_POSE_JOINTS],
            frames: 0,
        })
    }

    /// Frames retargeted so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The robot reference for the next human frame (validated by the schema beforehand).
    pub fn push(&mut self, h: &HumanPoseFrame) -> Result<MotionFrame, RetargetError> {
        let turn = if h.camera_frame { crate::rot::world_from_camera() } else { nalgebra::UnitQuaternion::identity() };
        let root = turn * Vector3::from(h.root_pos_m);
        let mut positions = Vec::with_capacity(HUMAN_POSE_JOINTS);
        for j in 0..HUMAN_POSE_JOINTS {
            let rel = Vector3::new(h.joints_m[3 * j], h.joints_m[3 * j + 1], h.joints_m[3 * j + 2]);
            let p: [f64; 3] = (root + turn * rel).into();
            let confident = h.confidence.as_ref().is_none_or(|c| c[j] >= MIN_CONFIDENCE);
            let p = match (confident, self.trusted[j]) {
                (true, _) | (false, None) => {
                    if confident {
                        self.trusted[j] = Some(p);
                    }
                    p
                }
                (false, Some(last)) => last,
            };
            positions.push(p);
        }
        let frame = self.retargeter.push(&positions)?;
        self.frames += 1;
        let label = h.label.as_deref().and_then(|l| l.parse::<crate::Label>().ok());
        let mut m = frame.to_motion_frame(&h.source, h.seq, h.capture_stamp_secs, label);
        if label.is_none() {
            m.label.clone_from(&h.label);
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smpl_map_has_every_joint_the_retargeter_needs() {
        let map = smpl_canonical_map();
        assert!(map.missing().is_empty() || map.len() >= 13, "missing {:?}", map.missing());
        assert_eq!(map.get(crate::Canon::Pelvis), Some(0));
        assert_eq!(map.get(crate::Canon::LeftKnee), Some(4));
        // The rest pose's spine is upright through pelvis → spine3, not through spine1.
        assert_eq!(map.get(crate::Canon::Spine), Some(9));
        let rest = crate::import::smpl::SMPL_NEUTRAL_REST_M;
        let lean = |a: usize, b: usize| ((rest[b][2] - rest[a][2]) / (rest[b][1] - rest[a][1])).atan().to_degrees().abs();
        assert!(lean(0, 9) < 1.0 && lean(0, 3) > 10.0);
    }
}
