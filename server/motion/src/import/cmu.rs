//! CMU / Acclaim ASF (skeleton) and AMC (motion).
//!
//! Conventions, as the ASF/AMC files define them:
//! - Lengths are in units of `1 / :units length` inches: with `length 0.45`, one unit is
//!   `0.0254 / 0.45 = 0.05644` m. Bone lengths and the AMC root translation are scaled by that.
//! - `direction` is the bone's unit vector in the *world* frame of the rest pose, where every
//!   bone frame is world-aligned. A bone rotates about its start (its parent's end).
//! - `axis a b c XYZ` defines the bone's axis frame C = Rz(c)·Ry(b)·Rx(a) (the letters give the
//!   order in which the rotations apply about fixed axes). AMC values are the bone's motion
//!   rotation M in that frame, composed in the `dof` order the same way (X first for
//!   `rx ry rz`). The bone's rotation relative to its parent is then `C · M · C⁻¹`, and its end
//!   is `start + world_rot · (length · direction)`. The root works the same way with
//!   `orientation` as its axis frame, `axis` as its order and `order` listing the AMC values;
//!   AMC `TX TY TZ` give the root position (`position` is used where the root has none).
//! - Angles are in `:units angle` (deg or rad); an AMC `:DEGREES` / `:RADIANS` line overrides.
//!
//! Skeleton built from that: joint 0 `root`, then one joint per bone placed at the bone's
//! *start* (so `lfemur` is the hip, `ltibia` the knee, `lfoot` the ankle), its offset being the
//! parent bone's `length · direction`; each bone without children gets an end joint
//! `<bone>_end` at its tip. Joints are in depth-first order of `:hierarchy`.
//!
//! World frame: CMU is Y up, Z forward, X left (the rest pose faces +Z); it is turned into
//! Z up, X forward, Y left with [`crate::rot::world_from_y_up`] (`(x, y, z) ↦ (z, x, y)`), a
//! proper rotation. The subject walks in arbitrary directions; nothing is re-centred.

use std::collections::HashMap;

use nalgebra::{UnitQuaternion, Vector3};

use super::{INCH_M, check_fps, clip_name, number, numbers, show};
use crate::MotionError;
use crate::human::{HumanFrame, HumanMotion, SkelJoint, Skeleton, SourceFormat};
use crate::rot::{Axis, compose_extrinsic, world_from_y_up};

/// The CMU capture rate.
pub const CMU_FPS: f64 = 120.0;

/// Angle unit of an ASF/AMC pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AngleUnit {
    Degrees,
    Radians,
}

impl AngleUnit {
    fn to_rad(self, v: f64) -> f64 {
        match self {
            AngleUnit::Degrees => v.to_radians(),
            AngleUnit::Radians => v,
        }
    }
}

/// `:units` of an ASF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AsfUnits {
    pub mass: f64,
    /// The `length` factor: file lengths are `inches · length`.
    pub length: f64,
    pub angle: AngleUnit,
}

impl AsfUnits {
    /// Metres per file length unit (`0.0254 / length`).
    pub fn metres_per_unit(&self) -> f64 {
        INCH_M / self.length
    }
}

impl Default for AsfUnits {
    fn default() -> Self {
        Self { mass: 1.0, length: 1.0, angle: AngleUnit::Degrees }
    }
}

/// A root or bone degree of freedom.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dof {
    Translation(Axis),
    Rotation(Axis),
}

/// The `:root` section.
#[derive(Debug, Clone, PartialEq)]
pub struct AsfRoot {
    /// The AMC root values, in order.
    pub order: Vec<Dof>,
    /// Order of the `orientation` angles.
    pub axis_order: [Axis; 3],
    /// Rest position, file units, ASF frame.
    pub position: [f64; 3],
    pub orientation_rad: [f64; 3],
}

/// One `:bonedata` entry.
#[derive(Debug, Clone, PartialEq)]
pub struct AsfBone {
    pub id: Option<i64>,
    pub name: String,
    /// Unit direction, ASF (Y-up) frame.
    pub direction: [f64; 3],
    /// Length, file units.
    pub length: f64,
    pub axis_rad: [f64; 3],
    pub axis_order: [Axis; 3],
    /// Rotational degrees of freedom, in AMC value order.
    pub dof: Vec<Axis>,
    pub limits_rad: Vec<(f64, f64)>,
    /// The skeleton joint at the start of this bone.
    pub joint: usize,
}

/// A parsed ASF: the raw sections plus the converted [`Skeleton`].
#[derive(Debug, Clone, PartialEq)]
pub struct Asf {
    pub name: String,
    pub units: AsfUnits,
    pub root: AsfRoot,
    pub bones: Vec<AsfBone>,
    /// World convention (metres, Z up).
    pub skeleton: Skeleton,
}

#[derive(Clone, Copy, PartialEq)]
enum Section {
    None,
    Skip,
    Units,
    Root,
    BoneData,
    Hierarchy,
}

#[derive(Default)]
struct RawBone {
    line: usize,
    id: Option<i64>,
    name: Option<String>,
    direction: Option<[f64; 3]>,
    length: Option<f64>,
    axis: Option<([f64; 3], [Axis; 3])>,
    dof: Vec<Axis>,
    limits: Vec<(f64, f64)>,
    in_limits: bool,
}

fn axis_order(token: &str) -> Result<[Axis; 3], String> {
    let axes: Vec<Axis> = token.chars().filter_map(Axis::from_char).collect();
    let valid = token.chars().count() == 3
        && axes.len() == 3
        && axes[0] != axes[1]
        && axes[1] != axes[2]
        && axes[0] != axes[2];
    match (valid, axes.as_slice()) {
        (true, [a, b, c]) => Ok([*a, *b, *c]),
        _ => Err(format!("axis order `{}` is not a permutation of XYZ", show(token))),
    }
}

fn three(tokens: &[&str], what: &str) -> Result<[f64; 3], String> {
    let v = numbers(tokens.iter().copied(), 3, what)?;
    Ok([v[0], v[1], v[2]])
}

/// Limit values may be `inf` / `-inf`; NaN is refused.
fn limit_value(token: &str) -> Result<f64, String> {
    match token.to_ascii_lowercase().as_str() {
        "inf" | "+inf" => Ok(f64::INFINITY),
        "-inf" => Ok(f64::NEG_INFINITY),
        _ => number(token),
    }
}

/// Parses `(a b)` pairs from the tokens of a `limits` line.
fn parse_limits(tokens: &[&str], out: &mut Vec<(f64, f64)>) -> Result<(), String> {
    let joined = tokens.join(" ");
    let mut rest = joined.as_str();
    while let Some(open) = rest.find('(') {
        let close = rest[open..].find(')').map(|c| open + c).ok_or("limits: `(` without `)`")?;
        let inner: Vec<&str> = rest[open + 1..close].split_whitespace().collect();
        if inner.len() != 2 {
            return Err(format!("limits: expected 2 values in `({})`", show(&rest[open + 1..close])));
        }
        let (lo, hi) = (limit_value(inner[0])?, limit_value(inner[1])?);
        out.push((lo, hi));
        rest = &rest[close + 1..];
    }
    if !rest.trim().is_empty() {
        return Err(format!("limits: unexpected `{}`", show(rest.trim())));
    }
    Ok(())
}

fn dof_token(token: &str) -> Option<Dof> {
    let t = token.to_ascii_lowercase();
    let mut chars = t.chars();
    let kind = chars.next()?;
    let axis = Axis::from_char(chars.next()?)?;
    if chars.next().is_some() {
        return None;
    }
    match kind {
        't' => Some(Dof::Translation(axis)),
        'r' => Some(Dof::Rotation(axis)),
        _ => None,
    }
}

/// Parses an ASF skeleton. `source_name` names the file in errors.
pub fn parse_asf(text: &str, source_name: &str) -> Result<Asf, MotionError> {
    let err = |line: usize, msg: String| MotionError::line(source_name, line, msg);
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }
    let mut section = Section::None;
    let mut skel_name = clip_name(source_name);
    let mut units = AsfUnits::default();
    let mut root_order: Option<Vec<Dof>> = None;
    let mut root_axis = [Axis::X, Axis::Y, Axis::Z];
    let mut root_position = [0.0; 3];
    let mut root_orientation = [0.0; 3];
    let mut bones: Vec<RawBone> = Vec::new();
    let mut current: Option<RawBone> = None;
    let mut hierarchy: Vec<(usize, Vec<String>)> = Vec::new();
    let mut in_hierarchy_block = false;
    let mut hierarchy_done = false;
    let mut seen_bonedata = false;
    let mut seen_hierarchy = false;

    for (i, raw_line) in text.lines().enumerate() {
        let line = i + 1;
        let content = raw_line.split('#').next().unwrap_or("");
        let tokens: Vec<&str> = content.split_whitespace().collect();
        let Some(&first) = tokens.first() else { continue };
        if let Some(keyword) = first.strip_prefix(':') {
            if current.is_some() {
                return Err(err(line, format!("`{}` inside a bone (missing `end`)", show(first))));
            }
            section = match keyword.to_ascii_lowercase().as_str() {
                "version" => Section::None,
                "name" => {
                    if tokens.len() > 1 {
                        skel_name = tokens[1..].join(" ");
                    }
                    Section::None
                }
                "units" => Section::Units,
                "root" => Section::Root,
                "bonedata" => {
                    seen_bonedata = true;
                    Section::BoneData
                }
                "hierarchy" => {
                    seen_hierarchy = true;
                    Section::Hierarchy
                }
                _ => Section::Skip, // :documentation and anything unknown
            };
            continue;
        }
        match section {
            Section::None => return Err(err(line, format!("unexpected `{}` outside a section", show(first)))),
            Section::Skip => {}
            Section::Units => {
                let value = tokens.get(1).ok_or_else(|| err(line, format!("`{}` has no value", show(first))))?;
                match first.to_ascii_lowercase().as_str() {
                    "mass" => units.mass = number(value).map_err(|m| err(line, m))?,
                    "length" => {
                        let v = number(value).map_err(|m| err(line, m))?;
                        if v <= 0.0 {
                            return Err(err(line, format!("length unit {v} is not positive")));
                        }
                        units.length = v;
                    }
                    "angle" => {
                        units.angle = match value.to_ascii_lowercase().as_str() {
                            "deg" | "degree" | "degrees" => AngleUnit::Degrees,
                            "rad" | "radian" | "radians" => AngleUnit::Radians,
                            other => return Err(err(line, format!("angle unit `{}` is not deg or rad", show(other)))),
                        }
                    }
                    _ => {}
                }
            }
            Section::Root => match first.to_ascii_lowercase().as_str() {
                "order" => {
                    let order = tokens[1..]
                        .iter()
                        .map(|t| dof_token(t).ok_or_else(|| err(line, format!("root order: unknown dof `{}`", show(t)))))
                        .collect::<Result<Vec<Dof>, MotionError>>()?;
                    for (k, d) in order.iter().enumerate() {
                        if order[..k].contains(d) {
                            return Err(err(line, "root order repeats a dof".into()));
                        }
                    }
                    root_order = Some(order);
                }
                "axis" => {
                    let t = tokens.get(1).ok_or_else(|| err(line, "root axis has no value".into()))?;
                    root_axis = axis_order(t).map_err(|m| err(line, m))?;
                }
                "position" => root_position = three(&tokens[1..], "root position").map_err(|m| err(line, m))?,
                "orientation" => {
                    root_orientation = three(&tokens[1..], "root orientation").map_err(|m| err(line, m))?
                }
                other => return Err(err(line, format!("unknown root field `{}`", show(other)))),
            },
            Section::BoneData => {
                let key = first.to_ascii_lowercase();
                let Some(bone) = current.as_mut() else {
                    if key == "begin" {
                        current = Some(RawBone { line, ..RawBone::default() });
                        continue;
                    }
                    return Err(err(line, format!("expected `begin`, got `{}`", show(first))));
                };
                if bone.in_limits && first.starts_with('(') {
                    parse_limits(&tokens, &mut bone.limits).map_err(|m| err(line, m))?;
                    continue;
                }
                bone.in_limits = false;
                match key.as_str() {
                    "begin" => return Err(err(line, "`begin` inside a bone (missing `end`)".into())),
                    "end" => {
                        if let Some(b) = current.take() {
                            bones.push(b);
                        }
                    }
                    "id" => {
                        let t = tokens.get(1).ok_or_else(|| err(line, "id has no value".into()))?;
                        bone.id = Some(t.parse().map_err(|_| err(line, format!("id `{}` is not an integer", show(t))))?);
                    }
                    "name" => {
                        let t = tokens.get(1).ok_or_else(|| err(line, "name has no value".into()))?;
                        bone.name = Some((*t).to_owned());
                    }
                    "direction" => {
                        let d = three(&tokens[1..], "direction").map_err(|m| err(line, m))?;
                        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                        if !(n > 0.5 && n < 1.5) {
                            return Err(err(line, format!("direction has norm {n}, expected a unit vector")));
                        }
                        bone.direction = Some(d);
                    }
                    "length" => {
                        let t = tokens.get(1).ok_or_else(|| err(line, "length has no value".into()))?;
                        let v = number(t).map_err(|m| err(line, m))?;
                        if v < 0.0 || tokens.len() != 2 {
                            return Err(err(line, "expected one non-negative length".into()));
                        }
                        bone.length = Some(v);
                    }
                    "axis" => {
                        if tokens.len() != 5 {
                            return Err(err(line, format!("expected 3 angles and an order for axis, got {} values", tokens.len() - 1)));
                        }
                        let a = three(&tokens[1..4], "axis").map_err(|m| err(line, m))?;
                        let order = axis_order(tokens[4]).map_err(|m| err(line, m))?;
                        bone.axis = Some((a, order));
                    }
                    "dof" => {
                        for t in &tokens[1..] {
                            match dof_token(t) {
                                Some(Dof::Rotation(a)) if !bone.dof.contains(&a) => bone.dof.push(a),
                                Some(Dof::Rotation(_)) => return Err(err(line, format!("dof `{}` repeated", show(t)))),
                                _ => {
                                    return Err(err(
                                        line,
                                        format!("dof `{}` is not supported (bones may have rx, ry, rz)", show(t)),
                                    ));
                                }
                            }
                        }
                    }
                    "limits" => {
                        parse_limits(&tokens[1..], &mut bone.limits).map_err(|m| err(line, m))?;
                        bone.in_limits = true;
                    }
                    _ => {} // bodymass, cofmass, ...
                }
            }
            Section::Hierarchy => {
                let key = first.to_ascii_lowercase();
                if hierarchy_done {
                    return Err(err(line, format!("unexpected `{}` after the hierarchy's `end`", show(first))));
                }
                if !in_hierarchy_block {
                    if key != "begin" {
                        return Err(err(line, format!("expected `begin`, got `{}`", show(first))));
                    }
                    in_hierarchy_block = true;
                } else if key == "end" {
                    in_hierarchy_block = false;
                    hierarchy_done = true;
                } else {
                    hierarchy.push((line, tokens.iter().map(|t| (*t).to_owned()).collect()));
                }
            }
        }
    }
    let last_line = text.lines().count();
    if let Some(b) = &current {
        return Err(err(b.line, "bone has no `end` (truncated?)".into()));
    }
    if !seen_bonedata || !seen_hierarchy {
        return Err(MotionError::invalid(source_name, "missing :bonedata or :hierarchy (truncated?)"));
    }
    if in_hierarchy_block || !hierarchy_done {
        return Err(err(last_line, ":hierarchy has no `end` (truncated?)".into()));
    }
    let root_order = root_order.unwrap_or_else(|| {
        vec![
            Dof::Translation(Axis::X),
            Dof::Translation(Axis::Y),
            Dof::Translation(Axis::Z),
            Dof::Rotation(Axis::X),
            Dof::Rotation(Axis::Y),
            Dof::Rotation(Axis::Z),
        ]
    });

    // Finish the bones.
    let mut finished: Vec<AsfBone> = Vec::with_capacity(bones.len());
    let mut by_name: HashMap<String, usize> = HashMap::new();
    for b in bones {
        let name = b.name.ok_or_else(|| err(b.line, "bone has no name".into()))?;
        let direction = b.direction.ok_or_else(|| err(b.line, format!("bone {name} has no direction")))?;
        let length = b.length.ok_or_else(|| err(b.line, format!("bone {name} has no length")))?;
        let (axis, axis_order) = b.axis.ok_or_else(|| err(b.line, format!("bone {name} has no axis")))?;
        if !b.limits.is_empty() && b.limits.len() != b.dof.len() {
            return Err(err(b.line, format!("bone {name}: {} dof but {} limits", b.dof.len(), b.limits.len())));
        }
        if name == "root" || by_name.contains_key(&name) {
            return Err(err(b.line, format!("bone name `{}` is used twice", show(&name))));
        }
        by_name.insert(name.clone(), finished.len());
        let to_rad = |v: f64| units.angle.to_rad(v);
        finished.push(AsfBone {
            id: b.id,
            name,
            direction,
            length,
            axis_rad: axis.map(to_rad),
            axis_order,
            dof: b.dof,
            limits_rad: b.limits.iter().map(|(lo, hi)| (to_rad(*lo), to_rad(*hi))).collect(),
            joint: 0,
        });
    }

    // Hierarchy: children per parent (None = root), in listed order.
    let mut children: HashMap<Option<usize>, Vec<usize>> = HashMap::new();
    let mut has_parent = vec![false; finished.len()];
    for (line, names) in &hierarchy {
        let parent = match names[0].as_str() {
            "root" => None,
            n => Some(*by_name.get(n).ok_or_else(|| err(*line, format!("unknown bone `{}` in :hierarchy", show(n))))?),
        };
        for child in &names[1..] {
            let c = *by_name.get(child).ok_or_else(|| err(*line, format!("unknown bone `{}` in :hierarchy", show(child))))?;
            if has_parent[c] {
                return Err(err(*line, format!("bone {child} has two parents")));
            }
            has_parent[c] = true;
            children.entry(parent).or_default().push(c);
        }
    }

    // Depth-first (pre-order) over the hierarchy, iteratively.
    let scale = units.metres_per_unit();
    let world_from_asf = world_from_y_up();
    let bone_vec = |b: &AsfBone| -> Vector3<f64> {
        world_from_asf * (Vector3::from(b.direction) * (b.length * scale))
    };
    let mut joints = vec![SkelJoint { name: "root".into(), parent: None, offset_m: Vector3::zeros() }];
    // The bone whose start each joint is (None for the root and end joints).
    let mut joint_bone: Vec<Option<usize>> = vec![None];
    let mut stack: Vec<(usize, usize)> = Vec::new(); // (bone, parent joint)
    let push_children = |stack: &mut Vec<(usize, usize)>, parent: Option<usize>, parent_joint: usize| {
        if let Some(cs) = children.get(&parent) {
            for c in cs.iter().rev() {
                stack.push((*c, parent_joint));
            }
        }
    };
    push_children(&mut stack, None, 0);
    let mut visited = vec![false; finished.len()];
    while let Some((b, parent_joint)) = stack.pop() {
        if visited[b] {
            return Err(MotionError::invalid(source_name, format!("bone {} is reached twice in :hierarchy", finished[b].name)));
        }
        visited[b] = true;
        // This bone starts at its parent bone's end (the root has no length).
        let offset = match joint_bone.get(parent_joint).copied().flatten() {
            Some(parent_bone) => bone_vec(&finished[parent_bone]),
            None => Vector3::zeros(),
        };
        let joint = joints.len();
        joints.push(SkelJoint { name: finished[b].name.clone(), parent: Some(parent_joint), offset_m: offset });
        joint_bone.push(Some(b));
        finished[b].joint = joint;
        if children.get(&Some(b)).is_none_or(|c| c.is_empty()) {
            joints.push(SkelJoint {
                name: format!("{}_end", finished[b].name),
                parent: Some(joint),
                offset_m: bone_vec(&finished[b]),
            });
            joint_bone.push(None);
        } else {
            push_children(&mut stack, Some(b), joint);
        }
    }
    if let Some(b) = visited.iter().position(|v| !v) {
        return Err(MotionError::invalid(source_name, format!("bone {} is not connected to the root in :hierarchy", finished[b].name)));
    }
    let skeleton = Skeleton { joints };
    skeleton.check().map_err(|m| MotionError::invalid(source_name, m))?;

    let to_rad = |v: f64| units.angle.to_rad(v);
    Ok(Asf {
        name: skel_name,
        units,
        root: AsfRoot {
            order: root_order,
            axis_order: root_axis,
            position: root_position,
            orientation_rad: root_orientation.map(to_rad),
        },
        bones: finished,
        skeleton,
    })
}

/// Parses an AMC motion against its ASF. `fps` is the capture rate ([`CMU_FPS`] for CMU).
/// Every bone with degrees of freedom must appear in every frame; frames are numbered
/// consecutively.
pub fn parse_amc(text: &str, asf: &Asf, source_name: &str, fps: f64) -> Result<HumanMotion, MotionError> {
    let err = |line: usize, msg: String| MotionError::line(source_name, line, msg);
    check_fps(source_name, fps)?;
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }
    let scale = asf.units.metres_per_unit();
    let world_from_asf = world_from_y_up();
    // world_from_axis = P · C per bone; the bone's local rotation is (P C) M (P C)⁻¹.
    let axis_frame = |angles: [f64; 3], order: [Axis; 3]| -> UnitQuaternion<f64> {
        world_from_asf * compose_extrinsic(order.iter().map(|a| (*a, angles[a.index()])))
    };
    let bone_frames: Vec<(UnitQuaternion<f64>, UnitQuaternion<f64>)> = asf
        .bones
        .iter()
        .map(|b| {
            let f = axis_frame(b.axis_rad, b.axis_order);
            (f, f.inverse())
        })
        .collect();
    let root_frame = axis_frame(asf.root.orientation_rad, asf.root.axis_order);
    let root_frame_inv = root_frame.inverse();
    let by_name: HashMap<&str, usize> = asf.bones.iter().enumerate().map(|(i, b)| (b.name.as_str(), i)).collect();
    let n_joints = asf.skeleton.len();
    let required: Vec<usize> = (0..asf.bones.len()).filter(|b| !asf.bones[*b].dof.is_empty()).collect();

    let mut angle = asf.units.angle;
    let mut frames: Vec<HumanFrame> = Vec::new();
    let mut seen_bone = vec![usize::MAX; asf.bones.len()];
    let mut seen_root = false;
    let mut frame_line = 0;
    let mut frame_number: Option<i64> = None;
    let mut current: Option<HumanFrame> = None;
    let mut values: Vec<f64> = Vec::with_capacity(8);

    let finish = |frame: Option<HumanFrame>,
                  seen_root: bool,
                  seen_bone: &[usize],
                  frames: &mut Vec<HumanFrame>,
                  frame_line: usize,
                  number: Option<i64>|
     -> Result<(), MotionError> {
        let Some(frame) = frame else { return Ok(()) };
        let index = frames.len();
        let missing: Vec<&str> =
            required.iter().filter(|b| seen_bone[**b] != index).map(|b| asf.bones[*b].name.as_str()).collect();
        if !seen_root || !missing.is_empty() {
            let mut names = if seen_root { Vec::new() } else { vec!["root"] };
            names.extend(missing);
            return Err(err(
                frame_line,
                format!("frame {} is missing {} (truncated?)", number.unwrap_or(0), names.join(", ")),
            ));
        }
        frames.push(frame);
        Ok(())
    };

    for (i, raw_line) in text.lines().enumerate() {
        let line = i + 1;
        let content = raw_line.split('#').next().unwrap_or("");
        let mut tokens = content.split_ascii_whitespace();
        let Some(first) = tokens.next() else { continue };
        if let Some(keyword) = first.strip_prefix(':') {
            if current.is_some() || !frames.is_empty() {
                return Err(err(line, format!("header `{}` after the first frame", show(first))));
            }
            match keyword.to_ascii_uppercase().as_str() {
                "DEGREES" => angle = AngleUnit::Degrees,
                "RADIANS" => angle = AngleUnit::Radians,
                _ => {}
            }
            continue;
        }
        let rest_is_empty = content.split_ascii_whitespace().nth(1).is_none();
        if rest_is_empty && first.bytes().all(|c| c.is_ascii_digit()) {
            let n: i64 = first.parse().map_err(|_| err(line, format!("frame number `{}` is too large", show(first))))?;
            if let Some(prev) = frame_number
                && n != prev + 1
            {
                return Err(err(line, format!("frame number {n} does not follow {prev}")));
            }
            finish(current.take(), seen_root, &seen_bone, &mut frames, frame_line, frame_number)?;
            frame_number = Some(n);
            frame_line = line;
            seen_root = false;
            current = Some(HumanFrame {
                root_pos_m: world_from_asf * (Vector3::from(asf.root.position) * scale),
                local_rot: vec![UnitQuaternion::identity(); n_joints],
                joint_offset_m: Vec::new(),
            });
            continue;
        }
        let Some(frame) = current.as_mut() else {
            return Err(err(line, format!("expected a frame number, got `{}`", show(first))));
        };
        values.clear();
        for t in tokens {
            values.push(number(t).map_err(|m| err(line, format!("bone {}: {m}", show(first))))?);
        }
        if first == "root" {
            if seen_root {
                return Err(err(line, "root appears twice in one frame".into()));
            }
            seen_root = true;
            if values.len() != asf.root.order.len() {
                return Err(err(line, format!("expected {} values for root, got {}", asf.root.order.len(), values.len())));
            }
            let mut pos = Vector3::from(asf.root.position);
            let mut rot = Vec::with_capacity(3);
            for (dof, v) in asf.root.order.iter().zip(&values) {
                match dof {
                    Dof::Translation(a) => pos[a.index()] = *v,
                    Dof::Rotation(a) => rot.push((*a, angle.to_rad(*v))),
                }
            }
            frame.root_pos_m = world_from_asf * (pos * scale);
            if let Some(slot) = frame.local_rot.first_mut() {
                *slot = root_frame * compose_extrinsic(rot) * root_frame_inv;
            }
            continue;
        }
        let b = *by_name
            .get(first)
            .ok_or_else(|| err(line, format!("unknown bone `{}` (not in the ASF)", show(first))))?;
        let bone = &asf.bones[b];
        if values.len() != bone.dof.len() {
            return Err(err(line, format!("expected {} values for bone {}, got {}", bone.dof.len(), bone.name, values.len())));
        }
        if seen_bone[b] == frames.len() {
            return Err(err(line, format!("bone {} appears twice in one frame", bone.name)));
        }
        seen_bone[b] = frames.len();
        let m = compose_extrinsic(bone.dof.iter().zip(&values).map(|(a, v)| (*a, angle.to_rad(*v))));
        let (f, f_inv) = &bone_frames[b];
        if let Some(slot) = frame.local_rot.get_mut(bone.joint) {
            *slot = f * m * f_inv;
        }
    }
    finish(current.take(), seen_root, &seen_bone, &mut frames, frame_line, frame_number)?;
    if frames.is_empty() {
        return Err(MotionError::invalid(source_name, "no frames"));
    }
    Ok(HumanMotion {
        name: clip_name(source_name),
        fps,
        format: SourceFormat::CmuAsf,
        skeleton: asf.skeleton.clone(),
        frames,
    })
}

#[cfg(test)]
#[path = "cmu_tests.rs"]
mod tests;
