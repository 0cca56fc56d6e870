//! What a scenario measured in one simulator, and the two-sided verdict between two.

use super::*;

/// What one scenario measured in one simulator.
#[derive(Debug, Clone, Default)]
pub struct RunMetrics {
    pub seconds: f64,
    /// Time until the fall (the full scenario when it never fell).
    pub survived_secs: f64,
    /// A phase-based skill reached the end of its phase at this time, and the run ended
    /// there (the loop would hand over).
    pub finished_secs: Option<f64>,
    pub fell: bool,
    /// The policy declared itself failed (`policy failed: non-finite actions at tick 12`):
    /// the run stopped there, and its errors mean nothing.
    pub failure: Option<String>,
    /// Mean ‖(vx, vy) − command‖ in the heading frame, m/s (after the settle time).
    pub lin_vel_err: f64,
    /// Mean |yaw rate − command|, rad/s.
    pub yaw_rate_err: f64,
    /// Mean |target − q| over joints, rad.
    pub joint_err: f64,
    /// Mean |reference − q| over joints, rad, for controllers with their own reference
    /// (whole-body tracking policies): the tracking error proper.
    pub ref_joint_err: Option<f64>,
    /// Mean |τ| over joints, N m.
    pub tau_mean: f64,
    pub tau_peak: f64,
    /// Mean achieved (vx, vy, wz), heading frame.
    pub mean_vel: [f64; 3],
    /// The command the policy was given (after the manifest's own clip).
    pub command: [f64; 3],
    pub samples: usize,
    /// Where the robot was after every tick (from the first, settle time included), for
    /// comparing two simulators' runs directly ([`agreement`]).
    pub trajectory: Vec<TrajPoint>,
}

/// The robot after one tick of a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajPoint {
    pub base_xy_m: [f64; 2],
    pub yaw_rad: f64,
    pub joint_pos_rad: [f64; ACTION_DIM],
}

/// How far apart two runs of one scenario went, tick by tick, over the ticks both ran.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agreement {
    pub secs: f64,
    /// Horizontal distance between the two bases at the last common tick, and the largest.
    pub base_apart_end_m: f64,
    pub base_apart_max_m: f64,
    /// Heading difference at the last common tick (rad, wrapped to ±π).
    pub heading_apart_end_rad: f64,
    /// RMS of the joint-angle differences over every common tick and joint.
    pub joint_rms_rad: f64,
}

/// The two runs compared directly (both start from the same reset): `None` when they share
/// no tick.
pub fn agreement(a: &RunMetrics, b: &RunMetrics, control_hz: f64) -> Option<Agreement> {
    let n = a.trajectory.len().min(b.trajectory.len());
    if n == 0 {
        return None;
    }
    let (mut max, mut sq) = (0.0_f64, 0.0);
    for (p, q) in a.trajectory[..n].iter().zip(&b.trajectory[..n]) {
        let d = ((p.base_xy_m[0] - q.base_xy_m[0]).powi(2) + (p.base_xy_m[1] - q.base_xy_m[1]).powi(2)).sqrt();
        max = max.max(d);
        sq += p.joint_pos_rad.iter().zip(&q.joint_pos_rad).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    }
    let (p, q) = (&a.trajectory[n - 1], &b.trajectory[n - 1]);
    let end = ((p.base_xy_m[0] - q.base_xy_m[0]).powi(2) + (p.base_xy_m[1] - q.base_xy_m[1]).powi(2)).sqrt();
    let dyaw = (p.yaw_rad - q.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    Some(Agreement {
        secs: n as f64 / control_hz,
        base_apart_end_m: end,
        base_apart_max_m: max,
        heading_apart_end_rad: dyaw,
        joint_rms_rad: (sq / (n * ACTION_DIM) as f64).sqrt(),
    })
}

impl RunMetrics {
    /// One number for "velocity tracking": linear and yaw-rate errors added (m/s + rad/s,
    /// the two terms Isaac Lab's velocity task rewards).
    pub fn vel_err(&self) -> f64 {
        self.lin_vel_err + self.yaw_rate_err
    }
}

/// Heading-frame (vx, vy) and world yaw rate from the sensors.
/// The base velocity in the heading frame: (vx, vy, yaw rate).
pub fn heading_velocity(s: &Sensors) -> [f64; 3] {
    let [w, x, y, z] = s.base_quat_wxyz;
    let rot = UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z));
    let yaw = s.roll_pitch_yaw_rad[2];
    let (sy, cy) = yaw.sin_cos();
    let [vx, vy, _] = s.base_lin_vel_mps;
    let wz = (rot * Vector3::from(s.base_ang_vel_radps)).z;
    [cy * vx + sy * vy, -sy * vx + cy * vy, wz]
}

/// The velocity command after the policy's own `velocity_command` clip (what it is asked).
pub fn effective_command(manifest: &exbody_policy::Manifest, cmd: [f64; 3]) -> [f64; 3] {
    let Some(term) = manifest.obs.iter().find(|t| t.kind == TermKind::VelocityCommand) else { return cmd };
    let mut out = cmd;
    for k in 0..term.size {
        let i = term.indices.as_ref().map_or(k, |ix| ix[k]);
        if let Some(v) = out.get_mut(i) {
            *v = term.bound(k, *v);
        }
    }
    out
}

/// Errors both below this (m/s, or rad for tracking) are compared absolutely: a ratio of two
/// near-zero errors means nothing, so they must agree within this much instead.
pub const NEAR_ZERO_ERR: f64 = 0.02;
/// The twin's error may be at most this many times MuJoCo's, and at least its inverse.
pub const MAX_ERR_RATIO: f64 = 1.5;

/// The bar, as the table states it.
pub const BAR: &str = "two-sided: both survive, and the twin's error is within [1/1.5, 1.5]× MuJoCo's (within 0.02 of it where both are below 0.02)";

/// The verdict of one scenario, two-sided: the simulators agree on survival (a fall in both is
/// a failure too: nothing is shown about the twin by a policy that falls everywhere), and the
/// twin's error is within [1/1.5, 1.5]× MuJoCo's; where both errors are below
/// [`NEAR_ZERO_ERR`] they must differ by at most that much. Tracking policies (their own
/// reference) are judged on the reference joint error, the others on the velocity error.
pub fn verdict(rapier: &RunMetrics, mujoco: &RunMetrics) -> (bool, String) {
    let (a, b, what) = match (rapier.ref_joint_err, mujoco.ref_joint_err) {
        (Some(a), Some(b)) => (a, b, "ref joint err"),
        _ => (rapier.vel_err(), mujoco.vel_err(), "vel err"),
    };
    if let Some(f) = rapier.failure.as_ref().or(mujoco.failure.as_ref()) {
        return (false, format!("FAIL: {f}: the run shows nothing about the twin"));
    }
    if rapier.samples == 0 || mujoco.samples == 0 {
        return (false, "FAIL: a run ended before the settle time: no errors to compare".into());
    }
    match (rapier.fell, mujoco.fell) {
        (true, true) => {
            return (
                false,
                format!("FAIL: falls in both (twin {:.1} s, MuJoCo {:.1} s): the run shows nothing about the twin", rapier.survived_secs, mujoco.survived_secs),
            );
        }
        (true, false) => return (false, format!("FAIL: falls in the twin at {:.1} s, survives in MuJoCo", rapier.survived_secs)),
        (false, true) => return (false, format!("FAIL: survives in the twin, falls in MuJoCo at {:.1} s", mujoco.survived_secs)),
        (false, false) => {}
    }
    if rapier.finished_secs.is_some() != mujoco.finished_secs.is_some() {
        return (false, "FAIL: the skill reached the end of its phase in one simulator only".into());
    }
    if let (Some(t), None) = (rapier.finished_secs, rapier.ref_joint_err) {
        // A skill without a reference inside the model: its velocity is not commanded, so
        // the only thing both runs show is that it completed.
        return (true, format!("pass: the skill completes in both ({t:.1} s) without a fall; no reference inside the model to compare tracking with"));
    }
    if a < NEAR_ZERO_ERR && b < NEAR_ZERO_ERR {
        let ok = (a - b).abs() <= NEAR_ZERO_ERR;
        let word = if ok { "pass" } else { "FAIL" };
        return (ok, format!("{word}: {what} twin {a:.3}, MuJoCo {b:.3}: both below {NEAR_ZERO_ERR}, compared absolutely"));
    }
    let ratio = a / b.max(1e-9);
    let ok = (1.0 / MAX_ERR_RATIO..=MAX_ERR_RATIO).contains(&ratio);
    let word = if ok { "pass" } else { "FAIL" };
    let side = if ratio > MAX_ERR_RATIO { " > 1.5" } else if ratio < 1.0 / MAX_ERR_RATIO { " < 1/1.5" } else { "" };
    (ok, format!("{word}: {what} twin {a:.3} / MuJoCo {b:.3} = {ratio:.2}{side}"))
}
