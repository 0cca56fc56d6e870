//! BVH (Biovision hierarchy), any skeleton.
//!
//! - `HIERARCHY`: one `ROOT`, nested `JOINT`s and `End Site`s, each with `OFFSET x y z` (in the
//!   parent's frame) and, except end sites, `CHANNELS n ...` with any subset and order of
//!   `Xposition Yposition Zposition Xrotation Yrotation Zrotation`.
//! - `MOTION`: `Frames: N`, `Frame Time: dt` (fps = 1/dt), then N lines of values, one line
//!   per frame, in the order the channels were declared.
//! - Rotation channels (degrees) compose in listed order, outermost first:
//!   `Zrotation Xrotation Yrotation` is `Rz · Rx · Ry`.
//! - Position channels replace the matching `OFFSET` components. On the root they give the
//!   root position; on other joints they give that joint's offset from its parent in that
//!   frame ([`crate::human::HumanFrame::joint_offset_m`]): exporters often put the motion on
//!   `Hips` below a static `Root`, and the walk then travels as it did. Such joints are listed
//!   in [`BvhImport::translated_joints`].
//! - End sites become joints named `<parent>_end`.
//!
//! Units and up axis are guessed unless given in [`BvhOptions`]:
//! - up: the axis (Y or Z) from the feet to the head in the rest pose when the names show
//!   them (`Head`, `*Foot`/`*Ankle`/`*Toe*`), otherwise the axis along which the legs (the root's
//!   branches other than the largest one) extend most; Y when neither can tell.
//! - units: from the rest-pose height `h` along up: `h ≤ 5` metres, `h ≤ 500` centimetres,
//!   else millimetres (inches are never guessed; give them explicitly).
//!
//! World frame: a Y-up file is taken as the usual BVH convention (Y up, facing +Z, X left) and
//! turned with [`crate::rot::world_from_y_up`] (`(x, y, z) ↦ (z, x, y)`); a Z-up file is taken
//! as already Z up, X forward, Y left (no rotation). Lengths are scaled to metres.

use nalgebra::{UnitQuaternion, Vector3};

use super::{check_fps, clip_name, number, show};
use crate::MotionError;
use crate::canon::{Canon, canonical_map};
use crate::human::{HumanFrame, HumanMotion, SkelJoint, Skeleton, SourceFormat};
use crate::rot::{Axis, axis_rotation, conjugate, world_from_y_up};

/// A length unit of a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LengthUnit {
    Metres,
    Centimetres,
    Millimetres,
    Inches,
}

impl LengthUnit {
    pub fn metres_per_unit(self) -> f64 {
        match self {
            LengthUnit::Metres => 1.0,
            LengthUnit::Centimetres => 0.01,
            LengthUnit::Millimetres => 0.001,
            LengthUnit::Inches => super::INCH_M,
        }
    }
}

/// The up axis of a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpAxis {
    /// Y up, facing +Z, X left (the common BVH convention).
    Y,
    /// Z up, facing +X, Y left.
    Z,
}

/// Overrides for the guessed conventions (`None` = guess).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BvhOptions {
    pub units: Option<LengthUnit>,
    pub up: Option<UpAxis>,
}

/// A parsed BVH with the conventions that were used.
#[derive(Debug, Clone, PartialEq)]
pub struct BvhImport {
    pub motion: HumanMotion,
    pub units: LengthUnit,
    pub up: UpAxis,
    /// Non-root joints with position channels (applied per frame as their offset).
    pub translated_joints: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Channel {
    Position(Axis),
    Rotation(Axis),
}

struct RawJoint {
    name: String,
    parent: Option<usize>,
    offset: Option<Vector3<f64>>,
    channels: Vec<Channel>,
    is_end: bool,
    line: usize,
}

struct Tokens<'a> {
    items: Vec<(usize, &'a str)>,
    at: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn next(&mut self) -> Option<(usize, &'a str)> {
        let t = self.items.get(self.at).copied();
        self.at += 1;
        t
    }
}

fn parse_channel(token: &str) -> Option<Channel> {
    let lower = token.to_ascii_lowercase();
    let mut chars = lower.chars();
    let axis = Axis::from_char(chars.next()?)?;
    match chars.as_str() {
        "position" => Some(Channel::Position(axis)),
        "rotation" => Some(Channel::Rotation(axis)),
        _ => None,
    }
}

/// Parses a BVH file. `source_name` names it in errors.
pub fn parse_bvh(text: &str, source_name: &str, opts: &BvhOptions) -> Result<BvhImport, MotionError> {
    let err = |line: usize, msg: String| MotionError::line(source_name, line, msg);
    if text.trim().is_empty() {
        return Err(MotionError::invalid(source_name, "empty input"));
    }

    // Split into the hierarchy tokens and the motion lines.
    let mut items = Vec::new();
    let mut motion_line = None;
    let mut last_line = 0;
    for (i, line) in text.lines().enumerate() {
        last_line = i + 1;
        let mut toks = line.split_whitespace().peekable();
        if toks.peek().is_some_and(|t| t.eq_ignore_ascii_case("MOTION")) {
            motion_line = Some(i + 1);
            if toks.nth(1).is_some() {
                return Err(err(i + 1, "unexpected text after MOTION".into()));
            }
            break;
        }
        items.extend(toks.map(|t| (i + 1, t)));
    }
    let mut tokens = Tokens { items, at: 0, last_line };
    let joints = parse_hierarchy(&mut tokens, source_name)?;
    let motion_line = motion_line.ok_or_else(|| err(tokens.last_line, "no MOTION section (truncated?)".into()))?;

    // Motion header and frames.
    let mut lines = text.lines().enumerate().skip(motion_line).filter(|(_, l)| !l.trim().is_empty());
    let header = |lines: &mut dyn Iterator<Item = (usize, &str)>, key: &str| -> Result<(usize, f64), MotionError> {
        let (i, l) = lines.next().ok_or_else(|| err(last_line, format!("no `{key}` line (truncated?)")))?;
        let l = l.trim();
        let value = match l.get(..key.len()) {
            Some(k) if k.eq_ignore_ascii_case(key) => l[key.len()..].trim(),
            _ => return Err(err(i + 1, format!("expected `{key}`, got `{}`", show(l)))),
        };
        Ok((i + 1, number(value).map_err(|m| err(i + 1, m))?))
    };
    let (frames_line, n_frames) = header(&mut lines, "Frames:")?;
    if n_frames < 0.0 || n_frames.fract() != 0.0 || n_frames > 1e8 {
        return Err(err(frames_line, format!("frame count {n_frames} is not a count")));
    }
    let n_frames = n_frames as usize;
    let (time_line, frame_time) = header(&mut lines, "Frame Time:")?;
    if frame_time.is_nan() || frame_time <= 0.0 {
        return Err(err(time_line, format!("frame time {frame_time} is not positive")));
    }
    let fps = 1.0 / frame_time;
    check_fps(source_name, fps)?;
    if n_frames == 0 {
        return Err(err(frames_line, "no frames".into()));
    }
    let n_channels: usize = joints.iter().map(|j| j.channels.len()).sum();
    // Bounded by the text: a huge declared count cannot allocate more than the file holds.
    let mut data: Vec<f64> = Vec::with_capacity(n_frames.saturating_mul(n_channels).min(text.len() / 2 + 1));
    let mut read = 0;
    let mut data_last_line = time_line;
    for (i, l) in lines {
        if read == n_frames {
            return Err(err(i + 1, format!("more frame lines than the declared {n_frames}")));
        }
        let before = data.len();
        for t in l.split_whitespace() {
            data.push(number(t).map_err(|m| err(i + 1, format!("frame {read}: {m}")))?);
        }
        let got = data.len() - before;
        if got != n_channels {
            return Err(err(i + 1, format!("frame {read} has {got} values, expected {n_channels} (one per declared channel)")));
        }
        read += 1;
        data_last_line = i + 1;
    }
    if read != n_frames {
        return Err(err(data_last_line, format!("expected {n_frames} frames, got {read} (truncated?)")));
    }

    // Conventions.
    let names: Vec<String> = joints.iter().map(|j| j.name.clone()).collect();
    let parents: Vec<Option<usize>> = joints.iter().map(|j| j.parent).collect();
    let offsets: Vec<Vector3<f64>> = joints.iter().map(|j| j.offset.unwrap_or_else(Vector3::zeros)).collect();
    let mut rest: Vec<Vector3<f64>> = Vec::with_capacity(joints.len());
    for (i, p) in parents.iter().enumerate() {
        let base = p.and_then(|p| rest.get(p).copied()).unwrap_or_else(Vector3::zeros);
        rest.push(base + offsets[i]);
    }
    let up = opts.up.unwrap_or_else(|| guess_up(&names, &parents, &offsets, &rest));
    let up_index = match up {
        UpAxis::Y => 1,
        UpAxis::Z => 2,
    };
    let units = opts.units.unwrap_or_else(|| {
        let (lo, hi) = rest.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p[up_index]), hi.max(p[up_index]))
        });
        let h = hi - lo;
        if h.is_nan() || h <= 5.0 {
            LengthUnit::Metres
        } else if h <= 500.0 {
            LengthUnit::Centimetres
        } else {
            LengthUnit::Millimetres
        }
    });
    let scale = units.metres_per_unit();
    let world_from_file = match up {
        UpAxis::Y => world_from_y_up(),
        UpAxis::Z => UnitQuaternion::identity(),
    };

    let skeleton = Skeleton {
        joints: joints
            .iter()
            .zip(&offsets)
            .map(|(j, o)| SkelJoint { name: j.name.clone(), parent: j.parent, offset_m: world_from_file * (o * scale) })
            .collect(),
    };
    skeleton.check().map_err(|m| MotionError::invalid(source_name, m))?;
    let translated_joints: Vec<String> = joints
        .iter()
        .filter(|j| j.parent.is_some() && j.channels.iter().any(|c| matches!(c, Channel::Position(_))))
        .map(|j| j.name.clone())
        .collect();

    let mut frames = Vec::with_capacity(n_frames);
    for values in data.chunks_exact(n_channels.max(1)).take(n_frames) {
        frames.push(frame_from_values(&joints, &offsets, values, scale, &world_from_file));
    }
    if n_channels == 0 {
        // No channels at all: every frame is the rest pose.
        let rest_frame = frame_from_values(&joints, &offsets, &[], scale, &world_from_file);
        frames = vec![rest_frame; n_frames];
    }
    Ok(BvhImport {
        motion: HumanMotion { name: clip_name(source_name), fps, format: SourceFormat::Bvh, skeleton, frames },
        units,
        up,
        translated_joints,
    })
}

fn frame_from_values(
    joints: &[RawJoint],
    offsets: &[Vector3<f64>],
    values: &[f64],
    scale: f64,
    world_from_file: &UnitQuaternion<f64>,
) -> HumanFrame {
    let mut col = 0;
    let mut local_rot = Vec::with_capacity(joints.len());
    let mut joint_offset_m = Vec::new();
    let mut root_pos = offsets.first().copied().unwrap_or_else(Vector3::zeros);
    for (j, joint) in joints.iter().enumerate() {
        let mut rot = UnitQuaternion::identity();
        let mut offset: Option<Vector3<f64>> = None;
        for c in &joint.channels {
            let v = values.get(col).copied().unwrap_or(0.0);
            col += 1;
            match c {
                Channel::Rotation(a) => rot *= axis_rotation(*a, v.to_radians()),
                Channel::Position(a) if j == 0 => root_pos[a.index()] = v,
                Channel::Position(a) => offset.get_or_insert(offsets[j])[a.index()] = v,
            }
        }
        if let Some(o) = offset {
            joint_offset_m.push((j, world_from_file * (o * scale)));
        }
        local_rot.push(conjugate(world_from_file, &rot));
    }
    HumanFrame { root_pos_m: world_from_file * (root_pos * scale), local_rot, joint_offset_m }
}

fn parse_hierarchy(tokens: &mut Tokens<'_>, source_name: &str) -> Result<Vec<RawJoint>, MotionError> {
    let err = |line: usize, msg: String| MotionError::line(source_name, line, msg);
    let last_line = tokens.last_line;
    let eof = |what: &str| err(last_line, format!("unexpected end of input in {what} (truncated?)"));
    match tokens.next() {
        Some((_, t)) if t.eq_ignore_ascii_case("HIERARCHY") => {}
        Some((line, t)) => return Err(err(line, format!("expected HIERARCHY, got `{}`", show(t)))),
        None => return Err(MotionError::invalid(source_name, "no HIERARCHY")),
    }
    let mut joints: Vec<RawJoint> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    let mut closed = false;
    while let Some((line, tok)) = tokens.next() {
        if closed {
            if tok.eq_ignore_ascii_case("ROOT") {
                return Err(err(line, "a second ROOT is not supported".into()));
            }
            return Err(err(line, format!("expected MOTION after the hierarchy, got `{}`", show(tok))));
        }
        let upper = tok.to_ascii_uppercase();
        match upper.as_str() {
            "ROOT" | "JOINT" | "END" => {
                let is_end = upper == "END";
                if upper == "ROOT" && !joints.is_empty() {
                    return Err(err(line, "a second ROOT is not supported".into()));
                }
                if upper != "ROOT" && stack.is_empty() {
                    return Err(err(line, format!("{tok} outside ROOT")));
                }
                if joints.is_empty() && upper != "ROOT" {
                    return Err(err(line, format!("expected ROOT, got `{}`", show(tok))));
                }
                let parent = stack.last().copied();
                if let Some(p) = parent
                    && joints[p].is_end
                {
                    return Err(err(line, "an End Site cannot have children".into()));
                }
                let (_, name_tok) = tokens.next().ok_or_else(|| eof("a joint"))?;
                let name = if is_end {
                    if !name_tok.eq_ignore_ascii_case("Site") {
                        return Err(err(line, format!("expected `End Site`, got `End {}`", show(name_tok))));
                    }
                    let base = parent.map(|p| joints[p].name.clone()).unwrap_or_default();
                    let mut name = format!("{base}_end");
                    let mut k = 1;
                    while joints.iter().any(|j| j.name == name) {
                        k += 1;
                        name = format!("{base}_end{k}");
                    }
                    name
                } else {
                    if name_tok == "{" || name_tok == "}" {
                        return Err(err(line, format!("{tok} has no name")));
                    }
                    name_tok.to_owned()
                };
                match tokens.next() {
                    Some((_, "{")) => {}
                    Some((l, t)) => return Err(err(l, format!("expected `{{` after {}, got `{}`", show(&name), show(t)))),
                    None => return Err(eof("a joint")),
                }
                stack.push(joints.len());
                joints.push(RawJoint { name, parent, offset: None, channels: Vec::new(), is_end, line });
            }
            "OFFSET" => {
                let j = *stack.last().ok_or_else(|| err(line, "OFFSET outside a joint".into()))?;
                let mut v = [0.0; 3];
                for slot in &mut v {
                    let (l, t) = tokens.next().ok_or_else(|| eof("OFFSET"))?;
                    *slot = number(t).map_err(|m| err(l, format!("OFFSET of {}: {m}", joints[j].name)))?;
                }
                if joints[j].offset.is_some() {
                    return Err(err(line, format!("second OFFSET for {}", joints[j].name)));
                }
                joints[j].offset = Some(Vector3::from(v));
            }
            "CHANNELS" => {
                let j = *stack.last().ok_or_else(|| err(line, "CHANNELS outside a joint".into()))?;
                if joints[j].is_end {
                    return Err(err(line, "an End Site has no CHANNELS".into()));
                }
                if !joints[j].channels.is_empty() {
                    return Err(err(line, format!("second CHANNELS for {}", joints[j].name)));
                }
                let (l, t) = tokens.next().ok_or_else(|| eof("CHANNELS"))?;
                let n: usize = t.parse().map_err(|_| err(l, format!("channel count `{}` is not a count", show(t))))?;
                if n > 6 {
                    return Err(err(l, format!("{n} channels declared; at most 6 are possible")));
                }
                for k in 0..n {
                    let (l, t) = tokens.next().ok_or_else(|| eof("CHANNELS"))?;
                    let c = parse_channel(t).ok_or_else(|| {
                        err(l, format!("expected channel {} of {n} for {}, got `{}`", k + 1, joints[j].name, show(t)))
                    })?;
                    if joints[j].channels.contains(&c) {
                        return Err(err(l, format!("channel `{t}` repeated")));
                    }
                    joints[j].channels.push(c);
                }
            }
            "}" => {
                let j = stack.pop().ok_or_else(|| err(line, "unmatched `}`".into()))?;
                if joints[j].offset.is_none() {
                    return Err(err(joints[j].line, format!("{} has no OFFSET", joints[j].name)));
                }
                closed = stack.is_empty();
            }
            _ => return Err(err(line, format!("unexpected `{}` in HIERARCHY", show(tok)))),
        }
    }
    if let Some(j) = stack.last() {
        return Err(err(tokens.last_line, format!("{} is not closed (truncated?)", joints[*j].name)));
    }
    if joints.is_empty() {
        return Err(err(tokens.last_line, "no ROOT in HIERARCHY".into()));
    }
    Ok(joints)
}

fn guess_up(names: &[String], parents: &[Option<usize>], offsets: &[Vector3<f64>], rest: &[Vector3<f64>]) -> UpAxis {
    let lengths: Vec<f64> = offsets.iter().map(|o| o.norm()).collect();
    let map = canonical_map(SourceFormat::Bvh, names, parents, &lengths);
    let feet: Vec<Vector3<f64>> = [Canon::LeftAnkle, Canon::RightAnkle, Canon::LeftFoot, Canon::RightFoot]
        .into_iter()
        .filter_map(|c| map.get(c).and_then(|i| rest.get(i).copied()))
        .collect();
    if let (Some(head), false) = (map.get(Canon::Head).and_then(|i| rest.get(i)), feet.is_empty()) {
        let feet_mean = feet.iter().sum::<Vector3<f64>>() / feet.len() as f64;
        let d = head - feet_mean;
        if d.y.abs() > d.x.abs() && d.y.abs() > d.z.abs() {
            return UpAxis::Y;
        }
        if d.z.abs() > d.x.abs() && d.z.abs() > d.y.abs() {
            return UpAxis::Z;
        }
    }
    // Legs: the root's branches other than the one with the most joints.
    let mut branch_of = vec![usize::MAX; names.len()];
    for i in 1..names.len() {
        branch_of[i] = match parents[i] {
            Some(0) => i,
            Some(p) if p < i => branch_of[p],
            _ => usize::MAX,
        };
    }
    let mut branches: Vec<usize> = (1..names.len()).filter(|i| parents[*i] == Some(0)).collect();
    branches.sort_by_key(|b| std::cmp::Reverse(branch_of.iter().filter(|x| *x == b).count()));
    if branches.len() >= 2 {
        let extent = |axis: usize| -> f64 {
            let root = rest.first().map_or(0.0, |r| r[axis]);
            (1..names.len())
                .filter(|i| branches[1..].contains(&branch_of[*i]))
                .map(|i| (rest[i][axis] - root).abs())
                .fold(0.0, f64::max)
        };
        let (ey, ez) = (extent(1), extent(2));
        if ez > ey * 1.5 {
            return UpAxis::Z;
        }
        if ey > ez * 1.5 {
            return UpAxis::Y;
        }
    }
    UpAxis::Y
}

#[cfg(test)]
#[path = "bvh_tests.rs"]
mod tests;
