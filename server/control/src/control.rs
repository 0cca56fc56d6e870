//! Controllers: what turns a reference and the sensors into PD targets, once per tick.
//! The learned policies implement the same trait (policy runtime, later).

use exbody_schema::{ACTION_DIM, MotionFrame, NUM_WRISTS};

use crate::config::{AnkleBalanceConfig, Gains, TwinConfig};
use crate::sensors::Sensors;

/// What a controller sees each tick.
pub struct ControlInput<'a> {
    pub sensors: &'a Sensors,
    /// The latest reference frame (already validated), if any source has spoken.
    pub reference: Option<&'a MotionFrame>,
    /// Base velocity command (vx, vy, wz) in the heading frame.
    pub velocity_cmd: [f64; 3],
    /// Base height command (m) that came with it; `None`: the policy's default height.
    pub base_height_cmd: Option<f64>,
}

/// PD command for the six wrist joints ([`exbody_schema::G1_WRIST_JOINTS`] order), used when
/// the twin simulates them (`wrists = "pd"`).
#[derive(Debug, Clone, PartialEq)]
pub struct WristCommand {
    pub targets_rad: [f64; NUM_WRISTS],
    pub kp: [f64; NUM_WRISTS],
    pub kd: [f64; NUM_WRISTS],
}

/// A controller: called at the control rate, never blocks, cannot fail (a controller that
/// cannot act returns the default pose).
pub trait Controller: Send {
    fn name(&self) -> &str;
    /// PD gains the twin should use while this controller is active.
    fn gains(&self) -> Gains;
    /// PD targets (rad, ExBody2 order).
    fn act(&mut self, input: &ControlInput<'_>) -> [f64; ACTION_DIM];
    /// Called when the controller becomes active (clear histories).
    fn reset(&mut self) {}
    /// Just activated (after [`Controller::reset`]) while the twin holds `targets_rad`: a
    /// controller with memory (its last action, an observation history) starts from them
    /// instead of from zero, so its first action is not a jump. Default: nothing.
    fn warm_start(&mut self, _targets_rad: &[f64; ACTION_DIM]) {}
    /// A subset policy whose other joints another controller drives (`[other_joints] mode =
    /// "controller"`): that controller's name and the joints (ExBody2 order) it drives. The
    /// loop runs it in the same tick on the same input and takes its targets for those joints
    /// (the gains stay this controller's). Default: none.
    fn delegated_joints(&self) -> Option<(&str, [bool; ACTION_DIM])> {
        None
    }
    /// True when the controller can no longer be trusted (a policy producing non-finite
    /// actions, an inference error): the loop then switches to the standing controller.
    fn needs_fallback(&self) -> bool {
        false
    }
    /// Why the controller failed, once [`Controller::needs_fallback`] says it did (`non-finite
    /// actions`, `inference error: ...`), for reports.
    fn failure(&self) -> Option<String> {
        None
    }
    /// True when a controller with an end (a phase-based skill whose clock reached 1) is
    /// done: the loop then hands over (to the generalist under automatic selection, else to
    /// the standing controller) rather than run it past its phase.
    fn finished(&self) -> bool {
        false
    }
    /// Wrist targets and gains after [`Controller::act`], for a controller that drives or
    /// holds the wrists (29-DoF policies); `None`: the twin holds them at its own default.
    fn wrist_command(&self) -> Option<WristCommand> {
        None
    }
    /// The joint positions the controller is tracking right now, when it has its own
    /// reference (a policy with a motion clip inside its model), twin order.
    fn tracked_joint_pos(&self) -> Option<[f64; ACTION_DIM]> {
        None
    }
    /// A copy in the same state (histories, last action), stepping on exactly as this one
    /// will; `None`: the controller cannot be copied (a replay then seeks back by replaying
    /// from the start).
    fn boxed_clone(&self) -> Option<Box<dyn Controller>> {
        None
    }
    /// A hash of what defines the controller (policy weights, gains), for recordings.
    fn content_hash(&self) -> String {
        let g = self.gains();
        values_hash(g.kp.iter().chain(g.kd.iter()).copied())
    }
}

/// `gains:<FNV-1a of the values' bytes>`: the default [`Controller::content_hash`].
pub fn values_hash(values: impl IntoIterator<Item = f64>) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in values {
        for b in v.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("gains:{h:016x}")
}

/// PD straight to the reference joints (default pose without a reference), with the stiffened
/// reference gains, and optionally an ankle strategy ([`AnkleBalanceConfig`]): the stand-in
/// until a balancing policy runs. It cannot take a step.
#[derive(Clone)]
pub struct ReferencePd {
    gains: Gains,
    default_pose: [f64; ACTION_DIM],
    ankle_balance: Option<AnkleBalanceConfig>,
}

/// The ankle pitch joints, ExBody2 order.
const ANKLE_PITCH: [usize; 2] = [4, 10];

impl ReferencePd {
    pub const NAME: &'static str = "reference_pd";

    /// Without the ankle strategy.
    pub fn new(gains: Gains, default_pose: [f64; ACTION_DIM]) -> Self {
        Self { gains, default_pose, ankle_balance: None }
    }

    /// As a twin config says: its reference gains, default pose and ankle strategy.
    pub fn from_config(config: &TwinConfig) -> Self {
        Self {
            gains: config.reference_gains(),
            default_pose: config.default_pose(),
            ankle_balance: config.reference_controller.ankle_balance,
        }
    }

    /// The ankle pitch offset for this tick (0 without the ankle strategy).
    fn ankle_offset_rad(&self, input: &ControlInput<'_>) -> f64 {
        let Some(b) = self.ankle_balance else { return 0.0 };
        let s = input.sensors;
        let ref_pitch = input.reference.map_or(0.0, |r| pitch_of(&r.root_quat_wxyz));
        let u = b.pitch_gain * (s.roll_pitch_yaw_rad[1] - ref_pitch) + b.pitch_rate_gain * s.base_ang_vel_radps[1];
        if u.is_finite() { u.clamp(-b.max_offset_rad, b.max_offset_rad) } else { 0.0 }
    }
}

/// Pitch (rad, positive: nose down) of a wxyz quaternion, ZYX Euler as the twin reports it.
fn pitch_of(q: &[f64; 4]) -> f64 {
    let [w, x, y, z] = *q;
    (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin()
}

impl Controller for ReferencePd {
    fn name(&self) -> &str {
        Self::NAME
    }

    fn gains(&self) -> Gains {
        self.gains.clone()
    }

    fn act(&mut self, input: &ControlInput<'_>) -> [f64; ACTION_DIM] {
        let mut out = match input.reference {
            Some(r) if r.joint_pos_rad.len() == ACTION_DIM => std::array::from_fn(|i| r.joint_pos_rad[i]),
            _ => self.default_pose,
        };
        if self.ankle_balance.is_some() {
            let d = self.ankle_offset_rad(input);
            for i in ANKLE_PITCH {
                out[i] += d;
            }
        }
        out
    }

    fn content_hash(&self) -> String {
        let g = self.gains();
        let balance = self.ankle_balance.map(|b| [b.pitch_gain, b.pitch_rate_gain, b.max_offset_rad]);
        // Without the ankle strategy: the trait's gains-only hash (recordings made before it).
        values_hash(g.kp.iter().chain(g.kd.iter()).chain(balance.iter().flatten()).copied())
    }

    fn boxed_clone(&self) -> Option<Box<dyn Controller>> {
        Some(Box::new(self.clone()))
    }
}
