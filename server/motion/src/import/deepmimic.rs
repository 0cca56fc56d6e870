//! DeepMimic `humanoid3d` character and motion files (JSON).
//!
//! - Character (`character_humanoid3d.txt`): `Skeleton.Joints[]` with `ID` (= index), `Name`,
//!   `Type` (`none` for the root, `spherical`, `revolute`, `fixed`), `Parent` (-1 for the root,
//!   else a smaller ID) and `AttachX/Y/Z`, the joint's position in its parent's frame (metres).
//!   `AttachTheta*` must be zero (every released character has zero; a rotated joint frame is
//!   refused rather than guessed).
//! - Motion (`humanoid3d_*.txt`): `Frames[]`, each `[duration, root x y z, root w x y z, then
//!   per joint in ID order: spherical 4 values (quaternion w x y z, local), revolute 1 (angle
//!   about the joint's Z axis, radians), fixed 0]`. `Loop` is not used. Quaternions are
//!   normalised (the released clips have norms between 0.58 and 1.12).
//! - Frame rate: 1 / the median frame duration (the last frame's duration is 0, a terminator;
//!   `humanoid3d_roll` has one double-length frame; frames are not resampled).
//!
//! World frame: DeepMimic is Y up, X forward, Z right; it is turned with
//! [`crate::rot::world_from_deepmimic`] (`(x, y, z) ↦ (x, -z, y)`), a proper rotation.

use nalgebra::{UnitQuaternion, Vector3};
use serde::Deserialize;

use super::clip_name;
use crate::MotionError;
use crate::human::{HumanFrame, HumanMotion, SkelJoint, Skeleton, SourceFormat};
use crate::rot::{Axis, axis_rotation, conjugate, quat_from_wxyz, world_from_deepmimic};

/// Largest accepted deviation of a quaternion's norm from 1. The released clips are not
/// normalised (norms from 0.58 in `kick` to 1.12 in `backflip`); DeepMimic normalises on load,
/// and so does this importer. Only degenerate values (norm < 0.1 or > 1.9) are refused.
const QUAT_NORM_TOLERANCE: f64 = 0.9;

/// The kind of a DeepMimic joint, which sets its number of values per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmJointKind {
    /// The root (`none`): its pose is the frame's root position and quaternion.
    Root,
    Spherical,
    /// One angle about the joint's Z axis.
    Revolute,
    Fixed,
}

impl DmJointKind {
    fn num_values(self) -> usize {
        match self {
            DmJointKind::Root | DmJointKind::Fixed => 0,
            DmJointKind::Spherical => 4,
            DmJointKind::Revolute => 1,
        }
    }
}

/// A parsed character: its joints and the converted skeleton (same order).
#[derive(Debug, Clone, PartialEq)]
pub struct DeepMimicCharacter {
    pub kinds: Vec<DmJointKind>,
    pub skeleton: Skeleton,
}

impl DeepMimicCharacter {
    /// Values in one motion frame: duration, root position and quaternion, joints.
    pub fn frame_len(&self) -> usize {
        1 + 3 + 4 + self.kinds.iter().map(|k| k.num_values()).sum::<usize>()
    }
}

#[derive(Deserialize)]
struct CharacterFile {
    #[serde(rename = "Skeleton")]
    skeleton: SkeletonDef,
}

#[derive(Deserialize)]
struct SkeletonDef {
    #[serde(rename = "Joints")]
    joints: Vec<JointDef>,
}

#[derive(Deserialize)]
struct JointDef {
    #[serde(rename = "ID")]
    id: i64,
    #[serde(rename = "Name")]
    name: String,
    #[serde(rename = "Type")]
    kind: String,
    #[serde(rename = "Parent")]
    parent: i64,
    #[serde(rename = "AttachX")]
    x: f64,
    #[serde(rename = "AttachY")]
    y: f64,
    #[serde(rename = "AttachZ")]
    z: f64,
    #[serde(rename = "AttachThetaX", default)]
    theta_x: f64,
    #[serde(rename = "AttachThetaY", default)]
    theta_y: f64,
    #[serde(rename = "AttachThetaZ", default)]
    theta_z: f64,
}

#[derive(Deserialize)]
struct MotionFile {
    #[serde(rename = "Frames")]
    frames: Vec<Vec<f64>>,
}

fn json_error(source_name: &str, e: &serde_json::Error) -> MotionError {
    if e.line() == 0 {
        MotionError::invalid(source_name, e.to_string())
    } else {
        MotionError::line(source_name, e.line(), e.to_string())
    }
}

/// Parses a DeepMimic character file.
pub fn parse_deepmimic_character(text: &str, source_name: &str) -> Result<DeepMimicCharacter, MotionError> {
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }
    let file: CharacterFile = serde_json::from_str(text).map_err(|e| json_error(source_name, &e))?;
    let bad = |i: usize, msg: String| MotionError::invalid(source_name, format!("Skeleton.Joints[{i}]: {msg}"));
    let world_from_dm = world_from_deepmimic();
    let mut kinds = Vec::new();
    let mut joints = Vec::new();
    for (i, j) in file.skeleton.joints.iter().enumerate() {
        if j.id != i as i64 {
            return Err(bad(i, format!("ID {} is not its index", j.id)));
        }
        let kind = match j.kind.as_str() {
            "none" => DmJointKind::Root,
            "spherical" => DmJointKind::Spherical,
            "revolute" => DmJointKind::Revolute,
            "fixed" => DmJointKind::Fixed,
            other => return Err(bad(i, format!("joint type `{}` is not supported", super::show(other)))),
        };
        let parent = match (i, j.parent) {
            (0, -1) => None,
            (0, p) => return Err(bad(0, format!("the root must have parent -1, not {p}"))),
            (_, p) if p >= 0 && p < i as i64 => Some(p as usize),
            (_, p) => return Err(bad(i, format!("parent {p} does not precede joint {}", j.name))),
        };
        if (kind == DmJointKind::Root) != (i == 0) {
            return Err(bad(i, "exactly the first joint must be of type `none`".into()));
        }
        if j.theta_x != 0.0 || j.theta_y != 0.0 || j.theta_z != 0.0 {
            return Err(bad(i, format!("joint {}: non-zero AttachTheta is not supported", j.name)));
        }
        kinds.push(kind);
        joints.push(SkelJoint {
            name: j.name.clone(),
            parent,
            offset_m: world_from_dm * Vector3::new(j.x, j.y, j.z),
        });
    }
    let skeleton = Skeleton { joints };
    skeleton.check().map_err(|m| MotionError::invalid(source_name, m))?;
    Ok(DeepMimicCharacter { kinds, skeleton })
}

/// Parses a DeepMimic motion file for `character`.
pub fn parse_deepmimic_motion(
    text: &str,
    character: &DeepMimicCharacter,
    source_name: &str,
) -> Result<HumanMotion, MotionError> {
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }
    let file: MotionFile = serde_json::from_str(text).map_err(|e| json_error(source_name, &e))?;
    if file.frames.is_empty() {
        return Err(MotionError::invalid(source_name, "no frames"));
    }
    let world_from_dm = world_from_deepmimic();
    let expected = character.frame_len();
    let mut frames = Vec::with_capacity(file.frames.len());
    let mut durations = Vec::with_capacity(file.frames.len());
    for (f, values) in file.frames.iter().enumerate() {
        let bad = |msg: String| MotionError::frame(source_name, f, msg);
        if values.len() != expected {
            return Err(bad(format!("expected {expected} values, got {}", values.len())));
        }
        if values[0] < 0.0 {
            return Err(bad(format!("duration {} is negative", values[0])));
        }
        durations.push(values[0]);
        let quat = |at: usize, what: &str| -> Result<UnitQuaternion<f64>, MotionError> {
            let q = [values[at], values[at + 1], values[at + 2], values[at + 3]];
            quat_from_wxyz(q, QUAT_NORM_TOLERANCE)
                .ok_or_else(|| bad(format!("{what}: quaternion {q:?} is not of unit norm")))
        };
        let root_pos = Vector3::new(values[1], values[2], values[3]);
        let mut local_rot = vec![UnitQuaternion::identity(); character.kinds.len()];
        if let Some(slot) = local_rot.first_mut() {
            *slot = conjugate(&world_from_dm, &quat(4, "root")?);
        }
        let mut at = 8;
        for (j, kind) in character.kinds.iter().enumerate() {
            let name = character.skeleton.joints.get(j).map_or("?", |joint| joint.name.as_str());
            match kind {
                DmJointKind::Spherical => {
                    local_rot[j] = conjugate(&world_from_dm, &quat(at, name)?);
                }
                DmJointKind::Revolute => {
                    local_rot[j] = conjugate(&world_from_dm, &axis_rotation(Axis::Z, values[at]));
                }
                DmJointKind::Root | DmJointKind::Fixed => {}
            }
            at += kind.num_values();
        }
        frames.push(HumanFrame { root_pos_m: world_from_dm * root_pos, local_rot, joint_offset_m: Vec::new() });
    }
    // The last frame's duration is a terminator (0); use the others where there are any.
    let mut timed: Vec<f64> = if durations.len() > 1 { durations[..durations.len() - 1].to_vec() } else { durations };
    timed.sort_by(f64::total_cmp);
    let median = timed.get(timed.len() / 2).copied().unwrap_or(0.0);
    if median.is_nan() || median <= 0.0 {
        return Err(MotionError::invalid(source_name, "frame durations are zero: no frame rate"));
    }
    Ok(HumanMotion {
        name: clip_name(source_name),
        fps: 1.0 / median,
        format: SourceFormat::DeepMimic,
        skeleton: character.skeleton.clone(),
        frames,
    })
}

#[cfg(test)]
#[path = "deepmimic_tests.rs"]
mod tests;
