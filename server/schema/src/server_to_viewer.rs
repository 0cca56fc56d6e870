//! Messages from the server to viewers and recorders.

use serde::{Deserialize, Serialize};

use crate::{ACTION_DIM, Message, SchemaError, check_quat, check_values};

/// The twin's state after one control tick (50 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinState {
    pub tick: u64,
    pub sim_time_secs: f64,
    pub base_pos_m: [f64; 3],
    pub base_quat_wxyz: [f64; 4],
    /// Base linear velocity in the world frame (privileged).
    pub base_lin_vel_mps: [f64; 3],
    /// Base angular velocity in the base frame (IMU).
    pub base_ang_vel_radps: [f64; 3],
    pub joint_pos_rad: Vec<f64>,
    pub joint_vel_radps: Vec<f64>,
    /// Mean applied torque over the tick.
    pub joint_torque_nm: Vec<f64>,
    /// PD targets the controller asked for.
    pub joint_target_rad: Vec<f64>,
    /// The reference frame's joint positions (what the source asked for).
    pub ref_joint_pos_rad: Vec<f64>,
    /// Left, right foot in contact with the ground.
    pub foot_contact: [bool; 2],
    pub source: String,
    pub controller: String,
    pub label: Option<String>,
    pub paused: bool,
    pub fallen: bool,
    /// Payloads refused by the schema so far in this session.
    pub rejected_msgs: u64,
    /// The six wrist angles ([`crate::G1_WRIST_JOINTS`] order) when the twin simulates them
    /// (`wrists = "pd"`); `None` when they are welded.
    #[serde(default)]
    pub wrist_pos_rad: Option<Vec<f64>>,
    /// What the loop does with the reference: `tracking`, `blending`, `holding (frame
    /// refused)`, `standing (source silent)`, `waiting`; `None`: passed through unshaped.
    #[serde(default)]
    pub reference_mode: Option<String>,
    /// The action recogniser's label at its last run (automatic selection with a
    /// recogniser), and its probability.
    #[serde(default)]
    pub recognised_label: Option<String>,
    #[serde(default)]
    pub recognised_confidence: Option<f64>,
    /// A controller cross-fade in progress: how far (0..1); `None`: none.
    #[serde(default)]
    pub switch_blend: Option<f64>,
}

impl Message for TwinState {
    const KIND: &'static str = "twin_state";

    fn validate(&self) -> Result<(), SchemaError> {
        check_values("base_pos_m", &self.base_pos_m, None)?;
        check_quat("base_quat_wxyz", &self.base_quat_wxyz)?;
        check_values("base_lin_vel_mps", &self.base_lin_vel_mps, None)?;
        check_values("base_ang_vel_radps", &self.base_ang_vel_radps, None)?;
        check_values("joint_pos_rad", &self.joint_pos_rad, Some(ACTION_DIM))?;
        check_values("joint_vel_radps", &self.joint_vel_radps, Some(ACTION_DIM))?;
        check_values("joint_torque_nm", &self.joint_torque_nm, Some(ACTION_DIM))?;
        check_values("joint_target_rad", &self.joint_target_rad, Some(ACTION_DIM))?;
        check_values("ref_joint_pos_rad", &self.ref_joint_pos_rad, Some(ACTION_DIM))?;
        if let Some(w) = &self.wrist_pos_rad {
            check_values("wrist_pos_rad", w, Some(crate::NUM_WRISTS))?;
        }
        for (name, v) in [("recognised_confidence", self.recognised_confidence), ("switch_blend", self.switch_blend)] {
            if let Some(v) = v
                && !(0.0..=1.0).contains(&v)
            {
                return Err(SchemaError::Invalid { field: name, reason: format!("{v} is not in [0, 1]") });
            }
        }
        Ok(())
    }
}

/// Session metadata: published when it changes and at 1 Hz, answered on query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionInfo {
    pub session_id: String,
    pub started_unix_secs: f64,
    pub schema_version: u16,
    pub joint_names: Vec<String>,
    pub sources: Vec<String>,
    pub controllers: Vec<String>,
    pub active_source: String,
    pub active_controller: String,
    pub paused: bool,
    pub control_hz: f64,
    pub physics_hz: f64,
    pub recording_path: Option<String>,
    pub viewer_url: Option<String>,
    /// Live session: a clip is being recorded since this tick (`start_recording`).
    #[serde(default)]
    pub clip_from_tick: Option<u64>,
    /// Live session: clip files written so far (`stop_recording`), oldest first.
    #[serde(default)]
    pub clips: Vec<String>,
    /// Set when the server is a replay (`exbody replay --publish`).
    #[serde(default)]
    pub replay: Option<ReplayStatus>,
    /// Automatic policy selection's last decision and its reason (`policy: reason`).
    #[serde(default)]
    pub selection: Option<String>,
    /// The latest health report of each source that sends them ([`crate::SourceHealth`]),
    /// with its age at the time of this message, by source name.
    #[serde(default)]
    pub source_health: Vec<SourceHealthSeen>,
}

/// A source's latest [`crate::SourceHealth`] and how long ago the server received it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceHealthSeen {
    pub health: crate::SourceHealth,
    /// Seconds since the report arrived (a source whose reports stop ages here).
    pub age_secs: f64,
}

/// Where a replay stands (`SessionInfo.replay`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayStatus {
    /// The tick of the state shown last.
    pub tick: u64,
    /// First tick a viewer can seek to (a clip's start; 0 for a whole recording).
    pub first_tick: u64,
    /// Ticks in the recording (the last one is `total_ticks - 1`).
    pub total_ticks: u64,
    /// Times real time.
    pub speed: f64,
    /// Playback paused (by a viewer, or held at the end).
    pub paused: bool,
    /// A seek is being stepped to this tick (the replay steps unseen from a checkpoint or
    /// the end of its first pass); `tick` is still the state shown before it.
    #[serde(default)]
    pub seeking_to: Option<u64>,
}

impl Message for SessionInfo {
    const KIND: &'static str = "session_info";

    fn validate(&self) -> Result<(), SchemaError> {
        if self.joint_names.len() != ACTION_DIM {
            return Err(SchemaError::WrongLength {
                field: "joint_names",
                expected: ACTION_DIM,
                got: self.joint_names.len(),
            });
        }
        check_values("rates", &[self.control_hz, self.physics_hz], None)?;
        if let Some(r) = &self.replay {
            check_values("replay.speed", &[r.speed], None)?;
        }
        for h in &self.source_health {
            crate::Message::validate(&h.health)?;
            check_values("source_health.age_secs", &[h.age_secs], None)?;
        }
        Ok(())
    }
}

/// Most links a [`LinkPoses`] may carry (the G1 URDF has about 40).
pub const MAX_LINKS: usize = 256;

/// Where the robot's drawn links are, from the server's forward kinematics, published with
/// every twin state on `<prefix>/twin/links`: a viewer places each link's meshes (from the
/// URDF it draws) at these poses and needs no kinematic model of its own. The links are the
/// URDF links with a visual mesh, named in the message so that it stands alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkPoses {
    /// The [`TwinState::tick`] these poses belong to.
    pub tick: u64,
    /// URDF link names.
    pub links: Vec<String>,
    /// The twin's links in the world: per link x, y, z (m) then the quaternion w, x, y, z.
    pub twin: Vec<f64>,
    /// The reference pose's links (`ref_joint_pos_rad`, wrists at 0) at the twin's base pose:
    /// the ghost a viewer draws beside the twin. Same layout.
    pub reference: Vec<f64>,
}

impl LinkPoses {
    /// The pose of link `i` in `poses` (`twin` or `reference`): (position, wxyz).
    pub fn pose(poses: &[f64], i: usize) -> ([f64; 3], [f64; 4]) {
        let p = &poses[7 * i..7 * i + 7];
        ([p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]])
    }
}

impl Message for LinkPoses {
    const KIND: &'static str = "link_poses";

    fn validate(&self) -> Result<(), SchemaError> {
        let n = self.links.len();
        if n > MAX_LINKS {
            return Err(SchemaError::Invalid { field: "links", reason: format!("{n} links (at most {MAX_LINKS})") });
        }
        if self.links.iter().any(|l| l.is_empty() || l.len() > 128) {
            return Err(SchemaError::Invalid { field: "links", reason: "a link name is empty or longer than 128 bytes".into() });
        }
        for (field, poses) in [("twin", &self.twin), ("reference", &self.reference)] {
            check_values(field, poses, Some(7 * n))?;
            for i in 0..n {
                check_quat(field, &LinkPoses::pose(poses, i).1)?;
            }
        }
        Ok(())
    }
}
