//! What comes out of a tick ([`TickRecord`]) and the bounded, oldest-dropping queue each
//! sink reads it from ([`SinkQueue`]).

use super::*;

/// Everything that happened in one tick, for the sinks.
#[derive(Debug, Clone)]
pub struct TickRecord {
    pub tick: u64,
    pub sim_time_secs: f64,
    pub sensors: Sensors,
    pub targets_rad: [f64; ACTION_DIM],
    pub reference: Option<Arc<MotionFrame>>,
    /// What the controller was given (the reference after shaping: blends, holds, standing);
    /// the source's own frame when the loop does not shape.
    pub tracked: Option<Arc<MotionFrame>>,
    /// The shaper's mode (`tracking`, `blending`, ...), or `None` without shaping.
    pub reference_mode: Option<&'static str>,
    /// The reference differs from the previous tick's (a new frame, or none).
    pub reference_changed: bool,
    pub reference_stale: bool,
    pub velocity_cmd: [f64; 3],
    /// The base height command given with it (`None`: none, or it expired).
    pub base_height_cmd: Option<f64>,
    pub source: Arc<str>,
    pub controller: Arc<str>,
    pub paused: bool,
    pub rejected_msgs: u64,
    /// Wall time spent computing this tick (µs).
    pub compute_us: f64,
    /// How late this tick started against its schedule (µs, wall clock; `None` off the
    /// real-time [`Loop::run`], e.g. a replay stepping).
    pub start_late_us: Option<f64>,
    /// The active controller's inference was abandoned in this tick (the hang guard: it did
    /// not return in time, or panicked); a replay abandons it at the same tick.
    pub inference_abandoned: bool,
    /// Age of the reference, capture to this tick, ms ([`InputSource::reference_age_ms`]).
    pub reference_age_ms: Option<f64>,
    /// Controls applied before this tick.
    pub controls: Vec<Control>,
    /// Set when the session metadata changed (source, controller, pause, clip).
    pub info_changed: bool,
    /// A clip is being recorded since this tick (`start_recording`; the recorder writes it
    /// at `stop_recording`).
    pub clip_from_tick: Option<u64>,
    /// Automatic selection's last decision with its reason (`policy: reason`).
    pub selection: Option<Arc<str>>,
    /// The action recogniser's label at its last run and its probability.
    pub recognised: Option<(Arc<str>, f64)>,
    /// A controller cross-fade in progress: how far (0..1).
    pub switch_blend: Option<f64>,
}

impl TickRecord {
    /// The record as the wire's twin state (published, recorded, compared on replay).
    pub fn twin_state(&self) -> TwinState {
        let s = &self.sensors;
        TwinState {
            tick: self.tick,
            sim_time_secs: self.sim_time_secs,
            base_pos_m: s.base_pos_m,
            base_quat_wxyz: s.base_quat_wxyz,
            base_lin_vel_mps: s.base_lin_vel_mps,
            base_ang_vel_radps: s.base_ang_vel_radps,
            joint_pos_rad: s.joint_pos_rad.to_vec(),
            joint_vel_radps: s.joint_vel_radps.to_vec(),
            joint_torque_nm: s.joint_torque_nm.to_vec(),
            joint_target_rad: self.targets_rad.to_vec(),
            ref_joint_pos_rad: self
                .tracked
                .as_ref()
                .map_or_else(|| self.targets_rad.to_vec(), |r| r.joint_pos_rad.clone()),
            foot_contact: s.foot_contact,
            source: self.source.to_string(),
            controller: self.controller.to_string(),
            label: self.tracked.as_ref().and_then(|r| r.label.clone()),
            paused: self.paused,
            fallen: s.fallen,
            rejected_msgs: self.rejected_msgs,
            wrist_pos_rad: s.wrists.map(|w| w.pos_rad.to_vec()),
            reference_mode: self.reference_mode.map(str::to_owned),
            recognised_label: self.recognised.as_ref().map(|(l, _)| l.to_string()),
            recognised_confidence: self.recognised.as_ref().map(|(_, p)| *p),
            switch_blend: self.switch_blend,
        }
    }
}

/// A sink's bounded queue: the loop pushes, a sink thread pops; when full the oldest record
/// is dropped and counted.
#[derive(Clone)]
pub struct SinkQueue {
    pub name: &'static str,
    tx: Sender<Arc<TickRecord>>,
    rx: Receiver<Arc<TickRecord>>,
    dropped: Arc<AtomicU64>,
}

impl SinkQueue {
    pub fn new(name: &'static str, capacity: usize) -> Self {
        let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
        Self { name, tx, rx, dropped: Arc::new(AtomicU64::new(0)) }
    }

    pub fn receiver(&self) -> Receiver<Arc<TickRecord>> {
        self.rx.clone()
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// The drop counter alone (holding a queue clone would keep its channel open).
    pub fn drop_counter(&self) -> Arc<AtomicU64> {
        Arc::clone(&self.dropped)
    }

    pub(super) fn push(&self, rec: &Arc<TickRecord>) {
        let mut item = Arc::clone(rec);
        loop {
            match self.tx.try_send(item) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    if self.rx.try_recv().is_ok() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    item = back;
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
    }
}
