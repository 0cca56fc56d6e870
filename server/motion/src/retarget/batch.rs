//! Whole clips: resample, smooth (zero-phase), align, scale, detect contacts, fix the height,
//! hold contact feet, solve every frame warm-started, and derive velocities by central
//! differences.

use nalgebra::{UnitQuaternion, Vector3};

use exbody_schema::{ACTION_DIM, NUM_KEY_BODIES};

use crate::canon::CanonicalMap;
use crate::human::HumanPositions;

use super::contact::{self, FloorLevels};
use super::filter;
use super::human::{self, CanonPose, HumanProportions, median_in_place};
use super::ik::{IkState, Solver};
use super::model::{RobotModel, key};
use super::targets::{self, ClipParams, FrameTargets};
use super::{ClipInfo, RETARGET_VERSION, RefFrame, RetargetConfig, RetargetError, RetargetedClip};

/// What the retargeting aimed at, for metrics and inspection.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// The scaled human key bodies of every output frame, world frame of the clip (after the
    /// heading alignment and the height fix, before the contact hold).
    pub keypoints_m: Vec<[[f64; 3]; NUM_KEY_BODIES]>,
    /// The human's proportions (median over the clip).
    pub human: HumanProportions,
    /// G1 leg length over the human's.
    pub leg_scale: f64,
    /// Height added to the scaled targets so that contact ankles sit at the flat-foot height.
    pub height_offset_m: f64,
    /// The human foot's ankle→toe slope when flat (rad).
    pub foot_pitch_rad: f64,
    /// Accepted IK steps over the clip.
    pub ik_iterations: usize,
}

/// Canonical poses of every frame; refuses bad fps, empty clips and malformed frames.
pub(crate) fn canon_poses(positions: &HumanPositions, map: &CanonicalMap) -> Result<Vec<CanonPose>, RetargetError> {
    if !(positions.fps.is_finite() && positions.fps > 0.0) {
        return Err(RetargetError::BadFps(positions.fps));
    }
    if positions.positions_m.is_empty() {
        return Err(RetargetError::Empty);
    }
    human::check_map(map, positions.joint_names.len().max(positions.positions_m[0].len()))?;
    positions.positions_m.iter().enumerate().map(|(i, f)| human::extract(f, map, i)).collect()
}

/// Rotation about Z by `-yaw` around `pivot`, then `pivot` (x, y) moved to the origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Alignment {
    pub yaw_rad: f64,
    pub pivot_xy: [f64; 2],
}

impl Alignment {
    pub(crate) fn of_human(p: &CanonPose) -> Self {
        let hip = p.hip_mid();
        Self { yaw_rad: human::heading_yaw(&human::pelvis_frame(p)), pivot_xy: [hip.x, hip.y] }
    }

    pub(crate) fn of_robot(s: &IkState) -> Self {
        Self { yaw_rad: human::heading_yaw(&s.root_rot), pivot_xy: [s.root_pos_m.x, s.root_pos_m.y] }
    }

    pub(crate) fn rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -self.yaw_rad)
    }

    pub(crate) fn point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation() * (p - Vector3::new(self.pivot_xy[0], self.pivot_xy[1], 0.0))
    }

    pub(crate) fn pose(&self, p: &CanonPose) -> CanonPose {
        p.map(|v| self.point(&v))
    }

    pub(crate) fn state(&self, s: &IkState) -> IkState {
        IkState { root_pos_m: self.point(&s.root_pos_m), root_rot: self.rotation() * s.root_rot, q_rad: s.q_rad }
    }
}

/// The heading (yaw-only) rotation of a root orientation.
pub(crate) fn heading(rot: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), human::heading_yaw(rot))
}

/// World angular velocity taking `a` to `b` in `dt_secs`.
pub(crate) fn angular_velocity(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>, dt_secs: f64) -> Vector3<f64> {
    (b * a.inverse()).scaled_axis() / dt_secs
}

/// One output frame from a solved state and its world velocities.
pub(crate) fn ref_frame(
    model: &RobotModel,
    solver: &mut Solver,
    s: &IkState,
    lin_vel_world: Vector3<f64>,
    ang_vel_world: Vector3<f64>,
    contact: [bool; 2],
) -> RefFrame {
    let fk = solver.fk(model, s);
    let keys = fk.key_positions(model);
    let head_inv = heading(&s.root_rot).inverse();
    let local = |v: Vector3<f64>| -> [f64; 3] { (head_inv * v).into() };
    RefFrame {
        root_pos_m: s.root_pos_m.into(),
        root_quat_wxyz: crate::rot::wxyz(&s.root_rot),
        joint_pos_rad: s.q_rad,
        keypoints_local_m: std::array::from_fn(|k| local(keys[k] - s.root_pos_m)),
        root_lin_vel_local_mps: local(lin_vel_world),
        root_ang_vel_local_radps: local(ang_vel_world),
        contact,
    }
}

/// The human's foot slope when flat: median over contact frames of the ankle→toe declination.
fn foot_pitch(poses: &[CanonPose], flags: &[[bool; 2]], configured: Option<f64>) -> f64 {
    if let Some(p) = configured {
        return p;
    }
    let mut v: Vec<f64> = poses
        .iter()
        .zip(flags)
        .flat_map(|(p, f)| {
            (0..2).filter(|s| f[*s]).filter_map(|s| human::toe_vector(p, s)).map(|d| -human::elevation(&d))
        })
        .collect();
    if v.is_empty() {
        v = poses
            .iter()
            .flat_map(|p| (0..2).filter_map(|s| human::toe_vector(p, s)))
            .map(|d| -human::elevation(&d))
            .collect();
    }
    median_in_place(&mut v)
}

/// Height offset putting contact ankles at the G1's flat-foot ankle height (median over contact
/// frames); without contacts, the lowest ankle of the clip goes there.
fn height_offset(t: &[FrameTargets], flags: &[[bool; 2]], ankle_height_m: f64) -> f64 {
    let mut v: Vec<f64> = t
        .iter()
        .zip(flags)
        .flat_map(|(t, f)| (0..2).filter(|s| f[*s]).map(|s| ankle_height_m - t.key[key::ANKLES[s]].z))
        .collect();
    if v.is_empty() {
        return t
            .iter()
            .flat_map(|t| key::ANKLES.iter().map(|k| ankle_height_m - t.key[*k].z))
            .fold(f64::NEG_INFINITY, f64::max);
    }
    median_in_place(&mut v)
}

/// Every joint of `positions` linearly resampled to `fps` (what [`retarget_clip`] does to the
/// canonical joints first; live sources at another rate can use it to feed a [`super::Retargeter`]).
pub fn resample_positions(positions: &HumanPositions, fps: f64) -> Result<HumanPositions, RetargetError> {
    if !(positions.fps.is_finite() && positions.fps > 0.0) {
        return Err(RetargetError::BadFps(positions.fps));
    }
    if !(fps.is_finite() && fps > 0.0) {
        return Err(RetargetError::BadFps(fps));
    }
    let n = positions.positions_m.len();
    if n == 0 {
        return Err(RetargetError::Empty);
    }
    let joints = positions.positions_m[0].len();
    if let Some(i) = positions.positions_m.iter().position(|f| f.len() != joints) {
        return Err(RetargetError::Frame {
            frame: i,
            msg: format!("{} joints, the first frame has {joints}", positions.positions_m[i].len()),
        });
    }
    let n_out = if n < 2 { n } else { (((n - 1) as f64 / positions.fps) * fps + 1e-9).floor() as usize + 1 };
    let frames = (0..n_out)
        .map(|k| {
            let t = k as f64 / fps * positions.fps;
            let i = (t.floor() as usize).min(n.saturating_sub(2));
            let a = if n < 2 { 0.0 } else { (t - i as f64).clamp(0.0, 1.0) };
            let (p, q) = (&positions.positions_m[i], &positions.positions_m[(i + 1).min(n - 1)]);
            p.iter().zip(q).map(|(x, y)| std::array::from_fn(|c| x[c] + (y[c] - x[c]) * a)).collect()
        })
        .collect();
    Ok(HumanPositions { fps, positions_m: frames, ..positions.clone() })
}

/// Retargets a whole clip (non-causal smoothing; see the module docs of [`super`]).
pub fn retarget_clip(
    model: &RobotModel,
    positions: &HumanPositions,
    map: &CanonicalMap,
    info: &ClipInfo,
    config: &RetargetConfig,
) -> Result<RetargetedClip, RetargetError> {
    retarget_clip_with_reference(model, positions, map, info, config).map(|(c, _)| c)
}

/// [`retarget_clip`] plus what it aimed at (for [`super::metrics::evaluate`]).
pub fn retarget_clip_with_reference(
    model: &RobotModel,
    positions: &HumanPositions,
    map: &CanonicalMap,
    info: &ClipInfo,
    config: &RetargetConfig,
) -> Result<(RetargetedClip, Reference), RetargetError> {
    config.validate()?;
    let raw = canon_poses(positions, map)?;
    let fps = config.out_fps;
    let dt = 1.0 / fps;
    let mut poses = filter::resample(&raw, positions.fps, fps);
    filter::gaussian_smooth(&mut poses, config.smoothing_sigma_frames);
    let align = Alignment::of_human(&poses[0]);
    let poses: Vec<CanonPose> = poses.iter().map(|p| align.pose(p)).collect();

    let human = HumanProportions::median(&poses);
    let floors = FloorLevels::of_clip(&poses);
    let flags = contact::detect_clip(&poses, fps, &floors, &config.contact);
    let mut params = ClipParams {
        leg_scale: ClipParams::leg_scale(model, &human),
        height_offset_m: 0.0,
        foot_pitch_rad: foot_pitch(&poses, &flags, config.foot_rest_pitch_rad),
        rest_tilt_rad: map.rest_tilt_rad(),
    };
    let ankle_height = model.proportions.ankle_height_m;
    let mut targets: Vec<FrameTargets> =
        poses.iter().map(|p| targets::build(model, p, &params, config.scaling)).collect();
    if config.ground {
        params.height_offset_m = height_offset(&targets, &flags, ankle_height);
        for t in &mut targets {
            t.raise(params.height_offset_m);
        }
    }
    let reference: Vec<[Vector3<f64>; NUM_KEY_BODIES]> = targets.iter().map(|t| t.key).collect();
    if config.lock_contacts {
        contact::hold_clip(&mut targets, &flags, ankle_height, config.contact.blend_frames);
    } else {
        for (t, f) in targets.iter_mut().zip(&flags) {
            t.contact = *f;
        }
    }

    let mut solver =
        Solver::new(model, config.weights.clone(), config.ik.clone(), config.ground, model.default_pose_rad);
    let mut state = solver.initial_state(&targets[0]);
    let mut q_prev = solver.default_q();
    let mut states = Vec::with_capacity(targets.len());
    let mut iterations = 0;
    for (i, t) in targets.iter().enumerate() {
        let iters = if i == 0 { config.ik.first_frame_iters } else { config.ik.iters };
        iterations += solver.solve_robust(model, &mut state, t, &q_prev, iters).iterations;
        q_prev = state.q_rad;
        states.push(state.clone());
    }

    let steps = filter::max_joint_steps(model, config.ik.joint_speed_limit_scale, dt);
    let mut q: Vec<[f64; ACTION_DIM]> = states.iter().map(|s| s.q_rad).collect();
    filter::slew_limit_zero_phase(&mut q, &steps);
    for (s, q) in states.iter_mut().zip(q) {
        s.q_rad = q;
    }

    // Exact alignment: the robot faces +X at x = y = 0 in the first frame.
    let robot_align = Alignment::of_robot(&states[0]);
    let states: Vec<IkState> = states.iter().map(|s| robot_align.state(s)).collect();
    let n = states.len();
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
        let span = (b - a).max(1) as f64 * dt;
        let (lin, ang) = if b > a {
            (
                (states[b].root_pos_m - states[a].root_pos_m) / span,
                angular_velocity(&states[a].root_rot, &states[b].root_rot, span),
            )
        } else {
            (Vector3::zeros(), Vector3::zeros())
        };
        frames.push(ref_frame(model, &mut solver, &states[i], lin, ang, targets[i].contact));
    }
    let keypoints_m = reference.iter().map(|r| std::array::from_fn(|k| robot_align.point(&r[k]).into())).collect();
    let clip = RetargetedClip {
        name: info.name.clone(),
        label: info.label,
        source_file: info.source_file.clone(),
        source_fps: positions.fps,
        fps,
        retarget_version: RETARGET_VERSION,
        frames,
    };
    let reference = Reference {
        keypoints_m,
        human,
        leg_scale: params.leg_scale,
        height_offset_m: params.height_offset_m,
        foot_pitch_rad: params.foot_pitch_rad,
        ik_iterations: iterations,
    };
    Ok((clip, reference))
}
