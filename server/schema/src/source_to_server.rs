//! Messages from motion sources (mocap players, live RGB, VR, synthesis) to the server.

use serde::{Deserialize, Serialize};

use crate::{ACTION_DIM, Message, NUM_KEY_BODIES, NUM_WRISTS, SchemaError, check_quat, check_values};

/// One frame of a robot-space motion reference.
///
/// Positions are in metres in the world frame (z up), joint angles in radians in the ExBody2
/// order ([`crate::EXBODY2_JOINTS`]). Velocities and keypoints, when present, are in the
/// robot's heading frame: the decoupled velocity target of ExBody2.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MotionFrame {
    /// Name of the publishing source (matches the last segment of its key).
    pub source: String,
    /// Monotonic frame counter of the source.
    pub seq: u64,
    /// Source time of the frame.
    pub stamp_secs: f64,
    /// Action label (walk, dance, idle, ...), when the source knows it.
    pub label: Option<String>,
    pub root_pos_m: [f64; 3],
    pub root_quat_wxyz: [f64; 4],
    /// 23 joint targets.
    pub joint_pos_rad: Vec<f64>,
    /// Root linear velocity in the heading frame.
    pub root_lin_vel_mps: Option<[f64; 3]>,
    /// Root angular velocity in the heading frame.
    pub root_ang_vel_radps: Option<[f64; 3]>,
    /// 12 key-body positions in the robot's local frame, flattened (x, y, z per body).
    pub keypoints_m: Option<Vec<f64>>,
    /// The six wrist targets ([`crate::G1_WRIST_JOINTS`] order), when the source has them
    /// (G1 clips); trackers of the 29-DoF G1 use their default wrist pose otherwise.
    #[serde(default)]
    pub wrist_pos_rad: Option<Vec<f64>>,
    /// Foot contact (left, right) of the reference, when the source knows it.
    #[serde(default)]
    pub foot_contact: Option<[bool; 2]>,
    /// The same reference a little ahead in time, ascending `dt_secs`: only sources that know
    /// the future send it (files, the built-in program); live sources leave it empty.
    #[serde(default)]
    pub lookahead: Vec<LookaheadFrame>,
}

/// Most look-ahead frames a [`MotionFrame`] may carry.
pub const MAX_LOOKAHEAD_FRAMES: usize = 16;
/// Farthest look-ahead accepted, seconds.
pub const MAX_LOOKAHEAD_SECS: f64 = 5.0;

/// A reference `dt_secs` after its [`MotionFrame`] (same frames and units).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LookaheadFrame {
    pub dt_secs: f64,
    pub root_pos_m: [f64; 3],
    pub root_quat_wxyz: [f64; 4],
    /// 23 joint targets.
    pub joint_pos_rad: Vec<f64>,
    #[serde(default)]
    pub wrist_pos_rad: Option<Vec<f64>>,
    /// Heading frame, as in [`MotionFrame`].
    #[serde(default)]
    pub root_lin_vel_mps: Option<[f64; 3]>,
    #[serde(default)]
    pub root_ang_vel_radps: Option<[f64; 3]>,
}

impl Message for MotionFrame {
    const KIND: &'static str = "motion_frame";

    fn validate(&self) -> Result<(), SchemaError> {
        if self.source.is_empty() {
            return Err(SchemaError::Invalid { field: "source", reason: "empty".into() });
        }
        // Time stamps are only required finite: a long-running source's clock has no bound.
        if !self.stamp_secs.is_finite() {
            return Err(SchemaError::BadValue { field: "stamp_secs", index: 0, value: self.stamp_secs });
        }
        check_values("root_pos_m", &self.root_pos_m, None)?;
        check_quat("root_quat_wxyz", &self.root_quat_wxyz)?;
        check_values("joint_pos_rad", &self.joint_pos_rad, Some(ACTION_DIM))?;
        if let Some(v) = &self.root_lin_vel_mps {
            check_values("root_lin_vel_mps", v, None)?;
        }
        if let Some(w) = &self.root_ang_vel_radps {
            check_values("root_ang_vel_radps", w, None)?;
        }
        if let Some(k) = &self.keypoints_m {
            check_values("keypoints_m", k, Some(3 * NUM_KEY_BODIES))?;
        }
        if let Some(w) = &self.wrist_pos_rad {
            check_values("wrist_pos_rad", w, Some(NUM_WRISTS))?;
        }
        if self.lookahead.len() > MAX_LOOKAHEAD_FRAMES {
            return Err(SchemaError::WrongLength {
                field: "lookahead",
                expected: MAX_LOOKAHEAD_FRAMES,
                got: self.lookahead.len(),
            });
        }
        let mut last_dt = 0.0;
        for (i, f) in self.lookahead.iter().enumerate() {
            if !(f.dt_secs.is_finite() && f.dt_secs > last_dt && f.dt_secs <= MAX_LOOKAHEAD_SECS) {
                return Err(SchemaError::BadValue { field: "lookahead.dt_secs", index: i, value: f.dt_secs });
            }
            last_dt = f.dt_secs;
            check_values("lookahead.root_pos_m", &f.root_pos_m, None)?;
            check_quat("lookahead.root_quat_wxyz", &f.root_quat_wxyz)?;
            check_values("lookahead.joint_pos_rad", &f.joint_pos_rad, Some(ACTION_DIM))?;
            if let Some(w) = &f.wrist_pos_rad {
                check_values("lookahead.wrist_pos_rad", w, Some(NUM_WRISTS))?;
            }
            if let Some(v) = &f.root_lin_vel_mps {
                check_values("lookahead.root_lin_vel_mps", v, None)?;
            }
            if let Some(v) = &f.root_ang_vel_radps {
                check_values("lookahead.root_ang_vel_radps", v, None)?;
            }
        }
        Ok(())
    }
}

impl MotionFrame {
    /// The frame `dt_secs` ahead as a frame of its own (keypoints, contacts and look-ahead
    /// dropped), when the source sent one within `tolerance_secs`.
    pub fn ahead(&self, dt_secs: f64, tolerance_secs: f64) -> Option<MotionFrame> {
        let f = self.lookahead.iter().find(|f| (f.dt_secs - dt_secs).abs() <= tolerance_secs)?;
        Some(MotionFrame {
            source: self.source.clone(),
            seq: self.seq,
            stamp_secs: self.stamp_secs + f.dt_secs,
            label: self.label.clone(),
            root_pos_m: f.root_pos_m,
            root_quat_wxyz: f.root_quat_wxyz,
            joint_pos_rad: f.joint_pos_rad.clone(),
            root_lin_vel_mps: f.root_lin_vel_mps,
            root_ang_vel_radps: f.root_ang_vel_radps,
            keypoints_m: None,
            wrist_pos_rad: f.wrist_pos_rad.clone(),
            foot_contact: None,
            lookahead: Vec::new(),
        })
    }
}

/// Range of a commanded base height (m): a G1 pelvis from a deep squat to tiptoe.
pub const BASE_HEIGHT_CMD_RANGE_M: [f64; 2] = [0.2, 1.2];

/// A base velocity command for locomotion policies, in the robot's heading frame, and the
/// other commands such policies take with it. It lives as long as the velocity does (the
/// dead-man's rule): when it expires the height command goes back to the policy's default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VelocityCommand {
    pub source: String,
    pub seq: u64,
    pub vx_mps: f64,
    pub vy_mps: f64,
    pub wz_radps: f64,
    /// Base (pelvis) height command, m, for policies with a `base_height_command` term
    /// (each clamps it to its manifest's range); `None`: the manifest's default height.
    #[serde(default)]
    pub base_height_m: Option<f64>,
}

impl Message for VelocityCommand {
    const KIND: &'static str = "velocity_command";

    fn validate(&self) -> Result<(), SchemaError> {
        check_values("velocity", &[self.vx_mps, self.vy_mps, self.wz_radps], None)?;
        for (i, v) in [self.vx_mps, self.vy_mps, self.wz_radps].into_iter().enumerate() {
            if v.abs() > 5.0 {
                return Err(SchemaError::BadValue { field: "velocity", index: i, value: v });
            }
        }
        if let Some(h) = self.base_height_m {
            let [lo, hi] = BASE_HEIGHT_CMD_RANGE_M;
            if !(lo..=hi).contains(&h) {
                return Err(SchemaError::BadValue { field: "base_height_m", index: 0, value: h });
            }
        }
        Ok(())
    }
}

/// Number of joints of a [`HumanPoseFrame`] (SMPL-24, the HybrIK layout).
pub const HUMAN_POSE_JOINTS: usize = 24;

/// One frame of a human pose (live RGB pose estimation, VR, mocap streamed as joints), to be
/// retargeted to the G1 in the server, causally, frame by frame.
///
/// Joints in the SMPL-24 order (`pelvis, left_hip, right_hip, spine1, left_knee, right_knee,
/// spine2, left_ankle, right_ankle, spine3, left_foot, right_foot, neck, left_collar,
/// right_collar, head, left_shoulder, right_shoulder, left_elbow, right_elbow, left_wrist,
/// right_wrist, left_hand, right_hand`), metres, relative to the pelvis; `root_pos_m` places
/// the pelvis. Axes: a Z-up world frame, or with `camera_frame` the camera's (X right, Y down,
/// Z forward: HybrIK's output), which the server turns upright.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct HumanPoseFrame {
    /// Name of the publishing source (must match the last segment of its key).
    pub source: String,
    pub seq: u64,
    /// Capture time of the image or sample, source clock, seconds.
    pub capture_stamp_secs: f64,
    pub label: Option<String>,
    /// Pelvis position.
    pub root_pos_m: [f64; 3],
    /// 24 × (x, y, z), pelvis-relative.
    pub joints_m: Vec<f64>,
    /// Optional 24 global joint rotations (w, x, y, z each), flattened.
    #[serde(default)]
    pub joint_rot_wxyz: Option<Vec<f64>>,
    /// Optional per-joint confidence in [0, 1].
    #[serde(default)]
    pub confidence: Option<Vec<f64>>,
    #[serde(default)]
    pub camera_frame: bool,
}

impl Message for HumanPoseFrame {
    const KIND: &'static str = "human_pose_frame";

    fn validate(&self) -> Result<(), SchemaError> {
        if self.source.is_empty() {
            return Err(SchemaError::Invalid { field: "source", reason: "empty".into() });
        }
        if !self.capture_stamp_secs.is_finite() {
            return Err(SchemaError::BadValue { field: "capture_stamp_secs", index: 0, value: self.capture_stamp_secs });
        }
        check_values("root_pos_m", &self.root_pos_m, None)?;
        check_values("joints_m", &self.joints_m, Some(3 * HUMAN_POSE_JOINTS))?;
        // A body is at most a few metres across: anything else is a broken estimate.
        if let Some((i, v)) = self.joints_m.iter().enumerate().find(|(_, v)| v.abs() > 3.0) {
            return Err(SchemaError::BadValue { field: "joints_m", index: i, value: *v });
        }
        if let Some(r) = &self.joint_rot_wxyz {
            check_values("joint_rot_wxyz", r, Some(4 * HUMAN_POSE_JOINTS))?;
        }
        if let Some(c) = &self.confidence {
            check_values("confidence", c, Some(HUMAN_POSE_JOINTS))?;
            if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
                return Err(SchemaError::BadValue { field: "confidence", index: i, value: *v });
            }
        }
        Ok(())
    }
}

/// A tracked pose in a WebXR reference space: metres and a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct XrPose {
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f64; 4],
}

impl XrPose {
    fn check(&self, pos: &'static str, quat: &'static str) -> Result<(), SchemaError> {
        check_values(pos, &self.pos_m, None)?;
        // A tracked device is in the room: tens of metres at most.
        if let Some((i, v)) = self.pos_m.iter().enumerate().find(|(_, v)| v.abs() > MAX_ABS_XR_POS_M) {
            return Err(SchemaError::BadValue { field: pos, index: i, value: *v });
        }
        check_quat(quat, &self.quat_wxyz)
    }
}

/// Farthest a tracked VR device may be from the reference space's origin, metres.
pub const MAX_ABS_XR_POS_M: f64 = 50.0;

/// One frame of a VR headset and its two controllers (or tracked hands), to be turned into a
/// whole-body reference in the server ([`crate::keys::Keys::vr`]).
///
/// Poses are in the page's WebXR `local-floor` reference space, as `XRFrame.getViewerPose`
/// and `getPose(inputSource.gripSpace)` give them: metres, +Y up, −Z forward at the session's
/// start, the floor at y = 0. The sticks are the `xr-standard` gamepad's thumbstick axes
/// (axes 2 and 3: x to the right, y towards the user, so pushing forward is negative), in
/// [−1, 1]: the left stick drives the root velocity, the right stick's x turns.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct VrPoseFrame {
    /// Name of the publishing source (must match the last segment of its key).
    pub source: String,
    pub seq: u64,
    /// Capture time of the XR frame, source clock (Unix time), seconds.
    pub capture_stamp_secs: f64,
    pub label: Option<String>,
    pub head: XrPose,
    /// Grip pose of the left controller (or hand); `None` while it is not tracked.
    pub left_hand: Option<XrPose>,
    pub right_hand: Option<XrPose>,
    pub left_stick: [f64; 2],
    pub right_stick: [f64; 2],
}

impl Message for VrPoseFrame {
    const KIND: &'static str = "vr_pose_frame";

    fn validate(&self) -> Result<(), SchemaError> {
        if self.source.is_empty() {
            return Err(SchemaError::Invalid { field: "source", reason: "empty".into() });
        }
        if !self.capture_stamp_secs.is_finite() {
            return Err(SchemaError::BadValue { field: "capture_stamp_secs", index: 0, value: self.capture_stamp_secs });
        }
        self.head.check("head.pos_m", "head.quat_wxyz")?;
        if let Some(h) = &self.left_hand {
            h.check("left_hand.pos_m", "left_hand.quat_wxyz")?;
        }
        if let Some(h) = &self.right_hand {
            h.check("right_hand.pos_m", "right_hand.quat_wxyz")?;
        }
        for (field, stick) in [("left_stick", &self.left_stick), ("right_stick", &self.right_stick)] {
            check_values(field, stick, None)?;
            if let Some((i, v)) = stick.iter().enumerate().find(|(_, v)| v.abs() > 1.0 + 1e-6) {
                return Err(SchemaError::BadValue { field, index: i, value: *v });
            }
        }
        Ok(())
    }
}

/// Longest `state` or `detail` text of a [`SourceHealth`].
pub const MAX_HEALTH_TEXT: usize = 200;

/// A motion source's report on itself, about once a second ([`crate::keys::Keys::health`]):
/// what the viewers show beside the source, and what tells a stalled source from a dead one.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SourceHealth {
    pub source: String,
    pub seq: u64,
    /// When the report was made, source clock (Unix time), seconds.
    pub stamp_secs: f64,
    /// One word: `running`, `no_person`, `several_people`, `frozen`, `camera_lost`,
    /// `no_session`, `ended`, ... (sources name their own states).
    pub state: String,
    /// Frames published per second over the last report period.
    pub fps: f64,
    /// Median capture-to-publish latency over the period, ms (`None`: nothing published).
    pub latency_ms: Option<f64>,
    /// Frames dropped since the source started (camera frames skipped, poses not found, ...).
    pub drops: u64,
    /// A human-readable line (`no person in view for 3.2 s`).
    #[serde(default)]
    pub detail: Option<String>,
}

impl Message for SourceHealth {
    const KIND: &'static str = "source_health";

    fn validate(&self) -> Result<(), SchemaError> {
        if self.source.is_empty() {
            return Err(SchemaError::Invalid { field: "source", reason: "empty".into() });
        }
        if !self.stamp_secs.is_finite() {
            return Err(SchemaError::BadValue { field: "stamp_secs", index: 0, value: self.stamp_secs });
        }
        if self.state.is_empty() || self.state.len() > MAX_HEALTH_TEXT {
            return Err(SchemaError::Invalid { field: "state", reason: "empty or too long".into() });
        }
        if self.detail.as_ref().is_some_and(|d| d.len() > MAX_HEALTH_TEXT) {
            return Err(SchemaError::Invalid { field: "detail", reason: "too long".into() });
        }
        if !(self.fps.is_finite() && (0.0..=10_000.0).contains(&self.fps)) {
            return Err(SchemaError::BadValue { field: "fps", index: 0, value: self.fps });
        }
        if let Some(l) = self.latency_ms {
            if !(l.is_finite() && (0.0..=3.6e6).contains(&l)) {
                return Err(SchemaError::BadValue { field: "latency_ms", index: 0, value: l });
            }
        }
        Ok(())
    }
}
