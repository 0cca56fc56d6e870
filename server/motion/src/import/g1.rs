//! G1 robot-space motion: already retargeted clips, 29 joints in URDF order ([`G1_JOINTS`]).
//!
//! LAFAN1-G1 CSV (→ [`parse_g1_csv`]): no header, one frame per line, 36 comma-separated
//! values `x y z qx qy qz qw` (pelvis position in metres, world Z up; pelvis orientation,
//! quaternion **x y z w**) then the 29 joint angles in radians. The rate is not stored: LAFAN1
//! retargets are 30 fps ([`LAFAN1_G1_FPS`]).
//!
//! BeyondMimic / holosoma-style `.npz` (→ [`parse_g1_npz`]):
//! - `joint_pos` `(N, 29)`, radians, URDF order (required);
//! - root: `body_pos_w` `(N, B, 3)` and `body_quat_w` `(N, B, 4)` (**w x y z**), body 0 being
//!   the pelvis; else `root_pos` `(N, 3)` and `root_quat` `(N, 4)` (**w x y z**);
//! - `fps`: a scalar (or a one-element array); when absent, the `fps` argument is used.
//!
//! Other arrays (`joint_vel`, `body_lin_vel_w`, ...) are ignored. Quaternions must be of unit
//! norm within 1e-2 and are normalised.

use super::npy::{Npz, rows};
use super::{check_fps, clip_name, number};
use crate::MotionError;
use crate::robot::{G1_JOINTS, G1_NUM_JOINTS, RobotMotion};
use crate::rot::{quat_from_wxyz, wxyz};

/// The frame rate of the LAFAN1 G1 retargets.
pub const LAFAN1_G1_FPS: f64 = 30.0;

const QUAT_NORM_TOLERANCE: f64 = 1e-2;

const CSV_WIDTH: usize = 7 + G1_NUM_JOINTS;

/// Parses a LAFAN1-G1 CSV. `fps` is the clip's rate ([`LAFAN1_G1_FPS`] for LAFAN1).
pub fn parse_g1_csv(text: &str, source_name: &str, fps: f64) -> Result<RobotMotion, MotionError> {
    check_fps(source_name, fps)?;
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }
    let mut m = RobotMotion {
        name: clip_name(source_name),
        fps,
        root_pos_m: Vec::new(),
        root_quat_wxyz: Vec::new(),
        joint_pos_rad: Vec::new(),
    };
    let mut v = [0.0; CSV_WIDTH];
    for (i, line) in text.lines().enumerate() {
        let err = |msg: String| MotionError::line(source_name, i + 1, msg);
        if line.trim().is_empty() {
            continue;
        }
        let mut n = 0;
        for field in line.split(',') {
            let x = number(field.trim()).map_err(|e| err(format!("column {}: {e}", n + 1)))?;
            if n < CSV_WIDTH {
                v[n] = x;
            }
            n += 1;
        }
        if n != CSV_WIDTH {
            return Err(err(format!(
                "expected {CSV_WIDTH} values (x y z qx qy qz qw + {G1_NUM_JOINTS} joints), got {n}"
            )));
        }
        let q = quat_from_wxyz([v[6], v[3], v[4], v[5]], QUAT_NORM_TOLERANCE)
            .ok_or_else(|| err(format!("root quaternion (x y z w) {:?} is not of unit norm", &v[3..7])))?;
        m.root_pos_m.push([v[0], v[1], v[2]]);
        m.root_quat_wxyz.push(wxyz(&q));
        let mut q_rad = [0.0; G1_NUM_JOINTS];
        q_rad.copy_from_slice(&v[7..]);
        m.joint_pos_rad.push(q_rad);
    }
    Ok(m)
}

/// Parses a BeyondMimic / holosoma-style `.npz`; `fps` is used when the file has no `fps`.
pub fn parse_g1_npz(bytes: &[u8], source_name: &str, fps: Option<f64>) -> Result<RobotMotion, MotionError> {
    let mut npz = Npz::new(bytes, source_name)?;
    let joint_pos = npz.array("joint_pos")?;
    if joint_pos.shape.len() != 2 {
        return Err(MotionError::array(
            source_name,
            "joint_pos",
            format!("shape {:?}: expected (N, {G1_NUM_JOINTS}) in the order {} ... {}", joint_pos.shape, G1_JOINTS[0], G1_JOINTS[28]),
        ));
    }
    let joint_rows = rows(source_name, "joint_pos", &joint_pos, G1_NUM_JOINTS)?;
    let n = joint_rows.len();
    if n == 0 {
        return Err(MotionError::array(source_name, "joint_pos", "no frames"));
    }
    let frames_match = |name: &str, count: usize| -> Result<(), MotionError> {
        if count == n {
            Ok(())
        } else {
            Err(MotionError::array(source_name, name, format!("{count} frames, but `joint_pos` has {n}")))
        }
    };

    // Root: body 0 of the body arrays, or explicit root arrays.
    let (pos_name, quat_name, pos, quat) = match (npz.get("body_pos_w")?, npz.get("body_quat_w")?) {
        (Some(bp), Some(bq)) => {
            let first_body = |name: &str, a: &super::npy::NpyArray, width: usize| -> Result<Vec<Vec<f64>>, MotionError> {
                match a.shape.as_slice() {
                    [_, bodies, w] if *bodies >= 1 && *w == width => {
                        let all = rows(source_name, name, a, bodies * width)?;
                        Ok(all.into_iter().map(|r| r[..width].to_vec()).collect())
                    }
                    _ => Err(MotionError::array(source_name, name, format!("shape {:?}: expected (N, bodies, {width})", a.shape))),
                }
            };
            ("body_pos_w", "body_quat_w", first_body("body_pos_w", &bp, 3)?, first_body("body_quat_w", &bq, 4)?)
        }
        (Some(_), None) | (None, Some(_)) => {
            return Err(MotionError::invalid(source_name, "body_pos_w and body_quat_w must come together"));
        }
        (None, None) => match (npz.get("root_pos")?, npz.get("root_quat")?) {
            (Some(rp), Some(rq)) => {
                ("root_pos", "root_quat", rows(source_name, "root_pos", &rp, 3)?, rows(source_name, "root_quat", &rq, 4)?)
            }
            _ => {
                return Err(MotionError::invalid(
                    source_name,
                    format!("no root pose: expected body_pos_w + body_quat_w or root_pos + root_quat (arrays: {})", npz.names().join(", ")),
                ));
            }
        },
    };
    frames_match(pos_name, pos.len())?;
    frames_match(quat_name, quat.len())?;

    let fps = match npz.get("fps")? {
        Some(a) => a
            .scalar()
            .ok_or_else(|| MotionError::array(source_name, "fps", format!("shape {:?}: expected a scalar", a.shape)))?,
        None => fps.ok_or_else(|| MotionError::invalid(source_name, "no `fps` array and no frame rate given"))?,
    };
    check_fps(source_name, fps)?;

    let mut root_quat_wxyz = Vec::with_capacity(n);
    for (f, q) in quat.iter().enumerate() {
        let q = quat_from_wxyz([q[0], q[1], q[2], q[3]], QUAT_NORM_TOLERANCE).ok_or_else(|| {
            MotionError::array(source_name, quat_name, format!("frame {f}: quaternion {q:?} is not of unit norm"))
        })?;
        root_quat_wxyz.push(wxyz(&q));
    }
    Ok(RobotMotion {
        name: clip_name(source_name),
        fps,
        root_pos_m: pos.iter().map(|p| [p[0], p[1], p[2]]).collect(),
        root_quat_wxyz,
        joint_pos_rad: joint_rows
            .iter()
            .map(|r| {
                let mut q = [0.0; G1_NUM_JOINTS];
                q.copy_from_slice(r);
                q
            })
            .collect(),
    })
}

#[cfg(test)]
#[path = "g1_tests.rs"]
mod tests;
