//! Motion files as a live source: a [`ClipTrack`] (a retargeted clip or a G1 robot-space
//! motion, one form) played by a [`ClipPlayer`] at any control rate, looping or once, at a
//! chosen speed, with look-ahead frames (the player knows the future).
//!
//! Sampling is linear between the track's frames (slerp for the root orientation). Root
//! velocities are central differences of the track's own frames at its frame rate (the
//! lower frame of the pair, not interpolated: the convention of TWIST2's motion library),
//! expressed in the heading frame as every [`MotionFrame`] carries them. A looping clip
//! carries on from where its last frame left the root (position and heading), so the root
//! never teleports at a wrap; the joints jump back to the first frame, which the loop's
//! reference shaper blends.

use exbody_schema::{ACTION_DIM, LookaheadFrame, MotionFrame, NUM_KEY_BODIES, NUM_WRISTS};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::retarget::RetargetedClip;
use crate::robot::{EXBODY2_FROM_G1, G1_NUM_JOINTS, RobotMotion};

/// Indices of the wrists in the G1's 29 joints ([`exbody_schema::G1_WRIST_JOINTS`] order).
const G1_WRISTS: [usize; NUM_WRISTS] = [19, 20, 21, 26, 27, 28];

/// A motion in the one form the player plays.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipTrack {
    pub name: String,
    pub label: Option<String>,
    pub fps: f64,
    pub root_pos_m: Vec<[f64; 3]>,
    pub root_rot: Vec<UnitQuaternion<f64>>,
    pub joint_pos_rad: Vec<[f64; ACTION_DIM]>,
    /// Present for robot-space motions (G1 files have wrists).
    pub wrist_pos_rad: Option<Vec<[f64; NUM_WRISTS]>>,
    /// Heading-frame key bodies, when the track has them (retargeted clips).
    pub keypoints_m: Option<Vec<[f64; 3 * NUM_KEY_BODIES]>>,
    pub contacts: Option<Vec<[bool; 2]>>,
}

fn quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    q.euler_angles().2
}

impl ClipTrack {
    pub fn from_retargeted(clip: &RetargetedClip) -> Self {
        Self {
            name: clip.name.clone(),
            label: Some(clip.label.as_str().to_owned()),
            fps: clip.fps,
            root_pos_m: clip.frames.iter().map(|f| f.root_pos_m).collect(),
            root_rot: clip.frames.iter().map(|f| quat(f.root_quat_wxyz)).collect(),
            joint_pos_rad: clip.frames.iter().map(|f| f.joint_pos_rad).collect(),
            wrist_pos_rad: None,
            keypoints_m: Some(
                clip.frames
                    .iter()
                    .map(|f| {
                        let mut k = [0.0; 3 * NUM_KEY_BODIES];
                        k.copy_from_slice(f.keypoints_local_m.as_flattened());
                        k
                    })
                    .collect(),
            ),
            contacts: Some(clip.frames.iter().map(|f| f.contact).collect()),
        }
    }

    pub fn from_robot(m: &RobotMotion, label: Option<String>) -> Self {
        let q: &[[f64; G1_NUM_JOINTS]] = &m.joint_pos_rad;
        Self {
            name: m.name.clone(),
            label,
            fps: m.fps,
            root_pos_m: m.root_pos_m.clone(),
            root_rot: m.root_quat_wxyz.iter().map(|q| quat(*q)).collect(),
            joint_pos_rad: q.iter().map(|j| EXBODY2_FROM_G1.map(|i| j[i])).collect(),
            wrist_pos_rad: Some(q.iter().map(|j| G1_WRISTS.map(|i| j[i])).collect()),
            keypoints_m: None,
            contacts: None,
        }
    }

    pub fn num_frames(&self) -> usize {
        self.joint_pos_rad.len()
    }

    /// Keeps the first `frames` frames (all of them when the track is shorter).
    pub fn truncate(&mut self, frames: usize) {
        self.root_pos_m.truncate(frames);
        self.root_rot.truncate(frames);
        self.joint_pos_rad.truncate(frames);
        if let Some(w) = &mut self.wrist_pos_rad {
            w.truncate(frames);
        }
        if let Some(k) = &mut self.keypoints_m {
            k.truncate(frames);
        }
        if let Some(c) = &mut self.contacts {
            c.truncate(frames);
        }
    }

    pub fn duration_secs(&self) -> f64 {
        if self.num_frames() < 2 { 0.0 } else { (self.num_frames() - 1) as f64 / self.fps }
    }

    /// Checks the track can be played: two frames or more, a positive rate, finite values.
    pub fn check(&self) -> Result<(), String> {
        let n = self.num_frames();
        if n < 2 {
            return Err(format!("{}: {n} frames; a clip needs at least 2", self.name));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(format!("{}: frame rate {} is not positive", self.name, self.fps));
        }
        if self.root_pos_m.len() != n || self.root_rot.len() != n {
            return Err(format!("{}: root and joint frame counts differ", self.name));
        }
        for i in 0..n {
            let finite = self.root_pos_m[i].iter().chain(self.joint_pos_rad[i].iter()).all(|v| v.is_finite())
                && self.root_rot[i].coords.iter().all(|v| v.is_finite());
            if !finite {
                return Err(format!("{}: frame {i} is not finite", self.name));
            }
        }
        Ok(())
    }

    /// World linear and angular velocity at frame `i` (central difference, one-sided at ends).
    fn velocity(&self, i: usize) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.num_frames();
        let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
        let dt = (b - a) as f64 / self.fps;
        if dt <= 0.0 {
            return (Vector3::zeros(), Vector3::zeros());
        }
        let lin = (Vector3::from(self.root_pos_m[b]) - Vector3::from(self.root_pos_m[a])) / dt;
        let ang = (self.root_rot[b] * self.root_rot[a].inverse()).scaled_axis() / dt;
        (lin, ang)
    }
}

/// How a clip plays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlayOptions {
    pub looping: bool,
    /// Playback speed (1: as recorded).
    pub speed: f64,
    /// Look-ahead frames sent with every frame, seconds of player time (ascending).
    pub lookahead_secs: [f64; 2],
}

impl Default for PlayOptions {
    fn default() -> Self {
        Self { looping: true, speed: 1.0, lookahead_secs: [0.02, 0.1] }
    }
}

/// One sampled pose of a track.
struct Sample {
    root_pos: Vector3<f64>,
    root_rot: UnitQuaternion<f64>,
    joints: [f64; ACTION_DIM],
    wrists: Option<[f64; NUM_WRISTS]>,
    keypoints: Option<[f64; 3 * NUM_KEY_BODIES]>,
    contact: Option<[bool; 2]>,
    lin_world: Vector3<f64>,
    ang_world: Vector3<f64>,
}

/// Plays a [`ClipTrack`] as [`MotionFrame`]s.
#[derive(Debug, Clone)]
pub struct ClipPlayer {
    track: ClipTrack,
    options: PlayOptions,
    /// Per completed loop: the root offset (yaw, then xy) that carries the motion on.
    loop_yaw_rad: f64,
    loop_shift_m: Vector3<f64>,
}

impl ClipPlayer {
    pub fn new(track: ClipTrack, options: PlayOptions) -> Result<Self, String> {
        track.check()?;
        if !(options.speed.is_finite() && options.speed > 0.0 && options.speed <= 10.0) {
            return Err(format!("speed {} is not in (0, 10]", options.speed));
        }
        let (first, last) = (0, track.num_frames() - 1);
        // The offset one loop adds: the end pose relative to the start pose, yaw and ground
        // plane only.
        let loop_yaw_rad = yaw_of(&track.root_rot[last]) - yaw_of(&track.root_rot[first]);
        let start = Vector3::from(track.root_pos_m[first]);
        let end = Vector3::from(track.root_pos_m[last]);
        let mut loop_shift_m = end - UnitQuaternion::from_euler_angles(0.0, 0.0, loop_yaw_rad) * start;
        loop_shift_m.z = 0.0;
        Ok(Self { track, options, loop_yaw_rad, loop_shift_m })
    }

    pub fn track(&self) -> &ClipTrack {
        &self.track
    }

    pub fn options(&self) -> PlayOptions {
        self.options
    }

    /// Seconds of wall (session) time one pass of the clip takes.
    pub fn pass_secs(&self) -> f64 {
        self.track.duration_secs() / self.options.speed
    }

    /// Whether a once-playing clip has ended at session time `t_secs` since its start.
    pub fn finished(&self, t_secs: f64) -> bool {
        !self.options.looping && t_secs * self.options.speed > self.track.duration_secs()
    }

    /// Completed loops at session time `t_secs`.
    pub fn loops_done(&self, t_secs: f64) -> u64 {
        let d = self.track.duration_secs();
        if d <= 0.0 { 0 } else { (t_secs * self.options.speed / d).floor().max(0.0) as u64 }
    }

    /// The root offset after `k` completed loops, in closed form (constant time however long
    /// the session): yaw `kθ`, shift `Σ_{i<k} R(θ)^i s` = `s (1 - e^{ikθ}) / (1 - e^{iθ})` in
    /// the ground plane as complex numbers (`k s` when the loop does not turn).
    fn loop_offset(&self, k: f64) -> (f64, Vector3<f64>) {
        let th = self.loop_yaw_rad;
        let (sx, sy) = (self.loop_shift_m.x, self.loop_shift_m.y);
        if th.abs() < 1e-9 {
            return (0.0, Vector3::new(k * sx, k * sy, 0.0));
        }
        // num = 1 - e^{ikθ}, den = 1 - e^{iθ}; shift = s · num / den.
        let (num_re, num_im) = (1.0 - (k * th).cos(), -(k * th).sin());
        let (den_re, den_im) = (1.0 - th.cos(), -th.sin());
        let d = den_re * den_re + den_im * den_im;
        let (q_re, q_im) = ((num_re * den_re + num_im * den_im) / d, (num_im * den_re - num_re * den_im) / d);
        (k * th, Vector3::new(sx * q_re - sy * q_im, sx * q_im + sy * q_re, 0.0))
    }

    fn sample(&self, clip_t: f64) -> Sample {
        let tr = &self.track;
        let d = tr.duration_secs();
        let (pass, local) = if self.options.looping && d > 0.0 {
            let pass = (clip_t / d).floor();
            (pass, clip_t - pass * d)
        } else {
            (0.0, clip_t.clamp(0.0, d))
        };
        // Frame position; within 1e-9 of a frame it is that frame, so that a tick time such as
        // (6 * 0.02 + 0.02) * 50 = 6.999... reads frame 7 (and its velocity), not frame 6.
        let x = local * tr.fps;
        let x = if (x - x.round()).abs() < 1e-9 { x.round() } else { x };
        let i = (x.floor() as usize).min(tr.num_frames() - 1);
        let j = (i + 1).min(tr.num_frames() - 1);
        let a = (x - i as f64).clamp(0.0, 1.0);
        let lerp = |p: f64, q: f64| p + (q - p) * a;
        let mut joints = [0.0; ACTION_DIM];
        for k in 0..ACTION_DIM {
            joints[k] = lerp(tr.joint_pos_rad[i][k], tr.joint_pos_rad[j][k]);
        }
        let wrists = tr.wrist_pos_rad.as_ref().map(|w| {
            let mut out = [0.0; NUM_WRISTS];
            for k in 0..NUM_WRISTS {
                out[k] = lerp(w[i][k], w[j][k]);
            }
            out
        });
        let keypoints = tr.keypoints_m.as_ref().map(|kp| {
            let mut out = [0.0; 3 * NUM_KEY_BODIES];
            for k in 0..out.len() {
                out[k] = lerp(kp[i][k], kp[j][k]);
            }
            out
        });
        let root_pos = Vector3::from(tr.root_pos_m[i]).lerp(&Vector3::from(tr.root_pos_m[j]), a);
        let root_rot = tr.root_rot[i].slerp(&tr.root_rot[j], a);
        let (lin, ang) = tr.velocity(i);
        let (yaw, shift) = self.loop_offset(pass);
        let turn = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        let s = self.options.speed;
        Sample {
            root_pos: turn * root_pos + shift,
            root_rot: turn * root_rot,
            joints,
            wrists,
            keypoints,
            contact: tr.contacts.as_ref().map(|c| c[if a < 0.5 { i } else { j }]),
            lin_world: turn * lin * s,
            ang_world: turn * ang * s,
        }
    }

    /// The frame at session time `t_secs` since the clip started.
    pub fn frame(&self, source: &str, seq: u64, t_secs: f64) -> MotionFrame {
        let s = self.options.speed;
        let now = self.sample(t_secs * s);
        let heading = |smp: &Sample, v: &Vector3<f64>| -> [f64; 3] {
            let yaw = yaw_of(&smp.root_rot);
            (UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw) * v).into()
        };
        let lookahead = self
            .options
            .lookahead_secs
            .iter()
            .filter(|dt| **dt > 0.0)
            .map(|dt| {
                let f = self.sample((t_secs + dt) * s);
                LookaheadFrame {
                    dt_secs: *dt,
                    root_pos_m: f.root_pos.into(),
                    root_quat_wxyz: crate::rot::wxyz(&f.root_rot),
                    joint_pos_rad: f.joints.to_vec(),
                    wrist_pos_rad: f.wrists.map(|w| w.to_vec()),
                    root_lin_vel_mps: Some(heading(&f, &f.lin_world)),
                    root_ang_vel_radps: Some(heading(&f, &f.ang_world)),
                }
            })
            .collect();
        MotionFrame {
            source: source.to_owned(),
            seq,
            stamp_secs: t_secs,
            label: self.track.label.clone(),
            root_pos_m: now.root_pos.into(),
            root_quat_wxyz: crate::rot::wxyz(&now.root_rot),
            joint_pos_rad: now.joints.to_vec(),
            root_lin_vel_mps: Some(heading(&now, &now.lin_world)),
            root_ang_vel_radps: Some(heading(&now, &now.ang_world)),
            keypoints_m: now.keypoints.map(|k| k.to_vec()),
            wrist_pos_rad: now.wrists.map(|w| w.to_vec()),
            foot_contact: now.contact,
            lookahead,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight walk at 1 m/s along +x with a joint that ramps, at 10 fps.
    fn walk(frames: usize) -> ClipTrack {
        ClipTrack {
            name: "walk".into(),
            label: Some("walk".into()),
            fps: 10.0,
            root_pos_m: (0..frames).map(|i| [i as f64 * 0.1, 0.0, 0.75]).collect(),
            root_rot: vec![UnitQuaternion::identity(); frames],
            joint_pos_rad: (0..frames).map(|i| [i as f64 * 0.01; ACTION_DIM]).collect(),
            wrist_pos_rad: None,
            keypoints_m: None,
            contacts: None,
        }
    }

    #[test]
    fn samples_interpolate_and_velocities_are_central_differences() {
        let p = ClipPlayer::new(walk(11), PlayOptions::default()).expect("player");
        let f = p.frame("clip", 0, 0.25);
        assert!((f.root_pos_m[0] - 0.25).abs() < 1e-12);
        assert!((f.joint_pos_rad[3] - 0.025).abs() < 1e-12);
        let v = f.root_lin_vel_mps.expect("velocity");
        assert!((v[0] - 1.0).abs() < 1e-9 && v[1].abs() < 1e-9);
        let ahead = f.ahead(0.02, 1e-6).expect("look-ahead");
        assert!((ahead.root_pos_m[0] - 0.27).abs() < 1e-12);
    }

    #[test]
    fn a_loop_carries_the_root_on_instead_of_teleporting() {
        let p = ClipPlayer::new(walk(11), PlayOptions::default()).expect("player");
        // One pass is 1 s (10 intervals at 10 fps): at 1.05 s the root is 1.05 m along.
        let f = p.frame("clip", 0, 1.05);
        assert!((f.root_pos_m[0] - 1.05).abs() < 1e-9, "{:?}", f.root_pos_m);
        assert_eq!(p.loops_done(1.05), 1);
        // Joints restart.
        assert!((f.joint_pos_rad[0] - 0.005).abs() < 1e-9);
    }

    #[test]
    fn the_loop_offset_of_a_turning_clip_is_the_sum_of_its_loops() {
        let mut t = walk(11);
        t.root_rot = (0..11).map(|i| UnitQuaternion::from_euler_angles(0.0, 0.0, 0.03 * i as f64)).collect();
        let p = ClipPlayer::new(t, PlayOptions::default()).expect("player");
        let (mut yaw, mut shift) = (0.0, Vector3::zeros());
        for k in 0..40 {
            let (y, s) = p.loop_offset(k as f64);
            assert!((y - yaw).abs() < 1e-9 && (s - shift).norm() < 1e-9, "loop {k}: {s:?} vs {shift:?}");
            shift = UnitQuaternion::from_euler_angles(0.0, 0.0, p.loop_yaw_rad) * shift + p.loop_shift_m;
            yaw += p.loop_yaw_rad;
        }
    }

    #[test]
    fn speed_scales_time_and_velocity_and_once_ends() {
        let opts = PlayOptions { looping: false, speed: 2.0, ..Default::default() };
        let p = ClipPlayer::new(walk(11), opts).expect("player");
        let f = p.frame("clip", 0, 0.25);
        assert!((f.root_pos_m[0] - 0.5).abs() < 1e-12);
        assert!((f.root_lin_vel_mps.expect("v")[0] - 2.0).abs() < 1e-9);
        assert!(!p.finished(0.49) && p.finished(0.51));
        // After the end a once-clip holds its last frame.
        assert!((p.frame("clip", 0, 3.0).root_pos_m[0] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_tracks_are_refused() {
        assert!(ClipPlayer::new(walk(1), PlayOptions::default()).is_err());
        let mut t = walk(5);
        t.joint_pos_rad[2][4] = f64::NAN;
        assert!(ClipPlayer::new(t, PlayOptions::default()).unwrap_err().contains("frame 2"));
        assert!(ClipPlayer::new(walk(5), PlayOptions { speed: 0.0, ..Default::default() }).is_err());
    }
}
