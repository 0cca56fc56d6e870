//! The built-in demo motion: sinusoid terms on the G1 default pose, defined in
//! `motion_sources/builtin_motions.toml` (the formula is documented there). This is its one
//! implementation: the Python publisher `motion_sources/builtin_source.py` reads these frames
//! from `exbody motion builtin`.

use serde::Deserialize;

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS, MotionFrame};

use crate::MotionError;

/// The project's built-in motions, embedded so the demo needs no files.
pub const BUILTIN_MOTIONS_TOML: &str = include_str!("../../../motion_sources/builtin_motions.toml");

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    version: u32,
    crossfade_secs: f64,
    clip: Vec<ClipDef>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClipDef {
    name: String,
    label: String,
    duration_secs: f64,
    terms: Vec<TermDef>,
    root_z: Vec<RootTermDef>,
    /// Forward root speed at full envelope (m/s, heading frame; default 0: in place).
    #[serde(default)]
    root_vx_mps: f64,
    /// The clip takes steps: only a controller that can step plays it (a PD puppet falls).
    #[serde(default)]
    stepping: bool,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TermDef {
    joint: String,
    amp: f64,
    freq_hz: f64,
    phase_rad: f64,
    offset: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RootTermDef {
    amp: f64,
    freq_hz: f64,
    phase_rad: f64,
    offset: f64,
}

#[derive(Debug, Clone)]
struct Term {
    joint: usize,
    amp: f64,
    freq_hz: f64,
    phase_rad: f64,
    offset: f64,
}

impl Term {
    fn value(&self, t: f64) -> f64 {
        self.offset + self.amp * (std::f64::consts::TAU * self.freq_hz * t + self.phase_rad).sin()
    }
}

#[derive(Debug, Clone)]
struct Clip {
    name: String,
    label: String,
    start_secs: f64,
    duration_secs: f64,
    terms: Vec<Term>,
    root_z: Vec<Term>,
    root_vx_mps: f64,
    /// Root x at the clip's start (the distance walked by the clips before it in one loop).
    start_x_m: f64,
}

/// A sample of the program.
#[derive(Debug, Clone, PartialEq)]
pub struct BuiltinSample {
    pub clip: String,
    pub label: String,
    pub joint_pos_rad: [f64; ACTION_DIM],
    pub root_z_m: f64,
    /// Forward root position (the program walks along +X) and speed.
    pub root_x_m: f64,
    pub root_vx_mps: f64,
}

/// The looping built-in program.
#[derive(Debug, Clone)]
pub struct BuiltinProgram {
    clips: Vec<Clip>,
    crossfade_secs: f64,
    total_secs: f64,
    default_pose: [f64; ACTION_DIM],
    spawn_height_m: f64,
    /// Distance walked in one loop of the program.
    loop_x_m: f64,
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// `∫₀ᵗ env`, the envelope's integral over a clip of duration `d` with crossfade `c`, in closed
/// form: `∫₀ᵘ smoothstep = u³ − u⁴/2` on the ramps, 1 in between.
fn envelope_integral(t: f64, d: f64, c: f64) -> f64 {
    let t = t.clamp(0.0, d);
    if c <= 0.0 {
        return t;
    }
    let ramp = |u: f64| c * (u.powi(3) - 0.5 * u.powi(4));
    if t <= c {
        ramp(t / c)
    } else if t <= d - c {
        t - 0.5 * c
    } else {
        (d - c) - ramp((d - t) / c)
    }
}

impl BuiltinProgram {
    /// Parses a motions file without its stepping clips (what a PD puppet can play);
    /// `default_pose` and `spawn_height_m` come from the twin config.
    pub fn from_toml(text: &str, default_pose: [f64; ACTION_DIM], spawn_height_m: f64) -> Result<Self, MotionError> {
        Self::from_toml_with(text, default_pose, spawn_height_m, false)
    }

    /// [`BuiltinProgram::from_toml`], with the clips marked `stepping` when `stepping` (for a
    /// controller that can take steps: a tracking policy).
    pub fn from_toml_with(
        text: &str,
        default_pose: [f64; ACTION_DIM],
        spawn_height_m: f64,
        stepping: bool,
    ) -> Result<Self, MotionError> {
        let file: File = toml::from_str(text).map_err(|e| MotionError::Builtin(e.to_string()))?;
        if file.version != 1 {
            return Err(MotionError::Builtin(format!("version {} is not supported", file.version)));
        }
        if file.clip.is_empty() {
            return Err(MotionError::Builtin("no clips".into()));
        }
        let mut start = 0.0;
        let mut x = 0.0;
        let mut clips = Vec::new();
        for c in file.clip {
            if c.stepping && !stepping {
                continue;
            }
            if !(c.root_vx_mps.is_finite() && c.root_vx_mps.abs() <= 2.0) {
                return Err(MotionError::Builtin(format!("clip `{}`: root_vx_mps must be within ±2 m/s", c.name)));
            }
            if !(c.duration_secs > 2.0 * file.crossfade_secs) {
                return Err(MotionError::Builtin(format!("clip `{}`: duration must exceed two crossfades", c.name)));
            }
            let terms = c
                .terms
                .iter()
                .map(|t| {
                    let joint = EXBODY2_JOINTS.iter().position(|n| *n == t.joint).ok_or_else(|| {
                        MotionError::Builtin(format!("clip `{}`: unknown joint `{}`", c.name, t.joint))
                    })?;
                    Ok(Term { joint, amp: t.amp, freq_hz: t.freq_hz, phase_rad: t.phase_rad, offset: t.offset })
                })
                .collect::<Result<Vec<_>, MotionError>>()?;
            let root_z = c
                .root_z
                .iter()
                .map(|t| Term { joint: 0, amp: t.amp, freq_hz: t.freq_hz, phase_rad: t.phase_rad, offset: t.offset })
                .collect();
            clips.push(Clip {
                name: c.name,
                label: c.label,
                start_secs: start,
                duration_secs: c.duration_secs,
                terms,
                root_z,
                root_vx_mps: c.root_vx_mps,
                start_x_m: x,
            });
            x += c.root_vx_mps * envelope_integral(c.duration_secs, c.duration_secs, file.crossfade_secs);
            start += c.duration_secs;
        }
        if clips.is_empty() {
            return Err(MotionError::Builtin("no clips without `stepping`".into()));
        }
        Ok(Self {
            clips,
            crossfade_secs: file.crossfade_secs,
            total_secs: start,
            default_pose,
            spawn_height_m,
            loop_x_m: x,
        })
    }

    /// The embedded program, without its stepping clips.
    pub fn embedded(default_pose: [f64; ACTION_DIM], spawn_height_m: f64) -> Result<Self, MotionError> {
        Self::from_toml(BUILTIN_MOTIONS_TOML, default_pose, spawn_height_m)
    }

    /// The embedded program with its stepping clips (the walk) when `stepping`.
    pub fn embedded_with(default_pose: [f64; ACTION_DIM], spawn_height_m: f64, stepping: bool) -> Result<Self, MotionError> {
        Self::from_toml_with(BUILTIN_MOTIONS_TOML, default_pose, spawn_height_m, stepping)
    }

    pub fn duration_secs(&self) -> f64 {
        self.total_secs
    }

    pub fn clip_names(&self) -> Vec<&str> {
        self.clips.iter().map(|c| c.name.as_str()).collect()
    }

    /// The pose at program time `t_secs` (the program loops).
    pub fn sample(&self, t_secs: f64) -> BuiltinSample {
        let t = t_secs.rem_euclid(self.total_secs);
        let loops = ((t_secs - t) / self.total_secs).round();
        let clip = self
            .clips
            .iter()
            .rev()
            .find(|c| c.start_secs <= t)
            .unwrap_or(&self.clips[0]);
        let local = t - clip.start_secs;
        let c = self.crossfade_secs;
        let env = if c > 0.0 { smoothstep((local / c).min((clip.duration_secs - local) / c).min(1.0)) } else { 1.0 };
        let mut q = self.default_pose;
        for term in &clip.terms {
            q[term.joint] += env * term.value(local);
        }
        let root_z = self.spawn_height_m + env * clip.root_z.iter().map(|r| r.value(local)).sum::<f64>();
        let walked = if clip.root_vx_mps == 0.0 { 0.0 } else { clip.root_vx_mps * envelope_integral(local, clip.duration_secs, c) };
        BuiltinSample {
            clip: clip.name.clone(),
            label: clip.label.clone(),
            joint_pos_rad: q,
            root_z_m: root_z,
            root_x_m: loops * self.loop_x_m + clip.start_x_m + walked,
            root_vx_mps: env * clip.root_vx_mps,
        }
    }

    /// The sample as a schema frame.
    pub fn frame(&self, source: &str, seq: u64, t_secs: f64) -> MotionFrame {
        let s = self.sample(t_secs);
        MotionFrame {
            source: source.to_owned(),
            seq,
            stamp_secs: t_secs,
            label: Some(s.label),
            root_pos_m: [s.root_x_m, 0.0, s.root_z_m],
            root_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            joint_pos_rad: s.joint_pos_rad.to_vec(),
            // It walks along +X (the walk) or stands in place.
            root_lin_vel_mps: Some([s.root_vx_mps, 0.0, 0.0]),
            root_ang_vel_radps: Some([0.0; 3]),
            keypoints_m: None,
            // It knows its own future: the look-ahead trackers read (0.02 s: one tick).
            lookahead: [0.02, 0.1]
                .into_iter()
                .map(|dt| {
                    let a = self.sample(t_secs + dt);
                    exbody_schema::LookaheadFrame {
                        dt_secs: dt,
                        root_pos_m: [a.root_x_m, 0.0, a.root_z_m],
                        root_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                        joint_pos_rad: a.joint_pos_rad.to_vec(),
                        wrist_pos_rad: None,
                        root_lin_vel_mps: Some([a.root_vx_mps, 0.0, 0.0]),
                        root_ang_vel_radps: Some([0.0; 3]),
                    }
                })
                .collect(),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn program() -> BuiltinProgram {
        BuiltinProgram::embedded([0.1; ACTION_DIM], 0.8).expect("embedded motions parse")
    }

    #[test]
    fn clips_start_and_end_in_the_default_pose() {
        let p = program();
        let mut t = 0.0;
        for c in &p.clips {
            assert_eq!(p.sample(t).joint_pos_rad, [0.1; ACTION_DIM], "{} starts at default", c.name);
            t += c.duration_secs;
        }
        assert!(p.duration_secs() > 20.0);
    }

    #[test]
    fn mid_clip_value_follows_the_formula() {
        let p = program();
        // The wave clip: right elbow = default + offset + amp sin(2π f t) at full envelope.
        let wave = p.clips.iter().find(|c| c.name == "wave").expect("wave clip");
        let local = 2.0;
        let s = p.sample(wave.start_secs + local);
        let elbow = EXBODY2_JOINTS.iter().position(|n| *n == "right_elbow_joint").expect("joint");
        let expected = 0.1 + 0.4 + 0.45 * (std::f64::consts::TAU * 1.2 * local).sin();
        assert!((s.joint_pos_rad[elbow] - expected).abs() < 1e-12);
        assert_eq!(s.label, "gesture");
    }

    #[test]
    fn program_loops() {
        let p = program();
        let a = p.sample(3.3);
        let b = p.sample(3.3 + p.duration_secs());
        for (x, y) in a.joint_pos_rad.iter().zip(b.joint_pos_rad) {
            assert!((x - y).abs() < 1e-9);
        }
    }

    #[test]
    fn unknown_joint_is_an_error() {
        let text = BUILTIN_MOTIONS_TOML.replace("right_elbow_joint", "right_elbo_joint");
        let err = BuiltinProgram::from_toml(&text, [0.0; ACTION_DIM], 0.8).expect_err("typo").to_string();
        assert!(err.contains("right_elbo_joint"), "{err}");
    }

    #[test]
    fn frames_validate_against_the_schema() {
        use exbody_schema::Message;
        let p = program();
        for i in 0..200 {
            p.frame("builtin", i, f64::from(i as u32) * 0.17).validate().expect("valid frame");
        }
    }

    /// The walk (a stepping clip) is left out by default and played when asked for; its root x
    /// is the integral of its root speed (checked by summing the speed numerically, not with
    /// the closed form under test), continuous across clips and loops.
    #[test]
    fn the_walk_moves_forward_at_its_speed() {
        let plain = program();
        assert!(!plain.clip_names().contains(&"walk"), "{:?}", plain.clip_names());
        let p = BuiltinProgram::embedded_with([0.1; ACTION_DIM], 0.8, true).expect("with the walk");
        assert!(p.clip_names().contains(&"walk"));
        assert_eq!(p.duration_secs(), plain.duration_secs() + 10.0);
        let dt = 1e-3;
        let (mut x, mut t) = (0.0, 0.0);
        let mut prev = p.sample(0.0);
        let mut max_jump: f64 = 0.0;
        while t < 2.5 * p.duration_secs() {
            let next = p.sample(t + dt);
            x += 0.5 * (prev.root_vx_mps + next.root_vx_mps) * dt;
            max_jump = max_jump.max((next.root_x_m - prev.root_x_m).abs());
            t += dt;
            prev = next;
            assert!((prev.root_x_m - x).abs() < 1e-4, "t = {t:.3}: x {} vs integrated speed {x}", prev.root_x_m);
        }
        // 2.5 loops: two whole walks (0.5 m/s over 10 s less one crossfade each) and a part.
        assert!(x > 2.0 * 0.5 * 9.0 - 1e-3, "{x}");
        assert!(max_jump < 0.5 * dt * 1.01, "a jump of {max_jump} m in x");
        // Mid-walk: full speed, the legs out of phase.
        let walk_start = p.duration_secs() - 10.0;
        let s = p.sample(walk_start + 5.25);
        assert!((s.root_vx_mps - 0.5).abs() < 1e-12 && s.clip == "walk");
        let hip = |side: &str| s.joint_pos_rad[EXBODY2_JOINTS.iter().position(|n| *n == format!("{side}_hip_pitch_joint")).expect("joint")];
        assert!((hip("left") - 0.1 + 0.22).abs() < 1e-3 && (hip("right") - 0.1 - 0.22).abs() < 1e-3, "{} {}", hip("left"), hip("right"));
        let f = p.frame("builtin", 0, walk_start + 5.25);
        assert_eq!(f.root_lin_vel_mps, Some([0.5, 0.0, 0.0]));
        assert!(f.lookahead.iter().all(|a| a.root_pos_m[0] > f.root_pos_m[0]));
    }

    #[test]
    fn a_root_speed_out_of_range_is_an_error() {
        let text = BUILTIN_MOTIONS_TOML.replace("root_vx_mps = 0.5", "root_vx_mps = 5.0");
        let err = BuiltinProgram::from_toml_with(&text, [0.0; ACTION_DIM], 0.8, true).expect_err("too fast").to_string();
        assert!(err.contains("root_vx_mps"), "{err}");
    }
}
