//! Robot-space motion for the Unitree G1 (29 DoF), and its 23-joint ExBody2 view.

use exbody_schema::ACTION_DIM;

pub const G1_NUM_JOINTS: usize = 29;

/// The 29 joints of the G1 URDF in its joint order (defined once, in the schema).
pub const G1_JOINTS: [&str; G1_NUM_JOINTS] = exbody_schema::G1_JOINTS_29;

/// For each joint of [`exbody_schema::EXBODY2_JOINTS`], its index in [`G1_JOINTS`] (the
/// wrists are dropped). A test checks the names.
pub const EXBODY2_FROM_G1: [usize; ACTION_DIM] =
    [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 22, 23, 24, 25];

/// A G1 motion: per frame the floating base pose and the 29 joint angles.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotMotion {
    pub name: String,
    pub fps: f64,
    /// Pelvis (floating base) position, world frame (Z up).
    pub root_pos_m: Vec<[f64; 3]>,
    /// Pelvis orientation, world-from-pelvis, unit quaternion (w, x, y, z).
    pub root_quat_wxyz: Vec<[f64; 4]>,
    /// Joint angles in [`G1_JOINTS`] order.
    pub joint_pos_rad: Vec<[f64; G1_NUM_JOINTS]>,
}

impl RobotMotion {
    pub fn num_frames(&self) -> usize {
        self.joint_pos_rad.len()
    }

    pub fn duration_secs(&self) -> f64 {
        if self.fps > 0.0 { self.num_frames() as f64 / self.fps } else { 0.0 }
    }

    /// The 23 ExBody2 joints of every frame ([`exbody_schema::EXBODY2_JOINTS`] order).
    pub fn exbody_joint_pos_rad(&self) -> Vec<[f64; ACTION_DIM]> {
        self.joint_pos_rad.iter().map(exbody_from_g1).collect()
    }
}

/// The 23 ExBody2 joints of one 29-joint G1 vector.
pub fn exbody_from_g1(q: &[f64; G1_NUM_JOINTS]) -> [f64; ACTION_DIM] {
    EXBODY2_FROM_G1.map(|i| q[i])
}

#[cfg(test)]
mod tests {
    use super::*;
    use exbody_schema::EXBODY2_JOINTS;

    #[test]
    fn exbody_joints_are_the_g1_joints_without_wrists() {
        for (k, name) in EXBODY2_JOINTS.iter().enumerate() {
            assert_eq!(G1_JOINTS[EXBODY2_FROM_G1[k]], *name);
        }
        let dropped: Vec<&str> =
            (0..G1_NUM_JOINTS).filter(|i| !EXBODY2_FROM_G1.contains(i)).map(|i| G1_JOINTS[i]).collect();
        assert_eq!(dropped.len(), 6);
        assert!(dropped.iter().all(|n| n.contains("wrist")), "{dropped:?}");
    }

    #[test]
    fn exbody_view_selects_values() {
        let mut q = [0.0; G1_NUM_JOINTS];
        for (i, v) in q.iter_mut().enumerate() {
            *v = i as f64;
        }
        let m = RobotMotion {
            name: "t".into(),
            fps: 30.0,
            root_pos_m: vec![[0.0; 3]],
            root_quat_wxyz: vec![[1.0, 0.0, 0.0, 0.0]],
            joint_pos_rad: vec![q],
        };
        let e = m.exbody_joint_pos_rad();
        assert_eq!(e[0][19], 22.0);
        assert_eq!(e[0][22], 25.0);
    }
}
