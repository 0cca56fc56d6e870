//! What a controller senses: the G1's measured state from any simulator ([`RawState`]) and
//! everything derived from it the same way ([`Sensors`]).

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use exbody_schema::{ACTION_DIM, NUM_WRISTS};

use crate::config::TwinConfig;

/// Everything a controller or policy may read after a control tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensors {
    pub sim_time_secs: f64,
    pub base_pos_m: [f64; 3],
    pub base_quat_wxyz: [f64; 4],
    /// World frame (privileged: a real robot does not measure it).
    pub base_lin_vel_mps: [f64; 3],
    /// Base frame (IMU gyro).
    pub base_ang_vel_radps: [f64; 3],
    pub roll_pitch_yaw_rad: [f64; 3],
    /// Gravity direction in the base frame.
    pub projected_gravity: [f64; 3],
    pub joint_pos_rad: [f64; ACTION_DIM],
    pub joint_vel_radps: [f64; ACTION_DIM],
    /// Mean applied joint torque over the last tick.
    pub joint_torque_nm: [f64; ACTION_DIM],
    /// Left, right.
    pub foot_contact: [bool; 2],
    pub fallen: bool,
    /// The wrists when the twin simulates them (`wrists = "pd"`); `None`: welded.
    pub wrists: Option<WristState>,
}

/// Wrist joint state, [`G1_WRIST_JOINTS`] order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WristState {
    pub pos_rad: [f64; NUM_WRISTS],
    pub vel_radps: [f64; NUM_WRISTS],
}

/// The measured state of a G1 from any simulator (the twin, or a reference simulator in the
/// fidelity harness), from which [`Sensors`] derives everything else the same way.
#[derive(Debug, Clone, PartialEq)]
pub struct RawState {
    pub sim_time_secs: f64,
    pub base_pos_m: [f64; 3],
    pub base_quat_wxyz: [f64; 4],
    pub base_lin_vel_world_mps: [f64; 3],
    pub base_ang_vel_body_radps: [f64; 3],
    pub joint_pos_rad: [f64; ACTION_DIM],
    pub joint_vel_radps: [f64; ACTION_DIM],
    pub joint_torque_nm: [f64; ACTION_DIM],
    pub foot_contact: [bool; 2],
    pub wrists: Option<WristState>,
}

impl Sensors {
    /// Derived sensors (roll/pitch/yaw, projected gravity, fall flag) from a raw state; the
    /// fall thresholds come from `config`.
    pub fn from_state(s: &RawState, config: &TwinConfig) -> Self {
        let [w, x, y, z] = s.base_quat_wxyz;
        // Unit quaternions in (the twin's and MuJoCo's are); not renormalised, so the twin's
        // sensors stay bit-identical to its pose.
        let rot = UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z));
        let gravity = rot.inverse() * Vector3::new(0.0, 0.0, -1.0);
        let (roll, pitch, yaw) = rot.euler_angles();
        let q = rot.quaternion();
        let tilt = (-gravity.z).clamp(-1.0, 1.0).acos();
        let height = s.base_pos_m[2];
        Sensors {
            sim_time_secs: s.sim_time_secs,
            base_pos_m: s.base_pos_m,
            base_quat_wxyz: [q.w, q.i, q.j, q.k],
            base_lin_vel_mps: s.base_lin_vel_world_mps,
            base_ang_vel_radps: s.base_ang_vel_body_radps,
            roll_pitch_yaw_rad: [roll, pitch, yaw],
            projected_gravity: [gravity.x, gravity.y, gravity.z],
            joint_pos_rad: s.joint_pos_rad,
            joint_vel_radps: s.joint_vel_radps,
            joint_torque_nm: s.joint_torque_nm,
            foot_contact: s.foot_contact,
            wrists: s.wrists,
            fallen: !height.is_finite()
                || height < config.sim.fallen_height_m
                || !(tilt <= config.sim.fallen_tilt_rad),
        }
    }
}

/// How far below the reference's pelvis (m) and how much more tilted than it (rad) the robot
/// may be before a trip of the fall rule counts as a fall ([`fall_check`]).
pub const FALL_HEIGHT_MARGIN_M: f64 = 0.15;
pub const FALL_TILT_MARGIN_RAD: f64 = 0.5;

/// What [`fall_check`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FallCheck {
    /// A fall.
    pub fell: bool,
    /// The fall rule tripped, but the reference asked for it.
    pub asked: bool,
}

/// Whether the fall rule's trip (`s.fallen`: pelvis below `fallen_height_m` or tilted beyond
/// `fallen_tilt_rad`) is a fall, given what the tracked reference asks for. A trip is a fall
/// unless the reference's own pelvis is as low (within [`FALL_HEIGHT_MARGIN_M`]) where the
/// height tripped it, and as tilted (within [`FALL_TILT_MARGIN_RAD`]) where the tilt did: a
/// squat whose pelvis goes down to 0.40 m, tracked, is not a fall; 0.20 m below it still is.
/// Without a reference every trip is a fall.
pub fn fall_check(s: &Sensors, reference: Option<&exbody_schema::MotionFrame>, config: &TwinConfig) -> FallCheck {
    if !s.fallen {
        return FallCheck::default();
    }
    let Some(r) = reference else { return FallCheck { fell: true, asked: false } };
    let tilt_of = |q: [f64; 4]| (1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])).clamp(-1.0, 1.0).acos();
    let (tilt, ref_tilt) = (tilt_of(s.base_quat_wxyz), tilt_of(r.root_quat_wxyz));
    let height = s.base_pos_m[2];
    let low = !(height >= config.sim.fallen_height_m);
    let tilted = !(tilt <= config.sim.fallen_tilt_rad);
    let low_unasked = low && !(height >= r.root_pos_m[2] - FALL_HEIGHT_MARGIN_M);
    let tilted_unasked = tilted && !(tilt <= ref_tilt + FALL_TILT_MARGIN_RAD);
    let fell = low_unasked || tilted_unasked || !(low || tilted);
    FallCheck { fell, asked: !fell }
}
