//! Rotation helpers and the fixed frame changes from source conventions to the crate's world
//! convention: metres, **Z up, X forward, Y left** (right-handed).
//!
//! A frame change `world_from_src` is a proper rotation (never a mirror). It maps a source
//! vector as `v_world = world_from_src * v_src` and a source rotation by conjugation,
//! `q_world = world_from_src * q_src * world_from_src⁻¹`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// A coordinate axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    /// The unit vector along the axis.
    pub fn unit(self) -> Vector3<f64> {
        match self {
            Axis::X => Vector3::x(),
            Axis::Y => Vector3::y(),
            Axis::Z => Vector3::z(),
        }
    }

    /// Parses `x`, `X`.
    pub fn from_char(c: char) -> Option<Self> {
        match c.to_ascii_lowercase() {
            'x' => Some(Axis::X),
            'y' => Some(Axis::Y),
            'z' => Some(Axis::Z),
            _ => None,
        }
    }

    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// A rotation of `angle_rad` about a coordinate axis.
pub fn axis_rotation(axis: Axis, angle_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_unchecked(axis.unit()), angle_rad)
}

/// Composes axis rotations listed outermost first (BVH channel order, "intrinsic"):
/// `[(Z, a), (X, b), (Y, c)]` gives `Rz(a) · Rx(b) · Ry(c)`. The same product read right to left
/// is the fixed-axes ("extrinsic") order: the ASF `dof rx ry rz` / `axis XYZ` convention
/// (X applied first, about fixed axes) is `Rz · Ry · Rx`, i.e. this function with the list
/// reversed.
pub fn compose_intrinsic(rotations: impl IntoIterator<Item = (Axis, f64)>) -> UnitQuaternion<f64> {
    rotations
        .into_iter()
        .fold(UnitQuaternion::identity(), |acc, (axis, angle)| acc * axis_rotation(axis, angle))
}

/// Composes axis rotations in application order about fixed axes ("extrinsic"):
/// `[(X, a), (Y, b), (Z, c)]` gives `Rz(c) · Ry(b) · Rx(a)` (the ASF/AMC convention).
pub fn compose_extrinsic(rotations: impl IntoIterator<Item = (Axis, f64)>) -> UnitQuaternion<f64> {
    rotations
        .into_iter()
        .fold(UnitQuaternion::identity(), |acc, (axis, angle)| axis_rotation(axis, angle) * acc)
}

fn from_rows(rows: [[f64; 3]; 3]) -> UnitQuaternion<f64> {
    let m = Matrix3::new(
        rows[0][0], rows[0][1], rows[0][2], //
        rows[1][0], rows[1][1], rows[1][2], //
        rows[2][0], rows[2][1], rows[2][2],
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// "Y up, Z forward, X left" (CMU ASF/AMC, the BVH convention, the SMPL body frame) → world:
/// `(x, y, z) ↦ (z, x, y)`, a 120° turn about (1, 1, 1).
pub fn world_from_y_up() -> UnitQuaternion<f64> {
    from_rows([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
}

/// DeepMimic's "Y up, X forward, Z right" → world: `(x, y, z) ↦ (x, -z, y)`, +90° about X.
pub fn world_from_deepmimic() -> UnitQuaternion<f64> {
    from_rows([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
}

/// A camera frame (X right, Y down, Z away from the camera; HybrIK, OpenCV), taking the subject
/// as facing the camera: `(x, y, z) ↦ (-z, x, -y)` (forward = towards the camera).
pub fn world_from_camera() -> UnitQuaternion<f64> {
    from_rows([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
}

/// WebXR's "X right, Y up, Z backward" (a `local-floor` reference space, the devices' own
/// axes) → world: `(x, y, z) ↦ (−z, −x, y)`.
pub fn world_from_webxr() -> UnitQuaternion<f64> {
    from_rows([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
}

/// `frame * q * frame⁻¹`: a rotation expressed in another frame.
pub fn conjugate(frame: &UnitQuaternion<f64>, q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    frame * q * frame.inverse()
}

/// A rotation from an axis-angle (rotation) vector, radians; zero gives identity.
pub fn from_rotation_vector(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*v)
}

/// A unit quaternion from `[w, x, y, z]`, normalised; `None` when the norm is not within
/// `tolerance` of 1 (or not finite).
pub fn quat_from_wxyz(q: [f64; 4], tolerance: f64) -> Option<UnitQuaternion<f64>> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > tolerance {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])))
}

/// `[w, x, y, z]` of a unit quaternion.
pub fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
        (a - b).norm() < 1e-12
    }

    #[test]
    fn frame_changes_are_proper_rotations_with_the_documented_mapping() {
        let v = Vector3::new(1.0, 2.0, 3.0);
        assert!(close(&(world_from_y_up() * v), &Vector3::new(3.0, 1.0, 2.0)));
        assert!(close(&(world_from_deepmimic() * v), &Vector3::new(1.0, -3.0, 2.0)));
        assert!(close(&(world_from_camera() * v), &Vector3::new(-3.0, 1.0, -2.0)));
    }

    #[test]
    fn extrinsic_is_intrinsic_reversed() {
        let angles = [(Axis::X, 0.3), (Axis::Y, -1.1), (Axis::Z, 2.0)];
        let e = compose_extrinsic(angles);
        let i = compose_intrinsic(angles.iter().rev().copied());
        assert!(e.angle_to(&i) < 1e-12);
        let expected = axis_rotation(Axis::Z, 2.0) * axis_rotation(Axis::Y, -1.1) * axis_rotation(Axis::X, 0.3);
        assert!(e.angle_to(&expected) < 1e-12);
    }

    #[test]
    fn quaternion_norm_is_checked() {
        assert!(quat_from_wxyz([1.0, 0.0, 0.0, 0.0], 1e-3).is_some());
        assert!(quat_from_wxyz([0.0, 0.0, 0.0, 0.0], 1e-3).is_none());
        assert!(quat_from_wxyz([f64::NAN, 0.0, 0.0, 0.0], 1e-3).is_none());
        assert!(quat_from_wxyz([1.1, 0.0, 0.0, 0.0], 1e-3).is_none());
    }
}
