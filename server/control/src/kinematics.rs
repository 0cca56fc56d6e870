//! Forward kinematics of the prepared model (f64), for references, keypoints and drawing.

use nalgebra::{Isometry3, Unit, UnitQuaternion};

use crate::model::G1Model;

/// Joint-space configuration → world poses of every body.
pub struct Kinematics<'m> {
    model: &'m G1Model,
    world_from_body: Vec<Isometry3<f64>>,
}

impl<'m> Kinematics<'m> {
    pub fn new(model: &'m G1Model) -> Self {
        Self { model, world_from_body: vec![Isometry3::identity(); model.bodies.len()] }
    }

    /// Computes all body poses. `q_rad[i]` is the angle of `model.joints[i]`.
    pub fn update(&mut self, world_from_root: &Isometry3<f64>, q_rad: &[f64]) {
        self.world_from_body[0] = *world_from_root;
        for (i, j) in self.model.joints.iter().enumerate() {
            let q = q_rad.get(i).copied().unwrap_or(0.0);
            let rot = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(j.axis), q);
            self.world_from_body[j.child_body] =
                self.world_from_body[j.parent_body] * j.parent_from_joint * Isometry3::from_parts(Default::default(), rot);
        }
    }

    pub fn body_poses(&self) -> &[Isometry3<f64>] {
        &self.world_from_body
    }

    /// World pose of any original URDF link (merged ones included).
    pub fn frame(&self, name: &str) -> Option<Isometry3<f64>> {
        let (body, body_from_link) = self.model.frames.get(name)?;
        Some(self.world_from_body[*body] * body_from_link)
    }
}

/// Yaw of a frame's x axis (its heading), radians. When x points straight up or down the z
/// axis (pointing forward or back) gives the heading instead.
pub fn heading_yaw(q: &UnitQuaternion<f64>) -> f64 {
    let x = q * nalgebra::Vector3::x();
    if x.x.hypot(x.y) > 1e-6 {
        x.y.atan2(x.x)
    } else {
        let z = q * nalgebra::Vector3::z();
        let s = if x.z > 0.0 { -1.0 } else { 1.0 };
        (s * z.y).atan2(s * z.x)
    }
}

/// The robot's own key-body positions in the layout of a reference frame's keypoints: each of
/// [`exbody_schema::KEY_BODIES`] relative to the base, in the heading (yaw-only) frame, from the
/// measured joint angles and base pose. Feeds the policies' key-body terms.
pub struct KeypointFk {
    model: std::sync::Arc<G1Model>,
    /// Model joint index of each ExBody2 joint.
    joint_of_action: Vec<Option<usize>>,
}

impl KeypointFk {
    /// Fails when a key body is not a link of the model.
    pub fn new(model: std::sync::Arc<G1Model>) -> Result<Self, crate::TwinError> {
        if let Some(missing) = exbody_schema::KEY_BODIES.iter().find(|k| !model.frames.contains_key(**k)) {
            return Err(crate::TwinError::Model(format!("key body `{missing}` is not a link of the model")));
        }
        let joint_of_action = exbody_schema::EXBODY2_JOINTS.iter().map(|n| model.joint_index(n)).collect();
        Ok(Self { model, joint_of_action })
    }

    /// Writes the 12 × 3 local key-body positions (m) for the state in `sensors`.
    pub fn compute(&self, sensors: &crate::Sensors, out: &mut [f64; 3 * exbody_schema::NUM_KEY_BODIES]) {
        let mut q = vec![0.0; self.model.joints.len()];
        for (i, j) in self.joint_of_action.iter().enumerate() {
            if let Some(j) = j {
                q[*j] = sensors.joint_pos_rad[i];
            }
        }
        let [w, x, y, z] = sensors.base_quat_wxyz;
        let rot = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z));
        let p = sensors.base_pos_m;
        let base = Isometry3::from_parts(nalgebra::Translation3::new(p[0], p[1], p[2]), rot);
        let mut fk = Kinematics::new(&self.model);
        fk.update(&base, &q);
        let heading_inv = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), heading_yaw(&rot)).inverse();
        for (k, name) in exbody_schema::KEY_BODIES.iter().enumerate() {
            let world = fk.frame(name).map_or(base.translation.vector, |f| f.translation.vector);
            let local = heading_inv * (world - base.translation.vector);
            out[3 * k..3 * k + 3].copy_from_slice(local.as_slice());
        }
    }
}
