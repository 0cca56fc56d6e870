//! SMPL-24 motion from `.npz`: AMASS-style rotations, or HybrIK-style joint positions.
//!
//! AMASS layout (→ [`HumanMotion`]):
//! - `poses` `(N, 72)` axis-angle, SMPL order (root orientation, then 23 body joints), or wider
//!   (SMPL-H `(N, 156)`, SMPL-X `(N, 165)`): then only the first 22 joints (66 values) are body
//!   joints and `left_hand`/`right_hand` (leaf joints) get identity.
//! - `trans` `(N, 3)`; `mocap_framerate` or `mocap_frame_rate` (scalar); `betas` is ignored.
//! - Skeleton: a fixed neutral body ([`SMPL_NEUTRAL_REST_M`], ~1.7 m tall); betas do not change
//!   it. The pelvis is at `trans + J_pelvis` (SMPL rotates the body about the pelvis joint).
//!
//! HybrIK layout (→ [`HumanPositions`]): `joints` or `joints3d` or `pred_xyz_jts` `(N, J, 3)` or
//! `(N, 3·J)` with `J ≥ 24` (the first 24 are SMPL-24), metres, plus optional `root_trans` or
//! `transl` `(N, 3)` added to every joint. No frame rate is stored: give [`SmplOptions::fps`].
//!
//! Frames ([`SmplFrame`]): AMASS is Z up already (default for `poses`); HybrIK positions are in
//! the camera frame, Y down (default for positions). The SMPL body frame itself (rest pose) is
//! X left, Y up, Z forward; joint offsets and local rotations are turned into the crate's rest
//! convention (X forward, Z up) with [`crate::rot::world_from_y_up`], and the root rotation
//! absorbs that change, so positions are exactly SMPL's.

use nalgebra::{UnitQuaternion, Vector3};

use super::npy::{Npz, rows};
use super::{check_fps, clip_name};
use crate::MotionError;
use crate::human::{HumanFrame, HumanMotion, HumanPositions, SkelJoint, Skeleton, SourceFormat};
use crate::rot::{conjugate, from_rotation_vector, world_from_camera, world_from_y_up};

pub const SMPL_NUM_JOINTS: usize = 24;

/// SMPL-24 joint names.
pub const SMPL_JOINTS: [&str; SMPL_NUM_JOINTS] = [
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
];

/// SMPL-24 parents.
pub const SMPL_PARENTS: [Option<usize>; SMPL_NUM_JOINTS] = [
    None,
    Some(0),
    Some(0),
    Some(0),
    Some(1),
    Some(2),
    Some(3),
    Some(4),
    Some(5),
    Some(6),
    Some(7),
    Some(8),
    Some(9),
    Some(9),
    Some(9),
    Some(12),
    Some(13),
    Some(14),
    Some(16),
    Some(17),
    Some(18),
    Some(19),
    Some(20),
    Some(21),
];

/// Approximate rest joint positions of a neutral SMPL body (SMPL body frame: X left, Y up,
/// Z forward; metres), left/right symmetric, rounded from the neutral model's regressed joints.
/// Ankle to head joint ≈ 1.46 m, so ≈ 1.7 m standing height with the head and sole.
pub const SMPL_NEUTRAL_REST_M: [[f64; 3]; SMPL_NUM_JOINTS] = [
    [0.0, -0.223, 0.028],   // pelvis
    [0.069, -0.314, 0.022], // left_hip
    [-0.069, -0.314, 0.022],
    [0.0, -0.119, 0.0],     // spine1
    [0.103, -0.705, 0.014], // left_knee
    [-0.103, -0.705, 0.014],
    [0.0, 0.018, 0.0],       // spine2
    [0.089, -1.110, -0.020], // left_ankle
    [-0.089, -1.110, -0.020],
    [0.0, 0.069, 0.027],    // spine3
    [0.120, -1.167, 0.103], // left_foot
    [-0.120, -1.167, 0.103],
    [0.0, 0.281, -0.033],    // neck
    [0.077, 0.194, -0.018],  // left_collar
    [-0.077, 0.194, -0.018], // right_collar
    [0.0, 0.347, 0.022],     // head
    [0.195, 0.240, -0.020],  // left_shoulder
    [-0.195, 0.240, -0.020],
    [0.457, 0.217, -0.043], // left_elbow
    [-0.457, 0.217, -0.043],
    [0.723, 0.232, -0.047], // left_wrist
    [-0.723, 0.232, -0.047],
    [0.808, 0.218, -0.065], // left_hand
    [-0.808, 0.218, -0.065],
];

/// The world frame of the file's data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SmplFrame {
    /// Z up (AMASS): used as is.
    ZUp,
    /// Y up, Z forward, X left (SMPL's own frame): turned with `world_from_y_up`.
    YUp,
    /// Camera, X right, Y down, Z away (HybrIK): turned with `world_from_camera`.
    CameraYDown,
}

impl SmplFrame {
    fn world_from_file(self) -> UnitQuaternion<f64> {
        match self {
            SmplFrame::ZUp => UnitQuaternion::identity(),
            SmplFrame::YUp => world_from_y_up(),
            SmplFrame::CameraYDown => world_from_camera(),
        }
    }
}

/// Options for the SMPL importers.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SmplOptions {
    /// The data's frame; `None`: Z up for rotations (AMASS), camera Y down for positions.
    pub frame: Option<SmplFrame>,
    /// Frame rate; overrides the file's, and is required when the file has none.
    pub fps: Option<f64>,
}

/// What an SMPL `.npz` held.
#[derive(Debug, Clone, PartialEq)]
pub enum SmplImport {
    Motion(HumanMotion),
    Positions(HumanPositions),
}

impl SmplImport {
    pub fn into_positions(self) -> HumanPositions {
        match self {
            SmplImport::Motion(m) => m.to_positions(),
            SmplImport::Positions(p) => p,
        }
    }
}

/// The forward pitch of the pelvis and torso frames of [`SMPL_NEUTRAL_REST_M`] standing upright
/// (see [`crate::CanonicalMap::rest_tilt_rad`]): SMPL's spine is not straight in its rest pose
/// (pelvis → spine1 leans back, spine3 → neck leans back), so an upright person's frames tilt.
pub(crate) fn rest_tilt_rad() -> [f64; 2] {
    static TILT: std::sync::OnceLock<[f64; 2]> = std::sync::OnceLock::new();
    *TILT.get_or_init(|| {
        let body = world_from_y_up();
        let rest: Vec<[f64; 3]> = SMPL_NEUTRAL_REST_M
            .iter()
            .map(|p| {
                let v = body * Vector3::from(*p);
                [v.x, v.y, v.z]
            })
            .collect();
        let names: Vec<String> = SMPL_JOINTS.iter().map(|s| (*s).to_owned()).collect();
        let map = crate::canon::smpl_joint_map(&names);
        let pose = crate::retarget::human::extract(&rest, &map, 0).expect("the SMPL rest pose has every canonical joint");
        let pitch = |q: UnitQuaternion<f64>| {
            let up = q * Vector3::z();
            up.x.atan2(up.z)
        };
        [pitch(crate::retarget::human::pelvis_frame(&pose)), pitch(crate::retarget::human::torso_frame(&pose))]
    })
}

/// The neutral SMPL skeleton in the crate's rest convention.
pub fn smpl_skeleton() -> Skeleton {
    let body = world_from_y_up();
    Skeleton {
        joints: (0..SMPL_NUM_JOINTS)
            .map(|j| {
                let offset = match SMPL_PARENTS[j] {
                    Some(p) => Vector3::from(SMPL_NEUTRAL_REST_M[j]) - Vector3::from(SMPL_NEUTRAL_REST_M[p]),
                    None => Vector3::zeros(),
                };
                SkelJoint { name: SMPL_JOINTS[j].to_owned(), parent: SMPL_PARENTS[j], offset_m: body * offset }
            })
            .collect(),
    }
}

fn frame_rate(npz: &mut Npz<'_>, opts: &SmplOptions, names: &[&'static str]) -> Result<f64, MotionError> {
    let source = npz.source_name().to_owned();
    let fps = match opts.fps {
        Some(fps) => fps,
        None => match npz.first_of(names)? {
            Some((name, a)) => a
                .scalar()
                .ok_or_else(|| MotionError::array(&source, name, format!("shape {:?}: expected a scalar", a.shape)))?,
            None => {
                return Err(MotionError::invalid(
                    &source,
                    format!("no frame rate (no {}); give SmplOptions::fps", names.join(" or ")),
                ));
            }
        },
    };
    check_fps(&source, fps)?;
    Ok(fps)
}

/// Parses an AMASS-style `.npz` (`poses`, `trans`, frame rate).
pub fn parse_amass_npz(bytes: &[u8], source_name: &str, opts: &SmplOptions) -> Result<HumanMotion, MotionError> {
    let mut npz = Npz::new(bytes, source_name)?;
    amass(&mut npz, source_name, opts)
}

fn amass(npz: &mut Npz<'_>, source_name: &str, opts: &SmplOptions) -> Result<HumanMotion, MotionError> {
    let poses = npz.array("poses")?;
    let width: usize = poses.shape.get(1..).map_or(0, |s| s.iter().product());
    if poses.shape.len() < 2 || width < 72 || !width.is_multiple_of(3) {
        return Err(MotionError::array(source_name, "poses", format!("shape {:?}: expected (N, 72) or wider", poses.shape)));
    }
    let body_joints = if width == 72 { SMPL_NUM_JOINTS } else { 22 };
    let poses = rows(source_name, "poses", &poses, width)?;
    let trans = rows(source_name, "trans", &npz.array("trans")?, 3)?;
    if trans.len() != poses.len() {
        return Err(MotionError::array(
            source_name,
            "trans",
            format!("{} frames, but `poses` has {}", trans.len(), poses.len()),
        ));
    }
    if poses.is_empty() {
        return Err(MotionError::array(source_name, "poses", "no frames"));
    }
    let fps = frame_rate(npz, opts, &["mocap_framerate", "mocap_frame_rate"])?;
    let world = opts.frame.unwrap_or(SmplFrame::ZUp).world_from_file();
    let body = world_from_y_up();
    let body_inv = body.inverse();
    let pelvis_rest = Vector3::from(SMPL_NEUTRAL_REST_M[0]);
    let frames = poses
        .iter()
        .zip(&trans)
        .map(|(pose, t)| {
            let mut local_rot = vec![UnitQuaternion::identity(); SMPL_NUM_JOINTS];
            for (j, slot) in local_rot.iter_mut().enumerate().take(body_joints) {
                let q = from_rotation_vector(&Vector3::new(pose[3 * j], pose[3 * j + 1], pose[3 * j + 2]));
                *slot = if j == 0 { world * q * body_inv } else { conjugate(&body, &q) };
            }
            HumanFrame { root_pos_m: world * (Vector3::new(t[0], t[1], t[2]) + pelvis_rest), local_rot, joint_offset_m: Vec::new() }
        })
        .collect();
    Ok(HumanMotion { name: clip_name(source_name), fps, format: SourceFormat::Smpl, skeleton: smpl_skeleton(), frames })
}

/// Parses a HybrIK-style `.npz` of SMPL-24 joint positions.
pub fn parse_hybrik_npz(bytes: &[u8], source_name: &str, opts: &SmplOptions) -> Result<HumanPositions, MotionError> {
    let mut npz = Npz::new(bytes, source_name)?;
    hybrik(&mut npz, source_name, opts)
}

const POSITION_ARRAYS: [&str; 3] = ["joints", "joints3d", "pred_xyz_jts"];

fn hybrik(npz: &mut Npz<'_>, source_name: &str, opts: &SmplOptions) -> Result<HumanPositions, MotionError> {
    let (name, joints) = npz.first_of(&POSITION_ARRAYS)?.ok_or_else(|| {
        MotionError::invalid(source_name, format!("no joint positions (no {})", POSITION_ARRAYS.join(", ")))
    })?;
    let width: usize = joints.shape.get(1..).map_or(0, |s| s.iter().product());
    let shape_ok = match joints.shape.as_slice() {
        [_, j, 3] => *j >= SMPL_NUM_JOINTS,
        [_, w] => *w >= 3 * SMPL_NUM_JOINTS && w.is_multiple_of(3),
        _ => false,
    };
    if !shape_ok {
        return Err(MotionError::array(source_name, name, format!("shape {:?}: expected (N, J, 3) with J ≥ 24", joints.shape)));
    }
    let joints = rows(source_name, name, &joints, width)?;
    if joints.is_empty() {
        return Err(MotionError::array(source_name, name, "no frames"));
    }
    let root = match npz.first_of(&["root_trans", "transl"])? {
        Some((root_name, a)) => {
            let r = rows(source_name, root_name, &a, 3)?;
            if r.len() != joints.len() {
                return Err(MotionError::array(
                    source_name,
                    root_name,
                    format!("{} frames, but `{name}` has {}", r.len(), joints.len()),
                ));
            }
            Some(r)
        }
        None => None,
    };
    let fps = frame_rate(npz, opts, &["fps", "mocap_framerate", "mocap_frame_rate"])?;
    let world = opts.frame.unwrap_or(SmplFrame::CameraYDown).world_from_file();
    let positions_m = joints
        .iter()
        .enumerate()
        .map(|(f, row)| {
            let offset = root.as_ref().and_then(|r| r.get(f)).map_or_else(Vector3::zeros, |t| Vector3::new(t[0], t[1], t[2]));
            (0..SMPL_NUM_JOINTS)
                .map(|j| {
                    let p = world * (Vector3::new(row[3 * j], row[3 * j + 1], row[3 * j + 2]) + offset);
                    [p.x, p.y, p.z]
                })
                .collect()
        })
        .collect();
    Ok(HumanPositions {
        name: clip_name(source_name),
        fps,
        format: SourceFormat::Smpl,
        joint_names: SMPL_JOINTS.iter().map(|s| (*s).to_owned()).collect(),
        parents: SMPL_PARENTS.to_vec(),
        positions_m,
    })
}

/// Parses either layout: `poses` → [`SmplImport::Motion`], joint positions →
/// [`SmplImport::Positions`].
pub fn parse_smpl_npz(bytes: &[u8], source_name: &str, opts: &SmplOptions) -> Result<SmplImport, MotionError> {
    let mut npz = Npz::new(bytes, source_name)?;
    if npz.contains("poses") {
        return amass(&mut npz, source_name, opts).map(SmplImport::Motion);
    }
    if POSITION_ARRAYS.iter().any(|n| npz.contains(n)) {
        return hybrik(&mut npz, source_name, opts).map(SmplImport::Positions);
    }
    Err(MotionError::invalid(
        source_name,
        format!("neither `poses` nor joint positions ({}); arrays: {}", POSITION_ARRAYS.join(", "), npz.names().join(", ")),
    ))
}

#[cfg(test)]
#[path = "smpl_tests.rs"]
mod tests;
