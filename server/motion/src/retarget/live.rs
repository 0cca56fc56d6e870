//! Live streams, frame by frame: the same targets and IK as the batch path with causal
//! estimates (one-euro filter, running proportions and floor, contact hold from where the
//! contact began, height offset and foot slope as running averages) and the previous solution
//! as the warm start.

use nalgebra::Vector3;

use exbody_schema::NUM_KEY_BODIES;

use crate::canon::CanonicalMap;

use super::batch::{Alignment, angular_velocity, ref_frame};
use super::contact::LiveContacts;
use super::filter::{self, OneEuro};
use super::human::{self, CanonPose, HumanProportions};
use super::ik::{IkState, Solver};
use super::model::{RobotModel, key};
use super::targets::{self, ClipParams};
use super::{RefFrame, RetargetConfig, RetargetError};

/// Weight of a new contact sample in the running height offset and foot slope.
const RUNNING_RATE: f64 = 0.05;

/// Retargets a live stream of human joint positions, one frame per [`Retargeter::push`].
#[derive(Debug, Clone)]
pub struct Retargeter {
    model: RobotModel,
    map: CanonicalMap,
    config: RetargetConfig,
    dt_secs: f64,
    solver: Solver,
    filters: Vec<OneEuro>,
    align: Option<Alignment>,
    human: HumanProportions,
    samples: usize,
    contacts: LiveContacts,
    height_offset_m: Option<f64>,
    foot_pitch_rad: Option<f64>,
    state: Option<IkState>,
    robot_align: Option<Alignment>,
    prev: Option<IkState>,
    frames: usize,
    reference: [[f64; 3]; NUM_KEY_BODIES],
}

impl Retargeter {
    /// A retargeter for a stream at `source_fps` whose frames carry the joints `map` names.
    pub fn new(
        model: &RobotModel,
        map: CanonicalMap,
        source_fps: f64,
        config: RetargetConfig,
    ) -> Result<Self, RetargetError> {
        config.validate()?;
        if !(source_fps.is_finite() && source_fps > 0.0) {
            return Err(RetargetError::BadFps(source_fps));
        }
        for c in human::REQUIRED {
            if map.get(c).is_none() {
                return Err(RetargetError::MissingJoint(c.as_str()));
            }
        }
        let f = &config.live_filter;
        let filters =
            (0..crate::canon::Canon::COUNT).map(|_| OneEuro::new(f.min_cutoff_hz, f.beta, f.d_cutoff_hz)).collect();
        let solver =
            Solver::new(model, config.weights.clone(), config.ik.clone(), config.ground, model.default_pose_rad);
        Ok(Self {
            model: model.clone(),
            map,
            dt_secs: 1.0 / source_fps,
            solver,
            filters,
            align: None,
            human: HumanProportions::default(),
            samples: 0,
            contacts: LiveContacts::default(),
            height_offset_m: None,
            foot_pitch_rad: config.foot_rest_pitch_rad,
            state: None,
            robot_align: None,
            prev: None,
            frames: 0,
            reference: [[0.0; 3]; NUM_KEY_BODIES],
            config,
        })
    }

    /// Forgets the stream: the next frame starts over (new heading, floor, warm start).
    pub fn reset(&mut self) {
        let f = &self.config.live_filter;
        for filter in &mut self.filters {
            *filter = OneEuro::new(f.min_cutoff_hz, f.beta, f.d_cutoff_hz);
        }
        self.align = None;
        self.human = HumanProportions::default();
        self.samples = 0;
        self.contacts = LiveContacts::default();
        self.height_offset_m = None;
        self.foot_pitch_rad = self.config.foot_rest_pitch_rad;
        self.state = None;
        self.robot_align = None;
        self.prev = None;
        self.frames = 0;
        self.reference = [[0.0; 3]; NUM_KEY_BODIES];
    }

    /// The scaled human key bodies of the last pushed frame, in the output's world frame
    /// (before the contact hold): what the G1 key bodies aimed at.
    pub fn reference_keypoints(&self) -> [[f64; 3]; NUM_KEY_BODIES] {
        self.reference
    }

    /// Frames pushed since the start (or the last reset).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Retargets the next frame (`positions[joint]`, world, Z up, metres), one nominal frame
    /// period after the last.
    pub fn push(&mut self, positions: &[[f64; 3]]) -> Result<RefFrame, RetargetError> {
        self.push_after(positions, self.dt_secs)
    }

    /// Retargets the next frame, `dt_secs` after the last (a live stream's own time step:
    /// frames dropped, decimated or jittered keep the filters and the root velocity right).
    /// A step that is not positive and finite is taken as the nominal period.
    pub fn push_after(&mut self, positions: &[[f64; 3]], dt_secs: f64) -> Result<RefFrame, RetargetError> {
        let raw = human::extract(positions, &self.map, self.frames)?;
        let dt = if dt_secs.is_finite() && dt_secs > 0.0 { dt_secs } else { self.dt_secs };
        let mut pose = raw;
        for (slot, filter) in pose.0.iter_mut().zip(&mut self.filters) {
            if let Some(p) = slot {
                *p = filter.filter(*p, dt);
            }
        }
        let align = *self.align.get_or_insert_with(|| Alignment::of_human(&pose));
        let pose: CanonPose = align.pose(&pose);

        self.samples += 1;
        self.human.mean_update(&HumanProportions::of(&pose), self.samples);
        let flags = self.contacts.detect(&pose, dt, &self.config.contact);

        let slope_now = |sides: &[usize]| -> Option<f64> {
            let v: Vec<f64> =
                sides.iter().filter_map(|s| human::toe_vector(&pose, *s)).map(|d| -human::elevation(&d)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let contact_sides: Vec<usize> = (0..2).filter(|s| flags[*s]).collect();
        if self.config.foot_rest_pitch_rad.is_none() {
            match (self.foot_pitch_rad, slope_now(&contact_sides)) {
                (None, _) => self.foot_pitch_rad = slope_now(&[0, 1]),
                (Some(p), Some(s)) => self.foot_pitch_rad = Some(p + (s - p) * RUNNING_RATE),
                _ => {}
            }
        }
        let params = ClipParams {
            leg_scale: ClipParams::leg_scale(&self.model, &self.human),
            height_offset_m: 0.0,
            foot_pitch_rad: self.foot_pitch_rad.unwrap_or(0.0),
            rest_tilt_rad: self.map.rest_tilt_rad(),
        };
        let mut t = targets::build(&self.model, &pose, &params, self.config.scaling);
        let ankle_height = self.model.proportions.ankle_height_m;
        if self.config.ground {
            let gap = |s: usize| ankle_height - t.key[key::ANKLES[s]].z;
            let dz = match self.height_offset_m {
                None => gap(0).max(gap(1)),
                Some(dz) if !contact_sides.is_empty() => {
                    let sample = contact_sides.iter().map(|s| gap(*s)).sum::<f64>() / contact_sides.len() as f64;
                    dz + (sample - dz) * RUNNING_RATE
                }
                Some(dz) => dz,
            };
            self.height_offset_m = Some(dz);
            t.raise(dz);
        }
        let free_keys = t.key;
        if self.config.lock_contacts {
            self.contacts.hold(&mut t, ankle_height, self.config.contact.blend_frames);
        } else {
            t.contact = self.contacts.state();
        }

        let first = self.state.is_none();
        let mut state = self.state.take().unwrap_or_else(|| self.solver.initial_state(&t));
        let q_prev = if first { self.solver.default_q() } else { state.q_rad };
        let iters = if first { self.config.ik.first_frame_iters } else { self.config.ik.iters };
        self.solver.solve_robust(&self.model, &mut state, &t, &q_prev, iters);
        let robot_align = *self.robot_align.get_or_insert_with(|| Alignment::of_robot(&state));
        let mut out = robot_align.state(&state);
        if let Some(p) = &self.prev {
            // The solver's own state stays free; its output moves within the joints' speed limits.
            let steps = filter::max_joint_steps(&self.model, self.config.ik.joint_speed_limit_scale, dt);
            filter::slew_limit(&mut out.q_rad, &p.q_rad, &steps);
        }
        self.reference = free_keys.map(|k| robot_align.point(&k).into());
        self.state = Some(state);

        let (lin, ang) = match &self.prev {
            Some(p) => ((out.root_pos_m - p.root_pos_m) / dt, angular_velocity(&p.root_rot, &out.root_rot, dt)),
            None => (Vector3::zeros(), Vector3::zeros()),
        };
        let frame = ref_frame(&self.model, &mut self.solver, &out, lin, ang, t.contact);
        self.prev = Some(out);
        self.frames += 1;
        Ok(frame)
    }
}
