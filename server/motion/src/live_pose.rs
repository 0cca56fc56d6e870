//! Human pose frames from the bus ([`HumanPoseFrame`], SMPL-24 in the HybrIK layout) turned
//! into robot references, causally, frame by frame, through the live [`Retargeter`].
//!
//! Joints with a confidence below [`MIN_CONFIDENCE`] keep their last trusted position (a
//! joint that was never trusted is used as sent). Legs unseen for longer than
//! [`UNSEEN_LEGS_SECS`] (a person at a desk, a webcam that sees the upper body) are replaced by
//! a standing stance under the pelvis, so the tracker is asked to stand instead of following
//! noise. Camera-frame poses (X right, Y down, Z forward) are turned upright with
//! [`crate::rot::world_from_camera`].

use exbody_schema::{HUMAN_POSE_JOINTS, HumanPoseFrame, MotionFrame};
use nalgebra::Vector3;

use crate::canon::CanonicalMap;
use crate::import::smpl::SMPL_JOINTS;
use crate::retarget::{RetargetConfig, RetargetError, Retargeter, RobotModel};

/// Joints less certain than this hold their last trusted position.
pub const MIN_CONFIDENCE: f64 = 0.3;
/// A knee or ankle untrusted for longer than this (s), or never trusted, puts the legs in a
/// standing stance.
pub const UNSEEN_LEGS_SECS: f64 = 0.5;
/// SMPL-24 leg joints: hips, knees, ankles, feet.
const LEGS: [usize; 8] = [1, 2, 4, 5, 7, 8, 10, 11];
/// The knees and ankles, whose visibility decides.
const LEG_CHECKS: [usize; 4] = [4, 5, 7, 8];

/// The canonical map of a live SMPL-24 stream: the importers' SMPL map, rest tilt included
/// (SMPL's spine is not straight in its rest pose; the retargeter removes the tilt so an
/// upright person maps to an upright robot, [`crate::CanonicalMap::rest_tilt_rad`]).
pub fn smpl_canonical_map() -> CanonicalMap {
    let names: Vec<String> = SMPL_JOINTS.iter().map(|s| (*s).to_owned()).collect();
    crate::canon::canonical_map(crate::SourceFormat::Smpl, &names, &[], &[])
}

/// One live human source's retargeting state.
#[derive(Debug, Clone)]
pub struct LivePose {
    retargeter: Retargeter,
    trusted: Vec<Option<[f64; 3]>>,
    /// Frames since each joint was last trusted (`u64::MAX`: never).
    untrusted_for: Vec<u64>,
    fps: f64,
    frames: u64,
    standing_legs_frames: u64,
    last_stamp_secs: Option<f64>,
}

impl LivePose {
    /// `fps`: the stream's nominal rate (the retargeter's filters assume it).
    pub fn new(model: &RobotModel, fps: f64) -> Result<Self, RetargetError> {
        Ok(Self {
            retargeter: Retargeter::new(model, smpl_canonical_map(), fps, RetargetConfig::default())?,
            trusted: vec![None; HUMAN_POSE_JOINTS],
            untrusted_for: vec![u64::MAX; HUMAN_POSE_JOINTS],
            fps,
            frames: 0,
            standing_legs_frames: 0,
            last_stamp_secs: None,
        })
    }

    /// Frames retargeted so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames whose legs were replaced by the standing stance (legs unseen).
    pub fn standing_legs_frames(&self) -> u64 {
        self.standing_legs_frames
    }

    /// Puts the leg joints of `positions` in SMPL's rest stance under the pelvis, facing where
    /// the hips (when seen) or the shoulders face.
    fn stand_legs(&self, positions: &mut [[f64; 3]], seen: &dyn Fn(usize) -> bool) {
        let v = |j: usize| Vector3::from(positions[j]);
        let lateral = if seen(1) && seen(2) { v(1) - v(2) } else { v(16) - v(17) };
        let yaw = if lateral.xy().norm() > 1e-6 { (-lateral.x).atan2(lateral.y) } else { 0.0 };
        let turn = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * crate::rot::world_from_y_up();
        let rest = crate::import::smpl::SMPL_NEUTRAL_REST_M;
        let pelvis = v(0);
        for j in LEGS {
            positions[j] = (pelvis + turn * (Vector3::from(rest[j]) - Vector3::from(rest[0]))).into();
        }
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
            self.untrusted_for[j] = if confident { 0 } else { self.untrusted_for[j].saturating_add(1) };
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
        let limit = (UNSEEN_LEGS_SECS * self.fps).ceil() as u64;
        if LEG_CHECKS.iter().any(|j| self.untrusted_for[*j] > limit) {
            let conf = h.confidence.clone();
            self.stand_legs(&mut positions, &|j| conf.as_ref().is_none_or(|c| c[j] >= MIN_CONFIDENCE));
            self.standing_legs_frames += 1;
        }
        // The stream's own time step, from the capture stamps, when it is plausible (a quarter
        // to four nominal periods): decimated, dropped or jittered frames keep the filters and
        // the root velocity right; anything else (a clock jump) is one nominal period.
        let nominal = 1.0 / self.fps;
        let dt = self
            .last_stamp_secs
            .map(|t| h.capture_stamp_secs - t)
            .filter(|d| (0.25 * nominal..=4.0 * nominal).contains(d))
            .unwrap_or(nominal);
        self.last_stamp_secs = Some(h.capture_stamp_secs);
        let frame = self.retargeter.push_after(&positions, dt)?;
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

    /// SMPL's neutral rest skeleton upright in the world frame, pelvis-relative, flattened.
    fn rest_joints_m() -> Vec<f64> {
        let body = crate::rot::world_from_y_up();
        let pelvis = Vector3::from(crate::import::smpl::SMPL_NEUTRAL_REST_M[0]);
        crate::import::smpl::SMPL_NEUTRAL_REST_M
            .iter()
            .flat_map(|p| {
                let v = body * (Vector3::from(*p) - pelvis);
                [v.x, v.y, v.z]
            })
            .collect()
    }

    #[test]
    fn the_smpl_map_has_every_joint_the_retargeter_needs() {
        let map = smpl_canonical_map();
        assert!(map.missing().is_empty() || map.len() >= 13, "missing {:?}", map.missing());
        assert_eq!(map.get(crate::Canon::Pelvis), Some(0));
        assert_eq!(map.get(crate::Canon::LeftKnee), Some(4));
        // SMPL's rest spine leans back (pelvis → spine1 15°, spine3 → neck 16°): the map carries
        // that tilt for the retargeter to remove (measured independently from the rest joints).
        let rest = crate::import::smpl::SMPL_NEUTRAL_REST_M;
        let lean = |a: usize, b: usize| -((rest[a][2] - rest[b][2]) / (rest[b][1] - rest[a][1])).atan();
        let [pelvis, torso] = map.rest_tilt_rad();
        assert!((pelvis - lean(0, 3)).abs() < 0.02, "pelvis tilt {pelvis} vs pelvis → spine1 {}", lean(0, 3));
        assert!((torso - lean(9, 12)).abs() < 0.02, "torso tilt {torso} vs spine3 → neck {}", lean(9, 12));
        assert!(pelvis < -0.2 && torso < -0.2, "{pelvis} {torso}");
    }

    /// A person standing still as SMPL's neutral rest skeleton (arms down is not needed: the
    /// frames depend on the trunk) is retargeted to an upright robot: torso and pelvis within 3°
    /// of vertical. Before the rest tilt was removed the waist pitched back 16° (the twin fell).
    #[test]
    fn an_upright_rest_pose_person_gives_an_upright_robot() {
        use exbody_schema::EXBODY2_JOINTS;
        let joints_m = rest_joints_m();
        let mut live = LivePose::new(crate::test_support::g1_model(), 30.0).expect("live pose");
        let mut last = None;
        for k in 0..30 {
            let h = HumanPoseFrame {
                source: "rest".into(),
                seq: k,
                capture_stamp_secs: k as f64 / 30.0,
                label: None,
                root_pos_m: [0.0, 0.0, 0.93],
                joints_m: joints_m.clone(),
                joint_rot_wxyz: None,
                confidence: None,
                camera_frame: false,
            };
            last = Some(live.push(&h).expect("retarget"));
        }
        let f = last.expect("frames");
        let j = |n: &str| f.joint_pos_rad[EXBODY2_JOINTS.iter().position(|x| *x == n).expect("joint")];
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f.root_quat_wxyz[0], f.root_quat_wxyz[1], f.root_quat_wxyz[2], f.root_quat_wxyz[3]));
        let up = q * Vector3::z();
        let root_pitch = up.x.atan2(up.z);
        let lim = 3f64.to_radians();
        assert!(j("waist_pitch_joint").abs() < lim, "waist pitch {:.3} rad", j("waist_pitch_joint"));
        assert!(root_pitch.abs() < lim, "root pitch {root_pitch:.3} rad");
        assert!((root_pitch + j("waist_pitch_joint")).abs() < lim, "torso pitch {:.3} rad", root_pitch + j("waist_pitch_joint"));
    }

    /// A person whose legs the camera does not see (confidence 0, positions noise): after
    /// half a second the legs are retargeted as standing, the same as an upright rest-pose
    /// person's, whatever the noise says; sent with full confidence the same noise bends them.
    #[test]
    fn unseen_legs_stand_instead_of_following_noise() {
        use exbody_schema::EXBODY2_JOINTS;
        let rest = rest_joints_m();
        let run = |noisy_legs: bool, leg_confidence: f64| -> Vec<f64> {
            let mut live = LivePose::new(crate::test_support::g1_model(), 30.0).expect("live pose");
            let mut rng = crate::test_support::Rng::new(7);
            let mut last = None;
            for k in 0..30 {
                let mut joints_m = rest.clone();
                if noisy_legs {
                    for j in LEGS {
                        for a in 0..3 {
                            joints_m[3 * j + a] += rng.uniform(-0.3, 0.3);
                        }
                    }
                }
                let mut confidence = vec![0.9; HUMAN_POSE_JOINTS];
                for j in LEGS {
                    confidence[j] = leg_confidence;
                }
                let h = HumanPoseFrame {
                    source: "desk".into(),
                    seq: k,
                    capture_stamp_secs: k as f64 / 30.0,
                    label: None,
                    root_pos_m: [0.0, 0.0, 0.93],
                    joints_m,
                    joint_rot_wxyz: None,
                    confidence: Some(confidence),
                    camera_frame: false,
                };
                last = Some(live.push(&h).expect("retarget"));
            }
            if leg_confidence < MIN_CONFIDENCE {
                assert!(live.standing_legs_frames() >= 30 - 16, "{} frames stood", live.standing_legs_frames());
            } else {
                assert_eq!(live.standing_legs_frames(), 0);
            }
            let f = last.expect("frames");
            EXBODY2_JOINTS.iter().enumerate().filter(|(_, n)| n.contains("hip") || n.contains("knee") || n.contains("ankle")).map(|(i, _)| f.joint_pos_rad[i]).collect()
        };
        let standing = run(false, 0.9);
        let unseen = run(true, 0.0);
        let worst = standing.iter().zip(&unseen).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 0.05, "unseen legs differ from a standing person's by {worst:.3} rad");
        let followed = run(true, 0.9);
        let moved = standing.iter().zip(&followed).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(moved > 0.3, "the noise should bend trusted legs ({moved:.3} rad)");
    }

    /// A person gliding forward at 0.6 m/s, sent at 30 fps with every other frame lost: the
    /// reference's root velocity is the person's (from the capture stamps), not twice it.
    #[test]
    fn dropped_frames_keep_the_root_velocity_right() {
        let rest = rest_joints_m();
        let run = |keep_every: u64| -> f64 {
            let mut live = LivePose::new(crate::test_support::g1_model(), 30.0).expect("live pose");
            let mut v = Vec::new();
            for k in (0..90).filter(|k| k % keep_every == 0) {
                let t = k as f64 / 30.0;
                let h = HumanPoseFrame {
                    source: "glide".into(),
                    seq: k,
                    capture_stamp_secs: 100.0 + t,
                    label: None,
                    root_pos_m: [0.6 * t, 0.0, 0.93],
                    joints_m: rest.clone(),
                    joint_rot_wxyz: None,
                    confidence: None,
                    camera_frame: false,
                };
                let m = live.push(&h).expect("retarget");
                if k >= 45 {
                    v.push(m.root_lin_vel_mps.expect("a velocity")[0]);
                }
            }
            v.iter().sum::<f64>() / v.len() as f64
        };
        let (all, half) = (run(1), run(2));
        assert!((all - half).abs() < 0.1 * all.abs().max(0.1), "every frame {all:.3} m/s, every other {half:.3} m/s");
        assert!(all > 0.3, "the glide is seen: {all:.3} m/s");
    }
}
