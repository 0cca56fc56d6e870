//! The G1 as the retargeting IK sees it: the 23-joint kinematic tree (wrists welded), the 12
//! key bodies, the foot sole boxes, and the proportions measured at the zero pose. Built from
//! the twin's prepared model ([`exbody_control::G1Model`]) so the IK and the twin agree on every
//! frame; the forward kinematics here is a lean copy of [`exbody_control::Kinematics`] that also
//! returns the world axis and origin of every joint (the Jacobian columns need them).

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS, KEY_BODIES, NUM_KEY_BODIES};
use exbody_control::G1Model;
use exbody_control::model::Joint;
use urdf_rs::Geometry;

use super::RetargetError;

/// Number of rigid bodies of the IK tree: the pelvis plus one child body per joint.
pub const NUM_BODIES: usize = ACTION_DIM + 1;

/// Index of each key body in [`KEY_BODIES`].
pub mod key {
    pub const LEFT_HIP: usize = 0;
    pub const LEFT_KNEE: usize = 1;
    pub const LEFT_ANKLE: usize = 2;
    pub const LEFT_SHOULDER: usize = 3;
    pub const LEFT_ELBOW: usize = 4;
    pub const LEFT_HAND: usize = 5;
    pub const RIGHT_HIP: usize = 6;
    pub const RIGHT_KNEE: usize = 7;
    pub const RIGHT_ANKLE: usize = 8;
    pub const RIGHT_SHOULDER: usize = 9;
    pub const RIGHT_ELBOW: usize = 10;
    pub const RIGHT_HAND: usize = 11;
    /// Ankle key body of each foot (left, right).
    pub const ANKLES: [usize; 2] = [LEFT_ANKLE, RIGHT_ANKLE];
}

/// One revolute joint, in [`EXBODY2_JOINTS`] order (which is topological: parents first).
#[derive(Debug, Clone)]
pub struct KinJoint {
    pub name: &'static str,
    /// Parent body (0 = pelvis, `i + 1` = child of joint `i`).
    pub parent_body: usize,
    pub parent_from_joint: Isometry3<f64>,
    /// Unit rotation axis in the joint frame.
    pub axis: Vector3<f64>,
    pub lower_rad: f64,
    pub upper_rad: f64,
    /// The URDF's velocity limit (rad/s; 0 when it gives none: unbounded).
    pub velocity_radps: f64,
}

/// An axis-aligned box in a body frame (the foot soles).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoleBox {
    pub center_m: Vector3<f64>,
    pub half_extents_m: Vector3<f64>,
}

impl SoleBox {
    /// The eight corners in the body frame.
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let h = self.half_extents_m;
        std::array::from_fn(|i| {
            let s = |bit: usize| if i & (1 << bit) == 0 { -1.0 } else { 1.0 };
            self.center_m + Vector3::new(s(0) * h.x, s(1) * h.y, s(2) * h.z)
        })
    }
}

/// A capsule fixed in an IK body: a segment and a radius (a URDF sphere is a capsule of zero
/// length; a URDF cylinder becomes the capsule around its axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub body: usize,
    pub a_m: Vector3<f64>,
    pub b_m: Vector3<f64>,
    pub radius_m: f64,
}

/// What the IK's self-clearance term keeps apart, from the URDF's collision shapes: spheres
/// along the arm shapes (shoulder yaw, elbow and hand links; their ends and middle) against
/// the trunk and leg shapes (pelvis, torso, thighs, shins). The arms are where retargeted
/// human motion most often passes through the G1: its thighs and hips are wider than a
/// person's relative to its arms.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClearanceShapes {
    /// (body, centre in the body frame, radius).
    pub arm_spheres: Vec<(usize, Vector3<f64>, f64)>,
    pub trunk: Vec<Capsule>,
}

/// A key body that is not fixed to its segment's base frame: the first joint of the limb (hip
/// pitch, shoulder pitch) swings it about an axis through an offset pivot. Given the limb's
/// direction, [`Swing::key_position`] estimates that joint's angle (the direction's rotation
/// about the axis from the zero pose) and places the key body accordingly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Swing {
    /// Pivot and unit axis in the base frame.
    pub pivot_m: Vector3<f64>,
    pub axis: Vector3<f64>,
    /// The key body and the limb's (unit) direction at the zero pose, base frame.
    pub key_zero_m: Vector3<f64>,
    pub dir_zero: Vector3<f64>,
}

impl Swing {
    /// The key body for a limb pointing along `dir` (unit, base frame).
    pub fn key_position(&self, dir: &Vector3<f64>) -> Vector3<f64> {
        let a = self.axis;
        let u0 = self.dir_zero - a * a.dot(&self.dir_zero);
        let u = dir - a * a.dot(dir);
        // Near the axis the angle is ill-defined: fade it out.
        let fade = (u.norm() / 0.5).min(1.0) * (u0.norm() / 0.5).min(1.0);
        let angle = u0.cross(&u).dot(&a).atan2(u0.dot(&u)) * fade;
        let rot = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(a), angle);
        self.pivot_m + rot * (self.key_zero_m - self.pivot_m)
    }
}

/// G1 proportions at the zero pose, the scaled targets are built from.
#[derive(Debug, Clone, PartialEq)]
pub struct G1Proportions {
    /// Hip key bodies (hip roll links) in the pelvis frame, left and right.
    pub hip_in_pelvis_m: [Vector3<f64>; 2],
    /// How the hip key bodies swing with hip pitch (pelvis frame).
    pub hip_swing: [Swing; 2],
    /// Torso link origin (the waist roll/pitch pivot) in the pelvis frame.
    pub waist_in_pelvis_m: Vector3<f64>,
    /// Shoulder key bodies (shoulder roll links) relative to the torso link origin, torso frame.
    pub shoulder_in_torso_m: [Vector3<f64>; 2],
    /// How the shoulder key bodies swing with shoulder pitch (torso frame, torso origin).
    pub shoulder_swing: [Swing; 2],
    /// Hip roll link → knee, knee → ankle roll link (mean of both sides).
    pub thigh_m: f64,
    pub shank_m: f64,
    /// Shoulder roll link → elbow, elbow → rubber hand.
    pub upper_arm_m: f64,
    pub forearm_m: f64,
    /// Height of the ankle roll link origin above the ground when the sole is flat on it.
    pub ankle_height_m: f64,
    /// Pelvis height when standing at the zero pose (soles on the ground).
    pub standing_pelvis_height_m: f64,
}

const SWING_NONE: Swing = Swing {
    pivot_m: Vector3::new(0.0, 0.0, 0.0),
    axis: Vector3::new(0.0, 1.0, 0.0),
    key_zero_m: Vector3::new(0.0, 0.0, 0.0),
    dir_zero: Vector3::new(0.0, 0.0, -1.0),
};

/// The G1 for retargeting.
#[derive(Debug, Clone)]
pub struct RobotModel {
    pub joints: [KinJoint; ACTION_DIM],
    /// For each key body: its body and its offset in that body's frame.
    pub key_bodies: [(usize, Vector3<f64>); NUM_KEY_BODIES],
    /// The torso body (child of `waist_pitch_joint`).
    pub torso_body: usize,
    /// Sole box of each foot (left, right) in the ankle roll body's frame.
    pub soles: [SoleBox; 2],
    /// The arm and trunk collision shapes the IK keeps apart.
    pub clearance: ClearanceShapes,
    /// For each body, a bit mask of the joints on its chain from the pelvis.
    pub ancestors: [u32; NUM_BODIES],
    pub proportions: G1Proportions,
    /// The twin's default pose (ExBody2 order): the IK's posture prior and first-frame start.
    pub default_pose_rad: [f64; ACTION_DIM],
}

/// World poses of every body and world axis/origin of every joint.
#[derive(Debug, Clone)]
pub struct FkState {
    pub world_from_body: [Isometry3<f64>; NUM_BODIES],
    pub joint_axis_world: [Vector3<f64>; ACTION_DIM],
    pub joint_origin_world: [Vector3<f64>; ACTION_DIM],
}

impl Default for FkState {
    fn default() -> Self {
        Self {
            world_from_body: [Isometry3::identity(); NUM_BODIES],
            joint_axis_world: [Vector3::zeros(); ACTION_DIM],
            joint_origin_world: [Vector3::zeros(); ACTION_DIM],
        }
    }
}

impl FkState {
    /// World position of key body `k`.
    pub fn key_position(&self, model: &RobotModel, k: usize) -> Vector3<f64> {
        let (body, offset) = model.key_bodies[k];
        self.world_from_body[body].transform_point(&Point3::from(offset)).coords
    }

    /// World positions of all key bodies.
    pub fn key_positions(&self, model: &RobotModel) -> [Vector3<f64>; NUM_KEY_BODIES] {
        std::array::from_fn(|k| self.key_position(model, k))
    }

    /// The lowest point (world z) of foot `side`'s sole box.
    pub fn sole_min_z(&self, model: &RobotModel, side: usize) -> f64 {
        let body = model.key_bodies[key::ANKLES[side]].0;
        let pose = &self.world_from_body[body];
        model.soles[side]
            .corners()
            .iter()
            .map(|c| pose.transform_point(&Point3::from(*c)).z)
            .fold(f64::INFINITY, f64::min)
    }
}

impl RobotModel {
    /// Parses the G1 URDF and prepares it with the twin's shipped configuration (wrists welded,
    /// welded links merged, one box per foot).
    pub fn from_urdf(urdf_text: &str) -> Result<Self, RetargetError> {
        let config = exbody_control::TwinConfig::from_toml(exbody_control::DEFAULT_CONFIG_TOML)
            .map_err(|e| RetargetError::Model(e.to_string()))?;
        let model = exbody_control::prepare_model(urdf_text, &config).map_err(|e| RetargetError::Model(e.to_string()))?;
        Self::from_g1_model(&model)
    }

    /// Builds the IK tree from a prepared twin model (it must have exactly the 23 ExBody2
    /// joints movable).
    pub fn from_g1_model(model: &G1Model) -> Result<Self, RetargetError> {
        let err = |m: String| RetargetError::Model(m);
        let default_pose_rad = exbody_control::TwinConfig::from_toml(exbody_control::DEFAULT_CONFIG_TOML)
            .map_err(|e| err(e.to_string()))?
            .default_pose();
        if model.joints.len() != ACTION_DIM {
            return Err(err(format!("expected {ACTION_DIM} movable joints, the model has {}", model.joints.len())));
        }
        // Twin body index → IK body index (pelvis 0, child of ExBody2 joint i → i + 1).
        let mut body_map = vec![None; model.bodies.len()];
        body_map[0] = Some(0);
        let mut joints_out: Vec<KinJoint> = Vec::with_capacity(ACTION_DIM);
        for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
            let j: &Joint = model
                .joints
                .iter()
                .find(|j| j.name == *name)
                .ok_or_else(|| err(format!("joint `{name}` is not movable in the model")))?;
            let parent_body = body_map
                .get(j.parent_body)
                .copied()
                .flatten()
                .ok_or_else(|| err(format!("joint `{name}`: its parent body precedes it in no ExBody2 order")))?;
            body_map[j.child_body] = Some(i + 1);
            joints_out.push(KinJoint {
                name,
                parent_body,
                parent_from_joint: j.parent_from_joint,
                axis: j.axis,
                lower_rad: j.lower_rad,
                upper_rad: j.upper_rad,
                velocity_radps: j.velocity_radps,
            });
        }
        let joints: [KinJoint; ACTION_DIM] =
            joints_out.try_into().map_err(|_| err("joint count changed while building".into()))?;

        let frame = |link: &str| -> Result<(usize, Isometry3<f64>), RetargetError> {
            let (b, t) = model.frames.get(link).ok_or_else(|| err(format!("link `{link}` is not in the model")))?;
            let body =
                body_map.get(*b).copied().flatten().ok_or_else(|| err(format!("link `{link}`: body not mapped")))?;
            Ok((body, *t))
        };
        let mut key_bodies = [(0usize, Vector3::zeros()); NUM_KEY_BODIES];
        for (k, name) in KEY_BODIES.iter().enumerate() {
            let (body, t) = frame(name)?;
            key_bodies[k] = (body, t.translation.vector);
        }
        let torso_body = frame("torso_link")?.0;

        let mut ancestors = [0u32; NUM_BODIES];
        for (i, j) in joints.iter().enumerate() {
            ancestors[i + 1] = ancestors[j.parent_body] | (1 << i);
        }

        let mut soles = [SoleBox { center_m: Vector3::zeros(), half_extents_m: Vector3::zeros() }; 2];
        for (side, k) in key::ANKLES.iter().enumerate() {
            let link_name = KEY_BODIES[*k];
            let (_, body_from_link) = frame(link_name)?;
            let link = model
                .robot
                .links
                .iter()
                .find(|l| l.name == link_name)
                .ok_or_else(|| err(format!("foot link `{link_name}` is not a body of the model")))?;
            let [collision] = link.collision.as_slice() else {
                return Err(err(format!(
                    "foot link `{link_name}` has {} collision shapes; the twin's box feet (foot_collider = \"box\") give one",
                    link.collision.len()
                )));
            };
            let Geometry::Box { size } = &collision.geometry else {
                return Err(err(format!("foot link `{link_name}`: the sole is not a box")));
            };
            let [x, y, z] = collision.origin.xyz.0;
            let rpy = collision.origin.rpy.0;
            if rpy.iter().any(|a| a.abs() > 1e-9) {
                return Err(err(format!("foot link `{link_name}`: the sole box is rotated")));
            }
            soles[side] = SoleBox {
                center_m: body_from_link.transform_point(&Point3::new(x, y, z)).coords,
                half_extents_m: Vector3::new(size.0[0], size.0[1], size.0[2]) * 0.5,
            };
        }

        let clearance = clearance_shapes(model, &body_map, torso_body);

        let mut out = Self {
            joints,
            key_bodies,
            torso_body,
            soles,
            clearance,
            ancestors,
            default_pose_rad,
            proportions: G1Proportions {
                hip_in_pelvis_m: [Vector3::zeros(); 2],
                hip_swing: [SWING_NONE; 2],
                shoulder_swing: [SWING_NONE; 2],
                waist_in_pelvis_m: Vector3::zeros(),
                shoulder_in_torso_m: [Vector3::zeros(); 2],
                thigh_m: 0.0,
                shank_m: 0.0,
                upper_arm_m: 0.0,
                forearm_m: 0.0,
                ankle_height_m: 0.0,
                standing_pelvis_height_m: 0.0,
            },
        };
        out.proportions = out.measure();
        Ok(out)
    }

    /// Every arm sphere against every trunk capsule: (sphere, capsule) indices.
    pub fn clearance_pairs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let n = self.clearance.trunk.len();
        (0..self.clearance.arm_spheres.len()).flat_map(move |a| (0..n).map(move |t| (a, t)))
    }

    /// Proportions at the zero pose, pelvis at the origin.
    fn measure(&self) -> G1Proportions {
        let mut fk = FkState::default();
        self.forward(&Isometry3::identity(), &[0.0; ACTION_DIM], &mut fk);
        let p = fk.key_positions(self);
        let torso = fk.world_from_body[self.torso_body];
        let dist = |a: usize, b: usize| (p[a] - p[b]).norm();
        let ankle_height_m = -(self.soles[0].center_m.z - self.soles[0].half_extents_m.z);
        let lowest = fk.sole_min_z(self, 0).min(fk.sole_min_z(self, 1));
        let to_torso = |v: Vector3<f64>| torso.inverse_transform_vector(&(v - torso.translation.vector));
        let swing = |joint: usize, key: usize, next: usize, in_torso: bool| {
            let frame = |v: Vector3<f64>| if in_torso { to_torso(v) } else { v };
            let dir = |v: Vector3<f64>| if in_torso { torso.inverse_transform_vector(&v) } else { v };
            Swing {
                pivot_m: frame(fk.joint_origin_world[joint]),
                axis: dir(fk.joint_axis_world[joint]),
                key_zero_m: frame(p[key]),
                dir_zero: dir(p[next] - p[key]).normalize(),
            }
        };
        G1Proportions {
            hip_in_pelvis_m: [p[key::LEFT_HIP], p[key::RIGHT_HIP]],
            hip_swing: [
                swing(0, key::LEFT_HIP, key::LEFT_KNEE, false),
                swing(6, key::RIGHT_HIP, key::RIGHT_KNEE, false),
            ],
            shoulder_swing: [
                swing(15, key::LEFT_SHOULDER, key::LEFT_ELBOW, true),
                swing(19, key::RIGHT_SHOULDER, key::RIGHT_ELBOW, true),
            ],
            waist_in_pelvis_m: torso.translation.vector,
            shoulder_in_torso_m: [
                torso.inverse_transform_vector(&(p[key::LEFT_SHOULDER] - torso.translation.vector)),
                torso.inverse_transform_vector(&(p[key::RIGHT_SHOULDER] - torso.translation.vector)),
            ],
            thigh_m: 0.5 * (dist(key::LEFT_HIP, key::LEFT_KNEE) + dist(key::RIGHT_HIP, key::RIGHT_KNEE)),
            shank_m: 0.5 * (dist(key::LEFT_KNEE, key::LEFT_ANKLE) + dist(key::RIGHT_KNEE, key::RIGHT_ANKLE)),
            upper_arm_m: 0.5
                * (dist(key::LEFT_SHOULDER, key::LEFT_ELBOW) + dist(key::RIGHT_SHOULDER, key::RIGHT_ELBOW)),
            forearm_m: 0.5 * (dist(key::LEFT_ELBOW, key::LEFT_HAND) + dist(key::RIGHT_ELBOW, key::RIGHT_HAND)),
            ankle_height_m,
            standing_pelvis_height_m: -lowest,
        }
    }

    /// Forward kinematics: every body pose plus every joint's world axis and origin.
    pub fn forward(&self, world_from_root: &Isometry3<f64>, q_rad: &[f64; ACTION_DIM], out: &mut FkState) {
        out.world_from_body[0] = *world_from_root;
        for (i, j) in self.joints.iter().enumerate() {
            let world_from_joint = out.world_from_body[j.parent_body] * j.parent_from_joint;
            let axis_world = world_from_joint.rotation * j.axis;
            out.joint_axis_world[i] = axis_world;
            out.joint_origin_world[i] = world_from_joint.translation.vector;
            let rot = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(j.axis), q_rad[i]);
            out.world_from_body[i + 1] = world_from_joint * Isometry3::from_parts(Translation3::identity(), rot);
        }
    }

    /// Joint limits `(lower, upper)` in ExBody2 order.
    pub fn limits(&self) -> [(f64, f64); ACTION_DIM] {
        std::array::from_fn(|i| (self.joints[i].lower_rad, self.joints[i].upper_rad))
    }

    /// `q` clamped into the joint limits.
    pub fn clamp(&self, q: &mut [f64; ACTION_DIM]) {
        for (v, j) in q.iter_mut().zip(&self.joints) {
            *v = v.clamp(j.lower_rad, j.upper_rad);
        }
    }
}

/// IK bodies by what they carry (ExBody2 joint `i` moves body `i + 1`): the arms from the
/// shoulder yaw joints down, and the trunk and legs the arms must clear.
const ARM_BODIES: [usize; 4] = [18, 19, 22, 23];
const LEG_BODIES: [usize; 4] = [2, 4, 8, 10];

fn clearance_shapes(model: &G1Model, body_map: &[Option<usize>], torso_body: usize) -> ClearanceShapes {
    let mut out = ClearanceShapes::default();
    for link in &model.robot.links {
        let Some((twin_body, body_from_link)) = model.frames.get(&link.name) else { continue };
        let Some(body) = body_map.get(*twin_body).copied().flatten() else { continue };
        let arm = ARM_BODIES.contains(&body);
        let trunk = body == 0 || body == torso_body || LEG_BODIES.contains(&body);
        if !(arm || trunk) {
            continue;
        }
        for c in &link.collision {
            let pose = body_from_link * exbody_control::model::iso_from_urdf(&c.origin);
            let (half, radius) = match c.geometry {
                Geometry::Cylinder { radius, length } => (0.5 * length, radius),
                Geometry::Capsule { radius, length } => (0.5 * length, radius),
                Geometry::Sphere { radius } => (0.0, radius),
                _ => continue,
            };
            let a = pose.transform_point(&Point3::new(0.0, 0.0, -half)).coords;
            let b = pose.transform_point(&Point3::new(0.0, 0.0, half)).coords;
            if arm {
                for t in [0.0, 0.5, 1.0] {
                    out.arm_spheres.push((body, a + (b - a) * t, radius));
                }
            } else {
                out.trunk.push(Capsule { body, a_m: a, b_m: b, radius_m: radius });
            }
        }
    }
    out
}
