//! What the tracker is asked to follow, made safe: the loop's reference shaper.
//!
//! Per tick it takes the active source's latest frame (or none, or a stale one) and the
//! robot's own pose, and returns the reference to track:
//!
//! - **Blends** from the robot's current pose into the motion over `blend_secs`: at the
//!   first frame, after every source switch, after a reset and when a silent source speaks
//!   again; and from the last reference into a frame whose root **jumps** (faster than
//!   `max_root_speed_mps`: a teleport), which is counted.
//! - **Limits joint speed**: no reference joint moves faster than `max_joint_speed_radps`
//!   (one-frame spikes of a retargeted clip, a looping clip's wrap); ticks limited are counted.
//! - **Refuses** impossible frames (non-finite values, the root below `min_root_height_m`,
//!   tilted past `max_tilt_rad`: lying down) and holds the last good reference; counted.
//! - **Stands** when the source is stale (silent, stalled, or refusing for longer than its
//!   timeout): the reference blends into the standing pose over `blend_secs` and holds it.
//!
//! Blending mixes joints linearly, the root height linearly and the root tilt by slerp (the
//! yaw is the motion's own: trackers see local quantities only), and scales the motion's
//! velocities by the blend weight. Deterministic: the loop replays it bit for bit.

use exbody_schema::{ACTION_DIM, LookaheadFrame, MotionFrame, NUM_WRISTS};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Limits and times of the shaper.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ShaperConfig {
    pub blend_secs: f64,
    pub max_joint_speed_radps: f64,
    pub max_root_speed_mps: f64,
    pub min_root_height_m: f64,
    pub max_tilt_rad: f64,
}

impl Default for ShaperConfig {
    fn default() -> Self {
        Self {
            blend_secs: 0.5,
            max_joint_speed_radps: 25.0,
            max_root_speed_mps: 6.0,
            min_root_height_m: 0.35,
            max_tilt_rad: 1.0,
        }
    }
}

/// What the shaper is doing this tick (shown on the HUD, recorded in every twin state).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShaperMode {
    /// No source has spoken: the standing pose.
    Waiting,
    /// Blending into the motion.
    Blending,
    Tracking,
    /// The last frame was refused: holding the previous reference.
    Holding,
    /// The source is stale: blending into / holding the standing pose.
    Standing,
}

impl ShaperMode {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Waiting => "waiting",
            Self::Blending => "blending",
            Self::Tracking => "tracking",
            Self::Holding => "holding (frame refused)",
            Self::Standing => "standing (source silent)",
        }
    }
}

/// Something worth a log line and a counter.
#[derive(Debug, Clone, PartialEq)]
pub enum ShaperEvent {
    BlendIn { reason: &'static str },
    Jump { what: String },
    Refused { why: String },
    Stand,
}

/// Counters since the start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShaperStats {
    pub blends: u64,
    pub jumps: u64,
    /// Ticks where a reference joint was slowed to the speed limit.
    pub speed_limited: u64,
    pub refused: u64,
    pub stands: u64,
}

#[derive(Debug, Clone)]
struct Blend {
    from: MotionFrame,
    start_secs: f64,
}

/// The shaper's state (cloned into loop checkpoints).
#[derive(Debug, Clone)]
pub struct ReferenceShaper {
    config: ShaperConfig,
    last_out: Option<MotionFrame>,
    /// The last input frame seen: seq, stamp, root position (what a jump is measured from).
    last_in: Option<(u64, f64, [f64; 3])>,
    blend: Option<Blend>,
    mode: ShaperMode,
    standing: bool,
    /// A fresh start is pending (first frame, source switch, reset).
    restart: Option<&'static str>,
    last_secs: Option<f64>,
    stats: ShaperStats,
}

fn quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Angle between the body's z axis and the world's (0 upright), rad.
pub fn tilt_rad(q: [f64; 4]) -> f64 {
    let up = quat(q) * Vector3::z();
    up.z.clamp(-1.0, 1.0).acos()
}

/// `to` with the orientation's yaw replaced by `yaw_from`'s.
fn with_yaw_of(q: [f64; 4], yaw_from: [f64; 4]) -> UnitQuaternion<f64> {
    let (r, p, _) = quat(q).euler_angles();
    let (_, _, y) = quat(yaw_from).euler_angles();
    UnitQuaternion::from_euler_angles(r, p, y)
}

fn mix(a: f64, b: f64, w: f64) -> f64 {
    a + (b - a) * w
}

fn mix_vec(a: &[f64], b: &[f64], w: f64) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| mix(*x, *y, w)).collect()
}

fn scale3(v: Option<[f64; 3]>, w: f64) -> Option<[f64; 3]> {
    v.map(|v| v.map(|x| x * w))
}

/// `from` (a pose: velocities ignored) blended into `to` with weight `w` in [0, 1].
pub fn blend_frames(from: &MotionFrame, to: &MotionFrame, w: f64, w_ahead: impl Fn(f64) -> f64) -> MotionFrame {
    let w = w.clamp(0.0, 1.0);
    let rot = |q_from: [f64; 4], q_to: [f64; 4], w: f64| {
        wxyz(&with_yaw_of(q_from, q_to).slerp(&quat(q_to), w))
    };
    let wrists = |fw: &Option<Vec<f64>>, tw: &Option<Vec<f64>>, w: f64| match (fw, tw) {
        (Some(a), Some(b)) if a.len() == NUM_WRISTS && b.len() == NUM_WRISTS => Some(mix_vec(a, b, w)),
        (_, b) => b.clone(),
    };
    let root_pos = |to: [f64; 3], w: f64| [to[0], to[1], mix(from.root_pos_m[2], to[2], w)];
    MotionFrame {
        source: to.source.clone(),
        seq: to.seq,
        stamp_secs: to.stamp_secs,
        label: to.label.clone(),
        root_pos_m: root_pos(to.root_pos_m, w),
        root_quat_wxyz: rot(from.root_quat_wxyz, to.root_quat_wxyz, w),
        joint_pos_rad: mix_vec(&from.joint_pos_rad, &to.joint_pos_rad, w),
        root_lin_vel_mps: scale3(to.root_lin_vel_mps, w),
        root_ang_vel_radps: scale3(to.root_ang_vel_radps, w),
        keypoints_m: to.keypoints_m.clone(),
        wrist_pos_rad: wrists(&from.wrist_pos_rad, &to.wrist_pos_rad, w),
        foot_contact: to.foot_contact,
        lookahead: to
            .lookahead
            .iter()
            .map(|a| {
                let wa = w_ahead(a.dt_secs).clamp(0.0, 1.0);
                LookaheadFrame {
                    dt_secs: a.dt_secs,
                    root_pos_m: root_pos(a.root_pos_m, wa),
                    root_quat_wxyz: rot(from.root_quat_wxyz, a.root_quat_wxyz, wa),
                    joint_pos_rad: mix_vec(&from.joint_pos_rad, &a.joint_pos_rad, wa),
                    wrist_pos_rad: wrists(&from.wrist_pos_rad, &a.wrist_pos_rad, wa),
                    root_lin_vel_mps: scale3(a.root_lin_vel_mps, wa),
                    root_ang_vel_radps: scale3(a.root_ang_vel_radps, wa),
                }
            })
            .collect(),
    }
}

impl ReferenceShaper {
    pub fn new(config: ShaperConfig) -> Self {
        Self {
            config,
            last_out: None,
            last_in: None,
            blend: None,
            mode: ShaperMode::Waiting,
            standing: false,
            restart: Some("start"),
            last_secs: None,
            stats: ShaperStats::default(),
        }
    }

    pub fn config(&self) -> ShaperConfig {
        self.config
    }

    pub fn mode(&self) -> ShaperMode {
        self.mode
    }

    pub fn stats(&self) -> ShaperStats {
        self.stats
    }

    /// The next frame starts from the robot's pose again (a source switch, a reset).
    pub fn restart(&mut self, reason: &'static str) {
        self.restart = Some(reason);
        self.last_in = None;
        if reason == "reset" {
            // The twin was put back in its default pose: nothing before it counts (a blend into
            // standing from the pose it fell in would pull the upright twin over again).
            self.last_out = None;
            self.blend = None;
        }
        // The blend from the robot's pose is the transition: no speed limit against the
        // reference from before.
        self.last_secs = None;
    }

    /// Why `f` cannot be tracked at all, if it cannot.
    fn impossible(&self, f: &MotionFrame) -> Option<String> {
        let finite = f.root_pos_m.iter().chain(&f.root_quat_wxyz).chain(&f.joint_pos_rad).all(|v| v.is_finite());
        if !finite || f.joint_pos_rad.len() != ACTION_DIM {
            return Some("non-finite or malformed frame".into());
        }
        if f.root_pos_m[2] < self.config.min_root_height_m {
            return Some(format!("root height {:.2} m is below {:.2} m (lying down)", f.root_pos_m[2], self.config.min_root_height_m));
        }
        let tilt = tilt_rad(f.root_quat_wxyz);
        if tilt > self.config.max_tilt_rad {
            return Some(format!("root tilted {:.2} rad (limit {:.2})", tilt, self.config.max_tilt_rad));
        }
        None
    }

    /// A root jump from the previous input frame to `f`, if there is one.
    fn jump(&self, f: &MotionFrame) -> Option<String> {
        let (_, stamp, prev_root) = self.last_in.as_ref()?;
        let dt = (f.stamp_secs - stamp).max(0.02);
        let dp = (Vector3::from(*prev_root) - Vector3::from(f.root_pos_m)).norm();
        if dp / dt > self.config.max_root_speed_mps {
            return Some(format!("root moved {dp:.2} m in {dt:.3} s"));
        }
        None
    }

    fn blend_weight(&self, b: &Blend, t_secs: f64) -> f64 {
        if self.config.blend_secs <= 0.0 { 1.0 } else { ((t_secs - b.start_secs) / self.config.blend_secs).clamp(0.0, 1.0) }
    }

    /// The reference for session time `t_secs`: `frame` is the source's latest (None: none
    /// yet), `stale` whether it went silent; `robot` is the robot's own pose as a frame and
    /// `standing` the pose to stand in. Events go to `events`.
    pub fn shape(
        &mut self,
        t_secs: f64,
        frame: Option<&MotionFrame>,
        stale: bool,
        robot: &MotionFrame,
        standing: &MotionFrame,
        events: &mut Vec<ShaperEvent>,
    ) -> MotionFrame {
        // The last reference's joints, copied (no allocation on the loop's thread).
        let previous = self.last_out.as_ref().filter(|p| p.joint_pos_rad.len() == ACTION_DIM).map(|p| {
            let mut q = [0.0; ACTION_DIM];
            q.copy_from_slice(&p.joint_pos_rad);
            let w = p.wrist_pos_rad.as_deref().and_then(|w| <[f64; NUM_WRISTS]>::try_from(w).ok());
            (q, w)
        });
        let dt = self.last_secs.map_or(0.0, |t| (t_secs - t).max(0.0));
        self.last_secs = Some(t_secs);
        let mut out = self.shape_unlimited(t_secs, frame, stale, robot, standing, events);
        if let Some((prev_q, prev_w)) = previous
            && dt > 0.0
        {
            let step = self.config.max_joint_speed_radps * dt;
            let mut limited = false;
            let mut limit = |v: &mut f64, p: f64| {
                let d = *v - p;
                if d.abs() > step {
                    *v = p + step.copysign(d);
                    limited = true;
                }
            };
            for (v, p) in out.joint_pos_rad.iter_mut().zip(&prev_q) {
                limit(v, *p);
            }
            if let (Some(w), Some(pw)) = (out.wrist_pos_rad.as_mut(), prev_w.as_ref()) {
                for (v, p) in w.iter_mut().zip(pw) {
                    limit(v, *p);
                }
            }
            if limited {
                self.stats.speed_limited += 1;
                // The limited reference is what the next tick is limited against.
                if let Some(last) = self.last_out.as_mut().filter(|l| l.joint_pos_rad.len() == out.joint_pos_rad.len()) {
                    last.joint_pos_rad.copy_from_slice(&out.joint_pos_rad);
                    last.wrist_pos_rad.clone_from(&out.wrist_pos_rad);
                }
            }
        }
        out
    }

    fn shape_unlimited(
        &mut self,
        t_secs: f64,
        frame: Option<&MotionFrame>,
        stale: bool,
        robot: &MotionFrame,
        standing: &MotionFrame,
        events: &mut Vec<ShaperEvent>,
    ) -> MotionFrame {
        let start_from = |s: &Self| s.last_out.clone().unwrap_or_else(|| robot.clone());
        // Stand: a silent source, or none at all.
        let frame = match frame {
            Some(f) if !stale => Some(f),
            _ => None,
        };
        let Some(f) = frame else {
            if self.last_out.is_none() {
                // Nothing tracked yet (the start, or a reset): the standing pose itself.
                self.mode = if self.standing { ShaperMode::Standing } else { ShaperMode::Waiting };
                self.restart.get_or_insert("start");
                let out = blend_frames(robot, standing, 1.0, |_| 1.0);
                return out;
            }
            if !self.standing {
                self.standing = true;
                self.stats.stands += 1;
                events.push(ShaperEvent::Stand);
                self.blend = Some(Blend { from: start_from(self), start_secs: t_secs });
                self.restart = Some("source back");
                self.last_in = None;
            }
            self.mode = ShaperMode::Standing;
            let out = match &self.blend {
                Some(b) => {
                    let w = self.blend_weight(b, t_secs);
                    blend_frames(&b.from, standing, w, |dt| self.blend_weight(b, t_secs + dt))
                }
                None => standing.clone(),
            };
            self.last_out = Some(out.clone());
            return out;
        };
        self.standing = false;

        if let Some(why) = self.impossible(f) {
            self.stats.refused += 1;
            events.push(ShaperEvent::Refused { why });
            self.mode = ShaperMode::Holding;
            let out = self.last_out.clone().unwrap_or_else(|| blend_frames(robot, standing, 1.0, |_| 1.0));
            self.last_out = Some(out.clone());
            return out;
        }
        let fresh = self.last_in.as_ref().is_none_or(|(seq, stamp, _)| *seq != f.seq || *stamp != f.stamp_secs);
        if let Some(reason) = self.restart.take() {
            self.stats.blends += 1;
            events.push(ShaperEvent::BlendIn { reason });
            let from = if reason == "source back" { start_from(self) } else { robot.clone() };
            self.blend = Some(Blend { from, start_secs: t_secs });
        } else if fresh && let Some(what) = self.jump(f) {
            self.stats.jumps += 1;
            events.push(ShaperEvent::Jump { what });
            self.blend = Some(Blend { from: start_from(self), start_secs: t_secs });
        }
        if fresh {
            self.last_in = Some((f.seq, f.stamp_secs, f.root_pos_m));
        }
        let out = match &self.blend {
            Some(b) if self.blend_weight(b, t_secs) < 1.0 => {
                self.mode = ShaperMode::Blending;
                let w = self.blend_weight(b, t_secs);
                blend_frames(&b.from, f, w, |dt| self.blend_weight(b, t_secs + dt))
            }
            _ => {
                self.blend = None;
                self.mode = ShaperMode::Tracking;
                f.clone()
            }
        };
        self.last_out = Some(out.clone());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(q: f64, z: f64, seq: u64, t: f64) -> MotionFrame {
        MotionFrame {
            source: "s".into(),
            seq,
            stamp_secs: t,
            root_pos_m: [0.0, 0.0, z],
            root_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            joint_pos_rad: vec![q; ACTION_DIM],
            root_lin_vel_mps: Some([1.0, 0.0, 0.0]),
            ..Default::default()
        }
    }

    fn run(sh: &mut ReferenceShaper, t: f64, f: Option<&MotionFrame>, stale: bool) -> (MotionFrame, Vec<ShaperEvent>) {
        let mut ev = Vec::new();
        let standing = MotionFrame { root_lin_vel_mps: Some([0.0; 3]), ..pose(0.1, 0.78, 0, 0.0) };
        let out = sh.shape(t, f, stale, &pose(0.0, 0.75, 0, 0.0), &standing, &mut ev);
        (out, ev)
    }

    #[test]
    fn starts_from_the_robot_and_blends_in() {
        let mut sh = ReferenceShaper::new(ShaperConfig::default());
        let (a, ev) = run(&mut sh, 0.0, Some(&pose(1.0, 0.75, 1, 0.0)), false);
        assert_eq!(ev, vec![ShaperEvent::BlendIn { reason: "start" }]);
        assert_eq!(a.joint_pos_rad[0], 0.0);
        assert_eq!(a.root_lin_vel_mps, Some([0.0, 0.0, 0.0]));
        let (b, _) = run(&mut sh, 0.25, Some(&pose(1.0, 0.75, 2, 0.25)), false);
        assert!((b.joint_pos_rad[0] - 0.5).abs() < 1e-12);
        assert_eq!(sh.mode(), ShaperMode::Blending);
        let (c, _) = run(&mut sh, 0.5, Some(&pose(1.0, 0.75, 3, 0.5)), false);
        assert_eq!(c.joint_pos_rad[0], 1.0);
        assert_eq!(sh.mode(), ShaperMode::Tracking);
    }

    #[test]
    fn a_jump_is_smoothed_and_counted() {
        let mut sh = ReferenceShaper::new(ShaperConfig { blend_secs: 0.0, ..Default::default() });
        run(&mut sh, 0.0, Some(&pose(0.0, 0.75, 1, 0.0)), false);
        let mut cfg = sh.config();
        cfg.blend_secs = 0.5;
        sh.config = cfg;
        // 2 rad in one tick: slowed to the speed limit (25 rad/s x 0.02 s), not a blend.
        let (out, ev) = run(&mut sh, 0.02, Some(&pose(2.0, 0.75, 2, 0.02)), false);
        assert!(ev.is_empty(), "{ev:?}");
        assert!((out.joint_pos_rad[0] - 0.5).abs() < 1e-12, "{}", out.joint_pos_rad[0]);
        assert_eq!(sh.stats().speed_limited, 1);
        let (out, _) = run(&mut sh, 0.04, Some(&pose(2.0, 0.75, 3, 0.04)), false);
        assert!((out.joint_pos_rad[0] - 1.0).abs() < 1e-12);
        // A 3 m teleport is a jump: blended from the last reference.
        let mut tele = pose(2.0, 0.75, 3, 0.06);
        tele.seq = 4;
        tele.root_pos_m = [3.0, 0.0, 0.75];
        let (_, ev) = run(&mut sh, 0.06, Some(&tele), false);
        assert!(matches!(ev.as_slice(), [ShaperEvent::Jump { .. }]), "{ev:?}");
        assert_eq!(sh.stats().jumps, 1);
    }

    #[test]
    fn lying_down_and_nan_are_refused_and_the_last_reference_held() {
        let mut sh = ReferenceShaper::new(ShaperConfig { blend_secs: 0.0, ..Default::default() });
        let (good, _) = run(&mut sh, 0.0, Some(&pose(0.3, 0.75, 1, 0.0)), false);
        let (held, ev) = run(&mut sh, 0.02, Some(&pose(0.3, 0.1, 2, 0.02)), false);
        assert!(matches!(ev.as_slice(), [ShaperEvent::Refused { .. }]));
        assert_eq!(held, good);
        let mut nan = pose(0.3, 0.75, 3, 0.04);
        nan.joint_pos_rad[5] = f64::NAN;
        let (held, _) = run(&mut sh, 0.04, Some(&nan), false);
        assert_eq!(held, good);
        assert_eq!(sh.stats().refused, 2);
        assert_eq!(sh.mode(), ShaperMode::Holding);
    }

    #[test]
    fn a_reset_while_standing_stands_at_once_instead_of_blending_from_the_fall() {
        let mut sh = ReferenceShaper::new(ShaperConfig::default());
        for k in 0..30 {
            run(&mut sh, k as f64 * 0.02, Some(&pose(1.0, 0.75, k + 1, k as f64 * 0.02)), false);
        }
        run(&mut sh, 0.6, None, true);
        let (mid, _) = run(&mut sh, 0.7, None, true);
        assert!(mid.joint_pos_rad[0] > 0.2, "still blending from the motion: {}", mid.joint_pos_rad[0]);
        sh.restart("reset");
        let (s, _) = run(&mut sh, 0.72, None, true);
        assert!((s.joint_pos_rad[0] - 0.1).abs() < 1e-12, "after the reset: {}", s.joint_pos_rad[0]);
        assert_eq!(sh.mode(), ShaperMode::Standing);
    }

    #[test]
    fn a_silent_source_blends_to_standing_and_back() {
        let mut sh = ReferenceShaper::new(ShaperConfig::default());
        let f = pose(1.0, 0.75, 1, 0.0);
        for k in 0..30 {
            run(&mut sh, k as f64 * 0.02, Some(&pose(1.0, 0.75, k + 1, k as f64 * 0.02)), false);
        }
        let (_, ev) = run(&mut sh, 0.6, Some(&f), true);
        assert_eq!(ev, vec![ShaperEvent::Stand]);
        let (s, _) = run(&mut sh, 1.2, Some(&f), true);
        assert!((s.joint_pos_rad[0] - 0.1).abs() < 1e-12, "{}", s.joint_pos_rad[0]);
        assert_eq!(s.root_lin_vel_mps, Some([0.0, 0.0, 0.0]));
        assert_eq!(sh.mode(), ShaperMode::Standing);
        // Back: blends from the standing reference, not a jump.
        let (b, ev) = run(&mut sh, 1.3, Some(&pose(1.0, 0.75, 99, 1.3)), false);
        assert_eq!(ev, vec![ShaperEvent::BlendIn { reason: "source back" }]);
        assert!((b.joint_pos_rad[0] - 0.1).abs() < 1e-12);
    }
}
