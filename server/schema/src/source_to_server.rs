//! Messages from motion sources (mocap players, live RGB, VR, synthesis) to the server.

use serde::{Deserialize, Serialize};

use crate::{ACTION_DIM, Message, NUM_KEY_BODIES, SchemaError, check_quat, check_values};

/// One frame of a robot-space motion reference.
///
/// Positions are in metres in the world frame (z up), joint angles in radians in the ExBody2
/// order ([`crate::EXBODY2_JOINTS`]). Velocities and keypoints, when present, are in the
/// robot's heading frame: the decoupled velocity target of ExBody2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
        Ok(())
    }
}

/// A base velocity command for locomotion policies, in the robot's heading frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VelocityCommand {
    pub source: String,
    pub seq: u64,
    pub vx_mps: f64,
    pub vy_mps: f64,
    pub wz_radps: f64,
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
        Ok(())
    }
}
