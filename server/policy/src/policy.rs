//! `OnnxPolicy`: a manifest + an ONNX model (tract) behind the twin's `Controller` trait.
//!
//! Per tick: observation → one inference → sanitised action → PD targets
//! `default + scale · clip(action)` on the twin's 23 joints. Safety:
//!
//! - a non-finite action value is replaced by 0 (the default pose for that joint), a value
//!   beyond `action.clip` is clamped; both are counted;
//! - `max_nonfinite_ticks` consecutive ticks with any non-finite value, or one inference error,
//!   make the policy [`PolicyStatus::Failed`]: from then on `act` returns the default pose
//!   without running the model, until `reset()` re-arms it. The loop reads the status (through
//!   [`OnnxPolicy::health`] or a [`HealthMonitor`] it keeps while the policy is boxed) and
//!   switches to the reference controller, which stands on stiffer gains.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicU32, AtomicU64, Ordering};

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS, G1_WRIST_JOINTS, MotionFrame, NUM_KEY_BODIES, NUM_WRISTS};
use exbody_control::{ControlInput, Controller, Gains, Sensors, WristCommand};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::{bail, format_err};
use tract_onnx::tract_hir::infer::{Factoid, GenericFactoid};

use crate::PolicyError;
use crate::joints::JointMap;
use crate::manifest::{Manifest, ReferenceSource, TermKind, WristHandling};
use crate::metadata;
use crate::observation::{ModelReference, ObservationBuilder, ObservationInput, ObservationStats, ReferenceInput};

/// Why a policy stopped acting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailReason {
    /// `max_nonfinite_ticks` consecutive ticks with NaN/inf in the action.
    NonFiniteActions,
    /// The model failed to run.
    InferenceError,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyStatus {
    Healthy,
    /// The policy returns the default pose and no longer runs its model; the loop should
    /// switch to its standing controller.
    Failed(FailReason),
}

/// A snapshot of the policy's counters (cumulative since load; `reset` clears only the status
/// and the consecutive count).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyHealth {
    pub status: PolicyStatus,
    /// Calls to `act`.
    pub ticks: u64,
    pub inferences: u64,
    pub inference_errors: u64,
    /// Action values that were NaN/inf (replaced by 0).
    pub nonfinite_action_values: u64,
    /// Ticks with at least one non-finite action value.
    pub nonfinite_action_ticks: u64,
    pub consecutive_nonfinite_ticks: u32,
    /// Action values beyond `action.clip` (clamped).
    pub clipped_action_values: u64,
    /// Observation values that were NaN/inf (replaced by 0).
    pub nonfinite_obs_values: u64,
    /// Times the policy entered `Failed`.
    pub failures: u64,
}

impl PolicyHealth {
    /// Whether the loop should hand control to its fallback controller.
    pub fn needs_fallback(&self) -> bool {
        matches!(self.status, PolicyStatus::Failed(_))
    }
}

const STATUS_HEALTHY: u8 = 0;
const STATUS_NONFINITE: u8 = 1;
const STATUS_INFERENCE: u8 = 2;

#[derive(Debug, Default)]
struct HealthShared {
    status: AtomicU8,
    ticks: AtomicU64,
    inferences: AtomicU64,
    inference_errors: AtomicU64,
    nonfinite_action_values: AtomicU64,
    nonfinite_action_ticks: AtomicU64,
    consecutive_nonfinite_ticks: AtomicU32,
    clipped_action_values: AtomicU64,
    nonfinite_obs_values: AtomicU64,
    failures: AtomicU64,
}

impl HealthShared {
    /// The counters as they are now, in a new cell (a copied policy's own health).
    fn copied(&self) -> Self {
        let r = Ordering::Relaxed;
        Self {
            status: AtomicU8::new(self.status.load(r)),
            ticks: AtomicU64::new(self.ticks.load(r)),
            inferences: AtomicU64::new(self.inferences.load(r)),
            inference_errors: AtomicU64::new(self.inference_errors.load(r)),
            nonfinite_action_values: AtomicU64::new(self.nonfinite_action_values.load(r)),
            nonfinite_action_ticks: AtomicU64::new(self.nonfinite_action_ticks.load(r)),
            consecutive_nonfinite_ticks: AtomicU32::new(self.consecutive_nonfinite_ticks.load(r)),
            clipped_action_values: AtomicU64::new(self.clipped_action_values.load(r)),
            nonfinite_obs_values: AtomicU64::new(self.nonfinite_obs_values.load(r)),
            failures: AtomicU64::new(self.failures.load(r)),
        }
    }
}

/// A cheap, lock-free handle on a policy's health, readable from the loop while the policy
/// itself sits behind `Box<dyn Controller>`.
#[derive(Debug, Clone)]
pub struct HealthMonitor(Arc<HealthShared>);

impl HealthMonitor {
    pub fn snapshot(&self) -> PolicyHealth {
        let h = &self.0;
        let r = Ordering::Relaxed;
        PolicyHealth {
            status: match h.status.load(r) {
                STATUS_NONFINITE => PolicyStatus::Failed(FailReason::NonFiniteActions),
                STATUS_INFERENCE => PolicyStatus::Failed(FailReason::InferenceError),
                _ => PolicyStatus::Healthy,
            },
            ticks: h.ticks.load(r),
            inferences: h.inferences.load(r),
            inference_errors: h.inference_errors.load(r),
            nonfinite_action_values: h.nonfinite_action_values.load(r),
            nonfinite_action_ticks: h.nonfinite_action_ticks.load(r),
            consecutive_nonfinite_ticks: h.consecutive_nonfinite_ticks.load(r),
            clipped_action_values: h.clipped_action_values.load(r),
            nonfinite_obs_values: h.nonfinite_obs_values.load(r),
            failures: h.failures.load(r),
        }
    }

    pub fn needs_fallback(&self) -> bool {
        self.0.status.load(Ordering::Relaxed) != STATUS_HEALTHY
    }
}

/// Robot key-body positions in its local frame for the `keybody_diff` term (the caller wires
/// forward kinematics; the runtime has no model of the robot).
/// Shared (an `Arc`), so a copied policy ([`Controller::boxed_clone`]) keeps it.
pub type KeypointProvider = Arc<dyn Fn(&Sensors, &mut [f64; 3 * NUM_KEY_BODIES]) + Send + Sync>;

/// The local key bodies of a reference pose (forward kinematics of its joints and root
/// orientation), for sources whose frames carry none (the built-in program, blends).
pub type ReferenceKeypointProvider = Arc<dyn Fn(&MotionFrame, &mut [f64; 3 * NUM_KEY_BODIES]) + Send + Sync>;

/// Model tensors the policy feeds and reads, by position.
#[derive(Clone)]
struct ModelIo {
    num_inputs: usize,
    obs_input: usize,
    /// Input index and datum type of the motion time step (model reference).
    time_step_input: Option<(usize, DatumType)>,
    /// Output positions after selection: 0 is the action; then the reference outputs.
    ref_joint_pos: Option<usize>,
    ref_joint_vel: Option<usize>,
    ref_anchor_xyzw: Option<usize>,
}

/// An ONNX policy with its manifest.
pub struct OnnxPolicy {
    manifest: Manifest,
    state: TypedSimpleState,
    io: ModelIo,
    metadata: BTreeMap<String, String>,
    builder: ObservationBuilder,
    map: JointMap,
    last_action: Vec<f32>,
    action: Vec<f32>,
    fallback_targets: [f64; ACTION_DIM],
    /// Twin joints the policy does not act on ([`crate::OtherJoints`]): twin index and spec.
    other_joints: Vec<(usize, crate::JointSpec)>,
    /// Policy index of each G1 wrist joint, when the manifest drives or holds the wrists
    /// (`held` / `actuated`) and lists all six.
    wrist_joints: Option<[usize; NUM_WRISTS]>,
    model_ref: Option<ModelReference>,
    motion_step: u64,
    keypoints: Option<KeypointProvider>,
    keypoint_buf: [f64; 3 * NUM_KEY_BODIES],
    reference_keypoints: Option<ReferenceKeypointProvider>,
    health: Arc<HealthShared>,
    last_error: Option<String>,
    /// FNV-1a of the ONNX bytes and of the parsed manifest, for recordings.
    content_hash: String,
}

impl OnnxPolicy {
    /// Parses the manifest text and loads the model.
    pub fn from_manifest_text(onnx_bytes: &[u8], manifest_toml: &str) -> Result<Self, PolicyError> {
        Self::load(onnx_bytes, Manifest::from_toml(manifest_toml)?)
    }

    /// Loads the model and checks it against the manifest: tensor names, observation size,
    /// action size, reference output sizes, and the ONNX metadata (joint names, gains, default
    /// pose, action scale) where the model carries it.
    pub fn load(onnx_bytes: &[u8], manifest: Manifest) -> Result<Self, PolicyError> {
        let name = manifest.name.clone();
        let onnx_err = |e: TractError| PolicyError::Onnx { name: name.clone(), reason: format!("{e:#}") };
        let mismatch = |reason: String| PolicyError::Mismatch { name: name.clone(), reason };

        let mut model = tract_onnx::onnx().model_for_read(&mut &onnx_bytes[..]).map_err(onnx_err)?;
        let meta = metadata::read(&model.properties);
        metadata::cross_check(&manifest, &meta)?;

        // Inputs.
        let input_names: Vec<String> = model
            .input_outlets()
            .map_err(onnx_err)?
            .iter()
            .map(|o| model.node(o.node).name.clone())
            .collect();
        let find_input = |wanted: &str| {
            input_names.iter().position(|n| n == wanted).ok_or_else(|| {
                mismatch(format!("the policy has no input `{wanted}` (its inputs: {})", input_names.join(", ")))
            })
        };
        let obs_input = find_input(&manifest.model.input)?;
        let obs_size = manifest.obs_size();
        let declared = declared_last_dim(&model, obs_input);
        if let Some(d) = declared
            && d != obs_size as i64
        {
            return Err(mismatch(format!(
                "observation spec gives {obs_size} values but policy input `{}` has {d}",
                manifest.model.input
            )));
        }
        let mut time_step_input = None;
        let mut fed = vec![obs_input];
        if let ReferenceSource::Model { time_step_input: ts, .. } = &manifest.reference {
            let ix = find_input(ts)?;
            let dt = match model.input_fact(ix).map_err(onnx_err)?.datum_type.concretize() {
                Some(DatumType::I64) => DatumType::I64,
                _ => DatumType::F32,
            };
            time_step_input = Some((ix, dt));
            fed.push(ix);
        }
        if let Some((i, n)) = input_names.iter().enumerate().find(|(i, _)| !fed.contains(i)) {
            return Err(mismatch(format!("policy input #{i} `{n}` is not fed by the manifest")));
        }
        model
            .set_input_fact(obs_input, InferenceFact::dt_shape(DatumType::F32, tvec![1, obs_size]))
            .map_err(onnx_err)?;
        if let Some((ix, dt)) = time_step_input {
            model.set_input_fact(ix, InferenceFact::dt_shape(dt, tvec![1, 1])).map_err(onnx_err)?;
        }

        // Outputs: the action first, then the reference outputs.
        let output_names: Vec<String> = model
            .output_outlets()
            .map_err(onnx_err)?
            .iter()
            .map(|o| model.outlet_label(*o).map_or_else(|| model.node(o.node).name.clone(), str::to_owned))
            .collect();
        let mut wanted = vec![manifest.model.output.clone()];
        let mut io = ModelIo {
            num_inputs: input_names.len(),
            obs_input,
            time_step_input,
            ref_joint_pos: None,
            ref_joint_vel: None,
            ref_anchor_xyzw: None,
        };
        if let ReferenceSource::Model { joint_pos_output, joint_vel_output, anchor_quat_xyzw_output, .. } =
            &manifest.reference
        {
            io.ref_joint_pos = Some(wanted.len());
            wanted.push(joint_pos_output.clone());
            if let Some(v) = joint_vel_output {
                io.ref_joint_vel = Some(wanted.len());
                wanted.push(v.clone());
            }
            if let Some(q) = anchor_quat_xyzw_output {
                io.ref_anchor_xyzw = Some(wanted.len());
                wanted.push(q.clone());
            }
        }
        if let Some(missing) = wanted.iter().find(|w| !output_names.contains(w)) {
            return Err(mismatch(format!(
                "the policy has no output `{missing}` (its outputs: {})",
                output_names.join(", ")
            )));
        }
        model.select_outputs_by_name(&wanted).map_err(onnx_err)?;

        let typed = model.into_optimized().map_err(|e| {
            mismatch(format!("the model rejects an observation of shape [1, {obs_size}]: {e:#}"))
        })?;
        let n = manifest.num_joints();
        let volume = |ix: usize| -> Result<usize, PolicyError> {
            let fact = typed.output_fact(ix).map_err(onnx_err)?;
            fact.shape.as_concrete().map(|s| s.iter().product()).ok_or_else(|| {
                mismatch(format!("output `{}` has no fixed shape ({:?})", wanted[ix], fact.shape))
            })
        };
        let actions = volume(0)?;
        if actions != n {
            return Err(mismatch(format!(
                "policy output `{}` has {actions} values but the manifest lists {n} joints",
                manifest.model.output
            )));
        }
        for (ix, expected) in [(io.ref_joint_pos, n), (io.ref_joint_vel, n), (io.ref_anchor_xyzw, 4)] {
            if let Some(ix) = ix {
                let got = volume(ix)?;
                if got != expected {
                    return Err(mismatch(format!("reference output `{}` has {got} values, expected {expected}", wanted[ix])));
                }
            }
        }
        let plan = typed.into_runnable().map_err(onnx_err)?;
        let state = plan.spawn().map_err(onnx_err)?;

        let map = JointMap::new(&manifest.joint_names());
        let mut fallback_targets = [0.0; ACTION_DIM];
        let mut other_joints = Vec::new();
        for (t, target) in fallback_targets.iter_mut().enumerate() {
            if let Some(p) = map.policy_of(t) {
                *target = manifest.joints[p].default_rad;
            } else if let Some(j) = manifest.other_joints.as_ref().and_then(|o| o.joints.iter().find(|j| j.name == EXBODY2_JOINTS[t])) {
                *target = j.default_rad;
                other_joints.push((t, j.clone()));
            }
        }
        let wrist_joints = match manifest.wrists {
            Some(WristHandling::Held | WristHandling::Actuated) => {
                let idx: Option<Vec<usize>> =
                    G1_WRIST_JOINTS.iter().map(|w| manifest.joints.iter().position(|j| j.name == *w)).collect();
                idx.and_then(|v| <[usize; NUM_WRISTS]>::try_from(v).ok())
            }
            _ => None,
        };
        let motion_step = match &manifest.reference {
            ReferenceSource::Model { start_step, .. } => *start_step,
            ReferenceSource::MotionFrame => 0,
        };
        let mut policy = Self {
            builder: ObservationBuilder::new(&manifest),
            state,
            io,
            metadata: meta,
            map,
            last_action: vec![0.0; n],
            action: vec![0.0; n],
            fallback_targets,
            other_joints,
            wrist_joints,
            model_ref: None,
            motion_step,
            keypoints: None,
            keypoint_buf: [0.0; 3 * NUM_KEY_BODIES],
            reference_keypoints: None,
            health: Arc::new(HealthShared::default()),
            last_error: None,
            content_hash: format!(
                "onnx:{:016x} manifest:{:016x}",
                fnv1a(onnx_bytes),
                fnv1a(format!("{manifest:?}").as_bytes())
            ),
            manifest,
        };
        policy.reset();
        if let Some(e) = &policy.last_error {
            return Err(PolicyError::Onnx { name: policy.manifest.name.clone(), reason: e.clone() });
        }
        Ok(policy)
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The model's `metadata_props`.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    pub fn health(&self) -> PolicyHealth {
        self.health_monitor().snapshot()
    }

    /// A handle the loop can keep after boxing the policy.
    pub fn health_monitor(&self) -> HealthMonitor {
        HealthMonitor(self.health.clone())
    }

    /// The last inference error, if any.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// The observation fed to the model on the last tick.
    pub fn last_observation(&self) -> &[f32] {
        self.builder.last()
    }

    pub fn observation_stats(&self) -> ObservationStats {
        self.builder.stats()
    }

    /// The last sanitised raw action (policy order).
    pub fn last_action(&self) -> &[f32] {
        &self.last_action
    }

    /// A copy in the same state (histories, last action), stepping on exactly as this one
    /// will; it has its own health (the counters as they are now).
    pub fn clone_policy(&self) -> Self {
        Self {
            manifest: self.manifest.clone(),
            state: self.state.clone(),
            io: self.io.clone(),
            metadata: self.metadata.clone(),
            builder: self.builder.clone(),
            map: self.map.clone(),
            last_action: self.last_action.clone(),
            action: self.action.clone(),
            fallback_targets: self.fallback_targets,
            other_joints: self.other_joints.clone(),
            wrist_joints: self.wrist_joints,
            model_ref: self.model_ref.clone(),
            motion_step: self.motion_step,
            keypoints: self.keypoints.clone(),
            keypoint_buf: self.keypoint_buf,
            reference_keypoints: self.reference_keypoints.clone(),
            health: Arc::new(self.health.copied()),
            last_error: self.last_error.clone(),
            content_hash: self.content_hash.clone(),
        }
    }

    /// Wires the robot's local key-body positions (for `keybody_diff`).
    pub fn set_keypoint_provider(&mut self, provider: KeypointProvider) {
        self.keypoints = Some(provider);
    }

    /// Wires the key bodies of a reference frame that has none (for `ref_keypoints_local`
    /// and `keybody_diff`): its own forward kinematics instead of zeros.
    pub fn set_reference_keypoint_provider(&mut self, provider: ReferenceKeypointProvider) {
        self.reference_keypoints = Some(provider);
    }

    /// Whether the observation reads the reference's key bodies.
    pub fn reads_reference_keypoints(&self) -> bool {
        self.manifest.obs.iter().any(|t| matches!(t.kind, TermKind::RefKeypointsLocal | TermKind::KeybodyDiff))
    }

    /// The default-pose targets returned while failed.
    pub fn fallback_targets(&self) -> [f64; ACTION_DIM] {
        self.fallback_targets
    }

    fn fail(&mut self, reason: FailReason) {
        let code = match reason {
            FailReason::NonFiniteActions => STATUS_NONFINITE,
            FailReason::InferenceError => STATUS_INFERENCE,
        };
        if self.health.status.swap(code, Ordering::Relaxed) == STATUS_HEALTHY {
            self.health.failures.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Runs the model on `obs` (and the motion step); writes the action and the model
    /// reference.
    fn infer(&mut self, obs: Tensor) -> TractResult<()> {
        let mut inputs: TVec<TValue> = TVec::with_capacity(self.io.num_inputs);
        let mut obs = Some(obs);
        for i in 0..self.io.num_inputs {
            if i == self.io.obs_input {
                let t = obs.take().ok_or_else(|| format_err!("observation fed twice"))?;
                inputs.push(t.into_tvalue());
            } else if let Some((ix, dt)) = self.io.time_step_input
                && ix == i
            {
                let t = match dt {
                    DatumType::I64 => Tensor::from_shape(&[1, 1], &[self.motion_step as i64])?,
                    _ => Tensor::from_shape(&[1, 1], &[self.motion_step as f32])?,
                };
                inputs.push(t.into_tvalue());
            } else {
                bail!("model input #{i} has no value");
            }
        }
        let outputs = self.state.run(inputs)?;
        let output = |ix: usize| outputs.get(ix).ok_or_else(|| format_err!("the model returned no output #{ix}"));
        let action = output(0)?.try_as_plain_ram()?;
        let action = action.as_slice::<f32>()?;
        if action.len() != self.action.len() {
            bail!("the model returned {} actions, expected {}", action.len(), self.action.len());
        }
        self.action.copy_from_slice(action);
        if let Some(jp) = self.io.ref_joint_pos {
            let mut r = self.model_ref.take().unwrap_or_default();
            let as_f64 = |ix: usize, out: &mut Vec<f64>| -> TractResult<()> {
                let view = output(ix)?.try_as_plain_ram()?;
                out.clear();
                out.extend(view.as_slice::<f32>()?.iter().map(|v| f64::from(*v)));
                Ok(())
            };
            as_f64(jp, &mut r.joint_pos_rad)?;
            if let Some(jv) = self.io.ref_joint_vel {
                as_f64(jv, &mut r.joint_vel_radps)?;
            }
            if let Some(q) = self.io.ref_anchor_xyzw {
                let view = output(q)?.try_as_plain_ram()?;
                let &[x, y, z, w] = view.as_slice::<f32>()? else {
                    bail!("the anchor quaternion output does not hold 4 values");
                };
                r.anchor_quat_wxyz = Some([w, x, y, z].map(f64::from));
            }
            self.model_ref = Some(r);
        }
        Ok(())
    }

    /// The joints the policy does not act on: held, or following the reference
    /// ([`crate::OtherJointsMode`]; another controller's are the loop's to fill in, held
    /// here). Their targets are not actions: a failed policy's fallback
    /// holds them at their pose like the rest.
    fn drive_other_joints(&self, input: &ControlInput<'_>, targets: &mut [f64; ACTION_DIM]) {
        let Some(o) = &self.manifest.other_joints else {
            return;
        };
        if o.mode == crate::OtherJointsMode::Reference
            && let Some(r) = input.reference
        {
            for (t, _) in &self.other_joints {
                targets[*t] = r.joint_pos_rad[*t];
            }
        }
    }

    fn inference_failed(&mut self, e: &TractError) {
        self.health.inference_errors.fetch_add(1, Ordering::Relaxed);
        self.last_error = Some(format!("{e:#}"));
        self.fail(FailReason::InferenceError);
    }
}

impl Controller for OnnxPolicy {
    fn name(&self) -> &str {
        &self.manifest.name
    }

    /// The manifest's gains on the twin's 23 joints (a locked wrist has none).
    fn gains(&self) -> Gains {
        let mut g = Gains { kp: [0.0; ACTION_DIM], kd: [0.0; ACTION_DIM] };
        for t in 0..ACTION_DIM {
            if let Some(p) = self.map.policy_of(t) {
                g.kp[t] = self.manifest.joints[p].kp;
                g.kd[t] = self.manifest.joints[p].kd;
            }
        }
        for (t, j) in &self.other_joints {
            g.kp[*t] = j.kp;
            g.kd[*t] = j.kd;
        }
        g
    }

    /// Held wrists: the policy's default pose; actuated: its wrist actions (the default pose
    /// while failed). Both with the manifest's gains. Locked: none.
    fn delegated_joints(&self) -> Option<(&str, [bool; ACTION_DIM])> {
        let o = self.manifest.other_joints.as_ref().filter(|o| o.mode == crate::OtherJointsMode::Controller)?;
        let mut mask = [false; ACTION_DIM];
        for (t, _) in &self.other_joints {
            mask[*t] = true;
        }
        Some((o.controller.as_deref()?, mask))
    }

    fn wrist_command(&self) -> Option<WristCommand> {
        let idx = self.wrist_joints?;
        let actuated = self.manifest.wrists == Some(WristHandling::Actuated)
            && self.health.status.load(Ordering::Relaxed) == STATUS_HEALTHY;
        let mut cmd = WristCommand { targets_rad: [0.0; NUM_WRISTS], kp: [0.0; NUM_WRISTS], kd: [0.0; NUM_WRISTS] };
        for (w, &p) in idx.iter().enumerate() {
            let j = &self.manifest.joints[p];
            let a = if actuated { f64::from(self.last_action[p]) } else { 0.0 };
            cmd.targets_rad[w] = j.default_rad + self.manifest.action.scale[p] * a;
            cmd.kp[w] = j.kp;
            cmd.kd[w] = j.kd;
        }
        Some(cmd)
    }

    /// The model's own reference (ONNX with a motion clip), on the twin's joints; locked
    /// joints keep their default.
    fn tracked_joint_pos(&self) -> Option<[f64; ACTION_DIM]> {
        let r = self.model_ref.as_ref()?;
        let mut out = self.fallback_targets;
        for (t, v) in out.iter_mut().enumerate() {
            if let Some(x) = self.map.policy_of(t).and_then(|p| r.joint_pos_rad.get(p)) {
                *v = *x;
            }
        }
        Some(out)
    }

    fn act(&mut self, input: &ControlInput<'_>) -> [f64; ACTION_DIM] {
        self.health.ticks.fetch_add(1, Ordering::Relaxed);
        if self.health.status.load(Ordering::Relaxed) != STATUS_HEALTHY {
            return self.fallback_targets;
        }
        let robot_keypoints = match &self.keypoints {
            Some(f) => {
                f(input.sensors, &mut self.keypoint_buf);
                Some(&self.keypoint_buf[..])
            }
            None => None,
        };
        // A frame without key bodies gets its own (forward kinematics of its pose).
        let filled = match (&self.reference_keypoints, input.reference) {
            (Some(fk), Some(f)) if f.keypoints_m.is_none() && matches!(self.manifest.reference, ReferenceSource::MotionFrame) => {
                let mut k = [0.0; 3 * NUM_KEY_BODIES];
                fk(f, &mut k);
                Some(MotionFrame { keypoints_m: Some(k.to_vec()), ..f.clone() })
            }
            _ => None,
        };
        let reference = match (&self.manifest.reference, &self.model_ref, filled.as_ref().or(input.reference)) {
            (ReferenceSource::Model { .. }, Some(r), _) => ReferenceInput::Model(r),
            (ReferenceSource::MotionFrame, _, Some(f)) => ReferenceInput::Motion(f),
            _ => ReferenceInput::None,
        };
        let before = self.builder.stats().nonfinite_values;
        let obs_input = ObservationInput {
            sensors: input.sensors,
            reference,
            velocity_cmd: input.velocity_cmd,
            base_height_cmd: input.base_height_cmd,
            last_action: &self.last_action,
            robot_keypoints_local_m: robot_keypoints,
        };
        let obs = self.builder.build(&obs_input);
        let tensor = Tensor::from_shape(&[1, obs.len()], obs);
        let bad_obs = self.builder.stats().nonfinite_values - before;
        if bad_obs > 0 {
            self.health.nonfinite_obs_values.fetch_add(bad_obs, Ordering::Relaxed);
        }
        let result = tensor.and_then(|t| self.infer(t));
        if let Err(e) = result {
            self.inference_failed(&e);
            return self.fallback_targets;
        }
        self.health.inferences.fetch_add(1, Ordering::Relaxed);
        if matches!(self.manifest.reference, ReferenceSource::Model { .. }) {
            self.motion_step += 1;
        }

        // Sanitise: NaN/inf → 0, beyond the clip → clamped.
        let clip = self.manifest.action.clip;
        let (mut nonfinite, mut clipped) = (0u64, 0u64);
        for a in &mut self.action {
            if !a.is_finite() {
                *a = 0.0;
                nonfinite += 1;
            } else if let Some(c) = clip
                && f64::from(a.abs()) > c
            {
                *a = a.clamp(-c as f32, c as f32);
                clipped += 1;
            }
        }
        let h = &self.health;
        h.clipped_action_values.fetch_add(clipped, Ordering::Relaxed);
        if nonfinite > 0 {
            h.nonfinite_action_values.fetch_add(nonfinite, Ordering::Relaxed);
            h.nonfinite_action_ticks.fetch_add(1, Ordering::Relaxed);
            let consecutive = h.consecutive_nonfinite_ticks.fetch_add(1, Ordering::Relaxed) + 1;
            if consecutive >= self.manifest.max_nonfinite_ticks {
                self.fail(FailReason::NonFiniteActions);
                return self.fallback_targets;
            }
        } else {
            h.consecutive_nonfinite_ticks.store(0, Ordering::Relaxed);
        }
        self.last_action.copy_from_slice(&self.action);

        let mut targets = self.fallback_targets;
        for (t, target) in targets.iter_mut().enumerate() {
            if let Some(p) = self.map.policy_of(t) {
                let j = &self.manifest.joints[p];
                *target = j.default_rad + self.manifest.action.scale[p] * f64::from(self.action[p]);
            }
        }
        self.drive_other_joints(input, &mut targets);
        targets
    }

    /// The last action as if the policy had commanded `targets_rad` (inverting target =
    /// default + scale x action, clipped): its first observation after a switch then says what
    /// the twin is doing, not "zero action".
    fn warm_start(&mut self, targets_rad: &[f64; ACTION_DIM]) {
        let clip = self.manifest.action.clip.unwrap_or(f64::INFINITY);
        for (t, target) in targets_rad.iter().enumerate() {
            if let Some(p) = self.map.policy_of(t) {
                let scale = self.manifest.action.scale[p];
                if scale != 0.0 && target.is_finite() {
                    let a = ((target - self.manifest.joints[p].default_rad) / scale).clamp(-clip, clip);
                    self.last_action[p] = a as f32;
                }
            }
        }
    }

    /// Identifies the weights and the manifest (gains, layout) in recordings.
    fn needs_fallback(&self) -> bool {
        self.health_monitor().needs_fallback()
    }

    fn failure(&self) -> Option<String> {
        match self.health().status {
            PolicyStatus::Healthy => None,
            PolicyStatus::Failed(FailReason::NonFiniteActions) => Some("non-finite actions".into()),
            PolicyStatus::Failed(FailReason::InferenceError) => {
                Some(format!("inference error: {}", self.last_error.as_deref().unwrap_or("unknown")))
            }
        }
    }

    /// A `[skill]` whose clock has reached 1.
    fn finished(&self) -> bool {
        self.manifest.skill.is_some() && self.builder.skill_phase() >= 1.0
    }

    /// The copy has its own health (the counters as they are now): a [`HealthMonitor`] taken
    /// from this policy does not follow the copy.
    fn boxed_clone(&self) -> Option<Box<dyn Controller>> {
        Some(Box::new(self.clone_policy()))
    }

    fn content_hash(&self) -> String {
        self.content_hash.clone()
    }

    /// Clears histories, the last action and the motion clock, re-arms a failed policy, and
    /// (for a model reference) primes the reference at the start step.
    fn reset(&mut self) {
        self.builder.reset();
        self.last_action.fill(0.0);
        self.action.fill(0.0);
        self.health.consecutive_nonfinite_ticks.store(0, Ordering::Relaxed);
        self.health.status.store(STATUS_HEALTHY, Ordering::Relaxed);
        self.last_error = None;
        self.model_ref = None;
        if let ReferenceSource::Model { start_step, .. } = self.manifest.reference {
            self.motion_step = start_step;
            // As holosoma-inference: one call with a zero observation gives the first reference.
            let primed = Tensor::from_shape(&[1, self.builder.len()], &vec![0.0f32; self.builder.len()])
                .and_then(|t| self.infer(t));
            if let Err(e) = primed {
                self.inference_failed(&e);
            }
            self.action.fill(0.0);
        }
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3))
}

/// The last dimension the ONNX file declares for input `ix`, when it is a number.
fn declared_last_dim(model: &InferenceModel, ix: usize) -> Option<i64> {
    let fact = model.input_fact(ix).ok()?;
    match fact.shape.dims().last()? {
        GenericFactoid::Only(d) => d.to_i64().ok(),
        GenericFactoid::Any => None,
    }
}
