//! Whole-body IK: damped least squares (Levenberg–Marquardt) on the floating base and the 23
//! joints, with the analytic Jacobian of the kinematic tree.
//!
//! Unknowns (29): pelvis translation (3), pelvis rotation increment in the world frame (3,
//! applied as `exp(δ) · R`), joint angles (23). For a point `p` on a body, the Jacobian column
//! of a revolute joint with world axis `a` through `o` is `a × (p − o)`, of the base rotation
//! about world axis `e_i` is `e_i × (p − p_root)`, of the base translation the identity; for a
//! direction `v` fixed in a body the columns are `a × v` and `e_i × v`. Each iteration solves
//! `(JᵀWJ + λI) δ = −JᵀWr`, takes the step if the cost drops (then λ shrinks) and otherwise
//! retries with a larger λ. Joint limits are kept by projection: after every step each angle
//! is clamped into its range, so every returned solution is within limits.

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};

use exbody_schema::{ACTION_DIM, NUM_KEY_BODIES};

use super::model::{FkState, RobotModel, key};
use super::targets::FrameTargets;
use super::{IkConfig, IkWeights};

/// Number of unknowns.
pub const DOF: usize = 6 + ACTION_DIM;

type Hessian = SMatrix<f64, DOF, DOF>;
type Gradient = SVector<f64, DOF>;

/// A G1 configuration: floating base plus joints.
#[derive(Debug, Clone, PartialEq)]
pub struct IkState {
    pub root_pos_m: Vector3<f64>,
    pub root_rot: UnitQuaternion<f64>,
    pub q_rad: [f64; ACTION_DIM],
}

impl IkState {
    pub fn root_pose(&self) -> nalgebra::Isometry3<f64> {
        nalgebra::Isometry3::from_parts(self.root_pos_m.into(), self.root_rot)
    }
}

/// What one solve did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct IkStats {
    /// Accepted steps.
    pub iterations: usize,
    /// Weighted squared residual at the end.
    pub cost: f64,
}

struct Normal {
    h: Hessian,
    g: Gradient,
    cost: f64,
}

/// Jacobian columns of one 3-row residual block: (unknown index, column).
struct Columns {
    cols: [(usize, Vector3<f64>); DOF],
    len: usize,
}

impl Columns {
    fn new() -> Self {
        Self { cols: [(0, Vector3::zeros()); DOF], len: 0 }
    }

    fn push(&mut self, i: usize, c: Vector3<f64>) {
        self.cols[self.len] = (i, c);
        self.len += 1;
    }

    fn as_slice(&self) -> &[(usize, Vector3<f64>)] {
        &self.cols[..self.len]
    }
}

impl Normal {
    fn zero() -> Self {
        Self { h: Hessian::zeros(), g: Gradient::zeros(), cost: 0.0 }
    }

    fn add(&mut self, cols: &[(usize, Vector3<f64>)], r: &Vector3<f64>, w: f64) {
        self.cost += w * r.norm_squared();
        for (a, (ia, ca)) in cols.iter().enumerate() {
            self.g[*ia] += w * ca.dot(r);
            for (ib, cb) in &cols[a..] {
                let v = w * ca.dot(cb);
                self.h[(*ia, *ib)] += v;
                if ia != ib {
                    self.h[(*ib, *ia)] += v;
                }
            }
        }
    }

    /// One scalar residual `r` with Jacobian row `row`.
    fn add_row(&mut self, row: &Gradient, r: f64, w: f64) {
        self.cost += w * r * r;
        self.g += row * (w * r);
        self.h += row * row.transpose() * w;
    }

    /// One row: component `axis` of a 3-row block.
    fn add_axis(&mut self, cols: &[(usize, Vector3<f64>)], axis: usize, r: f64, w: f64) {
        self.cost += w * r * r;
        for (a, (ia, ca)) in cols.iter().enumerate() {
            self.g[*ia] += w * ca[axis] * r;
            for (ib, cb) in &cols[a..] {
                let v = w * ca[axis] * cb[axis];
                self.h[(*ia, *ib)] += v;
                if ia != ib {
                    self.h[(*ib, *ia)] += v;
                }
            }
        }
    }
}

/// A limb for restarts: its joints (ExBody2 indices), the key bodies it places, seed angles.
struct Limb {
    joints: [usize; 4],
    distal: [usize; 2],
    /// Right limbs mirror the left seeds: roll and yaw change sign.
    right: bool,
    seeds: &'static [[f64; 4]],
}

impl Limb {
    fn mirror_sign(&self, joint: usize) -> f64 {
        let roll_or_yaw = matches!(joint, 16 | 17 | 20 | 21);
        if self.right && roll_or_yaw { -1.0 } else { 1.0 }
    }
}

/// Left arm seeds (shoulder pitch, roll, yaw, elbow): hanging, forward, up, sideways, sideways
/// and up, across the body.
const ARM_SEEDS: [[f64; 4]; 6] = [
    [0.0, 0.1, 0.0, 1.2],
    [-1.5, 0.1, 0.0, 1.2],
    [-2.8, 0.2, 0.0, 1.2],
    [0.0, 1.5, 0.0, 1.2],
    [-1.5, 1.4, 1.5, 0.5],
    [-1.2, -0.5, -1.0, 0.3],
];

const LIMBS: [Limb; 2] = [
    Limb { joints: [15, 16, 17, 18], distal: [key::LEFT_ELBOW, key::LEFT_HAND], right: false, seeds: &ARM_SEEDS },
    Limb { joints: [19, 20, 21, 22], distal: [key::RIGHT_ELBOW, key::RIGHT_HAND], right: true, seeds: &ARM_SEEDS },
];

/// The IK solver for one model and weight set; keeps its scratch state between frames.
#[derive(Debug, Clone)]
pub struct Solver {
    weights: IkWeights,
    config: IkConfig,
    ground: bool,
    default_q: [f64; ACTION_DIM],
    fk: FkState,
    /// Frames each limb waits before restarts are tried again (after restarts that failed).
    cooldown: [usize; 2],
    /// Restarts tried so far (seeds solved from), for tests and diagnostics.
    pub(crate) restarts_tried: u64,
    /// Scratch: the clearance shapes in the world (arm sphere centres, trunk capsule ends).
    clearance_world: (Vec<Vector3<f64>>, Vec<(Vector3<f64>, Vector3<f64>)>),
}

/// The point of the segment `a`-`b` closest to `p`.
fn closest_on_segment(a: &Vector3<f64>, b: &Vector3<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    let ab = b - a;
    let t = if ab.norm_squared() > 1e-12 { ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0) } else { 0.0 };
    a + ab * t
}

/// Frames without restarts for a limb after its restarts did not help.
const RESTART_COOLDOWN_FRAMES: usize = 10;

fn point_columns(model: &RobotModel, fk: &FkState, body: usize, p: &Vector3<f64>, out: &mut Columns) {
    out.len = 0;
    let root = fk.world_from_body[0].translation.vector;
    let arm = p - root;
    for i in 0..3 {
        out.push(i, Vector3::ith(i, 1.0));
    }
    for i in 0..3 {
        out.push(3 + i, Vector3::<f64>::ith(i, 1.0).cross(&arm));
    }
    let mut mask = model.ancestors[body];
    while mask != 0 {
        let j = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        out.push(6 + j, fk.joint_axis_world[j].cross(&(p - fk.joint_origin_world[j])));
    }
}

fn vector_columns(model: &RobotModel, fk: &FkState, body: usize, v: &Vector3<f64>, out: &mut Columns) {
    out.len = 0;
    for i in 0..3 {
        out.push(3 + i, Vector3::<f64>::ith(i, 1.0).cross(v));
    }
    let mut mask = model.ancestors[body];
    while mask != 0 {
        let j = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        out.push(6 + j, fk.joint_axis_world[j].cross(v));
    }
}

impl Solver {
    /// `default_q` is the posture prior (and the first frame's start).
    pub fn new(
        model: &RobotModel,
        weights: IkWeights,
        config: IkConfig,
        ground: bool,
        default_q: [f64; ACTION_DIM],
    ) -> Self {
        let mut default_q = default_q;
        model.clamp(&mut default_q);
        Self { weights, config, ground, default_q, fk: FkState::default(), cooldown: [0; 2], restarts_tried: 0, clearance_world: Default::default() }
    }

    pub fn default_q(&self) -> [f64; ACTION_DIM] {
        self.default_q
    }

    /// A start for the first frame: the targets' root pose and the default joints.
    pub(crate) fn initial_state(&self, t: &FrameTargets) -> IkState {
        IkState { root_pos_m: t.root_pos, root_rot: t.pelvis_rot, q_rad: self.default_q }
    }

    /// Forward kinematics, residuals and (normal equations of) the Jacobian at `s`.
    fn assemble(&mut self, model: &RobotModel, s: &IkState, t: &FrameTargets, q_prev: &[f64; ACTION_DIM]) -> Normal {
        let w = &self.weights;
        model.forward(&s.root_pose(), &s.q_rad, &mut self.fk);
        let fk = &self.fk;
        let mut n = Normal::zero();
        let mut cols = Columns::new();

        for k in 0..NUM_KEY_BODIES {
            let p = fk.key_position(model, k);
            let weight = match k {
                key::LEFT_HAND | key::RIGHT_HAND => w.hand,
                _ => w.key_body,
            };
            point_columns(model, fk, model.key_bodies[k].0, &p, &mut cols);
            let r = p - t.key[k];
            n.add(cols.as_slice(), &r, weight);
            if let Some(side) = key::ANKLES.iter().position(|a| *a == k) {
                // A held foot: its ankle stays put horizontally.
                let hold = t.stance[side] * w.contact_ankle;
                if hold > 0.0 {
                    n.add_axis(cols.as_slice(), 0, r.x, hold);
                    n.add_axis(cols.as_slice(), 1, r.y, hold);
                }
            }
        }

        let root = fk.world_from_body[0].translation.vector;
        point_columns(model, fk, 0, &root, &mut cols);
        n.add(cols.as_slice(), &(root - t.root_pos), w.root_pos);

        for (body, target, weight) in [(0, &t.pelvis_rot, w.pelvis_rot), (model.torso_body, &t.torso_rot, w.torso_rot)]
        {
            let rot = fk.world_from_body[body].rotation;
            for axis in [Vector3::x(), Vector3::z()] {
                let v = rot * axis;
                vector_columns(model, fk, body, &v, &mut cols);
                n.add(cols.as_slice(), &(v - target * axis), weight);
            }
        }

        for side in 0..2 {
            let body = model.key_bodies[key::ANKLES[side]].0;
            let rot = fk.world_from_body[body].rotation;
            if let Some(d) = t.foot_dir[side] {
                let v = rot * Vector3::x();
                vector_columns(model, fk, body, &v, &mut cols);
                n.add(cols.as_slice(), &(v - d), w.foot_dir);
            }
            if t.stance[side] > 0.0 {
                let v = rot * Vector3::z();
                vector_columns(model, fk, body, &v, &mut cols);
                n.add(cols.as_slice(), &(v - Vector3::z()), w.foot_flat * t.stance[side]);
            }
            // A held foot's lowest sole point sits on the ground (z = 0); any other corner
            // below the ground is pushed up (one-sided).
            let pose = fk.world_from_body[body];
            let corners = model.soles[side].corners().map(|c| (pose * nalgebra::Point3::from(c)).coords);
            let lowest = (0..corners.len()).min_by(|a, b| corners[*a].z.total_cmp(&corners[*b].z)).unwrap_or(0);
            let hold = t.stance[side] * w.contact_ankle;
            for (ci, p) in corners.iter().enumerate() {
                let below = if self.ground && p.z < 0.0 { w.ground } else { 0.0 };
                let weight = if ci == lowest { hold + below } else { below };
                if weight <= 0.0 {
                    continue;
                }
                point_columns(model, fk, body, p, &mut cols);
                n.add_axis(cols.as_slice(), 2, p.z, weight);
            }
        }

        // Self-clearance: each arm sphere at least `clearance_m` outside each trunk capsule
        // (one-sided). The residual is the overlap; its row is the contact normal times the
        // difference of the two points' Jacobians (the closest point moves with its capsule).
        if w.self_clearance > 0.0 {
            let shapes = &model.clearance;
            // Every shape in the world once (scratch reused, nothing allocated after the
            // first frame), then every pair.
            let spheres = &mut self.clearance_world.0;
            spheres.clear();
            spheres.extend(shapes.arm_spheres.iter().map(|(b, c, _)| fk.world_from_body[*b].transform_point(&(*c).into()).coords));
            let capsules = &mut self.clearance_world.1;
            capsules.clear();
            capsules.extend(shapes.trunk.iter().map(|cap| {
                let pose = &fk.world_from_body[cap.body];
                (pose.transform_point(&cap.a_m.into()).coords, pose.transform_point(&cap.b_m.into()).coords)
            }));
            let mut row_cols = Columns::new();
            for (ai, ti) in model.clearance_pairs() {
                let (arm_body, _, r_arm) = shapes.arm_spheres[ai];
                let cap = &shapes.trunk[ti];
                let c = self.clearance_world.0[ai];
                let (a, b) = self.clearance_world.1[ti];
                let closest = closest_on_segment(&a, &b, &c);
                let d = c - closest;
                let dist = d.norm();
                let overlap = r_arm + cap.radius_m + self.config.clearance_m - dist;
                if overlap <= 0.0 || dist < 1e-9 {
                    continue;
                }
                let normal = d / dist;
                let mut row = Gradient::zeros();
                point_columns(model, fk, arm_body, &c, &mut row_cols);
                for (i, col) in row_cols.as_slice() {
                    row[*i] -= normal.dot(col);
                }
                point_columns(model, fk, cap.body, &closest, &mut row_cols);
                for (i, col) in row_cols.as_slice() {
                    row[*i] += normal.dot(col);
                }
                n.add_row(&row, overlap, w.self_clearance);
            }
        }

        for j in 0..ACTION_DIM {
            let dp = s.q_rad[j] - q_prev[j];
            let dd = s.q_rad[j] - self.default_q[j];
            n.cost += w.temporal * dp * dp + w.posture * dd * dd;
            n.g[6 + j] += w.temporal * dp + w.posture * dd;
            n.h[(6 + j, 6 + j)] += w.temporal + w.posture;
        }
        n
    }

    fn step(model: &RobotModel, s: &IkState, delta: &Gradient) -> IkState {
        let mut q = s.q_rad;
        for (j, v) in q.iter_mut().enumerate() {
            *v += delta[6 + j];
        }
        model.clamp(&mut q);
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5])) * s.root_rot;
        IkState {
            root_pos_m: s.root_pos_m + Vector3::new(delta[0], delta[1], delta[2]),
            root_rot: UnitQuaternion::new_normalize(rot.into_inner()),
            q_rad: q,
        }
    }

    /// Improves `state` towards the targets with at most `max_iters` accepted steps.
    /// `q_prev` anchors the temporal prior (the previous frame's joints).
    pub(crate) fn solve(
        &mut self,
        model: &RobotModel,
        state: &mut IkState,
        t: &FrameTargets,
        q_prev: &[f64; ACTION_DIM],
        max_iters: usize,
    ) -> IkStats {
        let mut n = self.assemble(model, state, t, q_prev);
        let mut lambda = self.config.initial_damping.max(1e-9);
        let mut stats = IkStats { iterations: 0, cost: n.cost };
        'outer: for _ in 0..max_iters {
            for _attempt in 0..8 {
                let mut a = n.h;
                for i in 0..DOF {
                    a[(i, i)] += lambda;
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let delta = chol.solve(&(-n.g));
                let candidate = Self::step(model, state, &delta);
                let m = self.assemble(model, &candidate, t, q_prev);
                if m.cost < n.cost {
                    let moved = delta.amax();
                    *state = candidate;
                    n = m;
                    lambda = (lambda / 3.0).max(1e-9);
                    stats.iterations += 1;
                    stats.cost = n.cost;
                    if moved < self.config.step_tolerance {
                        break 'outer;
                    }
                    continue 'outer;
                }
                lambda *= 8.0;
            }
            break;
        }
        stats
    }

    /// [`Solver::solve`], then for every limb whose distal key bodies stay farther than
    /// `restart_error_m` from their targets, a few restarts of that limb's joints from fixed
    /// seeds (joint limits make the arms in particular prone to local minima when warm-started
    /// through a limit); the lowest cost wins.
    pub(crate) fn solve_robust(
        &mut self,
        model: &RobotModel,
        state: &mut IkState,
        t: &FrameTargets,
        q_prev: &[f64; ACTION_DIM],
        max_iters: usize,
    ) -> IkStats {
        let mut best = self.solve(model, state, t, q_prev, max_iters);
        if self.config.restart_error_m <= 0.0 {
            return best;
        }
        let (w_clearance, reach_m) = (self.weights.self_clearance, self.config.restart_error_m);
        for (li, limb) in LIMBS.iter().enumerate() {
            if self.cooldown[li] > 0 {
                self.cooldown[li] -= 1;
                continue;
            }
            let fk = self.fk(model, state);
            let far = limb.distal.map(|k| (fk.key_position(model, k) - t.key[k]).norm() > reach_m);
            if !far.contains(&true) {
                continue;
            }
            // A target inside the trunk or a thigh (grown by the clearance) is out of reach by
            // design: the clearance holds the arm off it (and the rest of the arm compromises
            // with it), and no seed does better.
            if w_clearance > 0.0 && limb.distal.iter().zip(far).any(|(k, far)| far && self.inside_body(model, limb, &t.key[*k])) {
                continue;
            }
            let mut improved = false;
            for seed in limb.seeds {
                let mut s = state.clone();
                for (j, v) in limb.joints.iter().zip(seed.iter()) {
                    s.q_rad[*j] = *v * limb.mirror_sign(*j);
                }
                model.clamp(&mut s.q_rad);
                self.restarts_tried += 1;
                let stats = self.solve(model, &mut s, t, q_prev, self.config.restart_iters);
                if stats.cost < best.cost * (1.0 - 1e-3) {
                    best = IkStats { iterations: best.iterations + stats.iterations, cost: stats.cost };
                    *state = s;
                    improved = true;
                }
            }
            if !improved {
                // The target is out of reach rather than the solve stuck: wait before retrying.
                self.cooldown[li] = RESTART_COOLDOWN_FRAMES;
            }
        }
        best
    }

    /// Whether `p` lies within a trunk or leg shape grown by the clearance and by the largest
    /// of `limb`'s arm spheres: where the clearance keeps that limb's key bodies from going
    /// (in the pose of the last [`Solver::fk`]).
    fn inside_body(&self, model: &RobotModel, limb: &Limb, p: &Vector3<f64>) -> bool {
        let shapes = &model.clearance;
        let r_arm = shapes
            .arm_spheres
            .iter()
            .filter(|(b, _, _)| model.ancestors[*b] & (1 << limb.joints[0]) != 0)
            .map(|(_, _, r)| *r)
            .fold(0.0, f64::max);
        shapes.trunk.iter().any(|cap| {
            let pose = &self.fk.world_from_body[cap.body];
            let a = pose.transform_point(&cap.a_m.into()).coords;
            let b = pose.transform_point(&cap.b_m.into()).coords;
            (p - closest_on_segment(&a, &b, p)).norm() < cap.radius_m + self.config.clearance_m + r_arm
        })
    }

    /// The forward kinematics of `state` (into the solver's scratch state).
    pub(crate) fn fk(&mut self, model: &RobotModel, state: &IkState) -> &FkState {
        model.forward(&state.root_pose(), &state.q_rad, &mut self.fk);
        &self.fk
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, g1_model};

    fn targets(rng: &mut Rng) -> FrameTargets {
        let v = |rng: &mut Rng, s: f64| Vector3::new(rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(-s, s));
        FrameTargets {
            root_pos: Vector3::new(0.0, 0.0, 0.75) + v(rng, 0.1),
            pelvis_rot: UnitQuaternion::from_scaled_axis(v(rng, 0.3)),
            torso_rot: UnitQuaternion::from_scaled_axis(v(rng, 0.3)),
            key: std::array::from_fn(|_| Vector3::new(0.0, 0.0, 0.6) + v(rng, 0.4)),
            foot_dir: [Some(Vector3::new(1.0, 0.2, -0.1).normalize()), Some(Vector3::new(0.9, -0.3, 0.2).normalize())],
            contact: [true, false],
            stance: [1.0, 0.4],
        }
    }

    /// The analytic gradient JᵀWr equals half the finite-difference gradient of the cost, for
    /// every unknown (base translation, base rotation, joints).
    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let model = g1_model();
        let cfg = crate::retarget::RetargetConfig::default();
        let mut solver = Solver::new(model, cfg.weights.clone(), cfg.ik.clone(), false, [0.1; ACTION_DIM]);
        let mut rng = Rng::new(3);
        for _ in 0..5 {
            let t = targets(&mut rng);
            let q: [f64; ACTION_DIM] = std::array::from_fn(|i| {
                let j = &model.joints[i];
                let margin = 0.2 * (j.upper_rad - j.lower_rad);
                rng.uniform(j.lower_rad + margin, j.upper_rad - margin)
            });
            let s = IkState {
                root_pos_m: Vector3::new(0.0, 0.0, 1.5),
                root_rot: UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7),
                q_rad: q,
            };
            let q_prev = [0.05; ACTION_DIM];
            check_gradient(&mut solver, model, &s, &t, &q_prev);
        }
    }

    /// JᵀWr against half the central finite-difference gradient of the cost, every unknown.
    fn check_gradient(solver: &mut Solver, model: &RobotModel, s: &IkState, t: &FrameTargets, q_prev: &[f64; ACTION_DIM]) {
        let n = solver.assemble(model, s, t, q_prev);
        let eps = 1e-6;
        for i in 0..DOF {
            let mut d = Gradient::zeros();
            d[i] = eps;
            let plus = solver.assemble(model, &Solver::step(model, s, &d), t, q_prev).cost;
            d[i] = -eps;
            let minus = solver.assemble(model, &Solver::step(model, s, &d), t, q_prev).cost;
            let fd = (plus - minus) / (2.0 * eps) / 2.0;
            assert!((fd - n.g[i]).abs() < 1e-5 * (1.0 + fd.abs()), "unknown {i}: analytic {} vs numeric {fd}", n.g[i]);
        }
    }

    /// The self-clearance rows are the gradient of their cost too: arms pressed into the
    /// thighs (so that pairs are active), every unknown checked by finite differences.
    #[test]
    fn clearance_jacobian_matches_finite_differences() {
        let model = g1_model();
        let cfg = crate::retarget::RetargetConfig::default();
        let mut weights = cfg.weights.clone();
        weights.self_clearance = 1.0;
        for w in [&mut weights.key_body, &mut weights.hand, &mut weights.contact_ankle, &mut weights.root_pos] {
            *w = 0.0;
        }
        let mut solver = Solver::new(model, weights, cfg.ik.clone(), false, [0.0; ACTION_DIM]);
        let mut rng = Rng::new(5);
        let mut q = [0.0; ACTION_DIM];
        q[16] = -0.25; // left shoulder roll, inwards
        q[20] = 0.25;
        q[18] = 0.1; // elbows nearly straight
        q[22] = 0.1;
        let s = IkState { root_pos_m: Vector3::new(0.0, 0.0, 0.8), root_rot: UnitQuaternion::identity(), q_rad: q };
        let t = targets(&mut rng);
        let q_prev = q;
        let n = solver.assemble(model, &s, &t, &q_prev);
        assert!(n.cost > 1e-4, "no clearance pair is active (cost {})", n.cost);
        check_gradient(&mut solver, model, &s, &t, &q_prev);
    }

    /// The targets of a pose's own key bodies, pelvis and torso (`fk` left at that pose), both
    /// feet in contact or neither.
    fn pose_targets(model: &RobotModel, pose: &IkState, fk: &mut FkState, contact: bool) -> FrameTargets {
        model.forward(&pose.root_pose(), &pose.q_rad, fk);
        FrameTargets {
            root_pos: pose.root_pos_m,
            pelvis_rot: pose.root_rot,
            torso_rot: fk.world_from_body[model.torso_body].rotation,
            key: fk.key_positions(model),
            foot_dir: [None, None],
            contact: [contact; 2],
            stance: [if contact { 1.0 } else { 0.0 }; 2],
        }
    }

    /// From a perturbed start the solver reaches a configuration's own key bodies (the targets
    /// are exactly reachable) and stays within limits.
    #[test]
    fn solver_converges_on_reachable_targets() {
        let model = g1_model();
        let cfg = crate::retarget::RetargetConfig::default();
        // Random configurations put arms inside the body, where the clearance term rightly
        // keeps the solver from the targets: here only convergence is tested.
        let weights = crate::retarget::IkWeights { self_clearance: 0.0, ..cfg.weights.clone() };
        let mut solver = Solver::new(model, weights, cfg.ik.clone(), false, [0.0; ACTION_DIM]);
        let mut rng = Rng::new(9);
        let mut fk = FkState::default();
        for _ in 0..10 {
            let q: [f64; ACTION_DIM] = std::array::from_fn(|i| {
                let j = &model.joints[i];
                rng.uniform(0.7 * j.lower_rad + 0.3 * j.upper_rad, 0.3 * j.lower_rad + 0.7 * j.upper_rad)
            });
            let root = IkState {
                root_pos_m: Vector3::new(0.3, -0.2, 0.8),
                root_rot: UnitQuaternion::from_euler_angles(0.1, 0.2, 1.0),
                q_rad: q,
            };
            let t = pose_targets(model, &root, &mut fk, false);
            let mut s = root.clone();
            for (j, v) in s.q_rad.iter_mut().enumerate() {
                *v += rng.uniform(-0.15, 0.15);
                *v = v.clamp(model.joints[j].lower_rad, model.joints[j].upper_rad);
            }
            solver.solve(model, &mut s, &t, &q, 50);
            let f = solver.fk(model, &s);
            let err = (0..NUM_KEY_BODIES).map(|k| (f.key_position(model, k) - t.key[k]).norm()).fold(0.0, f64::max);
            assert!(err < 2e-3, "largest key-body error {err} m");
            for (v, j) in s.q_rad.iter().zip(&model.joints) {
                assert!(*v >= j.lower_rad && *v <= j.upper_rad);
            }
        }
    }

    /// An arm whose hand target lies inside its thigh is held off by the clearance (its elbow
    /// compromises too): no restart can reach it, so none is tried (they made the live retargeter's p99 17x its p50). A
    /// target as far from the hand but in the open air is still restarted for.
    #[test]
    fn no_restarts_for_a_target_inside_the_body() {
        let model = g1_model();
        let cfg = crate::retarget::RetargetConfig::default();
        assert!(cfg.weights.self_clearance > 0.0 && cfg.ik.restart_error_m > 0.0);
        let mut fk = FkState::default();
        let root = IkState { root_pos_m: Vector3::new(0.0, 0.0, 0.78), root_rot: UnitQuaternion::identity(), q_rad: model.default_pose_rad };
        let base = pose_targets(model, &root, &mut fk, true);
        // The middle of the left thigh: between the hip pitch and knee joints.
        let thigh = 0.5 * (fk.joint_origin_world[0] + fk.joint_origin_world[3]);
        let hand = base.key[key::LEFT_HAND];
        let away = hand + Vector3::new(0.0, 1.0, 0.0) * (thigh - hand).norm();
        let restarts = |target: Vector3<f64>| {
            let mut t = base.clone();
            t.key[key::LEFT_HAND] = target;
            let mut solver = Solver::new(model, cfg.weights.clone(), cfg.ik.clone(), true, model.default_pose_rad);
            let mut s = root.clone();
            solver.solve_robust(model, &mut s, &t, &root.q_rad, cfg.ik.first_frame_iters);
            let f = solver.fk(model, &s);
            ((f.key_position(model, key::LEFT_HAND) - target).norm(), solver.restarts_tried)
        };
        let (inside_err, inside) = restarts(thigh);
        let (away_err, away) = restarts(away);
        assert!(inside_err > cfg.ik.restart_error_m, "the hand reached its target inside the thigh ({inside_err} m)?");
        assert_eq!(inside, 0, "restarts tried for a target inside the thigh");
        assert!(away_err > cfg.ik.restart_error_m && away > 0, "the open-air target: {away_err} m from the hand, {away} restarts");
    }
}
