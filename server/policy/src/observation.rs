//! The observation engine: every layout is built from the manifest's spec, nothing here knows
//! a particular policy.
//!
//! Per tick: each term's raw values are computed (policy joint order, by name from the twin's
//! 23), the `indices` are selected, `clip` bounds applied (raw units), `scale` multiplied, and
//! the result pushed into the term's history ring. The flat vector is then emitted in the
//! manifest's `history_order`. Non-finite inputs become 0 and are counted.

use exbody_schema::{ACTION_DIM, MotionFrame, NUM_KEY_BODIES};
use exbody_control::Sensors;

use crate::joints::{JointMap, twin_index};
use crate::manifest::{
    AnchorSpec, HistoryInit, HistoryOrder, Manifest, ObsTerm, PhaseEncoding, PhaseSpec, TermKind, YawAlignment,
};
use crate::math::{self, Quat};

const KEYPOINT_VALUES: usize = 3 * NUM_KEY_BODIES;

/// A reference produced by the policy model itself (holosoma WBT clips), policy joint order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelReference {
    pub joint_pos_rad: Vec<f64>,
    /// Empty when the model does not output joint velocities.
    pub joint_vel_radps: Vec<f64>,
    pub anchor_quat_wxyz: Option<[f64; 4]>,
}

/// The reference the reference terms read.
#[derive(Debug, Clone, Copy)]
pub enum ReferenceInput<'a> {
    /// No source has spoken: a neutral reference is used (default pose, zero velocities,
    /// upright at the robot's yaw, `neutral_height_m`), and the build is counted.
    None,
    Motion(&'a MotionFrame),
    Model(&'a ModelReference),
}

/// Everything one observation is built from.
#[derive(Debug, Clone, Copy)]
pub struct ObservationInput<'a> {
    pub sensors: &'a Sensors,
    pub reference: ReferenceInput<'a>,
    /// (vx, vy, wz) in the heading frame.
    pub velocity_cmd: [f64; 3],
    /// The base height command (m) given with it, for `base_height_command`.
    pub base_height_cmd: Option<f64>,
    /// The previous sanitised raw action, policy order (zeros after a reset).
    pub last_action: &'a [f32],
    /// The robot's own key-body positions in its local frame (12 × 3), for `keybody_diff`;
    /// zeros (counted) when absent.
    pub robot_keypoints_local_m: Option<&'a [f64]>,
}

/// Counters of inputs the builder had to make up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ObservationStats {
    pub builds: u64,
    /// Non-finite values replaced by 0.
    pub nonfinite_values: u64,
    /// Builds that needed a reference and had none (neutral reference used).
    pub missing_reference_builds: u64,
    /// Reference fields the term needed and the reference lacked (zeros used), per build.
    pub missing_reference_fields: u64,
    /// Builds where `keybody_diff` had no robot keypoints.
    pub missing_robot_keypoints: u64,
    /// Builds where a term wanted the reference ahead and the source sent no such frame
    /// (the current reference used).
    pub missing_lookahead_builds: u64,
}

#[derive(Clone)]
struct TermState {
    term: ObsTerm,
    /// `history` frames of `term.size` values.
    ring: Vec<f32>,
    /// Slot of the oldest frame once filled.
    next: usize,
    filled: bool,
    raw: Vec<f64>,
}

impl TermState {
    /// Frames kept: the emitted history, plus this tick's when only past ones are emitted.
    fn ring_len(term: &ObsTerm) -> usize {
        term.history + usize::from(!term.include_current)
    }

    /// Frame `k` of the ring, oldest first (the emitted ones are `0..history`).
    fn frame(&self, k_oldest_first: usize) -> &[f32] {
        let h = Self::ring_len(&self.term);
        let slot = (self.next + k_oldest_first) % h;
        &self.ring[slot * self.term.size..(slot + 1) * self.term.size]
    }

    fn push(&mut self, frame: &[f32], init: HistoryInit) {
        let (h, n) = (Self::ring_len(&self.term), self.term.size);
        if !self.filled {
            for slot in 0..h {
                let dst = &mut self.ring[slot * n..(slot + 1) * n];
                match init {
                    HistoryInit::RepeatFirst => dst.copy_from_slice(frame),
                    HistoryInit::Zeros if slot + 1 == h => dst.copy_from_slice(frame),
                    HistoryInit::Zeros => dst.fill(0.0),
                }
            }
            self.next = 0;
            self.filled = true;
        } else {
            self.ring[self.next * n..(self.next + 1) * n].copy_from_slice(frame);
            self.next = (self.next + 1) % h;
        }
    }
}

#[derive(Clone)]
struct Anchor {
    /// Per chain joint: twin index, policy index.
    joints: Vec<(Option<usize>, Option<usize>)>,
    axes: Vec<[f64; 3]>,
    yaw_alignment: YawAlignment,
}

/// The reference of one build, policy joint order.
#[derive(Clone)]
struct RefScratch {
    joint_pos: Vec<f64>,
    joint_vel: Vec<f64>,
    has_joint_vel: bool,
    keypoints: Option<[f64; KEYPOINT_VALUES]>,
    lin_vel: Option<[f64; 3]>,
    ang_vel: Option<[f64; 3]>,
    rpy: Option<[f64; 3]>,
    /// World-from-root orientation of the reference.
    root: Option<Quat>,
    height: Option<f64>,
    anchor: Option<Quat>,
}

impl RefScratch {
    fn new(n: usize) -> Self {
        Self {
            joint_pos: vec![0.0; n],
            joint_vel: vec![0.0; n],
            has_joint_vel: false,
            keypoints: None,
            lin_vel: None,
            ang_vel: None,
            rpy: None,
            root: None,
            height: None,
            anchor: None,
        }
    }

    /// A heading-frame vector of the reference in its root's own frame.
    fn heading_to_root(&self, v: Option<[f64; 3]>) -> Option<[f64; 3]> {
        let (v, root, rpy) = (v?, self.root?, self.rpy?);
        Some(math::rotate_inv(root, math::rotate(math::from_yaw(rpy[2]), v)))
    }
}

/// Builds the flat observation of one policy, with its history buffers.
#[derive(Clone)]
pub struct ObservationBuilder {
    terms: Vec<TermState>,
    /// Emission plan: (term, frame index oldest-first).
    plan: Vec<(usize, usize)>,
    init: HistoryInit,
    map: JointMap,
    default_rad: Vec<f64>,
    /// Wrist index ([`exbody_schema::G1_WRIST_JOINTS`]) of each policy joint, when the
    /// manifest wants measured wrists (`held`/`actuated`).
    wrist_of: Vec<Option<usize>>,
    /// Wrist index of each policy joint, for reference wrists (whatever the handling).
    ref_wrist_of: Vec<Option<usize>>,
    phase_spec: Option<PhaseSpec>,
    phase_rad: Vec<f64>,
    phase_dt_rad: f64,
    standing: bool,
    anchor: Option<Anchor>,
    yaw_offsets: Option<(f64, f64)>,
    neutral_height_m: f64,
    needs_reference: bool,
    ticks: u64,
    commands: crate::manifest::CommandSpec,
    /// A skill's length in ticks (`skill_phase`).
    skill_ticks: Option<f64>,
    frame: Vec<f32>,
    reference: RefScratch,
    /// The reference `lead_secs` ahead, for terms that read it.
    reference_lead: RefScratch,
    lead_secs: f64,
    control_hz: f64,
    q: Vec<f64>,
    qd: Vec<f64>,
    out: Vec<f32>,
    stats: ObservationStats,
}

impl ObservationBuilder {
    pub fn new(manifest: &Manifest) -> Self {
        let names = manifest.joint_names();
        let map = JointMap::new(&names);
        let n = map.len();
        let terms: Vec<TermState> = manifest
            .obs
            .iter()
            .map(|t| TermState {
                term: t.clone(),
                ring: vec![0.0; t.size * TermState::ring_len(t)],
                next: 0,
                filled: false,
                raw: Vec::with_capacity(t.size.max(2 * n)),
            })
            .collect();
        let plan = emission_plan(&manifest.obs, manifest.history_order, manifest.history_newest_first);
        let anchor = manifest.anchor.as_ref().map(|a: &AnchorSpec| Anchor {
            joints: a
                .joints
                .iter()
                .map(|j| (twin_index(j), names.iter().position(|p| p == j)))
                .collect(),
            axes: a.axes.clone(),
            yaw_alignment: a.yaw_alignment,
        });
        let phase_dt_rad = manifest
            .phase
            .as_ref()
            .map_or(0.0, |p| std::f64::consts::TAU / (manifest.control_rate_hz * p.period_secs));
        let max_size = manifest.obs.iter().map(|t| t.size).max().unwrap_or(0);
        let mut b = Self {
            terms,
            plan,
            init: manifest.history_init,
            map,
            default_rad: manifest.joints.iter().map(|j| j.default_rad).collect(),
            wrist_of: names
                .iter()
                .map(|n| match manifest.wrists {
                    Some(crate::WristHandling::Held | crate::WristHandling::Actuated) => {
                        exbody_schema::G1_WRIST_JOINTS.iter().position(|w| w == n)
                    }
                    _ => None,
                })
                .collect(),
            phase_spec: manifest.phase.clone(),
            phase_rad: Vec::new(),
            phase_dt_rad,
            standing: false,
            anchor,
            yaw_offsets: None,
            neutral_height_m: manifest.neutral_height_m,
            needs_reference: manifest.obs.iter().any(|t| t.kind.uses_reference()),
            ticks: 0,
            commands: manifest.commands.clone(),
            skill_ticks: manifest.skill.as_ref().map(|k| k.duration_secs * manifest.control_rate_hz),
            frame: Vec::with_capacity(max_size),
            reference: RefScratch::new(n),
            reference_lead: RefScratch::new(n),
            lead_secs: manifest.obs.iter().map(|t| t.lead_secs).fold(0.0, f64::max),
            control_hz: manifest.control_rate_hz,
            ref_wrist_of: names.iter().map(|n| exbody_schema::G1_WRIST_JOINTS.iter().position(|w| w == n)).collect(),
            q: vec![0.0; n],
            qd: vec![0.0; n],
            out: Vec::with_capacity(manifest.obs_size()),
            stats: ObservationStats::default(),
        };
        b.reset();
        b
    }

    /// Clears every history, the tick counter, the gait clock and the yaw alignment.
    pub fn reset(&mut self) {
        for t in &mut self.terms {
            t.filled = false;
            t.next = 0;
            t.ring.fill(0.0);
        }
        self.ticks = 0;
        self.phase_rad = self.phase_spec.as_ref().map(|p| p.offsets_rad.clone()).unwrap_or_default();
        self.standing = false;
        self.yaw_offsets = None;
    }

    /// Number of values of the flat observation.
    pub fn len(&self) -> usize {
        self.plan.iter().map(|(t, _)| self.terms[*t].term.size).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The observation of the last build (empty before the first).
    pub fn last(&self) -> &[f32] {
        &self.out
    }

    pub fn stats(&self) -> ObservationStats {
        self.stats
    }

    /// The skill clock the next build's `skill_phase` term reads: ticks since the reset over
    /// the skill's length in ticks, capped at 1 (0 without a `[skill]`).
    pub fn skill_phase(&self) -> f64 {
        self.skill_ticks.map_or(0.0, |n| (self.ticks as f64 / n).min(1.0))
    }

    /// Ticks since the last reset (the value the next build's `time_step` term reads).
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Builds this tick's observation (and advances histories, the tick counter and the gait
    /// clock).
    pub fn build(&mut self, input: &ObservationInput<'_>) -> &[f32] {
        self.stats.builds += 1;
        let s = input.sensors;
        for p in 0..self.map.len() {
            let (q, qd) = match (self.map.twin_of(p), self.wrist_of[p], &s.wrists) {
                (Some(t), _, _) => (s.joint_pos_rad[t], s.joint_vel_radps[t]),
                // A simulated wrist the policy drives or holds: measured.
                (None, Some(w), Some(ws)) => (ws.pos_rad[w], ws.vel_radps[w]),
                // A locked (or welded) wrist sits at its default pose.
                _ => (self.default_rad[p], 0.0),
            };
            self.q[p] = q;
            self.qd[p] = qd;
        }
        self.advance_phase(input.velocity_cmd);
        if self.needs_reference {
            self.resolve_reference(input);
        }
        let robot_anchor = self.robot_anchor(s);
        if self.yaw_offsets.is_none()
            && let (Some(a), Some(r)) = (&self.anchor, self.reference.anchor)
            && a.yaw_alignment == YawAlignment::AtStart
        {
            self.yaw_offsets = Some((math::yaw(robot_anchor), math::yaw(r)));
        }

        for ti in 0..self.terms.len() {
            let mut raw = std::mem::take(&mut self.terms[ti].raw);
            raw.clear();
            let term = &self.terms[ti].term;
            let (missing_fields, missing_keypoints) = self.raw_values(term, input, robot_anchor, &mut raw);
            self.stats.missing_reference_fields += missing_fields;
            self.stats.missing_robot_keypoints += u64::from(missing_keypoints);
            let term = &self.terms[ti].term;
            self.frame.clear();
            for k in 0..term.size {
                let src = term.indices.as_ref().map_or(k, |ix| ix[k]);
                let mut v = raw.get(src).copied().unwrap_or(0.0);
                if !v.is_finite() {
                    self.stats.nonfinite_values += 1;
                    v = 0.0;
                }
                v = term.bound(k, v);
                self.frame.push((v * term.scale[k]) as f32);
            }
            for k in &term.zeroed {
                self.frame[*k] = 0.0;
            }
            let frame = std::mem::take(&mut self.frame);
            self.terms[ti].push(&frame, self.init);
            self.frame = frame;
            self.terms[ti].raw = raw;
        }

        self.out.clear();
        for (t, k) in &self.plan {
            self.out.extend_from_slice(self.terms[*t].frame(*k));
        }
        self.ticks += 1;
        &self.out
    }

    fn advance_phase(&mut self, cmd: [f64; 3]) {
        let Some(p) = &self.phase_spec else { return };
        for ph in &mut self.phase_rad {
            *ph = wrap_pi(*ph + self.phase_dt_rad);
        }
        if let Some(th) = p.stand_below {
            let lin = (cmd[0] * cmd[0] + cmd[1] * cmd[1]).sqrt();
            if lin < th && cmd[2].abs() < th {
                self.phase_rad.fill(p.stand_phase_rad);
                self.standing = true;
            } else if self.standing {
                self.phase_rad.copy_from_slice(&p.offsets_rad);
                self.standing = false;
            }
        }
    }

    /// The robot's anchor orientation (the base when the manifest has no anchor).
    fn robot_anchor(&self, s: &Sensors) -> Quat {
        let base = math::normalize(s.base_quat_wxyz);
        let Some(a) = &self.anchor else { return base };
        anchor_orientation(a, base, |joint| match joint {
            (Some(t), _) => s.joint_pos_rad[t],
            (None, Some(p)) => self.default_rad[p],
            (None, None) => 0.0,
        })
    }

    fn resolve_reference(&mut self, input: &ObservationInput<'_>) {
        let mut r = std::mem::replace(&mut self.reference, RefScratch::new(0));
        self.fill_reference(&mut r, input.reference, input.sensors);
        self.reference = r;
        if self.lead_secs > 0.0 {
            let mut r = std::mem::replace(&mut self.reference_lead, RefScratch::new(0));
            match input.reference {
                ReferenceInput::Motion(f) => {
                    // Half a tick of tolerance: the look-ahead is sampled on the source's clock.
                    let tol = 0.5 / self.control_hz;
                    match f.ahead(self.lead_secs, tol) {
                        Some(a) => self.fill_reference(&mut r, ReferenceInput::Motion(&a), input.sensors),
                        None => {
                            self.stats.missing_lookahead_builds += 1;
                            self.fill_reference(&mut r, input.reference, input.sensors);
                        }
                    }
                }
                other => self.fill_reference(&mut r, other, input.sensors),
            }
            self.reference_lead = r;
        }
    }

    fn fill_reference(&mut self, r: &mut RefScratch, reference: ReferenceInput<'_>, sensors: &Sensors) {
        let n = self.map.len();
        match reference {
            ReferenceInput::Motion(f) if f.joint_pos_rad.len() == ACTION_DIM => {
                let wrists = f.wrist_pos_rad.as_ref().filter(|w| w.len() == exbody_schema::NUM_WRISTS);
                for p in 0..n {
                    r.joint_pos[p] = match (self.map.twin_of(p), self.ref_wrist_of[p], wrists) {
                        (Some(t), _, _) => f.joint_pos_rad[t],
                        (None, Some(w), Some(ws)) => ws[w],
                        _ => self.default_rad[p],
                    };
                }
                r.has_joint_vel = false;
                r.keypoints = f.keypoints_m.as_ref().and_then(|k| <[f64; KEYPOINT_VALUES]>::try_from(k.as_slice()).ok());
                r.lin_vel = f.root_lin_vel_mps;
                r.ang_vel = f.root_ang_vel_radps;
                let root = math::normalize(f.root_quat_wxyz);
                r.rpy = Some(math::roll_pitch_yaw(root));
                r.root = Some(root);
                r.height = Some(f.root_pos_m[2]);
                let default_rad = &self.default_rad;
                r.anchor = self.anchor.as_ref().map(|a| {
                    anchor_orientation(a, root, |joint| match joint {
                        (Some(t), _) => f.joint_pos_rad[t],
                        (None, Some(p)) => default_rad[p],
                        (None, None) => 0.0,
                    })
                });
            }
            ReferenceInput::Model(m) if m.joint_pos_rad.len() == n => {
                r.joint_pos.copy_from_slice(&m.joint_pos_rad);
                r.has_joint_vel = m.joint_vel_radps.len() == n;
                if r.has_joint_vel {
                    r.joint_vel.copy_from_slice(&m.joint_vel_radps);
                }
                r.keypoints = None;
                r.lin_vel = None;
                r.ang_vel = None;
                r.rpy = None;
                r.root = None;
                r.height = None;
                r.anchor = m.anchor_quat_wxyz.map(math::normalize);
            }
            _ => {
                self.stats.missing_reference_builds += 1;
                r.joint_pos.copy_from_slice(&self.default_rad);
                r.joint_vel.fill(0.0);
                r.has_joint_vel = true;
                r.keypoints = None;
                r.lin_vel = Some([0.0; 3]);
                r.ang_vel = Some([0.0; 3]);
                let yaw = sensors.roll_pitch_yaw_rad[2];
                r.rpy = Some([0.0, 0.0, yaw]);
                r.root = Some(math::from_yaw(yaw));
                r.height = Some(self.neutral_height_m);
                r.anchor = None;
            }
        }
        if r.anchor.is_none() && self.anchor.is_some() {
            // No reference orientation: the robot's own (relative rotation = identity).
            r.anchor = Some(self.robot_anchor(sensors));
        }
    }

    /// Appends the term's raw values; returns (reference fields missing, robot keypoints
    /// missing).
    fn raw_values(
        &self,
        term: &ObsTerm,
        input: &ObservationInput<'_>,
        robot_anchor: Quat,
        raw: &mut Vec<f64>,
    ) -> (u64, bool) {
        let s = input.sensors;
        let n = self.map.len();
        let r = if term.lead_secs > 0.0 { &self.reference_lead } else { &self.reference };
        let mut missing = 0u64;
        let mut missing_keypoints = false;
        let opt3 = |v: Option<[f64; 3]>, raw: &mut Vec<f64>| -> u64 {
            match v {
                Some(v) => {
                    raw.extend_from_slice(&v);
                    0
                }
                None => {
                    raw.extend_from_slice(&[0.0; 3]);
                    1
                }
            }
        };
        match term.kind {
            TermKind::BaseAngVel => raw.extend_from_slice(&s.base_ang_vel_radps),
            TermKind::ProjectedGravity => raw.extend_from_slice(&s.projected_gravity),
            TermKind::VelocityCommand => raw.extend_from_slice(&input.velocity_cmd),
            TermKind::JointPos => raw.extend_from_slice(&self.q),
            TermKind::JointPosRel => raw.extend(self.q.iter().zip(&self.default_rad).map(|(q, d)| q - d)),
            TermKind::JointVel => raw.extend_from_slice(&self.qd),
            TermKind::LastAction => {
                raw.extend((0..n).map(|p| input.last_action.get(p).copied().map_or(0.0, f64::from)));
            }
            TermKind::RollPitchYaw => raw.extend_from_slice(&s.roll_pitch_yaw_rad),
            TermKind::Roll => raw.push(s.roll_pitch_yaw_rad[0]),
            TermKind::Pitch => raw.push(s.roll_pitch_yaw_rad[1]),
            TermKind::Yaw => raw.push(s.roll_pitch_yaw_rad[2]),
            TermKind::BaseLinVel => {
                raw.extend_from_slice(&math::rotate_inv(math::normalize(s.base_quat_wxyz), s.base_lin_vel_mps));
            }
            TermKind::RefJointPos => raw.extend_from_slice(&r.joint_pos),
            TermKind::RefJointVel => {
                if r.has_joint_vel {
                    raw.extend_from_slice(&r.joint_vel);
                } else {
                    missing += 1;
                    raw.resize(n, 0.0);
                }
            }
            TermKind::RefKeypointsLocal => match &r.keypoints {
                Some(k) => raw.extend_from_slice(k),
                None => {
                    missing += 1;
                    raw.resize(KEYPOINT_VALUES, 0.0);
                }
            },
            TermKind::RefRootLinVel => missing += opt3(r.lin_vel, raw),
            TermKind::RefRootAngVel => missing += opt3(r.ang_vel, raw),
            TermKind::RefRootLinVelRoot => missing += opt3(r.heading_to_root(r.lin_vel), raw),
            TermKind::RefRootAngVelRoot => missing += opt3(r.heading_to_root(r.ang_vel), raw),
            TermKind::RefRollPitchYaw => missing += opt3(r.rpy, raw),
            TermKind::RefHeight => match r.height {
                Some(h) => raw.push(h),
                None => {
                    missing += 1;
                    raw.push(0.0);
                }
            },
            TermKind::RefOrientation6d => {
                let mut robot = robot_anchor;
                let mut reference = r.anchor.unwrap_or(robot_anchor);
                if let Some((robot_yaw0, ref_yaw0)) = self.yaw_offsets {
                    robot = math::mul(math::from_yaw(-robot_yaw0), robot);
                    reference = math::mul(math::from_yaw(-ref_yaw0), reference);
                }
                let m = math::matrix(math::mul(math::conj(robot), reference));
                raw.extend_from_slice(&[m[0][0], m[0][1], m[1][0], m[1][1], m[2][0], m[2][1]]);
            }
            TermKind::Phase => {
                let ph = &self.phase_rad;
                match term.encoding {
                    Some(PhaseEncoding::Sin) => raw.extend(ph.iter().map(|p| p.sin())),
                    Some(PhaseEncoding::Cos) => raw.extend(ph.iter().map(|p| p.cos())),
                    Some(PhaseEncoding::SinCos) => {
                        raw.extend(ph.iter().map(|p| p.sin()));
                        raw.extend(ph.iter().map(|p| p.cos()));
                    }
                    Some(PhaseEncoding::Rad) | None => raw.extend_from_slice(ph),
                }
            }
            TermKind::TimeStep => raw.push(self.ticks as f64),
            TermKind::Constant => raw.extend_from_slice(&term.values),
            TermKind::BaseHeightCommand => {
                let c = &self.commands;
                let commanded = input.base_height_cmd.map(|h| c.base_height_range_m.map_or(h, |[lo, hi]| h.clamp(lo, hi)));
                let height = commanded.or(c.base_height_m).unwrap_or(self.neutral_height_m);
                raw.push(height - c.height_offset_from_m.unwrap_or(0.0));
            }
            TermKind::StandFlag | TermKind::WalkFlag => {
                let [vx, vy, wz] = input.velocity_cmd;
                let below = self.commands.stand_below;
                let standing = vx.hypot(vy) < below && wz.abs() < below;
                raw.push(if standing == (term.kind == TermKind::StandFlag) { 1.0 } else { 0.0 });
            }
            TermKind::SkillPhase => raw.push(self.skill_phase()),
            TermKind::DofDiff => raw.extend(r.joint_pos.iter().zip(&self.q).map(|(r, q)| r - q)),
            TermKind::KeybodyDiff => {
                let robot = input.robot_keypoints_local_m.filter(|k| k.len() == KEYPOINT_VALUES);
                missing_keypoints = robot.is_none();
                if r.keypoints.is_none() {
                    missing += 1;
                }
                for i in 0..KEYPOINT_VALUES {
                    let re = r.keypoints.as_ref().map_or(0.0, |k| k[i]);
                    raw.push(re - robot.map_or(0.0, |k| k[i]));
                }
            }
        }
        (missing, missing_keypoints)
    }
}

/// `base ⊗ Π rot(axis_k, angle_k)` over the anchor's joint chain.
fn anchor_orientation(a: &Anchor, base: Quat, angle: impl Fn((Option<usize>, Option<usize>)) -> f64) -> Quat {
    let mut q = base;
    for (joint, axis) in a.joints.iter().zip(&a.axes) {
        q = math::mul(q, math::from_axis_angle(*axis, angle(*joint)));
    }
    math::normalize(q)
}

fn wrap_pi(x: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    (x + PI).rem_euclid(TAU) - PI
}

/// The order in which (term, history frame) pairs are written; frames are indexed oldest
/// first, and `newest_first` reverses each history's steps.
fn emission_plan(obs: &[ObsTerm], order: HistoryOrder, newest_first: bool) -> Vec<(usize, usize)> {
    let mut plan = emission_plan_oldest_first(obs, order);
    if newest_first {
        for (t, k) in &mut plan {
            *k = obs[*t].history - 1 - *k;
        }
    }
    plan
}

fn emission_plan_oldest_first(obs: &[ObsTerm], order: HistoryOrder) -> Vec<(usize, usize)> {
    let mut plan = Vec::new();
    match order {
        HistoryOrder::TermMajor => {
            for (i, t) in obs.iter().enumerate() {
                plan.extend((0..t.history).map(|k| (i, k)));
            }
        }
        HistoryOrder::StepMajor => {
            // The manifest guarantees the history terms are contiguous and share one length.
            let block: Vec<usize> = (0..obs.len()).filter(|i| obs[*i].in_history_block()).collect();
            let mut block_done = false;
            for (i, t) in obs.iter().enumerate() {
                if !t.in_history_block() {
                    plan.push((i, 0));
                } else if !block_done {
                    for k in 0..t.history {
                        plan.extend(block.iter().map(|b| (*b, k)));
                    }
                    block_done = true;
                }
            }
        }
    }
    plan
}
