//! One filled-in example of every message type, for tests and docs on both sides of the wire.

use crate::{
    ACTION_DIM, Control, ControlCommand, EXBODY2_JOINTS, HUMAN_POSE_JOINTS, HumanPoseFrame, LookaheadFrame, MotionFrame, NUM_KEY_BODIES, NUM_WRISTS, SessionInfo,
    SourceHealth, TwinState, VelocityCommand, VrPoseFrame, XrPose,
};

fn ramp(n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|i| scale * (i as f64 + 0.5) / n as f64 - 0.5 * scale).collect()
}

pub fn motion_frame() -> MotionFrame {
    MotionFrame {
        source: "builtin".into(),
        seq: 42,
        stamp_secs: 0.84,
        label: Some("idle/gesture".into()),
        root_pos_m: [0.1, -0.2, 0.79],
        root_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        joint_pos_rad: ramp(ACTION_DIM, 0.6),
        root_lin_vel_mps: Some([0.3, 0.0, 0.0]),
        root_ang_vel_radps: Some([0.0, 0.0, 0.1]),
        keypoints_m: Some(ramp(3 * NUM_KEY_BODIES, 1.2)),
        wrist_pos_rad: Some(ramp(NUM_WRISTS, 0.3)),
        foot_contact: Some([true, false]),
        lookahead: vec![LookaheadFrame {
            dt_secs: 0.02,
            root_pos_m: [0.11, -0.2, 0.79],
            root_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            joint_pos_rad: ramp(ACTION_DIM, 0.7),
            wrist_pos_rad: None,
            root_lin_vel_mps: Some([0.3, 0.0, 0.0]),
            root_ang_vel_radps: None,
        }],
    }
}

pub fn human_pose_frame() -> HumanPoseFrame {
    HumanPoseFrame {
        source: "webcam".into(),
        seq: 3,
        capture_stamp_secs: 12.5,
        label: Some("wave".into()),
        root_pos_m: [0.0, 0.0, 0.95],
        joints_m: ramp(3 * HUMAN_POSE_JOINTS, 1.0),
        joint_rot_wxyz: None,
        confidence: Some(vec![0.9; HUMAN_POSE_JOINTS]),
        camera_frame: true,
    }
}

pub fn vr_pose_frame() -> VrPoseFrame {
    VrPoseFrame {
        source: "quest".into(),
        seq: 9,
        capture_stamp_secs: 1_797_090_361.25,
        label: None,
        head: XrPose { pos_m: [0.02, 1.62, -0.05], quat_wxyz: [1.0, 0.0, 0.0, 0.0] },
        left_hand: Some(XrPose { pos_m: [-0.25, 1.0, -0.2], quat_wxyz: [0.0, 0.0, 1.0, 0.0] }),
        right_hand: None,
        left_stick: [0.0, -0.75],
        right_stick: [0.5, 0.0],
    }
}

pub fn source_health() -> SourceHealth {
    SourceHealth {
        source: "webcam".into(),
        seq: 4,
        stamp_secs: 1_797_090_362.0,
        state: "no_person".into(),
        fps: 24.5,
        latency_ms: Some(31.25),
        drops: 17,
        detail: Some("no person in view for 3.2 s".into()),
    }
}

pub fn velocity_command() -> VelocityCommand {
    VelocityCommand { source: "joystick".into(), seq: 7, vx_mps: 0.5, vy_mps: -0.1, wz_radps: 0.25, base_height_m: Some(0.72) }
}

pub fn controls() -> Vec<Control> {
    [
        ControlCommand::Pause,
        ControlCommand::Resume,
        ControlCommand::Reset,
        ControlCommand::SelectSource { name: "builtin".into() },
        ControlCommand::SelectPolicy { name: "reference_pd".into() },
        ControlCommand::Shutdown,
        ControlCommand::StartRecording,
        ControlCommand::StopRecording,
        ControlCommand::Seek { tick: 321 },
        ControlCommand::SetSpeed { factor: 2.5 },
        ControlCommand::Estop,
        ControlCommand::Release,
        ControlCommand::SetRegistry { toml: "[[policy]]\nname = \"g\"\nmanifest = \"g.toml\"\nrole = \"generalist\"\n".into() },
    ]
    .into_iter()
    .enumerate()
    .map(|(i, command)| Control { sender: "viewer-1".into(), seq: i as u64, command })
    .collect()
}

pub fn twin_state() -> TwinState {
    TwinState {
        tick: 1234,
        sim_time_secs: 24.68,
        base_pos_m: [0.01, 0.02, 0.78],
        base_quat_wxyz: [0.0, 0.0, 0.0, 1.0],
        base_lin_vel_mps: [0.1, 0.0, -0.01],
        base_ang_vel_radps: [0.0, 0.02, 0.0],
        joint_pos_rad: ramp(ACTION_DIM, 0.5),
        joint_vel_radps: ramp(ACTION_DIM, 2.0),
        joint_torque_nm: ramp(ACTION_DIM, 40.0),
        joint_target_rad: ramp(ACTION_DIM, 0.4),
        ref_joint_pos_rad: ramp(ACTION_DIM, 0.45),
        foot_contact: [true, false],
        source: "builtin".into(),
        controller: "reference_pd".into(),
        label: None,
        paused: false,
        fallen: false,
        rejected_msgs: 3,
        wrist_pos_rad: Some(ramp(crate::NUM_WRISTS, 0.3)),
        reference_mode: Some("tracking".into()),
        recognised_label: Some("walk".into()),
        recognised_confidence: Some(0.875),
        switch_blend: Some(0.25),
    }
}

pub fn session_info() -> SessionInfo {
    SessionInfo {
        session_id: "20261212-154600-abcd".into(),
        started_unix_secs: 1_797_090_360.5,
        schema_version: crate::SCHEMA_VERSION,
        joint_names: EXBODY2_JOINTS.iter().map(|s| (*s).to_owned()).collect(),
        sources: vec!["builtin".into(), "cam0".into()],
        controllers: vec!["reference_pd".into()],
        active_source: "builtin".into(),
        active_controller: "reference_pd".into(),
        paused: false,
        control_hz: 50.0,
        physics_hz: 500.0,
        recording_path: Some("recordings/20261212-154600-abcd.rrd".into()),
        viewer_url: None,
        clip_from_tick: Some(200),
        clips: vec!["recordings/20261212-154600-abcd-clip1.exrec".into()],
        replay: Some(crate::ReplayStatus { tick: 450, first_tick: 100, total_ticks: 600, speed: 0.5, paused: true, seeking_to: Some(520) }),
        selection: Some("exbody2_walk: label `walk` held 0.50 s (dwell 0.50 s)".into()),
        source_health: vec![crate::SourceHealthSeen { health: source_health(), age_secs: 0.5 }],
    }
}

pub fn link_poses() -> crate::LinkPoses {
    crate::LinkPoses {
        tick: 1234,
        links: vec!["pelvis".into(), "left_hip_pitch_link".into()],
        twin: vec![0.1, -0.2, 0.79, 1.0, 0.0, 0.0, 0.0, 0.1, -0.12, 0.7, 0.6, 0.8, 0.0, 0.0],
        reference: vec![0.1, -0.2, 0.79, 0.0, 0.0, 0.6, 0.8, 0.11, -0.1, 0.69, 1.0, 0.0, 0.0, 0.0],
    }
}

/// `(kind, encoded payload)` for every sample message, in a fixed order.
pub fn all_encoded() -> Vec<(&'static str, Vec<u8>)> {
    use crate::{Message, encode};
    let mut out = vec![
        (MotionFrame::KIND, encode(&motion_frame())),
        (HumanPoseFrame::KIND, encode(&human_pose_frame())),
        (VelocityCommand::KIND, encode(&velocity_command())),
        (VrPoseFrame::KIND, encode(&vr_pose_frame())),
        (SourceHealth::KIND, encode(&source_health())),
    ];
    out.extend(controls().iter().map(|c| (Control::KIND, encode(c))));
    out.push((TwinState::KIND, encode(&twin_state())));
    out.push((crate::LinkPoses::KIND, encode(&link_poses())));
    out.push((SessionInfo::KIND, encode(&session_info())));
    out
}
