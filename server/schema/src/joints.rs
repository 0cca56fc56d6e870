//! Joint and key-body names shared by every message that carries per-joint or per-body data.

/// The 23 actuated joints of the G1 with wrists locked, in the ExBody2 action order.
/// Every `joint_*` vector in the schema follows this order.
pub const EXBODY2_JOINTS: [&str; 23] = [
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
];

/// Number of actions (actuated joints) of the ExBody2 G1.
pub const ACTION_DIM: usize = EXBODY2_JOINTS.len();

/// The 12 key bodies whose positions are tracked (links of the G1 URDF).
pub const KEY_BODIES: [&str; 12] = [
    "left_hip_roll_link",
    "left_knee_link",
    "left_ankle_roll_link",
    "left_shoulder_roll_link",
    "left_elbow_link",
    "left_rubber_hand",
    "right_hip_roll_link",
    "right_knee_link",
    "right_ankle_roll_link",
    "right_shoulder_roll_link",
    "right_elbow_link",
    "right_rubber_hand",
];

/// Number of key bodies.
pub const NUM_KEY_BODIES: usize = KEY_BODIES.len();

/// The 29 joints of the G1 (29-DoF body) in the URDF and Unitree SDK motor order: left leg 6,
/// right leg 6, waist yaw/roll/pitch, left arm 7 (shoulder pitch, roll, yaw, elbow, wrist roll,
/// pitch, yaw), right arm 7.
/// The six wrist joints of the 29-DoF G1 (welded in the ExBody2 23-DoF twin, or PD-driven
/// beside the 23 actions when the twin config says `wrists = "pd"`).
pub const G1_WRIST_JOINTS: [&str; 6] = [
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
];

/// Number of wrist joints.
pub const NUM_WRISTS: usize = G1_WRIST_JOINTS.len();

pub const G1_JOINTS_29: [&str; 29] = [
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
];
