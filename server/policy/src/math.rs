//! Small rotation helpers on plain arrays (quaternions `[w, x, y, z]`), f64.

pub type Quat = [f64; 4];
pub type Vec3 = [f64; 3];

pub const IDENTITY: Quat = [1.0, 0.0, 0.0, 0.0];

pub fn normalize(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 0.0 && n.is_finite() { [q[0] / n, q[1] / n, q[2] / n, q[3] / n] } else { IDENTITY }
}

/// Hamilton product `a ⊗ b` (apply `b` first, then `a`).
pub fn mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

pub fn conj(q: Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

pub fn from_axis_angle(axis: Vec3, angle_rad: f64) -> Quat {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    if n == 0.0 || !n.is_finite() {
        return IDENTITY;
    }
    let (s, c) = (0.5 * angle_rad).sin_cos();
    [c, s * axis[0] / n, s * axis[1] / n, s * axis[2] / n]
}

pub fn from_yaw(yaw_rad: f64) -> Quat {
    from_axis_angle([0.0, 0.0, 1.0], yaw_rad)
}

/// Rotation matrix of a unit quaternion, row-major.
pub fn matrix(q: Quat) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// `R(q) v`: a vector of the frame of `q` in the world.
pub fn rotate(q: Quat, v: Vec3) -> Vec3 {
    let m = matrix(q);
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// `R(q)ᵀ v`: a world vector in the frame of `q`.
pub fn rotate_inv(q: Quat, v: Vec3) -> Vec3 {
    let m = matrix(q);
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// Roll, pitch, yaw with `R = Rz(yaw) Ry(pitch) Rx(roll)` (the convention of the twin's
/// `Sensors::roll_pitch_yaw_rad`, nalgebra's `euler_angles`).
pub fn roll_pitch_yaw(q: Quat) -> Vec3 {
    let m = matrix(q);
    let sp = (-m[2][0]).clamp(-1.0, 1.0);
    if sp.abs() < 1.0 - 1e-12 {
        [m[2][1].atan2(m[2][2]), sp.asin(), m[1][0].atan2(m[0][0])]
    } else {
        // Gimbal lock: put all of the remaining rotation in yaw.
        [0.0, sp.asin(), (-m[0][1]).atan2(m[1][1])]
    }
}

pub fn yaw(q: Quat) -> f64 {
    let m = matrix(q);
    m[1][0].atan2(m[0][0])
}
