//! The policy manifest: a TOML file beside each `.onnx` that says how to feed the policy and
//! how to turn its output into PD targets. `policies/README.md` documents every key; the
//! manifests in `policies/` are parsed by the tests.

use std::collections::HashSet;

use exbody_schema::{EXBODY2_JOINTS, NUM_KEY_BODIES};
use serde::Deserialize;

use crate::PolicyError;
use crate::joints::{G1_JOINTS_29, G1_WRIST_JOINTS};

/// What a policy is (informational; the observation spec alone decides the layout).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    Exbody2Student,
    Exbody2Teacher,
    IsaaclabVelocity,
    HolosomaLocomotion,
    HolosomaWbt,
    Custom,
}

/// How terms with a history are laid out in the flat observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryOrder {
    /// Each term's own history, oldest → newest, then the next term (Isaac Lab
    /// `ObservationManager` with `flatten_history_dim`).
    TermMajor,
    /// The per-step vectors of all history terms concatenated, oldest step → newest step, as one
    /// block at the place of the first history term (ExBody2's student proprio history).
    StepMajor,
}

/// What fills a history buffer before it has seen `history` steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryInit {
    /// The first observation after a reset fills every slot (Isaac Lab `CircularBuffer` backfill,
    /// legged_gym/ExBody2 `torch.stack([obs] * history_len)` at episode start).
    #[default]
    RepeatFirst,
    /// Empty slots are zeros (holosoma-inference's deques).
    Zeros,
}

/// What happens to a 29-DoF policy's wrist joints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WristHandling {
    /// Treated as welded at the policy's default pose: wrist actions are ignored, wrist
    /// observations are the default pose with zero velocity (whatever the twin does with
    /// them: welded, or held by the twin's own PD).
    Locked,
    /// On a twin that simulates the wrists (`wrists = "pd"`): held by PD at the policy's
    /// default pose with the policy's gains; wrist actions are ignored, wrist observations
    /// are measured. On a welded twin: as `locked`.
    Held,
    /// On a twin that simulates the wrists: driven by the policy's wrist actions like every
    /// other joint, observations measured. On a welded twin: as `locked`.
    Actuated,
}

/// Where the caller finds the ONNX file (the runtime itself reads nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelLocation {
    /// A path relative to the repository root (committed fixtures, `../shared/...`).
    Repo { path: String },
    /// A file inside an installed Python package: `path` is relative to `site-packages`.
    Package { requirement: String, path: String },
}

#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub location: ModelLocation,
    /// Name of the observation input tensor, shape `[1, input_size]`.
    pub input: String,
    pub input_size: usize,
    /// Name of the action output tensor (`output_size` values, one per joint).
    pub output: String,
    pub output_size: usize,
}

/// One joint of the policy, in the policy's order.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointSpec {
    pub name: String,
    pub kp: f64,
    pub kd: f64,
    pub default_rad: f64,
}

/// What drives the twin joints a subset policy does not act on ([`OtherJoints`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OtherJointsMode {
    /// Held by PD at their `default_rad`.
    Hold,
    /// Follow the source's reference joint positions (the decoupled lower-body locomotion
    /// layout: the policy walks, the reference moves the upper body); `default_rad` while no
    /// reference has arrived.
    Reference,
    /// Driven by another controller of the session, named by `controller` (a locomotion
    /// policy's legs, a tracker's upper body): it acts in the same tick on the same input and
    /// its targets for these joints are taken; the gains are the ones listed here.
    Controller,
}

/// The twin joints a policy does not list in `joints` (a 12-leg locomotion policy, a 27-DoF
/// policy without waist roll and pitch): each named with its gains and pose, none left limp.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OtherJoints {
    pub mode: OtherJointsMode,
    /// With `mode = "controller"`: the controller that drives them (a policy's manifest name
    /// or `reference_pd`), loaded in the same session.
    #[serde(default)]
    pub controller: Option<String>,
    pub joints: Vec<JointSpec>,
}

/// `target = default + scale · clip(action)`, per joint in the policy's order.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSpec {
    pub scale: Vec<f64>,
    /// Symmetric bound on the raw action; `None`: unbounded (non-finite values are still
    /// replaced).
    pub clip: Option<f64>,
}

/// An observation term: what it measures (see the README for units and frames).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TermKind {
    /// Base angular velocity, base frame (IMU gyro), rad/s.
    BaseAngVel,
    /// Gravity direction in the base frame (unit).
    ProjectedGravity,
    /// Velocity command (vx, vy in m/s, wz in rad/s), heading frame.
    VelocityCommand,
    /// Joint positions, rad.
    JointPos,
    /// Joint positions minus the default pose, rad.
    JointPosRel,
    /// Joint velocities, rad/s.
    JointVel,
    /// The previous (sanitised, clipped) raw action.
    LastAction,
    RollPitchYaw,
    Roll,
    Pitch,
    Yaw,
    /// Reference joint positions (absolute), rad.
    RefJointPos,
    /// Reference joint velocities, rad/s.
    RefJointVel,
    /// Reference key-body positions in the robot's local frame, 12 × 3, m.
    RefKeypointsLocal,
    /// Reference root linear velocity, heading frame, m/s.
    RefRootLinVel,
    /// Reference root angular velocity, heading frame, rad/s.
    RefRootAngVel,
    /// Reference root linear velocity in the reference root's own frame (rotated by the
    /// inverse of its full orientation), m/s (TWIST2).
    RefRootLinVelRoot,
    /// Reference root angular velocity in the reference root's own frame, rad/s (TWIST2).
    RefRootAngVelRoot,
    RefRollPitchYaw,
    /// Reference root height, m.
    RefHeight,
    /// Reference anchor orientation relative to the robot's anchor, first two columns of the
    /// rotation matrix (holosoma/BeyondMimic `motion_ref_ori_b`).
    RefOrientation6d,
    /// Gait phase clock (see [`PhaseSpec`]).
    Phase,
    /// Control ticks since the last reset.
    TimeStep,
    /// Privileged: reference joint positions minus joint positions, rad.
    DofDiff,
    /// Privileged: reference key-body positions minus the robot's, local frame, m.
    KeybodyDiff,
    /// Privileged: base linear velocity in the base frame, m/s.
    BaseLinVel,
    /// Fixed values (the term's `values`): a command a policy was trained with at one value.
    Constant,
    /// The base height command ([`CommandSpec`]), m: absolute, or an offset from a nominal.
    BaseHeightCommand,
    /// 1 while the velocity command is below [`CommandSpec::stand_below`], else 0.
    StandFlag,
    /// 1 while the velocity command is above [`CommandSpec::stand_below`], else 0.
    WalkFlag,
    /// A skill's clock: ticks since the reset over the skill's length ([`SkillSpec`]), capped
    /// at 1.
    SkillPhase,
}

const ALL_TERMS: [TermKind; 31] = [
    TermKind::BaseAngVel,
    TermKind::ProjectedGravity,
    TermKind::VelocityCommand,
    TermKind::JointPos,
    TermKind::JointPosRel,
    TermKind::JointVel,
    TermKind::LastAction,
    TermKind::RollPitchYaw,
    TermKind::Roll,
    TermKind::Pitch,
    TermKind::Yaw,
    TermKind::RefJointPos,
    TermKind::RefJointVel,
    TermKind::RefKeypointsLocal,
    TermKind::RefRootLinVel,
    TermKind::RefRootAngVel,
    TermKind::RefRootLinVelRoot,
    TermKind::RefRootAngVelRoot,
    TermKind::RefRollPitchYaw,
    TermKind::RefHeight,
    TermKind::RefOrientation6d,
    TermKind::Phase,
    TermKind::TimeStep,
    TermKind::DofDiff,
    TermKind::KeybodyDiff,
    TermKind::BaseLinVel,
    TermKind::Constant,
    TermKind::BaseHeightCommand,
    TermKind::StandFlag,
    TermKind::WalkFlag,
    TermKind::SkillPhase,
];

impl TermKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::BaseAngVel => "base_ang_vel",
            Self::ProjectedGravity => "projected_gravity",
            Self::VelocityCommand => "velocity_command",
            Self::JointPos => "joint_pos",
            Self::JointPosRel => "joint_pos_rel",
            Self::JointVel => "joint_vel",
            Self::LastAction => "last_action",
            Self::RollPitchYaw => "roll_pitch_yaw",
            Self::Roll => "roll",
            Self::Pitch => "pitch",
            Self::Yaw => "yaw",
            Self::RefJointPos => "ref_joint_pos",
            Self::RefJointVel => "ref_joint_vel",
            Self::RefKeypointsLocal => "ref_keypoints_local",
            Self::RefRootLinVel => "ref_root_lin_vel",
            Self::RefRootAngVel => "ref_root_ang_vel",
            Self::RefRootLinVelRoot => "ref_root_lin_vel_root",
            Self::RefRootAngVelRoot => "ref_root_ang_vel_root",
            Self::RefRollPitchYaw => "ref_roll_pitch_yaw",
            Self::RefHeight => "ref_height",
            Self::RefOrientation6d => "ref_orientation_6d",
            Self::Phase => "phase",
            Self::TimeStep => "time_step",
            Self::DofDiff => "dof_diff",
            Self::KeybodyDiff => "keybody_diff",
            Self::BaseLinVel => "base_lin_vel",
            Self::Constant => "constant",
            Self::BaseHeightCommand => "base_height_command",
            Self::StandFlag => "stand_flag",
            Self::WalkFlag => "walk_flag",
            Self::SkillPhase => "skill_phase",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        ALL_TERMS.iter().copied().find(|t| t.name() == name)
    }

    /// Every term name, for error messages and docs.
    pub fn all_names() -> Vec<&'static str> {
        ALL_TERMS.iter().map(|t| t.name()).collect()
    }

    /// Values the term produces before `indices` selection.
    fn raw_size(self, num_joints: usize, phase_values: usize) -> usize {
        match self {
            Self::BaseAngVel
            | Self::ProjectedGravity
            | Self::VelocityCommand
            | Self::RollPitchYaw
            | Self::RefRootLinVel
            | Self::RefRootAngVel
            | Self::RefRootLinVelRoot
            | Self::RefRootAngVelRoot
            | Self::RefRollPitchYaw
            | Self::BaseLinVel => 3,
            Self::Roll
            | Self::Pitch
            | Self::Yaw
            | Self::RefHeight
            | Self::TimeStep
            | Self::BaseHeightCommand
            | Self::StandFlag
            | Self::WalkFlag
            | Self::SkillPhase => 1,
            // Sized by its `values` (resolved in `resolve_term`).
            Self::Constant => 0,
            Self::JointPos
            | Self::JointPosRel
            | Self::JointVel
            | Self::LastAction
            | Self::RefJointPos
            | Self::RefJointVel
            | Self::DofDiff => num_joints,
            Self::RefKeypointsLocal | Self::KeybodyDiff => 3 * NUM_KEY_BODIES,
            Self::RefOrientation6d => 6,
            Self::Phase => phase_values,
        }
    }

    /// Whether the term reads the motion reference.
    pub fn uses_reference(self) -> bool {
        matches!(
            self,
            Self::RefJointPos
                | Self::RefJointVel
                | Self::RefKeypointsLocal
                | Self::RefRootLinVel
                | Self::RefRootAngVel
                | Self::RefRootLinVelRoot
                | Self::RefRootAngVelRoot
                | Self::RefRollPitchYaw
                | Self::RefHeight
                | Self::RefOrientation6d
                | Self::DofDiff
                | Self::KeybodyDiff
        )
    }
}

/// How the `phase` term encodes the gait clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseEncoding {
    Sin,
    Cos,
    /// `[sin(φ_0..k), cos(φ_0..k)]`.
    SinCos,
    /// The phase angles themselves, rad in [-π, π).
    Rad,
}

/// One term of the observation spec, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsTerm {
    pub kind: TermKind,
    /// Components taken from the raw term (e.g. `[0, 1]` of `velocity_command`); `None`: all.
    pub indices: Option<Vec<usize>>,
    /// Bounds per value in raw units (applied before `scale`, the Isaac Lab order).
    pub clip: Option<Vec<(f64, f64)>>,
    /// Multiplier per value.
    pub scale: Vec<f64>,
    /// Steps of history emitted: with `include_current`, the newest is this tick's (1: the
    /// current value only); without, the `history` steps before this tick (zeros, or the
    /// first value under `repeat_first`, before there were any).
    pub history: usize,
    pub include_current: bool,
    pub encoding: Option<PhaseEncoding>,
    /// Values per step.
    pub size: usize,
    /// Reference terms: read the reference this far ahead (the source's look-ahead frame;
    /// the current frame, counted, when the source has none). 0: the current reference.
    pub lead_secs: f64,
    /// The values of a `constant` term (empty for every other term).
    pub values: Vec<f64>,
    /// Positions (after `indices`) forced to 0 (a per-joint mask, from `zero_joints`).
    pub zeroed: Vec<usize>,
}

impl ObsTerm {
    /// Part of the step-major history block (more than the current value, or past values only).
    pub fn in_history_block(&self) -> bool {
        self.history > 1 || !self.include_current
    }

    /// Value `k` of this term after its clip (raw units, before `scale`).
    pub fn bound(&self, k: usize, v: f64) -> f64 {
        match self.clip.as_ref().and_then(|c| c.get(k)) {
            Some((lo, hi)) => v.clamp(*lo, *hi),
            None => v,
        }
    }
}

/// The gait clock read by `phase` terms: advanced once per tick before the observation is
/// built; `phase_i = offset_i + 2π · ticks / (rate · period)`, wrapped to [-π, π).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseSpec {
    pub period_secs: f64,
    /// Phase of each clock at the reset (one per foot for a biped gait).
    pub offsets_rad: Vec<f64>,
    /// When set: while |(vx, vy)| and |wz| of the command are both below this, every clock is
    /// held at `stand_phase_rad`, and the clocks restart from the offsets when the command
    /// rises (holosoma-inference's locomotion rule).
    #[serde(default)]
    pub stand_below: Option<f64>,
    #[serde(default = "default_stand_phase")]
    pub stand_phase_rad: f64,
}

fn default_stand_phase() -> f64 {
    std::f64::consts::PI
}

/// Commands beyond planar velocity (`[commands]`), read by `base_height_command`,
/// `stand_flag` and `walk_flag`. The stand and walk flags follow the velocity command; the
/// height is the velocity command message's `base_height_m` when it has one (clamped to
/// `base_height_range_m`), else `base_height_m` here.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandSpec {
    /// The base height command, m, when the velocity command gives none (needed by
    /// `base_height_command`).
    #[serde(default)]
    pub base_height_m: Option<f64>,
    /// The heights the policy was trained on, m (`[low, high]`): a commanded height is
    /// clamped to them. Absent: the command as given (within the message's own range).
    #[serde(default)]
    pub base_height_range_m: Option<[f64; 2]>,
    /// When set, `base_height_command` emits `base_height_m` minus this (an offset command
    /// about a nominal height) instead of the absolute height.
    #[serde(default)]
    pub height_offset_from_m: Option<f64>,
    /// Standing while |(vx, vy)| and |wz| of the command are both below this.
    #[serde(default = "default_stand_below")]
    pub stand_below: f64,
}

fn default_stand_below() -> f64 {
    0.05
}

impl Default for CommandSpec {
    fn default() -> Self {
        Self { base_height_m: None, base_height_range_m: None, height_offset_from_m: None, stand_below: default_stand_below() }
    }
}

/// A phase-based skill (`[skill]`): `skill_phase` = ticks since the reset / (rate · duration),
/// capped at 1. At 1 the skill is over ([`crate::OnnxPolicy::skill_finished`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillSpec {
    pub duration_secs: f64,
}

/// Whether anchor orientations are compared with their yaw at the reset removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YawAlignment {
    #[default]
    None,
    /// The robot's and the reference's anchor yaw at the first tick after a reset are
    /// subtracted from each (holosoma-inference's WBT start).
    AtStart,
}

/// The body `ref_orientation_6d` compares: the base rotated through a chain of joints
/// (joint frames without rotation offsets, as the G1's waist joints).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSpec {
    pub body: String,
    pub joints: Vec<String>,
    pub axes: Vec<[f64; 3]>,
    #[serde(default)]
    pub yaw_alignment: YawAlignment,
}

/// Where the reference terms come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ReferenceSource {
    /// The loop's latest `MotionFrame` (23 joints, ExBody2 order).
    MotionFrame,
    /// The ONNX carries its own motion clip: each call is fed `time_step_input` (motion step,
    /// starting at `start_step`) and returns the reference used by the next observation.
    Model {
        time_step_input: String,
        start_step: u64,
        joint_pos_output: String,
        joint_vel_output: Option<String>,
        anchor_quat_xyzw_output: Option<String>,
    },
}

/// A parsed, validated manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    pub name: String,
    pub kind: PolicyKind,
    pub source: String,
    pub license: String,
    pub description: Option<String>,
    pub control_rate_hz: f64,
    pub wrists: Option<WristHandling>,
    pub history_order: HistoryOrder,
    /// Each history is emitted newest step first (legged_gym-style buffers that insert at the
    /// front); default oldest first (Isaac Lab's `CircularBuffer`).
    pub history_newest_first: bool,
    pub history_init: HistoryInit,
    pub model: ModelSpec,
    pub joints: Vec<JointSpec>,
    /// Twin joints the policy does not act on, and what drives them (`[other_joints]`).
    pub other_joints: Option<OtherJoints>,
    pub action: ActionSpec,
    pub obs: Vec<ObsTerm>,
    pub phase: Option<PhaseSpec>,
    pub commands: CommandSpec,
    pub skill: Option<SkillSpec>,
    pub anchor: Option<AnchorSpec>,
    pub reference: ReferenceSource,
    /// Root height of the neutral reference used while no reference has arrived, m.
    pub neutral_height_m: f64,
    /// Consecutive ticks with a non-finite action before the policy declares itself failed.
    pub max_nonfinite_ticks: u32,
}

// ---- the TOML as written -------------------------------------------------------------------

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestToml {
    name: String,
    kind: PolicyKind,
    source: String,
    license: String,
    #[serde(default)]
    description: Option<String>,
    control_rate_hz: f64,
    #[serde(default)]
    wrists: Option<WristHandling>,
    history_order: String,
    #[serde(default)]
    history_newest_first: bool,
    #[serde(default)]
    history_init: HistoryInit,
    model: ModelToml,
    joints: Vec<JointSpec>,
    #[serde(default)]
    other_joints: Option<OtherJoints>,
    action: ActionToml,
    #[serde(default)]
    phase: Option<PhaseSpec>,
    #[serde(default)]
    commands: Option<CommandSpec>,
    #[serde(default)]
    skill: Option<SkillSpec>,
    #[serde(default)]
    anchor: Option<AnchorSpec>,
    #[serde(default)]
    reference: Option<ReferenceToml>,
    #[serde(default)]
    safety: Option<SafetyToml>,
    obs: Vec<TermToml>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelToml {
    #[serde(default)]
    path: Option<String>,
    #[serde(default)]
    package: Option<String>,
    #[serde(default)]
    package_path: Option<String>,
    input: String,
    input_size: usize,
    output: String,
    output_size: usize,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Scalars {
    One(f64),
    Many(Vec<f64>),
}

#[derive(Deserialize)]
#[serde(untagged)]
enum ClipToml {
    Symmetric(f64),
    Range([f64; 2]),
    PerValue(Vec<[f64; 2]>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionToml {
    scale: Scalars,
    #[serde(default)]
    clip: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ReferenceToml {
    source: String,
    #[serde(default)]
    time_step_input: Option<String>,
    #[serde(default)]
    start_step: u64,
    #[serde(default)]
    joint_pos_output: Option<String>,
    #[serde(default)]
    joint_vel_output: Option<String>,
    #[serde(default)]
    anchor_quat_xyzw_output: Option<String>,
    #[serde(default)]
    neutral_height_m: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SafetyToml {
    max_nonfinite_ticks: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TermToml {
    term: String,
    #[serde(default)]
    scale: Option<Scalars>,
    #[serde(default)]
    clip: Option<ClipToml>,
    #[serde(default = "one")]
    history: usize,
    #[serde(default)]
    indices: Option<Vec<usize>>,
    #[serde(default)]
    encoding: Option<PhaseEncoding>,
    #[serde(default = "yes")]
    include_current: bool,
    #[serde(default)]
    lead_secs: f64,
    #[serde(default)]
    zero_joints: Vec<String>,
    #[serde(default)]
    values: Option<Vec<f64>>,
}

fn yes() -> bool {
    true
}

fn one() -> usize {
    1
}

const DEFAULT_NEUTRAL_HEIGHT_M: f64 = 0.75;
const DEFAULT_MAX_NONFINITE_TICKS: u32 = 3;

impl Manifest {
    /// Parses and validates a manifest (self-consistency only; [`crate::OnnxPolicy::load`]
    /// also checks it against the ONNX model).
    pub fn from_toml(text: &str) -> Result<Self, PolicyError> {
        let raw: ManifestToml = toml::from_str(text).map_err(|e| PolicyError::ManifestSyntax(e.to_string()))?;
        let name = raw.name.clone();
        let fail = |reason: String| PolicyError::Manifest { name: name.clone(), reason };
        if name.trim().is_empty() {
            return Err(fail("`name` is empty".into()));
        }
        if !(raw.control_rate_hz.is_finite() && raw.control_rate_hz > 0.0) {
            return Err(fail(format!("control_rate_hz = {} must be positive", raw.control_rate_hz)));
        }
        let history_order = match raw.history_order.as_str() {
            "term_major" => HistoryOrder::TermMajor,
            "step_major" => HistoryOrder::StepMajor,
            other => {
                return Err(fail(format!(
                    "history_order = \"{other}\" is not one of \"term_major\", \"step_major\""
                )));
            }
        };

        validate_joints(&raw.joints, raw.other_joints.as_ref(), raw.wrists).map_err(&fail)?;
        let n = raw.joints.len();
        let joint_names: Vec<&str> = raw.joints.iter().map(|j| j.name.as_str()).collect();

        let scale = expand(&raw.action.scale, n).map_err(|e| fail(format!("action.scale: {e}")))?;
        if let Some(c) = raw.action.clip
            && !(c.is_finite() && c > 0.0)
        {
            return Err(fail(format!("action.clip = {c} must be positive")));
        }
        let action = ActionSpec { scale, clip: raw.action.clip };

        if let Some(p) = &raw.phase {
            if !(p.period_secs.is_finite() && p.period_secs > 0.0) {
                return Err(fail(format!("phase.period_secs = {} must be positive", p.period_secs)));
            }
            if p.offsets_rad.is_empty() || p.offsets_rad.iter().any(|o| !o.is_finite()) {
                return Err(fail("phase.offsets_rad must list at least one finite phase".into()));
            }
        }
        if let Some(a) = &raw.anchor {
            if a.joints.len() != a.axes.len() {
                return Err(fail(format!(
                    "anchor: {} joints but {} axes",
                    a.joints.len(),
                    a.axes.len()
                )));
            }
            if let Some(j) = a.joints.iter().find(|j| !G1_JOINTS_29.contains(&j.as_str())) {
                return Err(fail(format!("anchor joint `{j}` is not a G1 joint")));
            }
        }

        let commands = raw.commands.clone().unwrap_or_default();
        for (what, v) in [("base_height_m", commands.base_height_m), ("height_offset_from_m", commands.height_offset_from_m)] {
            if let Some(v) = v
                && !(v.is_finite() && (-2.0..=2.0).contains(&v))
            {
                return Err(fail(format!("commands.{what} = {v} is not a height in metres")));
            }
        }
        if let Some([lo, hi]) = commands.base_height_range_m
            && !(lo.is_finite() && hi.is_finite() && (0.0..=2.0).contains(&lo) && lo <= hi && hi <= 2.0)
        {
            return Err(fail(format!("commands.base_height_range_m = [{lo}, {hi}] is not a range of heights in metres (low <= high)")));
        }
        if !(commands.stand_below.is_finite() && commands.stand_below >= 0.0) {
            return Err(fail(format!("commands.stand_below = {} must be finite and >= 0", commands.stand_below)));
        }
        if let Some(k) = &raw.skill
            && !(k.duration_secs.is_finite() && k.duration_secs > 0.0)
        {
            return Err(fail(format!("skill.duration_secs = {} must be positive", k.duration_secs)));
        }
        let phase_values = raw.phase.as_ref().map_or(0, |p| p.offsets_rad.len());
        let mut obs = Vec::with_capacity(raw.obs.len());
        for (i, t) in raw.obs.iter().enumerate() {
            let term = resolve_term(t, &joint_names, phase_values, raw.phase.is_some(), raw.anchor.is_some())
                .and_then(|term| match term.kind {
                    TermKind::BaseHeightCommand if commands.base_height_m.is_none() => {
                        Err("`base_height_command` needs `base_height_m` in a [commands] table".into())
                    }
                    TermKind::SkillPhase if raw.skill.is_none() => Err("`skill_phase` needs a [skill] table".into()),
                    _ => Ok(term),
                })
                .map_err(|e| fail(format!("obs[{i}] (`{}`): {e}", t.term)))?;
            obs.push(term);
        }
        let mut leads: Vec<f64> = obs.iter().map(|t| t.lead_secs).filter(|l| *l > 0.0).collect();
        leads.dedup();
        if leads.len() > 1 {
            return Err(fail(format!("reference terms may share one `lead_secs` > 0, found {leads:?}")));
        }
        if obs.is_empty() {
            return Err(fail("the observation spec has no terms".into()));
        }
        if history_order == HistoryOrder::StepMajor {
            check_step_major(&obs).map_err(&fail)?;
        }

        let model = resolve_model(&raw.model).map_err(&fail)?;
        let spec_size: usize = obs.iter().map(|t| t.size * t.history).sum();
        if spec_size != model.input_size {
            return Err(fail(format!(
                "observation spec gives {spec_size} values but [model] input_size is {}",
                model.input_size
            )));
        }
        if model.output_size != n {
            return Err(fail(format!(
                "[model] output_size is {} but the manifest lists {n} joints",
                model.output_size
            )));
        }

        let reference = resolve_reference(raw.reference.as_ref()).map_err(&fail)?;
        let neutral_height_m =
            raw.reference.as_ref().and_then(|r| r.neutral_height_m).unwrap_or(DEFAULT_NEUTRAL_HEIGHT_M);
        let max_nonfinite_ticks = raw.safety.as_ref().map_or(DEFAULT_MAX_NONFINITE_TICKS, |s| s.max_nonfinite_ticks);
        if max_nonfinite_ticks == 0 {
            return Err(fail("safety.max_nonfinite_ticks must be at least 1".into()));
        }

        Ok(Self {
            name: raw.name,
            kind: raw.kind,
            source: raw.source,
            license: raw.license,
            description: raw.description,
            control_rate_hz: raw.control_rate_hz,
            wrists: raw.wrists,
            history_order,
            history_newest_first: raw.history_newest_first,
            history_init: raw.history_init,
            model,
            joints: raw.joints,
            other_joints: raw.other_joints,
            action,
            obs,
            phase: raw.phase,
            commands,
            skill: raw.skill,
            anchor: raw.anchor,
            reference,
            neutral_height_m,
            max_nonfinite_ticks,
        })
    }

    /// Total number of observation values (all terms, all history).
    pub fn obs_size(&self) -> usize {
        self.obs.iter().map(|t| t.size * t.history).sum()
    }

    pub fn num_joints(&self) -> usize {
        self.joints.len()
    }

    pub fn joint_names(&self) -> Vec<&str> {
        self.joints.iter().map(|j| j.name.as_str()).collect()
    }
}

fn check_joint(what: &str, i: usize, j: &JointSpec) -> Result<(), String> {
    if !G1_JOINTS_29.contains(&j.name.as_str()) {
        return Err(format!("{what}[{i}]: unknown joint name `{}` (not a G1 URDF joint)", j.name));
    }
    for (gain, v) in [("kp", j.kp), ("kd", j.kd)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(format!("{what}[{i}] `{}`: {gain} = {v} must be finite and >= 0", j.name));
        }
    }
    if !j.default_rad.is_finite() {
        return Err(format!("{what}[{i}] `{}`: default_rad is not finite", j.name));
    }
    Ok(())
}

/// The policy's joints (its action order) and the other joints together name each of the
/// twin's 23 exactly once; the wrists are all listed or none.
fn validate_joints(joints: &[JointSpec], other: Option<&OtherJoints>, wrists: Option<WristHandling>) -> Result<(), String> {
    let n = joints.len();
    if n == 0 || n > G1_JOINTS_29.len() {
        return Err(format!("{n} joints listed; a G1 policy acts on 1 to 29"));
    }
    let mut seen = HashSet::new();
    for (i, j) in joints.iter().enumerate() {
        check_joint("joints", i, j)?;
        if !seen.insert(j.name.as_str()) {
            return Err(format!("joints[{i}]: `{}` is listed twice", j.name));
        }
    }
    if let Some(o) = other {
        match (o.mode, o.controller.as_deref()) {
            (OtherJointsMode::Controller, None | Some("")) => {
                return Err("other_joints: mode = \"controller\" needs `controller`, the name of the controller that drives them".into());
            }
            (OtherJointsMode::Hold | OtherJointsMode::Reference, Some(c)) => {
                return Err(format!("other_joints: `controller = \"{c}\"` applies to mode = \"controller\" only"));
            }
            _ => {}
        }
        for (i, j) in o.joints.iter().enumerate() {
            check_joint("other_joints.joints", i, j)?;
            if G1_WRIST_JOINTS.contains(&j.name.as_str()) {
                return Err(format!("other_joints.joints[{i}]: `{}` is a wrist: wrists are handled by `wrists`", j.name));
            }
            if !seen.insert(j.name.as_str()) {
                return Err(format!("other_joints.joints[{i}]: `{}` is also listed elsewhere", j.name));
            }
        }
    }
    let missing: Vec<&str> = EXBODY2_JOINTS.iter().copied().filter(|t| !seen.contains(*t)).collect();
    if !missing.is_empty() {
        let hint = if other.is_some() { "add them to [other_joints]" } else { "list them, or name them in [other_joints] with a mode" };
        return Err(format!("twin joints {} are neither acted on nor in [other_joints]: {hint}", missing.join(", ")));
    }
    let listed_wrists = joints.iter().filter(|j| G1_WRIST_JOINTS.contains(&j.name.as_str())).count();
    if listed_wrists != 0 && listed_wrists != G1_WRIST_JOINTS.len() {
        return Err(format!("{listed_wrists} of the 6 wrist joints are listed: all six or none"));
    }
    if listed_wrists > 0 && wrists.is_none() {
        return Err("the policy drives wrist joints: say how the twin handles them (wrists = \"locked\", \"held\" or \"actuated\")".into());
    }
    Ok(())
}

fn expand(s: &Scalars, n: usize) -> Result<Vec<f64>, String> {
    let v = match s {
        Scalars::One(x) => vec![*x; n],
        Scalars::Many(v) if v.len() == n => v.clone(),
        Scalars::Many(v) if v.len() == 1 => vec![v[0]; n],
        Scalars::Many(v) => return Err(format!("{} values where 1 or {n} are expected", v.len())),
    };
    if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
        return Err(format!("{bad} is not finite"));
    }
    Ok(v)
}

fn resolve_term(
    t: &TermToml,
    joint_names: &[&str],
    phase_values: usize,
    has_phase: bool,
    has_anchor: bool,
) -> Result<ObsTerm, String> {
    let kind = TermKind::from_name(&t.term)
        .ok_or_else(|| format!("unknown term `{}`; known terms: {}", t.term, TermKind::all_names().join(", ")))?;
    if t.history == 0 {
        return Err("history must be at least 1".into());
    }
    if kind == TermKind::Phase && !has_phase {
        return Err("a `phase` term needs a [phase] table".into());
    }
    if kind == TermKind::RefOrientation6d && !has_anchor {
        return Err("`ref_orientation_6d` needs an [anchor] table".into());
    }
    let encoding = match (kind, t.encoding) {
        (TermKind::Phase, Some(e)) => Some(e),
        (TermKind::Phase, None) => return Err("`phase` needs `encoding` (sin, cos, sin_cos or rad)".into()),
        (_, Some(_)) => return Err("`encoding` applies to `phase` only".into()),
        (_, None) => None,
    };
    let values = match (kind, &t.values) {
        (TermKind::Constant, Some(v)) if !v.is_empty() && v.iter().all(|x| x.is_finite()) => v.clone(),
        (TermKind::Constant, _) => return Err("`constant` needs `values`: one or more finite numbers".into()),
        (_, Some(_)) => return Err("`values` applies to `constant` only".into()),
        (_, None) => Vec::new(),
    };
    let num_joints = joint_names.len();
    let mut raw_size = if kind == TermKind::Constant { values.len() } else { kind.raw_size(num_joints, phase_values) };
    if encoding == Some(PhaseEncoding::SinCos) {
        raw_size *= 2;
    }
    let size = match &t.indices {
        None => raw_size,
        Some(ix) => {
            if ix.is_empty() {
                return Err("`indices` is empty".into());
            }
            if let Some(bad) = ix.iter().find(|i| **i >= raw_size) {
                return Err(format!("index {bad} is out of range: the term has {raw_size} values"));
            }
            ix.len()
        }
    };
    let scale = match &t.scale {
        None => vec![1.0; size],
        Some(s) => expand(s, size).map_err(|e| format!("scale: {e}"))?,
    };
    let clip = match &t.clip {
        None => None,
        Some(ClipToml::Symmetric(c)) => {
            if !(c.is_finite() && *c > 0.0) {
                return Err(format!("clip = {c} must be positive"));
            }
            Some(vec![(-c, *c); size])
        }
        Some(ClipToml::Range([lo, hi])) => Some(vec![(*lo, *hi); size]),
        Some(ClipToml::PerValue(v)) if v.len() == size => Some(v.iter().map(|[lo, hi]| (*lo, *hi)).collect()),
        Some(ClipToml::PerValue(v)) => return Err(format!("clip: {} ranges where {size} are expected", v.len())),
    };
    if let Some(c) = &clip
        && let Some((lo, hi)) = c.iter().find(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo <= hi))
    {
        return Err(format!("clip range [{lo}, {hi}] is not a finite range"));
    }
    if !(t.lead_secs.is_finite() && (0.0..=exbody_schema::MAX_LOOKAHEAD_SECS).contains(&t.lead_secs)) {
        return Err(format!("lead_secs = {} must be in [0, {}]", t.lead_secs, exbody_schema::MAX_LOOKAHEAD_SECS));
    }
    if t.lead_secs > 0.0 && !kind.uses_reference() {
        return Err("`lead_secs` applies to reference terms only".into());
    }
    let mut zeroed = Vec::new();
    if !t.zero_joints.is_empty() {
        if kind.raw_size(num_joints, phase_values) != num_joints || kind == TermKind::Phase {
            return Err("`zero_joints` applies to per-joint terms only".into());
        }
        for name in &t.zero_joints {
            let j = joint_names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| format!("zero_joints: `{name}` is not one of the policy's joints"))?;
            let k = match &t.indices {
                None => Some(j),
                Some(ix) => ix.iter().position(|i| *i == j),
            };
            zeroed.extend(k);
        }
    }
    Ok(ObsTerm {
        kind,
        indices: t.indices.clone(),
        clip,
        scale,
        history: t.history,
        include_current: t.include_current,
        encoding,
        size,
        lead_secs: t.lead_secs,
        values,
        zeroed,
    })
}

fn check_step_major(obs: &[ObsTerm]) -> Result<(), String> {
    let hist: Vec<usize> = obs.iter().enumerate().filter(|(_, t)| t.in_history_block()).map(|(i, _)| i).collect();
    let (Some(first), Some(last)) = (hist.first(), hist.last()) else {
        return Ok(());
    };
    let (h, cur) = (obs[*first].history, obs[*first].include_current);
    if let Some(i) = hist.iter().find(|i| obs[**i].include_current != cur) {
        return Err(format!("step_major: every history term agrees on `include_current`, obs[{i}] does not"));
    }
    if let Some(i) = hist.iter().find(|i| obs[**i].history != h) {
        return Err(format!(
            "step_major: every history term shares one length, obs[{i}] has {} but obs[{first}] has {h}",
            obs[*i].history
        ));
    }
    if last - first + 1 != hist.len() {
        return Err("step_major: the history terms must be listed next to each other".into());
    }
    Ok(())
}

fn resolve_model(m: &ModelToml) -> Result<ModelSpec, String> {
    let location = match (&m.path, &m.package, &m.package_path) {
        (Some(path), None, None) => ModelLocation::Repo { path: path.clone() },
        (None, Some(req), Some(path)) => ModelLocation::Package { requirement: req.clone(), path: path.clone() },
        _ => return Err("[model] needs either `path` or both `package` and `package_path`".into()),
    };
    if m.input.is_empty() || m.output.is_empty() {
        return Err("[model] input and output tensor names must not be empty".into());
    }
    Ok(ModelSpec {
        location,
        input: m.input.clone(),
        input_size: m.input_size,
        output: m.output.clone(),
        output_size: m.output_size,
    })
}

fn resolve_reference(r: Option<&ReferenceToml>) -> Result<ReferenceSource, String> {
    let Some(r) = r else {
        return Ok(ReferenceSource::MotionFrame);
    };
    match r.source.as_str() {
        "motion_frame" => {
            if r.time_step_input.is_some() || r.joint_pos_output.is_some() {
                return Err("[reference] source = \"motion_frame\" takes no model tensor names".into());
            }
            Ok(ReferenceSource::MotionFrame)
        }
        "model" => {
            let (Some(ts), Some(jp)) = (&r.time_step_input, &r.joint_pos_output) else {
                return Err("[reference] source = \"model\" needs time_step_input and joint_pos_output".into());
            };
            Ok(ReferenceSource::Model {
                time_step_input: ts.clone(),
                start_step: r.start_step,
                joint_pos_output: jp.clone(),
                joint_vel_output: r.joint_vel_output.clone(),
                anchor_quat_xyzw_output: r.anchor_quat_xyzw_output.clone(),
            })
        }
        other => Err(format!("[reference] source = \"{other}\" is not one of \"motion_frame\", \"model\"")),
    }
}
