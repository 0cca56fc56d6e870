//! The G1 description prepared for simulation: locked joints welded, welded links merged into
//! their parent (mass, inertia, shapes, visuals), feet simplified. Pure data transformation on
//! a parsed URDF; reading the file is the caller's job.

use std::collections::HashMap;

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use urdf_rs::{Geometry, JointType, Robot};

use crate::TwinError;
use crate::config::{FootCollider, TwinConfig};

/// A mesh to draw, attached to a simulated body.
#[derive(Debug, Clone)]
pub struct VisualMesh {
    /// Index into [`G1Model::bodies`].
    pub body: usize,
    /// The URDF link the mesh belongs to (its frame is in [`G1Model::frames`]).
    pub link: String,
    /// Mesh path as written in the URDF (relative to the URDF's folder).
    pub filename: String,
    pub body_from_mesh: Isometry3<f64>,
    pub scale: [f64; 3],
    pub rgba: Option<[f64; 4]>,
}

/// One simulated rigid body (a URDF link plus everything welded to it).
#[derive(Debug, Clone)]
pub struct Body {
    pub name: String,
    /// Joint connecting it to its parent body; `None` for the root (pelvis).
    pub parent_joint: Option<usize>,
}

/// A movable joint of the prepared model.
#[derive(Debug, Clone)]
pub struct Joint {
    pub name: String,
    pub parent_body: usize,
    pub child_body: usize,
    pub parent_from_joint: Isometry3<f64>,
    /// Rotation axis in the joint frame (unit).
    pub axis: Vector3<f64>,
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub effort_nm: f64,
    /// The URDF's velocity limit (rad/s; 0 when it gives none).
    pub velocity_radps: f64,
}

/// The prepared G1.
#[derive(Debug, Clone)]
pub struct G1Model {
    /// The URDF after welding and merging: what the physics loader consumes.
    pub robot: Robot,
    pub bodies: Vec<Body>,
    /// Movable joints in topological order (parents before children).
    pub joints: Vec<Joint>,
    /// Every original link name → (body index, body_from_link).
    pub frames: HashMap<String, (usize, Isometry3<f64>)>,
    pub visuals: Vec<VisualMesh>,
    /// Total mass (kg).
    pub mass_kg: f64,
}

pub fn iso_from_urdf(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [r, pch, yw] = p.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, pch, yw),
    )
}

fn urdf_from_iso(t: &Isometry3<f64>) -> urdf_rs::Pose {
    let (r, p, y) = t.rotation.euler_angles();
    urdf_rs::Pose {
        xyz: urdf_rs::Vec3([t.translation.x, t.translation.y, t.translation.z]),
        rpy: urdf_rs::Vec3([r, p, y]),
    }
}

fn inertia_matrix(i: &urdf_rs::Inertia) -> Matrix3<f64> {
    Matrix3::new(i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz)
}

/// Combines two inertials given in a common frame (the parent link's).
fn combine_inertials(
    a: &urdf_rs::Inertial,
    b: &urdf_rs::Inertial,
    parent_from_b_link: &Isometry3<f64>,
) -> urdf_rs::Inertial {
    let ma = a.mass.value;
    let mb = b.mass.value;
    let m = ma + mb;
    if mb <= 0.0 {
        return a.clone();
    }
    let ta = iso_from_urdf(&a.origin);
    let tb = parent_from_b_link * iso_from_urdf(&b.origin);
    let ca = ta.translation.vector;
    let cb = tb.translation.vector;
    let com = (ma * ca + mb * cb) / m;
    let ra = ta.rotation.to_rotation_matrix();
    let rb = tb.rotation.to_rotation_matrix();
    let shifted = |mass: f64, d: Vector3<f64>| mass * (d.dot(&d) * Matrix3::identity() - d * d.transpose());
    let ia = ra.matrix() * inertia_matrix(&a.inertia) * ra.matrix().transpose() + shifted(ma, ca - com);
    let ib = rb.matrix() * inertia_matrix(&b.inertia) * rb.matrix().transpose() + shifted(mb, cb - com);
    let i = ia + ib;
    urdf_rs::Inertial {
        origin: urdf_rs::Pose { xyz: urdf_rs::Vec3([com.x, com.y, com.z]), rpy: urdf_rs::Vec3([0.0; 3]) },
        mass: urdf_rs::Mass { value: m },
        inertia: urdf_rs::Inertia {
            ixx: i[(0, 0)],
            ixy: i[(0, 1)],
            ixz: i[(0, 2)],
            iyy: i[(1, 1)],
            iyz: i[(1, 2)],
            izz: i[(2, 2)],
        },
    }
}

/// Axis-aligned bounds (in the link frame) of a primitive collision shape.
fn shape_bounds(geometry: &Geometry, origin: &Isometry3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let rot = origin.rotation.to_rotation_matrix();
    let c = origin.translation.vector;
    let half = match geometry {
        Geometry::Box { size } => {
            let h = Vector3::new(size.0[0], size.0[1], size.0[2]) * 0.5;
            rot.matrix().abs() * h
        }
        Geometry::Sphere { radius } => Vector3::repeat(*radius),
        Geometry::Cylinder { radius, length } | Geometry::Capsule { radius, length } => {
            // URDF cylinders run along their local z.
            let a = rot * Vector3::z();
            let cap = if matches!(geometry, Geometry::Capsule { .. }) { *radius } else { 0.0 };
            Vector3::from_fn(|i, _| {
                a[i].abs() * (length * 0.5) + radius * (1.0 - a[i] * a[i]).max(0.0).sqrt() + cap * a[i].abs()
            })
        }
        Geometry::Mesh { .. } => return None,
    };
    Some((c - half, c + half))
}

impl G1Model {
    /// Per body: mass (kg) and centre of mass in the body frame (the URDF's inertials, welded
    /// links merged).
    pub fn body_masses(&self) -> Vec<(f64, Vector3<f64>)> {
        self.robot
            .links
            .iter()
            .map(|l| {
                let o = &l.inertial.origin.xyz.0;
                (l.inertial.mass.value, Vector3::new(o[0], o[1], o[2]))
            })
            .collect()
    }

    /// The body of `foot` and the four bottom corners of its sole box in that body's frame
    /// (`foot_collider = "box"`); `None` for another foot model.
    pub fn sole_corners(&self, foot: &str) -> Option<(usize, [Vector3<f64>; 4])> {
        let b = self.robot.links.iter().position(|l| l.name == foot)?;
        let (o, size) = self.robot.links[b].collision.iter().find_map(|c| match &c.geometry {
            Geometry::Box { size } if size.0.iter().all(|s| *s >= 0.005) => Some((c.origin.xyz.0, size.0)),
            _ => None,
        })?;
        let c = Vector3::new(o[0], o[1], o[2] - 0.5 * size[2]);
        let (hx, hy) = (0.5 * size[0], 0.5 * size[1]);
        Some((
            b,
            [
                c + Vector3::new(hx, hy, 0.0),
                c + Vector3::new(-hx, hy, 0.0),
                c + Vector3::new(-hx, -hy, 0.0),
                c + Vector3::new(hx, -hy, 0.0),
            ],
        ))
    }

    /// Prepares a parsed URDF for the twin according to the config's model choices.
    pub fn prepare(mut robot: Robot, config: &TwinConfig) -> Result<Self, TwinError> {
        // 1. Weld the locked joints.
        for name in &config.model.locked_joints {
            let joint = robot
                .joints
                .iter_mut()
                .find(|j| &j.name == name)
                .ok_or_else(|| TwinError::Model(format!("locked joint `{name}` is not in the URDF")))?;
            joint.joint_type = JointType::Fixed;
        }
        // Every link starts as its own frame.
        let mut frames: HashMap<String, (String, Isometry3<f64>)> =
            robot.links.iter().map(|l| (l.name.clone(), (l.name.clone(), Isometry3::identity()))).collect();
        // Visuals follow their link through merges: (link, owner link, owner_from_mesh).
        let mut visuals: Vec<(String, String, String, Isometry3<f64>, [f64; 3], Option<[f64; 4]>)> = Vec::new();
        for link in &robot.links {
            for v in &link.visual {
                if let Geometry::Mesh { filename, scale } = &v.geometry {
                    let rgba = v.material.as_ref().and_then(|m| m.color.as_ref()).map(|c| c.rgba.0);
                    visuals.push((
                        link.name.clone(),
                        link.name.clone(),
                        filename.clone(),
                        iso_from_urdf(&v.origin),
                        scale.as_ref().map_or([1.0; 3], |s| s.0),
                        rgba,
                    ));
                }
            }
        }

        // 2. Merge welded links into their parents, leaves first so chains collapse fully.
        if config.model.merge_fixed_links {
            while let Some(ji) = robot.joints.iter().position(|j| j.joint_type == JointType::Fixed) {
                let joint = robot.joints.remove(ji);
                let parent_name = joint.parent.link.clone();
                let child_name = joint.child.link.clone();
                let parent_from_child = iso_from_urdf(&joint.origin);
                let ci = robot
                    .links
                    .iter()
                    .position(|l| l.name == child_name)
                    .ok_or_else(|| TwinError::Model(format!("joint `{}` names missing link `{child_name}`", joint.name)))?;
                let child = robot.links.remove(ci);
                let parent = robot
                    .links
                    .iter_mut()
                    .find(|l| l.name == parent_name)
                    .ok_or_else(|| TwinError::Model(format!("joint `{}` names missing link `{parent_name}`", joint.name)))?;
                parent.inertial = combine_inertials(&parent.inertial, &child.inertial, &parent_from_child);
                for mut c in child.collision {
                    c.origin = urdf_from_iso(&(parent_from_child * iso_from_urdf(&c.origin)));
                    parent.collision.push(c);
                }
                for mut v in child.visual {
                    v.origin = urdf_from_iso(&(parent_from_child * iso_from_urdf(&v.origin)));
                    parent.visual.push(v);
                }
                for j in robot.joints.iter_mut().filter(|j| j.parent.link == child_name) {
                    j.parent.link = parent_name.clone();
                    j.origin = urdf_from_iso(&(parent_from_child * iso_from_urdf(&j.origin)));
                }
                for (owner, t) in frames.values_mut() {
                    if *owner == child_name {
                        *owner = parent_name.clone();
                        *t = parent_from_child * *t;
                    }
                }
                for (_, owner, _, t, _, _) in visuals.iter_mut() {
                    if *owner == child_name {
                        *owner = parent_name.clone();
                        *t = parent_from_child * *t;
                    }
                }
            }
        }

        // 3. Simplify the feet: one box, the bounds of the URDF's foot shapes.
        if config.contact.foot_collider == FootCollider::Box {
            for foot in &config.contact.foot_links {
                let (owner, link_from_foot) = frames
                    .get(foot)
                    .cloned()
                    .ok_or_else(|| TwinError::Model(format!("foot link `{foot}` is not in the URDF")))?;
                if owner != *foot || link_from_foot.translation.vector.norm() > 0.0 {
                    return Err(TwinError::Model(format!("foot link `{foot}` was merged into `{owner}`")));
                }
                let link = robot
                    .links
                    .iter_mut()
                    .find(|l| l.name == *foot)
                    .ok_or_else(|| TwinError::Model(format!("foot link `{foot}` missing")))?;
                let mut lo = Vector3::repeat(f64::INFINITY);
                let mut hi = Vector3::repeat(f64::NEG_INFINITY);
                for c in &link.collision {
                    // Tiny marker boxes (contact-point frames) do not shape the sole.
                    if let Geometry::Box { size } = &c.geometry {
                        if size.0.iter().all(|s| *s < 0.005) {
                            continue;
                        }
                    }
                    if let Some((a, b)) = shape_bounds(&c.geometry, &iso_from_urdf(&c.origin)) {
                        lo = lo.inf(&a);
                        hi = hi.sup(&b);
                    }
                }
                if !lo.iter().all(|v| v.is_finite()) {
                    return Err(TwinError::Model(format!("foot link `{foot}` has no primitive collision shape")));
                }
                let size = hi - lo;
                let center = (hi + lo) * 0.5;
                link.collision = vec![urdf_rs::Collision {
                    name: Some(format!("{foot}_sole")),
                    origin: urdf_from_iso(&Isometry3::translation(center.x, center.y, center.z)),
                    geometry: Geometry::Box { size: urdf_rs::Vec3([size.x, size.y, size.z]) },
                }];
            }
        }

        // 4. Index bodies and movable joints in topological order.
        let body_index: HashMap<String, usize> =
            robot.links.iter().enumerate().map(|(i, l)| (l.name.clone(), i)).collect();
        let mut bodies: Vec<Body> =
            robot.links.iter().map(|l| Body { name: l.name.clone(), parent_joint: None }).collect();
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
        let mut has_parent = vec![false; robot.links.len()];
        for (ji, j) in robot.joints.iter().enumerate() {
            let p = *body_index
                .get(&j.parent.link)
                .ok_or_else(|| TwinError::Model(format!("joint `{}`: unknown parent `{}`", j.name, j.parent.link)))?;
            let c = *body_index
                .get(&j.child.link)
                .ok_or_else(|| TwinError::Model(format!("joint `{}`: unknown child `{}`", j.name, j.child.link)))?;
            if !matches!(j.joint_type, JointType::Revolute | JointType::Continuous | JointType::Fixed) {
                return Err(TwinError::Model(format!("joint `{}`: type {:?} is not supported", j.name, j.joint_type)));
            }
            children[p].push(ji);
            has_parent[c] = true;
        }
        let roots: Vec<usize> = (0..robot.links.len()).filter(|i| !has_parent[*i]).collect();
        if roots.len() != 1 {
            return Err(TwinError::Model(format!("expected one root link, found {}", roots.len())));
        }
        let mut joints = Vec::new();
        let mut stack = vec![roots[0]];
        while let Some(b) = stack.pop() {
            for &ji in children[b].iter().rev() {
                let j = &robot.joints[ji];
                let child = body_index[&j.child.link];
                let axis = Vector3::new(j.axis.xyz.0[0], j.axis.xyz.0[1], j.axis.xyz.0[2]);
                let axis = axis.try_normalize(1e-9).unwrap_or_else(Vector3::x);
                bodies[child].parent_joint = Some(joints.len());
                joints.push(Joint {
                    name: j.name.clone(),
                    parent_body: b,
                    child_body: child,
                    parent_from_joint: iso_from_urdf(&j.origin),
                    axis,
                    lower_rad: j.limit.lower,
                    upper_rad: j.limit.upper,
                    effort_nm: j.limit.effort,
                    velocity_radps: j.limit.velocity,
                });
                stack.push(child);
            }
        }
        if roots[0] != 0 {
            // Physics and kinematics both expect the root first; URDFs list it first in practice.
            return Err(TwinError::Model(format!("root link `{}` is not the first link", robot.links[roots[0]].name)));
        }
        let frames = frames
            .into_iter()
            .filter_map(|(name, (owner, t))| body_index.get(&owner).map(|&b| (name, (b, t))))
            .collect();
        let visuals = visuals
            .into_iter()
            .filter_map(|(link, owner, filename, t, scale, rgba)| {
                body_index.get(&owner).map(|&body| VisualMesh { body, link, filename, body_from_mesh: t, scale, rgba })
            })
            .collect();
        let mass_kg = robot.links.iter().map(|l| l.inertial.mass.value).sum();
        Ok(Self { robot, bodies, joints, frames, visuals, mass_kg })
    }

    /// Index of the movable joint with this name.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }
}
