//! Human motion in the crate's world convention (metres, Z up, X forward, Y left): a skeleton
//! with rest offsets, and per frame a root position plus one local rotation per joint; or, for
//! position-only sources, joint positions per frame ([`HumanPositions`]).

use nalgebra::{UnitQuaternion, Vector3};

use crate::canon::{self, CanonicalMap};

/// One joint of a [`Skeleton`].
#[derive(Debug, Clone, PartialEq)]
pub struct SkelJoint {
    pub name: String,
    /// Index of the parent joint; `None` for the root. Parents always precede their children.
    pub parent: Option<usize>,
    /// Position of this joint relative to its parent, in the parent's frame, at rest.
    pub offset_m: Vector3<f64>,
}

/// A joint tree. The rest pose (all local rotations identity) stands upright facing +X.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Skeleton {
    /// Joints in an order where each parent comes before its children (index 0 is the root).
    pub joints: Vec<SkelJoint>,
}

/// Which importer (and so which joint naming) a motion came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SourceFormat {
    /// CMU ASF/AMC: bone names (`lfemur`, `ltibia`, ...); a joint sits at the start of its bone.
    CmuAsf,
    /// BVH: any naming; canonical joints are guessed from common rigs (LAFAN1, Mixamo, CMU-BVH).
    Bvh,
    /// DeepMimic `humanoid3d`: `root`, `chest`, `neck`, `right_hip`, ...
    DeepMimic,
    /// SMPL-24: `pelvis`, `left_hip`, ... (see [`crate::import::smpl::SMPL_JOINTS`]).
    Smpl,
}

/// The pose of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct HumanFrame {
    /// World position of the root joint.
    pub root_pos_m: Vector3<f64>,
    /// One rotation per skeleton joint, local to the parent (the root's is world-from-root).
    pub local_rot: Vec<UnitQuaternion<f64>>,
    /// Joints whose offset from their parent moves in this frame (a BVH position channel on a
    /// joint below the root), replacing the skeleton's rest offset: (joint, offset in the
    /// parent's frame, metres). Empty for most sources.
    pub joint_offset_m: Vec<(usize, Vector3<f64>)>,
}

/// A human motion clip.
#[derive(Debug, Clone, PartialEq)]
pub struct HumanMotion {
    pub name: String,
    pub fps: f64,
    pub format: SourceFormat,
    pub skeleton: Skeleton,
    pub frames: Vec<HumanFrame>,
}

/// Joint positions per frame, from forward kinematics or from a position-only source.
#[derive(Debug, Clone, PartialEq)]
pub struct HumanPositions {
    pub name: String,
    pub fps: f64,
    pub format: SourceFormat,
    pub joint_names: Vec<String>,
    /// Parent of each joint (`None` for roots); parents precede children.
    pub parents: Vec<Option<usize>>,
    /// `positions_m[frame][joint]`, world frame.
    pub positions_m: Vec<Vec<[f64; 3]>>,
}

impl Skeleton {
    pub fn len(&self) -> usize {
        self.joints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.joints.is_empty()
    }

    /// Index of the joint named `name` (exact match).
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    pub fn names(&self) -> Vec<String> {
        self.joints.iter().map(|j| j.name.clone()).collect()
    }

    pub fn parents(&self) -> Vec<Option<usize>> {
        self.joints.iter().map(|j| j.parent).collect()
    }

    /// Checks the invariants: non-empty, exactly one root (index 0), parents precede children,
    /// finite offsets, unique names.
    pub fn check(&self) -> Result<(), String> {
        if self.joints.is_empty() {
            return Err("skeleton has no joints".into());
        }
        let mut names = std::collections::HashSet::new();
        for (i, j) in self.joints.iter().enumerate() {
            match j.parent {
                None if i != 0 => return Err(format!("joint `{}` is a second root", j.name)),
                Some(p) if p >= i => return Err(format!("joint `{}`: parent {p} does not precede it", j.name)),
                _ => {}
            }
            if !j.offset_m.iter().all(|v| v.is_finite()) {
                return Err(format!("joint `{}`: offset is not finite", j.name));
            }
            if !names.insert(j.name.as_str()) {
                return Err(format!("joint name `{}` appears twice", j.name));
            }
        }
        Ok(())
    }

    /// World rotation of every joint. Joints without a rotation in `frame` (a short
    /// `local_rot`) take identity; a malformed parent index is treated as the root.
    pub fn global_rotations(&self, frame: &HumanFrame) -> Vec<UnitQuaternion<f64>> {
        let mut global: Vec<UnitQuaternion<f64>> = Vec::with_capacity(self.joints.len());
        for (i, j) in self.joints.iter().enumerate() {
            let local = frame.local_rot.get(i).copied().unwrap_or_else(UnitQuaternion::identity);
            let g = match j.parent.and_then(|p| global.get(p)) {
                Some(parent) => parent * local,
                None => local,
            };
            global.push(g);
        }
        global
    }

    /// Forward kinematics: the world position of every joint in `frame`.
    pub fn forward_kinematics(&self, frame: &HumanFrame) -> Vec<Vector3<f64>> {
        let global = self.global_rotations(frame);
        let mut pos: Vec<Vector3<f64>> = Vec::with_capacity(self.joints.len());
        for (i, j) in self.joints.iter().enumerate() {
            let offset = frame.joint_offset_m.iter().find(|(k, _)| *k == i).map_or(j.offset_m, |(_, o)| *o);
            let p = match j.parent.and_then(|p| pos.get(p).zip(global.get(p))) {
                Some((parent_pos, parent_rot)) => parent_pos + parent_rot * offset,
                None if i == 0 => frame.root_pos_m,
                None => frame.root_pos_m + j.offset_m,
            };
            pos.push(p);
        }
        pos
    }

    /// Joint positions of the rest pose with the root at the origin.
    pub fn rest_positions(&self) -> Vec<Vector3<f64>> {
        let rest = HumanFrame { root_pos_m: Vector3::zeros(), local_rot: Vec::new(), joint_offset_m: Vec::new() };
        self.forward_kinematics(&rest)
    }

    /// Rest-pose distance of each joint from its parent (0 for the root).
    pub fn bone_lengths_m(&self) -> Vec<f64> {
        self.joints.iter().map(|j| if j.parent.is_some() { j.offset_m.norm() } else { 0.0 }).collect()
    }
}

impl HumanMotion {
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    pub fn duration_secs(&self) -> f64 {
        if self.fps > 0.0 { self.frames.len() as f64 / self.fps } else { 0.0 }
    }

    /// Index of the joint named `name` (exact match).
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.skeleton.joint_index(name)
    }

    /// World positions of every joint in frame `frame` (forward kinematics); `None` when the
    /// frame does not exist.
    pub fn global_positions(&self, frame: usize) -> Option<Vec<Vector3<f64>>> {
        self.frames.get(frame).map(|f| self.skeleton.forward_kinematics(f))
    }

    /// The skeleton joint of each canonical joint this format's naming provides.
    pub fn canonical(&self) -> CanonicalMap {
        canon::canonical_map(
            self.format,
            &self.skeleton.names(),
            &self.skeleton.parents(),
            &self.skeleton.bone_lengths_m(),
        )
    }

    /// Joint positions of every frame.
    pub fn to_positions(&self) -> HumanPositions {
        HumanPositions {
            name: self.name.clone(),
            fps: self.fps,
            format: self.format,
            joint_names: self.skeleton.names(),
            parents: self.skeleton.parents(),
            positions_m: self
                .frames
                .iter()
                .map(|f| self.skeleton.forward_kinematics(f).iter().map(|p| [p.x, p.y, p.z]).collect())
                .collect(),
        }
    }
}

/// Joint positions farther than this from the origin (m) are refused as implausible: a file
/// in the wrong units or a corrupt number, not a motion.
pub const MAX_PLAUSIBLE_POSITION_M: f64 = 10_000.0;

impl HumanPositions {
    pub fn num_frames(&self) -> usize {
        self.positions_m.len()
    }

    /// Every position finite and within [`MAX_PLAUSIBLE_POSITION_M`] of the origin; the first
    /// offender is named (frame, joint, value).
    pub fn check_plausible(&self) -> Result<(), String> {
        for (k, frame) in self.positions_m.iter().enumerate() {
            for (j, p) in frame.iter().enumerate() {
                if let Some(v) = p.iter().find(|v| !(v.abs() <= MAX_PLAUSIBLE_POSITION_M)) {
                    let name = self.joint_names.get(j).map_or("?", String::as_str);
                    return Err(format!(
                        "frame {k}: joint `{name}` at {v:e} m: not a plausible position (beyond {MAX_PLAUSIBLE_POSITION_M} m, or not finite)"
                    ));
                }
            }
        }
        Ok(())
    }

    /// Index of the joint named `name` (exact match).
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joint_names.iter().position(|n| n == name)
    }

    /// The joint of each canonical joint this format's naming provides (bone lengths, used to
    /// skip zero-length BVH spine joints, come from the first frame).
    pub fn canonical(&self) -> CanonicalMap {
        let first = self.positions_m.first();
        let lengths: Vec<f64> = self
            .parents
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let (Some(frame), Some(p)) = (first, p) else { return 0.0 };
                match (frame.get(i), frame.get(*p)) {
                    (Some(a), Some(b)) => ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt(),
                    _ => 0.0,
                }
            })
            .collect();
        canon::canonical_map(self.format, &self.joint_names, &self.parents, &lengths)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rot::{Axis, axis_rotation};

    fn chain() -> Skeleton {
        Skeleton {
            joints: vec![
                SkelJoint { name: "root".into(), parent: None, offset_m: Vector3::zeros() },
                SkelJoint { name: "a".into(), parent: Some(0), offset_m: Vector3::new(1.0, 0.0, 0.0) },
                SkelJoint { name: "b".into(), parent: Some(1), offset_m: Vector3::new(0.0, 0.0, 2.0) },
            ],
        }
    }

    #[test]
    fn forward_kinematics_composes_parent_rotations() {
        let s = chain();
        s.check().expect("valid");
        let frame = HumanFrame {
            root_pos_m: Vector3::new(0.0, 0.0, 1.0),
            local_rot: vec![
                axis_rotation(Axis::Z, std::f64::consts::FRAC_PI_2),
                axis_rotation(Axis::Y, std::f64::consts::FRAC_PI_2),
                UnitQuaternion::identity(),
            ],
            joint_offset_m: vec![],
        };
        let p = s.forward_kinematics(&frame);
        assert!((p[1] - Vector3::new(0.0, 1.0, 1.0)).norm() < 1e-12, "{:?}", p[1]);
        // b's offset (0,0,2) turned by Rz(90)·Ry(90): Ry maps z to x, Rz maps x to y.
        assert!((p[2] - Vector3::new(0.0, 3.0, 1.0)).norm() < 1e-12, "{:?}", p[2]);
    }

    #[test]
    fn malformed_frames_and_skeletons_do_not_panic() {
        let mut s = chain();
        let frame = HumanFrame { root_pos_m: Vector3::zeros(), local_rot: vec![], joint_offset_m: vec![] };
        assert_eq!(s.forward_kinematics(&frame).len(), 3);
        s.joints[1].parent = Some(7);
        assert!(s.check().is_err());
        assert_eq!(s.forward_kinematics(&frame).len(), 3);
    }

    #[test]
    fn positions_from_motion() {
        let m = HumanMotion {
            name: "t".into(),
            fps: 10.0,
            format: SourceFormat::Bvh,
            skeleton: chain(),
            frames: vec![HumanFrame { root_pos_m: Vector3::zeros(), local_rot: vec![], joint_offset_m: vec![] }; 3],
        };
        let p = m.to_positions();
        assert_eq!(p.num_frames(), 3);
        assert_eq!(p.positions_m[2][2], [1.0, 0.0, 2.0]);
        assert_eq!(p.joint_index("b"), Some(2));
        assert!(m.global_positions(3).is_none());
        assert!((m.duration_secs() - 0.3).abs() < 1e-12);
    }
}
