//! Foot contacts of the human, and the hold of contact feet on the G1 targets.
//!
//! A foot is in contact when its ankle or its toe is low (within `height_m` of the clip's floor
//! level for that joint) and still (horizontal speed below `speed_mps`). The floor level of a
//! joint is a low quantile of its height over the clip, both feet pooled (batch), or its running
//! minimum (live).

use nalgebra::Vector3;

use crate::canon::Canon;

use super::ContactConfig;
use super::human::{CanonPose, quantile_in_place};
use super::model::key;
use super::targets::{FrameTargets, flat};

const ANKLES: [Canon; 2] = [Canon::LeftAnkle, Canon::RightAnkle];
const TOES: [Canon; 2] = [Canon::LeftFoot, Canon::RightFoot];

/// Floor level of the human ankle and toe joints (z of each when on the ground).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FloorLevels {
    pub ankle_z: f64,
    pub toe_z: Option<f64>,
}

/// Quantile of the pooled joint heights that is taken as the floor level.
const FLOOR_QUANTILE: f64 = 0.05;

impl FloorLevels {
    pub(crate) fn of_clip(poses: &[CanonPose]) -> Self {
        let pooled = |joints: [Canon; 2]| -> Option<f64> {
            let mut z: Vec<f64> =
                poses.iter().flat_map(|p| joints.iter().filter_map(|j| p.get(*j).map(|v| v.z))).collect();
            (!z.is_empty()).then(|| quantile_in_place(&mut z, FLOOR_QUANTILE))
        };
        Self { ankle_z: pooled(ANKLES).unwrap_or(0.0), toe_z: pooled(TOES) }
    }

    /// The lower of the two feet of one pose (live start).
    pub(crate) fn of_pose(p: &CanonPose) -> Self {
        let low = |joints: [Canon; 2]| {
            joints
                .iter()
                .filter_map(|j| p.get(*j).map(|v| v.z))
                .fold(None, |m: Option<f64>, z| Some(m.map_or(z, |m| m.min(z))))
        };
        Self { ankle_z: low(ANKLES).unwrap_or(0.0), toe_z: low(TOES) }
    }

    /// Running minimum (live).
    pub(crate) fn lower_to(&mut self, other: &Self) {
        self.ankle_z = self.ankle_z.min(other.ankle_z);
        self.toe_z = match (self.toe_z, other.toe_z) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
    }
}

fn horizontal_speed(a: Vector3<f64>, b: Vector3<f64>, dt_secs: f64) -> f64 {
    (b - a).xy().norm() / dt_secs
}

/// Raw contact of foot `side` at a pose, given the joint velocities from neighbouring poses.
fn raw_contact(
    side: usize,
    now: &CanonPose,
    before: &CanonPose,
    after: &CanonPose,
    dt_secs: f64,
    floors: &FloorLevels,
    cfg: &ContactConfig,
) -> bool {
    let test = |joint: Canon, floor: Option<f64>| -> bool {
        let (Some(floor), Some(p), Some(a), Some(b)) = (floor, now.get(joint), before.get(joint), after.get(joint))
        else {
            return false;
        };
        p.z - floor < cfg.height_m && horizontal_speed(a, b, dt_secs) < cfg.speed_mps
    };
    test(ANKLES[side], Some(floors.ankle_z)) || test(TOES[side], floors.toe_z)
}

/// Contacts of every frame of a clip (central-difference speeds), cleaned of short runs.
pub(crate) fn detect_clip(poses: &[CanonPose], fps: f64, floors: &FloorLevels, cfg: &ContactConfig) -> Vec<[bool; 2]> {
    let n = poses.len();
    let mut flags: Vec<[bool; 2]> = (0..n)
        .map(|i| {
            let before = &poses[i.saturating_sub(1)];
            let after = &poses[(i + 1).min(n - 1)];
            let span = ((i + 1).min(n - 1) - i.saturating_sub(1)).max(1) as f64;
            std::array::from_fn(|side| raw_contact(side, &poses[i], before, after, span / fps, floors, cfg))
        })
        .collect();
    for side in 0..2 {
        clean_runs(&mut flags, side, cfg.min_frames);
    }
    flags
}

/// Fills gaps and removes contacts shorter than `min_frames` (gaps first).
fn clean_runs(flags: &mut [[bool; 2]], side: usize, min_frames: usize) {
    for value in [false, true] {
        let runs = runs_of(flags, side, value);
        for (s, e) in runs {
            // A run touching the clip's ends is not a blip: it may continue outside the clip.
            if e + 1 - s < min_frames && s > 0 && e + 1 < flags.len() {
                for f in &mut flags[s..=e] {
                    f[side] = !value;
                }
            }
        }
    }
}

/// Inclusive runs of frames where `flags[side] == value`.
fn runs_of(flags: &[[bool; 2]], side: usize, value: bool) -> Vec<(usize, usize)> {
    let mut runs = Vec::new();
    let mut start = None;
    for (i, f) in flags.iter().enumerate() {
        match (f[side] == value, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                runs.push((s, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        runs.push((s, flags.len() - 1));
    }
    runs
}

/// The contact segments of foot `side`.
pub(crate) fn segments(flags: &[[bool; 2]], side: usize) -> Vec<(usize, usize)> {
    runs_of(flags, side, true)
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// Batch hold: during each contact segment the ankle target sits at the segment's mean
/// horizontal position at the flat-foot height, the foot points along the segment's mean
/// direction and is held flat; `blend_frames` before and after it blend from the free target.
pub(crate) fn hold_clip(targets: &mut [FrameTargets], flags: &[[bool; 2]], ankle_height_m: f64, blend_frames: usize) {
    let n = targets.len();
    for (t, f) in targets.iter_mut().zip(flags) {
        t.contact = *f;
    }
    for side in 0..2 {
        let k = key::ANKLES[side];
        let segs = segments(flags, side);
        for (si, &(s, e)) in segs.iter().enumerate() {
            let m = e + 1 - s;
            let mean_xy = targets[s..=e].iter().map(|t| t.key[k]).sum::<Vector3<f64>>() / m as f64;
            let held = Vector3::new(mean_xy.x, mean_xy.y, ankle_height_m);
            let dir_sum: Vector3<f64> =
                targets[s..=e].iter().filter_map(|t| t.foot_dir[side].and_then(|d| flat(&d))).sum();
            let held_dir = flat(&dir_sum);
            for t in &mut targets[s..=e] {
                t.key[k] = held;
                t.stance[side] = 1.0;
                if held_dir.is_some() {
                    t.foot_dir[side] = held_dir;
                }
            }
            // Blend zones, not reaching into the neighbouring segments.
            let prev_end = if si > 0 { Some(segs[si - 1].1) } else { None };
            let next_start = segs.get(si + 1).map(|x| x.0);
            for d in 1..=blend_frames {
                let w = smoothstep(1.0 - d as f64 / (blend_frames + 1) as f64);
                if let Some(i) = s.checked_sub(d).filter(|i| prev_end.is_none_or(|pe| *i > pe)) {
                    blend(&mut targets[i], side, k, held, w);
                }
                let i = e + d;
                if i < n && next_start.is_none_or(|ns| i < ns) {
                    blend(&mut targets[i], side, k, held, w);
                }
            }
        }
    }
}

fn blend(t: &mut FrameTargets, side: usize, k: usize, held: Vector3<f64>, w: f64) {
    if w > t.stance[side] {
        t.key[k] += (held - t.key[k]) * w;
        t.stance[side] = w;
    }
}

/// Live contact detection and hold (causal).
#[derive(Debug, Clone, Default)]
pub(crate) struct LiveContacts {
    floors: Option<FloorLevels>,
    prev: Option<CanonPose>,
    state: [bool; 2],
    /// Frames for which the raw flag has disagreed with the state.
    pending: [usize; 2],
    held: [Option<(Vector3<f64>, Option<Vector3<f64>>)>; 2],
    /// After a contact: where the foot was held and frames since release.
    released: [Option<(Vector3<f64>, usize)>; 2],
}

impl LiveContacts {
    /// Updates the contact state with a new pose; returns the (debounced) contacts.
    pub(crate) fn detect(&mut self, pose: &CanonPose, dt_secs: f64, cfg: &ContactConfig) -> [bool; 2] {
        let now = FloorLevels::of_pose(pose);
        let floors = self.floors.get_or_insert(now);
        floors.lower_to(&now);
        let floors = *floors;
        let prev = self.prev.unwrap_or(*pose);
        self.prev = Some(*pose);
        let debounce = cfg.min_frames.saturating_sub(1).max(1);
        for side in 0..2 {
            let raw = raw_contact(side, pose, &prev, pose, dt_secs, &floors, cfg);
            if raw == self.state[side] {
                self.pending[side] = 0;
            } else {
                self.pending[side] += 1;
                if self.pending[side] >= debounce {
                    self.state[side] = raw;
                    self.pending[side] = 0;
                }
            }
        }
        self.state
    }

    /// Applies the hold to this frame's targets: a foot entering contact is held where it is.
    pub(crate) fn hold(&mut self, t: &mut FrameTargets, ankle_height_m: f64, blend_frames: usize) {
        t.contact = self.state;
        for side in 0..2 {
            let k = key::ANKLES[side];
            if self.state[side] {
                self.released[side] = None;
                let (pos, dir) = *self.held[side].get_or_insert_with(|| {
                    (Vector3::new(t.key[k].x, t.key[k].y, ankle_height_m), t.foot_dir[side].and_then(|d| flat(&d)))
                });
                t.key[k] = pos;
                t.stance[side] = 1.0;
                if dir.is_some() {
                    t.foot_dir[side] = dir;
                }
            } else {
                if let Some((pos, _)) = self.held[side].take() {
                    self.released[side] = Some((pos, 0));
                }
                if let Some((pos, since)) = self.released[side].as_mut() {
                    *since += 1;
                    if *since > blend_frames {
                        self.released[side] = None;
                    } else {
                        let w = smoothstep(1.0 - *since as f64 / (blend_frames + 1) as f64);
                        blend(t, side, k, *pos, w);
                    }
                }
            }
        }
    }

    pub(crate) fn state(&self) -> [bool; 2] {
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_runs_and_gaps_are_cleaned() {
        let pattern = "1110111100100001111";
        let mut flags: Vec<[bool; 2]> = pattern.chars().map(|c| [c == '1', false]).collect();
        clean_runs(&mut flags, 0, 3);
        let out: String = flags.iter().map(|f| if f[0] { '1' } else { '0' }).collect();
        assert_eq!(out, "1111111111100001111");
        assert_eq!(segments(&flags, 0), vec![(0, 10), (15, 18)]);
        // A run at the clip's end is kept however short.
        let mut flags: Vec<[bool; 2]> = "0000011".chars().map(|c| [false, c == '1']).collect();
        clean_runs(&mut flags, 1, 3);
        assert_eq!(segments(&flags, 1), vec![(5, 6)]);
    }
}
