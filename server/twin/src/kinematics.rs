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
