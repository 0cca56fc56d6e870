//! The real-time loop: latest reference in → controller → twin steps → tick record out.
//!
//! It never awaits and never blocks on a consumer: inputs arrive in latest-value slots
//! ([`Inputs`]), controls through a bounded channel applied between ticks, and every record goes
//! to bounded per-sink queues that drop their oldest entry when full (and count it). The clock
//! is injected: the same loop runs live (wall clock) or headless (simulated clock).
//!
//! Rooms: [`inputs`] (the
//! bus's slots and the sources the loop reads), [`clock`] (real or simulated time), [`sink`]
//! (the tick record and the sinks' queues); the loop itself is here. How the loop treats
//! references, falls and selection ([`LoopOptions`]) is recorded in a recording's header, so
//! it lives with the format in `exbody-recording`.

mod clock;
mod guard;
mod inputs;
mod sink;

pub use clock::*;
pub use inputs::*;
pub use exbody_recording::{LabelFrom, LoopOptions, RecogniserOptions, SelectionOptions, SwitchGuards};
pub use sink::*;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use exbody_motion::BuiltinProgram;
use exbody_motion::player::ClipPlayer;
use exbody_motion::shaper::{ReferenceShaper, ShaperEvent};
use exbody_schema::{
    ACTION_DIM, Control, ControlCommand, MotionFrame, SchemaError, TwinState, VelocityCommand, decode,
};
use exbody_twin::{ControlInput, Controller, Sensors, Twin};

/// Name of the in-process built-in source.
pub const BUILTIN_SOURCE: &str = "builtin";
/// The standing controller the loop falls back to when a policy fails.
pub const FALLBACK_CONTROLLER: &str = exbody_twin::ReferencePd::NAME;
/// Default lifetime of a motion source's frames and of a velocity command: silent (or
/// stalled: no newer time stamp) for longer, the source is stale (the loop stands, when it
/// shapes references) and the command is zero.
pub const STALE_AFTER_SECS: f64 = 0.25;
/// How far a frame's time stamp may run ahead of its source's clock as the server sees it (s).
pub const FUTURE_TOLERANCE_SECS: f64 = 1.0;
/// A time stamp this far behind its source's last (s) is a clock that started again.
pub const CLOCK_RESET_SECS: f64 = 1.0;
/// Most bus sources the server keeps (further new names are refused).
pub const MAX_SOURCES: usize = 64;
/// A source silent this long is forgotten when a new name needs its room (a long session with
/// churning sources would otherwise refuse every new name once it had heard [`MAX_SOURCES`]).
pub const FORGET_SOURCE_AFTER_SECS: f64 = 60.0;
/// Longest source name accepted.
pub const MAX_SOURCE_NAME_LEN: usize = 64;
/// Prefix of a file source's name: `clip:<path>`.
pub const CLIP_PREFIX: &str = "clip:";

/// An automatic switch decided and not yet made (waiting out an unsafe phase).
#[derive(Debug, Clone, Copy, PartialEq)]
struct PendingSwitch {
    to: usize,
    since: u64,
    waiting_logged: bool,
}

/// A controller switch in progress ([`LoopOptions::switch_blend_secs`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SwitchBlend {
    /// The controller handing over (still acting until the blend ends).
    from: usize,
    done: u32,
    total: u32,
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

fn mix_gains(a: &exbody_twin::Gains, b: &exbody_twin::Gains, w: f64) -> exbody_twin::Gains {
    exbody_twin::Gains {
        kp: std::array::from_fn(|i| a.kp[i] + w * (b.kp[i] - a.kp[i])),
        kd: std::array::from_fn(|i| a.kd[i] + w * (b.kd[i] - a.kd[i])),
    }
}

/// Robot tilt beyond the reference's by this much: about to fall.
const ABOUT_TO_FALL_TILT_RAD: f64 = 0.6;
/// Upright within this tilt for [`RECOVERED_SECS`]: recovered.
const RECOVERED_TILT_RAD: f64 = 0.2;
const RECOVERED_SECS: f64 = 1.0;

/// The watchdog replaces a controller over its budget this many ticks in a row ...
pub const WATCHDOG_OVERRUNS: u32 = 3;
/// ... or over this many budgets in one tick.
pub const WATCHDOG_STALL_FACTOR: u32 = 10;

/// Where the bus leaves inputs for the loop. Writers hold each lock for a copy only.
/// Why the loop stopped, and how it went.
#[derive(Debug, Clone)]
pub struct LoopSummary {
    pub ticks: u64,
    pub sim_time_secs: f64,
    pub falls: u64,
    pub rejected_msgs: u64,
    pub late_ticks: u64,
}

/// The loop's state.
pub struct RtLoop {
    twin: Twin,
    controllers: Vec<Box<dyn Controller>>,
    inputs: Box<dyn InputSource>,
    sinks: Vec<SinkQueue>,
    control_hz: f64,
    book: Bookkeeping,
    muted: bool,
    options: LoopOptions,
    /// Index of `options.balance_controller`.
    balance: Option<usize>,
    standing_pose: [f64; ACTION_DIM],
    standing_height_m: f64,
    events: Vec<ShaperEvent>,
    /// The action recogniser's model ([`RtLoop::set_recogniser`]).
    recogniser: Option<exbody_policy::Recogniser>,
    /// The twin as built, never stepped: a reset copies it rather than rebuild the physics
    /// world inside a tick.
    fresh_twin: Twin,
    /// The inference watchdog ([`RtLoop::set_policy_budget`]) and whether it has fired for
    /// the active controller.
    policy_budget: Option<std::time::Duration>,
    watchdog_fired: Option<usize>,
    /// Ticks in a row the active controller overran the budget.
    overruns: u32,
    /// The hang guard's worker (live loops with a budget; made at the first tick).
    hang_guard: Option<guard::HangGuard>,
}

/// Everything of a loop that stepping changes, copied after some tick: the twin's physics,
/// every controller's histories, the inputs' position and the loop's own bookkeeping. A loop
/// restored from it steps on bit for bit as the original did. The sinks are not part of it.
pub struct LoopCheckpoint {
    twin: Twin,
    controllers: Vec<Box<dyn Controller>>,
    inputs: Box<dyn InputSource>,
    book: Bookkeeping,
}

/// The loop's own state (what it steps from, besides the twin, controllers and inputs).
#[derive(Clone)]
struct Bookkeeping {
    active_controller: usize,
    active_source: Arc<str>,
    controller_name: Arc<str>,
    tick: u64,
    paused: bool,
    last_reference: Option<Arc<MotionFrame>>,
    falls: u64,
    fallen_ticks: u32,
    late_ticks: u64,
    /// The next tick's start against its schedule (µs), set by [`Loop::run`].
    start_late_us: Option<f64>,
    shutdown_requested: bool,
    clip_from: Option<u64>,
    shaper: Option<ReferenceShaper>,
    /// An `estop` holds until a `release`.
    estop: bool,
    /// The tracker a balance takeover will hand back to, and since when it is upright.
    balancing: Option<(usize, Option<u64>)>,
    /// A `select_policy` cross-fade in progress.
    switch_blend: Option<SwitchBlend>,
    /// Automatic selection by label ([`LoopOptions::selection`]) and its last decision.
    selector: Option<exbody_policy::Selector>,
    selection: Option<Arc<str>>,
    /// The PD targets of the last tick (what a switched-to controller warm-starts from).
    last_targets: Option<[f64; ACTION_DIM]>,
    /// The recogniser's window and last output, and the source it is of.
    recognition: Option<exbody_policy::RecogniserState>,
    recognition_source: Option<Arc<str>>,
    /// Its last confident-or-not label and probability (for the records).
    recognised: Option<(Arc<str>, f64)>,
    /// An automatic switch waiting for a safe phase; one made this tick, to be checked
    /// (the outgoing controller's index).
    pending_switch: Option<PendingSwitch>,
    switch_check: Option<usize>,
    /// Ticks in a row at fall risk under a specialist.
    risk_ticks: u32,
}

fn copy_parts(
    twin: &Twin,
    controllers: &[Box<dyn Controller>],
    inputs: &dyn InputSource,
    book: Bookkeeping,
) -> Option<LoopCheckpoint> {
    Some(LoopCheckpoint {
        twin: twin.clone(),
        controllers: controllers.iter().map(|c| c.boxed_clone()).collect::<Option<Vec<_>>>()?,
        inputs: inputs.boxed_clone()?,
        book,
    })
}

impl LoopCheckpoint {
    /// The next tick the restored loop steps.
    pub fn tick(&self) -> u64 {
        self.book.tick
    }
}

impl RtLoop {
    /// The loop's state now; `None` when a controller or the inputs cannot be copied (live
    /// inputs, a third-party controller without [`Controller::boxed_clone`]).
    pub fn checkpoint(&self) -> Option<LoopCheckpoint> {
        copy_parts(&self.twin, &self.controllers, self.inputs.as_ref(), self.book.clone())
    }

    /// Puts the loop back to `cp` (which stays usable for later restores); the sinks and the
    /// mute flag stay. False (nothing changed) when the copy fails.
    pub fn restore(&mut self, cp: &LoopCheckpoint) -> bool {
        let Some(c) = copy_parts(&cp.twin, &cp.controllers, cp.inputs.as_ref(), cp.book.clone()) else {
            return false;
        };
        (self.twin, self.controllers, self.inputs, self.book) = (c.twin, c.controllers, c.inputs, c.book);
        true
    }

    pub fn new(
        twin: Twin,
        controllers: Vec<Box<dyn Controller>>,
        source: &str,
        inputs: Box<dyn InputSource>,
        sinks: Vec<SinkQueue>,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(!controllers.is_empty(), "the loop needs at least one controller");
        for c in &controllers {
            if let Some((d, _)) = c.delegated_joints() {
                let names: Vec<&str> = controllers.iter().map(|c| c.name()).collect();
                let target = controllers.iter().find(|o| o.name() == d);
                anyhow::ensure!(
                    target.is_some(),
                    "policy {}: its other joints are driven by `{d}` ([other_joints] controller), which is not loaded (have: {})",
                    c.name(),
                    names.join(", ")
                );
                anyhow::ensure!(
                    d != c.name() && target.is_some_and(|t| t.delegated_joints().is_none()),
                    "policy {}: `{d}` cannot drive its other joints (itself, or a controller that hands joints on too)",
                    c.name()
                );
            }
        }
        let control_hz = twin.config().control_hz();
        let controller_name: Arc<str> = controllers[0].name().into();
        let book = Bookkeeping {
            active_controller: 0,
            active_source: source.into(),
            controller_name,
            tick: 0,
            paused: false,
            last_reference: None,
            falls: 0,
            fallen_ticks: 0,
            late_ticks: 0,
            start_late_us: None,
            shutdown_requested: false,
            clip_from: None,
            shaper: None,
            estop: false,
            balancing: None,
            switch_blend: None,
            selector: None,
            selection: None,
            last_targets: None,
            recognition: None,
            recognition_source: None,
            recognised: None,
            pending_switch: None,
            switch_check: None,
            risk_ticks: 0,
        };
        let fresh_twin = Twin::new(Arc::clone(twin.model()), twin.config().clone())?;
        let standing_pose = twin.config().default_pose();
        let standing_height_m = twin.config().sim.spawn_height_m;
        let mut lp = Self {
            twin,
            controllers,
            inputs,
            sinks,
            control_hz,
            book,
            muted: false,
            options: LoopOptions::default(),
            balance: None,
            standing_pose,
            standing_height_m,
            events: Vec::new(),
            recogniser: None,
            fresh_twin,
            policy_budget: None,
            watchdog_fired: None,
            overruns: 0,
            hang_guard: None,
        };
        let gains = lp.controllers[0].gains();
        lp.twin.set_gains(gains);
        Ok(lp)
    }

    pub fn control_hz(&self) -> f64 {
        self.control_hz
    }

    /// Reference shaping and the balance takeover (before the first tick).
    pub fn set_options(&mut self, options: LoopOptions) -> anyhow::Result<()> {
        self.balance = match &options.balance_controller {
            Some(name) => Some(self.controllers.iter().position(|c| c.name() == name).ok_or_else(|| {
                anyhow::anyhow!("unknown balance controller `{name}` (have: {})", self.controller_names().join(", "))
            })?),
            None => None,
        };
        self.book.shaper = options.shaper.clone().map(ReferenceShaper::new);
        self.book.selector = match &options.selection {
            Some(sel) => {
                let registry = exbody_policy::Registry::parse(&sel.registry_toml)?;
                let names = self.controller_names();
                if let Some(e) = registry.entries.iter().find(|e| !names.contains(&e.name)) {
                    anyhow::bail!("registry policy `{}` is not a loaded controller (have: {})", e.name, names.join(", "));
                }
                Some(exbody_policy::Selector::new(registry, sel.selector, self.control_hz))
            }
            None => None,
        };
        self.book.recognition = match options.selection.as_ref().and_then(|s| s.recogniser.as_ref()) {
            Some(ro) => {
                let r = self.recogniser.as_ref().ok_or_else(|| {
                    anyhow::anyhow!("the selection runs the recogniser {} but none is loaded", ro.manifest_path)
                })?;
                if r.content_hash() != ro.onnx_hash {
                    tracing::warn!("recogniser {} differs from the recorded one ({} vs {})", ro.manifest_path, r.content_hash(), ro.onnx_hash);
                }
                Some(r.state())
            }
            None => None,
        };
        self.options = options;
        Ok(())
    }

    /// The inference watchdog of a live loop: an active controller whose `act` takes longer
    /// than `budget` (wall time) in [`WATCHDOG_OVERRUNS`] ticks in a row, or longer than
    /// [`WATCHDOG_STALL_FACTOR`] budgets once, is replaced by the standing controller from the
    /// next tick, by a `select_policy` control the loop sends itself (recorded, so a replay,
    /// which runs no watchdog, switches at the same tick). A lone overrun the OS caused (the
    /// loop's thread preempted) is forgiven. With a budget the active controller also runs
    /// under the hang guard ([`guard`]): an inference still running after
    /// [`WATCHDOG_STALL_FACTOR`] budgets (or one that panicked) is abandoned, and the standing
    /// controller acts in that same tick. `None`: off (replays, which take an abandoned
    /// inference from the recording instead).
    pub fn set_policy_budget(&mut self, budget: Option<std::time::Duration>) {
        self.policy_budget = budget;
    }

    /// The action recogniser automatic selection may run (before [`Self::set_options`]).
    pub fn set_recogniser(&mut self, recogniser: exbody_policy::Recogniser) {
        self.recogniser = Some(recogniser);
    }

    /// The recogniser's last output (None without one or before it ran).
    pub fn recognition(&self) -> Option<&exbody_policy::Recognition> {
        self.book.recognition.as_ref().and_then(|s| s.last())
    }

    /// The selector's last decision and its reason (None without automatic selection).
    pub fn selection(&self) -> Option<&str> {
        self.book.selection.as_deref()
    }

    pub fn options(&self) -> &LoopOptions {
        &self.options
    }

    /// The shaper's counters (None without shaping).
    pub fn shaper_stats(&self) -> Option<exbody_motion::shaper::ShaperStats> {
        self.book.shaper.as_ref().map(ReferenceShaper::stats)
    }

    pub fn controller_names(&self) -> Vec<String> {
        self.controllers.iter().map(|c| c.name().to_owned()).collect()
    }

    pub fn active_source(&self) -> &str {
        &self.book.active_source
    }

    pub fn twin(&self) -> &Twin {
        &self.twin
    }

    /// The next tick to step (the number of ticks stepped so far).
    pub fn tick(&self) -> u64 {
        self.book.tick
    }

    /// The inputs have no tick `tick()` (a replay at its end).
    pub fn finished(&self) -> bool {
        self.inputs.finished(self.book.tick)
    }

    /// A muted loop steps without handing its records to the sinks (a replay fast-forwarding
    /// to a seek target or a clip's start).
    pub fn set_muted(&mut self, muted: bool) {
        self.muted = muted;
    }

    /// Hands a record to every sink again (a paused replay keeps its viewers' state fresh).
    pub fn push_to_sinks(&self, rec: &Arc<TickRecord>) {
        for s in &self.sinks {
            s.push(rec);
        }
    }

    /// The clip being recorded: since which tick (live sessions).
    pub fn clip_from_tick(&self) -> Option<u64> {
        self.book.clip_from
    }

    /// Runs until `stop` is set, a `Shutdown` control arrives, or `max_ticks` ticks ran.
    pub fn run(&mut self, clock: &mut dyn Clock, stop: &AtomicBool, max_ticks: Option<u64>) -> LoopSummary {
        let period = 1.0 / self.control_hz;
        let start_tick = self.book.tick;
        while !stop.load(Ordering::Relaxed) && !self.book.shutdown_requested {
            if max_ticks.is_some_and(|m| self.book.tick - start_tick >= m) || self.inputs.finished(self.book.tick) {
                break;
            }
            let deadline = (self.book.tick - start_tick) as f64 * period;
            if clock.now_secs() > deadline + period {
                self.book.late_ticks += 1;
            }
            clock.wait_until(deadline);
            self.book.start_late_us = clock.is_wall().then(|| (clock.now_secs() - deadline).max(0.0) * 1e6);
            self.step_once();
        }
        LoopSummary {
            ticks: self.book.tick,
            sim_time_secs: self.book.tick as f64 * period,
            falls: self.book.falls,
            rejected_msgs: self.inputs.rejected(),
            late_ticks: self.book.late_ticks,
        }
    }

    fn apply_control(&mut self, c: &Control) -> bool {
        match &c.command {
            ControlCommand::Pause => self.book.paused = true,
            ControlCommand::Resume => {
                // The twin stood still while the reference moved on: blend back in.
                if self.book.paused
                    && let Some(sh) = &mut self.book.shaper
                {
                    sh.restart("resume");
                }
                self.book.paused = false;
            }
            ControlCommand::Reset => self.reset_twin(),
            ControlCommand::SelectSource { name } => {
                self.book.active_source = name.as_str().into();
                self.book.last_reference = None;
                if let Some(sh) = &mut self.book.shaper {
                    sh.restart("source switch");
                }
            }
            ControlCommand::SelectPolicy { name } => {
                // With automatic selection a named policy is a manual override that holds
                // until `select_policy ""` hands back to the selector (from the generalist).
                let auto = self.book.selector.as_ref().map(|s| s.registry().generalist().name.clone());
                let wanted = match (&auto, name.is_empty()) {
                    (Some(g), true) => g.as_str(),
                    (None, true) => self.controllers[0].name(),
                    _ => name.as_str(),
                };
                let idx = self.controllers.iter().position(|k| k.name() == wanted);
                // A manual choice is the operator's: no automatic switch waits beside it.
                self.book.pending_switch = None;
                if let (Some(_), Some(sel)) = (idx, self.book.selector.as_mut()) {
                    let d = sel.set_manual((!name.is_empty()).then_some(name.as_str()));
                    tracing::info!(sender = c.sender, policy = %d.policy, "policy selection: {}", d.reason);
                    self.book.selection = Some(format!("{}: {}", d.policy, d.reason).into());
                }
                match idx {
                    Some(i) => self.switch_controller(i),
                    None => {
                        tracing::warn!(sender = c.sender, "unknown controller `{name}`: request ignored");
                        return false;
                    }
                }
            }
            ControlCommand::Shutdown => self.book.shutdown_requested = true,
            ControlCommand::StartRecording => {
                if let Some(from) = self.book.clip_from {
                    tracing::warn!(sender = c.sender, "start_recording: a clip is already recording since tick {from}");
                    return false;
                }
                self.book.clip_from = Some(self.book.tick);
            }
            ControlCommand::StopRecording => {
                if self.book.clip_from.take().is_none() {
                    tracing::warn!(sender = c.sender, "stop_recording: no clip is recording");
                    return false;
                }
            }
            ControlCommand::Estop => {
                if !self.book.estop {
                    tracing::warn!(sender = c.sender, tick = self.book.tick, "E-STOP: the twin stands until a release");
                }
                self.book.estop = true;
            }
            ControlCommand::Release => {
                if self.book.estop {
                    tracing::warn!(sender = c.sender, tick = self.book.tick, "e-stop released: tracking resumes");
                    if let Some(sh) = &mut self.book.shaper {
                        sh.restart("e-stop released");
                    }
                }
                self.book.estop = false;
            }
            ControlCommand::SetRegistry { toml } => return self.set_registry(&c.sender, toml),
            ControlCommand::Seek { .. } | ControlCommand::SetSpeed { .. } => {
                tracing::warn!(sender = c.sender, op = ?c.command, "only a replay seeks or changes speed: request ignored");
                return false;
            }
        }
        true
    }

    /// A new registry for automatic selection (`set_registry`): refused with the reason when
    /// it does not parse or names a policy not loaded (the running one stays). True when taken.
    fn set_registry(&mut self, sender: &str, toml: &str) -> bool {
        let names = self.controller_names();
        let Some(sel) = self.book.selector.as_mut() else {
            tracing::warn!(sender, "set_registry: this session has no automatic selection (serve --registry): ignored");
            return false;
        };
        let parsed = exbody_policy::Registry::parse(toml).map_err(|e| e.to_string()).and_then(|r| {
            match r.entries.iter().find(|e| !names.contains(&e.name)) {
                Some(e) => Err(format!("policy `{}` is not loaded in this session (have: {}; a new policy needs a restart)", e.name, names.join(", "))),
                None => Ok(r),
            }
        });
        match parsed {
            Ok(r) => {
                let summary: Vec<String> = r.entries.iter().map(|e| format!("{} ({:?}{})", e.name, e.role, if e.labels.is_empty() { String::new() } else { format!(": {}", e.labels.join(", ")) })).collect();
                tracing::info!(sender, tick = self.book.tick, "registry replaced: {}", summary.join("; "));
                sel.set_registry(r, self.book.tick);
                self.book.selection = Some(format!("{}: registry replaced ({})", sel.chosen(), summary.join("; ")).into());
                true
            }
            Err(why) => {
                tracing::warn!(sender, "set_registry refused, the running registry stays: {why}");
                let chosen = sel.chosen().to_owned();
                self.book.selection = Some(format!("{chosen}: registry refused ({why})").into());
                true
            }
        }
    }

    /// Makes the named controller active before the first tick (a `--controller` flag).
    pub fn select_controller(&mut self, name: &str) -> anyhow::Result<()> {
        let i = self
            .controllers
            .iter()
            .position(|c| c.name() == name)
            .ok_or_else(|| anyhow::anyhow!("unknown controller `{name}` (have: {})", self.controller_names().join(", ")))?;
        self.activate_controller(i);
        Ok(())
    }

    /// A requested switch: a cross-fade when [`LoopOptions::switch_blend_secs`] asks for one
    /// (the new controller is active and warm; the old one keeps acting until the blend ends),
    /// else at once.
    fn switch_controller(&mut self, i: usize) {
        let from = self.book.active_controller;
        let total = (self.options.switch_blend_secs * self.control_hz).round() as u32;
        if i == from || total == 0 {
            self.activate_controller(i);
            self.warm_start(i);
            return;
        }
        let old_gains = self.controllers[from].gains();
        self.activate_controller(i);
        self.warm_start(i);
        self.twin.set_gains(old_gains);
        self.book.switch_blend = Some(SwitchBlend { from, done: 0, total });
        tracing::info!(tick = self.book.tick, from = self.controllers[from].name(), to = self.controllers[i].name(), ticks = total, "controller switch: cross-fading");
    }

    /// [`LoopOptions::warm_switch`]: the new controller starts from the targets the twin holds.
    fn warm_start(&mut self, i: usize) {
        if self.options.warm_switch
            && let Some(t) = self.book.last_targets
        {
            self.controllers[i].warm_start(&t);
            if let Some((d, _)) = self.delegate_of(i) {
                self.controllers[d].warm_start(&t);
            }
        }
    }

    /// The controller that drives the other joints of controller `i`, with those joints
    /// ([`Controller::delegated_joints`]; checked to exist when the loop was made).
    fn delegate_of(&self, i: usize) -> Option<(usize, [bool; ACTION_DIM])> {
        let (name, mask) = self.controllers[i].delegated_joints()?;
        Some((self.controllers.iter().position(|c| c.name() == name)?, mask))
    }

    /// Controller `i` acts, its delegate too for the joints it drives.
    fn act_with_delegate(&mut self, i: usize, input: &ControlInput<'_>, mut targets: [f64; ACTION_DIM]) -> [f64; ACTION_DIM] {
        if let Some((d, mask)) = self.delegate_of(i) {
            let other = self.controllers[d].act(input);
            for (t, (o, m)) in targets.iter_mut().zip(other.iter().zip(mask)) {
                if m {
                    *t = *o;
                }
            }
        }
        targets
    }

    fn activate_controller(&mut self, i: usize) {
        self.watchdog_fired = None;
        self.overruns = 0;
        self.book.switch_blend = None;
        self.book.active_controller = i;
        self.controllers[i].reset();
        if let Some((d, _)) = self.delegate_of(i) {
            self.controllers[d].reset();
        }
        self.book.controller_name = self.controllers[i].name().into();
        let gains = self.controllers[i].gains();
        self.twin.set_gains(gains);
    }

    fn reset_twin(&mut self) {
        self.twin.reset_to(&self.fresh_twin);
        let i = self.book.active_controller;
        self.activate_controller(i);
        if let Some(sh) = &mut self.book.shaper {
            sh.restart("reset");
        }
    }

    /// The robot's own pose as a reference frame (what blends start from).
    fn robot_frame(&self, s: &Sensors) -> MotionFrame {
        MotionFrame {
            source: "robot".into(),
            root_pos_m: s.base_pos_m,
            root_quat_wxyz: s.base_quat_wxyz,
            joint_pos_rad: s.joint_pos_rad.to_vec(),
            wrist_pos_rad: s.wrists.map(|w| w.pos_rad.to_vec()),
            ..Default::default()
        }
    }

    /// Standing in place, upright at the robot's heading.
    fn standing_frame(&self, s: &Sensors) -> MotionFrame {
        let (sy, cy) = (0.5 * s.roll_pitch_yaw_rad[2]).sin_cos();
        MotionFrame {
            source: "standing".into(),
            label: Some("stand".into()),
            root_pos_m: [s.base_pos_m[0], s.base_pos_m[1], self.standing_height_m],
            root_quat_wxyz: [cy, 0.0, 0.0, sy],
            joint_pos_rad: self.standing_pose.to_vec(),
            root_lin_vel_mps: Some([0.0; 3]),
            root_ang_vel_radps: Some([0.0; 3]),
            ..Default::default()
        }
    }

    /// The balance takeover: hands a tracker about to fall to the balance controller, and
    /// back once the twin has been upright for a while. True when the controller changed.
    fn balance_handover(&mut self, s: &Sensors, reference: Option<&MotionFrame>) -> bool {
        let Some(b) = self.balance else { return false };
        let tilt = exbody_motion::shaper::tilt_rad;
        let robot_tilt = tilt(s.base_quat_wxyz);
        match self.book.balancing {
            None => {
                let active = self.book.active_controller;
                if active == b || self.controllers[active].name() == FALLBACK_CONTROLLER {
                    return false;
                }
                let ref_tilt = reference.map_or(0.0, |r| tilt(r.root_quat_wxyz));
                if robot_tilt - ref_tilt > ABOUT_TO_FALL_TILT_RAD {
                    tracing::warn!(
                        tick = self.book.tick,
                        tilt_rad = robot_tilt,
                        "about to fall: {} takes over from {}",
                        self.controllers[b].name(),
                        self.controllers[active].name()
                    );
                    self.book.balancing = Some((active, None));
                    self.activate_controller(b);
                    return true;
                }
                false
            }
            Some((tracker, upright_since)) => {
                if robot_tilt > RECOVERED_TILT_RAD || s.fallen {
                    self.book.balancing = Some((tracker, None));
                    return false;
                }
                let since = upright_since.unwrap_or(self.book.tick);
                self.book.balancing = Some((tracker, Some(since)));
                if (self.book.tick - since) as f64 >= RECOVERED_SECS * self.control_hz {
                    tracing::info!(tick = self.book.tick, "recovered: {} resumes", self.controllers[tracker].name());
                    self.book.balancing = None;
                    self.activate_controller(tracker);
                    if let Some(sh) = &mut self.book.shaper {
                        sh.restart("recovered");
                    }
                    return true;
                }
                false
            }
        }
    }

    /// Automatic selection: the source's label (none while it is stale) to the selector; a
    /// decision switches (cross-faded) to its policy. Not while the balance controller holds
    /// the twin or an e-stop stands it. True when the controller changed.
    fn select_by_label(&mut self, stale: bool, s: &Sensors) -> bool {
        if self.book.balancing.is_some() || self.book.estop {
            self.book.pending_switch = None;
            return false;
        }
        let source_label = if stale { None } else { self.book.last_reference.as_ref().and_then(|f| f.label.clone()) };
        let recognised = match (&self.recogniser, self.book.recognition.as_ref().and_then(|s| s.last())) {
            (Some(m), Some(r)) if !stale => r.confident(m.manifest().threshold).map(|l| (l.to_owned(), r.confidence)),
            _ => None,
        };
        let label_from = self.options.selection.as_ref().and_then(|s| s.recogniser.as_ref()).map(|r| r.label_from);
        let (label, origin) = match (label_from, source_label) {
            (Some(LabelFrom::Source) | None, Some(l)) => (Some(l), "the source's".to_owned()),
            (Some(_), _) => match recognised {
                Some((l, p)) => (Some(l), format!("recognised, p {p:.2}")),
                None => (None, "nothing recognised with confidence".to_owned()),
            },
            (None, None) => (None, "the source has none".to_owned()),
        };
        let tick = self.book.tick;
        let Some(d) = self.book.selector.as_mut().and_then(|s| s.decide(tick, label.as_deref())) else {
            return self.pending_switch(s);
        };
        tracing::info!(tick, policy = %d.policy, "policy selection: {} ({origin})", d.reason);
        self.book.selection = Some(format!("{}: {} ({origin})", d.policy, d.reason).into());
        self.book.pending_switch = match self.controllers.iter().position(|c| c.name() == d.policy) {
            Some(i) if i != self.book.active_controller => Some(PendingSwitch { to: i, since: tick, waiting_logged: false }),
            _ => None,
        };
        self.pending_switch(s);
        true
    }

    fn guards(&self) -> Option<SwitchGuards> {
        self.options.selection.as_ref().and_then(|s| s.guards)
    }

    /// Makes the decided switch unless the twin is in an unsafe phase (single support at
    /// speed), for at most [`SwitchGuards::max_wait_secs`]. True when the session info
    /// changed (a switch, or the wait began).
    fn pending_switch(&mut self, s: &Sensors) -> bool {
        let Some(mut p) = self.book.pending_switch else {
            return false;
        };
        if p.to == self.book.active_controller {
            self.book.pending_switch = None;
            return false;
        }
        if let Some(g) = self.guards() {
            let speed = s.base_lin_vel_mps[0].hypot(s.base_lin_vel_mps[1]);
            let single = s.foot_contact[0] != s.foot_contact[1];
            let waited = (self.book.tick - p.since) as f64 / self.control_hz;
            if single && speed > g.unsafe_speed_mps && waited + 1e-9 < g.max_wait_secs {
                let first = !p.waiting_logged;
                if first {
                    p.waiting_logged = true;
                    let to = self.controllers[p.to].name();
                    tracing::info!(tick = self.book.tick, to, "policy switch waits: single support at {speed:.2} m/s");
                    self.book.selection = Some(format!("{to}: waiting (single support at {speed:.2} m/s)").into());
                }
                self.book.pending_switch = Some(p);
                return first;
            }
            if p.waiting_logged {
                let to = self.controllers[p.to].name();
                let why = if waited + 1e-9 >= g.max_wait_secs { "waited the longest allowed" } else { "safe phase" };
                tracing::info!(tick = self.book.tick, to, "policy switch after {waited:.2} s ({why})");
                self.book.selection = Some(format!("{to}: switched after waiting {waited:.2} s ({why})").into());
            }
            self.book.switch_check = Some(self.book.active_controller);
        }
        self.book.pending_switch = None;
        self.switch_controller(p.to);
        true
    }

    /// The fall-risk handover: under a specialist the automatic selector chose, a tilt or
    /// tracking error past [`SwitchGuards`]' limits for long enough hands the twin to the
    /// generalist at once (no cross-fade), held there whatever the label. True when it did.
    fn fall_risk_handover(&mut self, s: &Sensors, reference: Option<&MotionFrame>) -> bool {
        let (Some(g), Some(sel)) = (self.guards(), self.book.selector.as_ref()) else {
            return false;
        };
        let active = self.book.active_controller;
        let specialist = sel.registry().get(self.controllers[active].name()).is_some_and(|e| e.role == exbody_policy::Role::Specialist);
        if !specialist || sel.manual().is_some() || self.book.balancing.is_some() || self.book.estop {
            self.book.risk_ticks = 0;
            return false;
        }
        let tilt = exbody_motion::shaper::tilt_rad;
        let robot_tilt = tilt(s.base_quat_wxyz);
        let tilt_excess = robot_tilt - reference.map_or(0.0, |r| tilt(r.root_quat_wxyz));
        let error = reference.filter(|r| r.joint_pos_rad.len() == ACTION_DIM).map_or(0.0, |r| {
            s.joint_pos_rad.iter().zip(&r.joint_pos_rad).map(|(a, b)| (a - b).abs()).sum::<f64>() / ACTION_DIM as f64
        });
        if tilt_excess > g.fall_risk_tilt_rad
            || robot_tilt > g.fall_risk_abs_tilt_rad
            || error > g.fall_risk_error_rad
        {
            self.book.risk_ticks += 1;
        } else {
            self.book.risk_ticks = 0;
        }
        if self.book.risk_ticks < g.fall_risk_ticks {
            return false;
        }
        self.book.risk_ticks = 0;
        let generalist = sel.registry().generalist().name.clone();
        let Some(i) = self.controllers.iter().position(|c| c.name() == generalist) else {
            return false;
        };
        let why = format!(
            "fall risk under {} (tilt {robot_tilt:.2} rad, {tilt_excess:.2} beyond the reference; joint error {error:.2} rad)",
            self.controllers[active].name()
        );
        tracing::warn!(tick = self.book.tick, "{why}: {generalist} takes over at once");
        self.book.selection = Some(format!("{generalist}: {why}, handed over at once").into());
        let until = self.book.tick + (g.fall_risk_hold_secs * self.control_hz).round() as u64;
        if let Some(sel) = self.book.selector.as_mut() {
            sel.force(&generalist, until);
        }
        self.book.pending_switch = None;
        self.activate_controller(i);
        self.warm_start(i);
        true
    }

    /// A skill at the end of its phase ([`Controller::finished`]) hands over, cross-faded: to
    /// the generalist when automatic selection runs (held there for the fall-risk hold, so
    /// the label does not restart the skill at once), else to the standing controller. True
    /// when it did.
    fn skill_handover(&mut self) -> bool {
        let active = self.book.active_controller;
        if !self.controllers[active].finished() || self.book.switch_blend.is_some() {
            return false;
        }
        let generalist = self.book.selector.as_ref().map(|s| s.registry().generalist().name.clone());
        let to = generalist.clone().unwrap_or_else(|| FALLBACK_CONTROLLER.to_owned());
        let Some(i) = self.controllers.iter().position(|c| c.name() == to).filter(|i| *i != active) else {
            return false;
        };
        tracing::info!(tick = self.book.tick, skill = self.controllers[active].name(), to = to.as_str(), "skill finished: handing over");
        if let Some(g) = &generalist {
            let hold = self.guards().map_or(2.0, |g| g.fall_risk_hold_secs);
            let until = self.book.tick + (hold * self.control_hz).round() as u64;
            self.book.selection = Some(format!("{g}: {} finished its phase, handed over", self.controllers[active].name()).into());
            if let Some(sel) = self.book.selector.as_mut() {
                sel.force(g, until);
            }
        }
        self.book.pending_switch = None;
        self.switch_controller(i);
        true
    }

    /// A switch made this tick under guards: refused when the incoming controller's first
    /// targets jump too far from the outgoing one's (`old`, computed this tick); the loop is
    /// then back on the outgoing controller as if nothing happened. True when refused.
    fn refuse_far_switch(&mut self, from: usize, targets: &[f64; ACTION_DIM], old: &[f64; ACTION_DIM]) -> bool {
        let Some(g) = self.guards() else { return false };
        let (joint, jump) = targets
            .iter()
            .zip(old)
            .map(|(a, b)| (a - b).abs())
            .enumerate()
            .fold((0, 0.0_f64), |(bj, bv), (j, v)| if v > bv { (j, v) } else { (bj, bv) });
        if jump <= g.max_first_jump_rad {
            return false;
        }
        let to = self.book.active_controller;
        let why = format!(
            "{}'s first targets are {jump:.2} rad from {}'s at {} (limit {:.2})",
            self.controllers[to].name(),
            self.controllers[from].name(),
            exbody_schema::EXBODY2_JOINTS[joint],
            g.max_first_jump_rad
        );
        tracing::warn!(tick = self.book.tick, "policy switch refused: {why}");
        self.book.selection = Some(format!("{}: switch refused ({why})", self.controllers[from].name()).into());
        self.book.switch_blend = None;
        self.book.active_controller = from;
        self.book.controller_name = self.controllers[from].name().into();
        let gains = self.controllers[from].gains();
        self.twin.set_gains(gains);
        let tick = self.book.tick;
        let name = self.controllers[from].name().to_owned();
        if let Some(sel) = self.book.selector.as_mut() {
            sel.revert(&name, tick);
        }
        true
    }

    /// The active controller's `act`: under the hang guard in a live loop with a budget; in
    /// a replay, an inference the recording says was abandoned is abandoned again (the same
    /// stand-in, so the same fallback, in the same tick). True: abandoned this tick.
    fn act_active(&mut self, input: &ControlInput<'_>, reference: Option<Arc<MotionFrame>>) -> ([f64; ACTION_DIM], bool) {
        let active = self.book.active_controller;
        if self.inputs.inference_abandoned(self.book.tick) {
            let gains = self.controllers[active].gains();
            return (self.abandon_active(gains, "its inference was abandoned here in the recorded session".into()), true);
        }
        let Some(budget) = self.policy_budget.filter(|_| self.controllers[active].name() != FALLBACK_CONTROLLER) else {
            return (self.controllers[active].act(input), false);
        };
        if self.hang_guard.is_none() {
            match guard::HangGuard::spawn() {
                Ok(g) => self.hang_guard = Some(g),
                Err(e) => {
                    tracing::error!("no inference thread ({e}): the policy runs unguarded");
                    return (self.controllers[active].act(input), false);
                }
            }
        }
        let Some(g) = self.hang_guard.as_ref() else { return (self.controllers[active].act(input), false) };
        // While the controller is on the worker its slot holds a placeholder (a zero-sized
        // one: nothing is allocated) that nothing reads before it is back.
        let gains = self.controllers[active].gains();
        let away = std::mem::replace(&mut self.controllers[active], Box::new(guard::Away));
        match g.act(away, input, reference, budget * WATCHDOG_STALL_FACTOR) {
            Ok((controller, targets)) => {
                self.controllers[active] = controller;
                (targets, false)
            }
            Err(why) => {
                self.hang_guard = None;
                let why = why.to_string();
                tracing::error!(
                    tick = self.book.tick,
                    policy = &*self.book.controller_name,
                    "{why}: abandoned (its thread is left to it), the standing controller acts from this tick"
                );
                (self.abandon_active(gains, why), true)
            }
        }
    }

    /// Puts the stand-in of an abandoned inference ([`guard::Abandoned`]: the active
    /// controller's name and `gains`, holding the last targets) in the active slot; returns
    /// what it holds.
    fn abandon_active(&mut self, gains: exbody_twin::Gains, why: String) -> [f64; ACTION_DIM] {
        let hold = self.book.last_targets.unwrap_or(self.standing_pose);
        let name = self.book.controller_name.to_string();
        self.controllers[self.book.active_controller] = Box::new(guard::Abandoned { name, gains, hold, why });
        hold
    }

    /// The inference watchdog ([`Self::set_policy_budget`]): once per overrunning controller.
    fn watchdog(&mut self, took: std::time::Duration) {
        let active = self.book.active_controller;
        let Some(budget) = self.policy_budget else { return };
        if took <= budget {
            self.overruns = 0;
            return;
        }
        self.overruns += 1;
        let stalled = took > budget * WATCHDOG_STALL_FACTOR;
        if (self.overruns < WATCHDOG_OVERRUNS && !stalled)
            || self.watchdog_fired == Some(active)
            || self.controllers[active].name() == FALLBACK_CONTROLLER
        {
            return;
        }
        self.watchdog_fired = Some(active);
        tracing::error!(
            tick = self.book.tick,
            policy = self.controllers[active].name(),
            "the policy took {:.1} ms in this tick, over its budget of {:.1} ms {} time(s) in a row: replaced by {FALLBACK_CONTROLLER} from the next tick",
            took.as_secs_f64() * 1e3,
            budget.as_secs_f64() * 1e3,
            self.overruns
        );
        self.inputs.inject_control(Control {
            sender: "watchdog".into(),
            seq: self.book.tick,
            command: ControlCommand::SelectPolicy { name: FALLBACK_CONTROLLER.into() },
        });
    }

    /// The recogniser's tick: the source's frame into its window (cleared while the source
    /// is stale or when another source takes over); every stride ticks it classifies.
    fn recognise(&mut self, stale: bool) {
        let (Some(model), Some(state)) = (&self.recogniser, self.book.recognition.as_mut()) else {
            return;
        };
        let source = &self.book.active_source;
        if stale || self.book.recognition_source.as_ref() != Some(source) {
            self.book.recognition_source = Some(Arc::clone(source));
            state.clear();
            self.book.recognised = None;
            if stale {
                return;
            }
        }
        let Some(f) = self.book.last_reference.as_deref() else {
            return;
        };
        let Ok(joint_pos_rad) = <[f64; ACTION_DIM]>::try_from(f.joint_pos_rad.as_slice()) else {
            return;
        };
        let pose = exbody_policy::RecogniserPose { root_pos_m: f.root_pos_m, root_quat_wxyz: f.root_quat_wxyz, joint_pos_rad };
        match state.push(model, self.book.tick, pose) {
            Ok(Some(r)) => {
                let changed = self.book.recognised.as_ref().is_none_or(|(l, _)| **l != *r.label);
                let label: Arc<str> = match &self.book.recognised {
                    Some((l, _)) if !changed => Arc::clone(l),
                    _ => r.label.as_str().into(),
                };
                self.book.recognised = Some((label, r.confidence));
            }
            Ok(None) => {}
            Err(e) => {
                tracing::warn!(tick = self.book.tick, "recogniser: {e}; its window starts again");
                state.clear();
                self.book.recognised = None;
            }
        }
    }

    /// One tick: controls, reference, controller, physics, record (returned, and handed to
    /// the sinks unless muted).
    pub fn step_once(&mut self) -> Arc<TickRecord> {
        let t0 = Instant::now();
        let controls = self.inputs.controls(self.book.tick);
        let mut info_changed = self.book.tick == 0;
        for c in &controls {
            info_changed |= self.apply_control(c);
        }
        let sim_time = self.book.tick as f64 / self.control_hz;

        // The reference: the active source's latest frame, held when it goes silent.
        let (frame, stale) = self.inputs.reference(self.book.tick, sim_time, &self.book.active_source);
        let previous = self.book.last_reference.clone();
        if frame.is_some() {
            self.book.last_reference = frame;
        }
        let reference_changed = match (&previous, &self.book.last_reference) {
            (Some(a), Some(b)) => !Arc::ptr_eq(a, b),
            (None, None) => false,
            _ => true,
        };

        let sensors_before = self.twin.sensors();
        // An e-stop wins over every input: no command, no source (the twin stands).
        let velocity_cmd = if self.book.estop { [0.0; 3] } else { self.inputs.velocity_cmd(self.book.tick) };
        let base_height_cmd = if self.book.estop { None } else { self.inputs.base_height_cmd(self.book.tick) };
        let stale = stale || self.book.estop;
        // What the controller tracks: the source's frame, shaped when the loop shapes.
        let (tracked, reference_mode) = match self.book.shaper.take() {
            Some(mut sh) => {
                let robot = self.robot_frame(&sensors_before);
                let standing = self.standing_frame(&sensors_before);
                let out = sh.shape(sim_time, self.book.last_reference.as_deref(), stale, &robot, &standing, &mut self.events);
                let mode = if self.book.estop { "e-stop (standing)" } else { sh.mode().as_str() };
                self.book.shaper = Some(sh);
                (Some(Arc::new(out)), Some(mode))
            }
            // Unshaped: an e-stop stands at once.
            None if self.book.estop => (Some(Arc::new(self.standing_frame(&sensors_before))), Some("e-stop (standing)")),
            None => (self.book.last_reference.clone(), None),
        };
        for e in self.events.drain(..) {
            let source = &*self.book.active_source;
            match e {
                ShaperEvent::BlendIn { reason } => tracing::info!(tick = self.book.tick, source, "reference: blending in ({reason})"),
                ShaperEvent::Jump { what } => tracing::warn!(tick = self.book.tick, source, "reference jump smoothed: {what}"),
                ShaperEvent::Refused { why } => tracing::warn!(tick = self.book.tick, source, "reference frame refused: {why}"),
                ShaperEvent::Stand => tracing::warn!(tick = self.book.tick, source, "source silent: standing"),
            }
            info_changed = true;
        }
        info_changed |= self.balance_handover(&sensors_before, tracked.as_deref());
        info_changed |= self.fall_risk_handover(&sensors_before, tracked.as_deref());
        info_changed |= self.skill_handover();
        self.recognise(stale);
        info_changed |= self.select_by_label(stale, &sensors_before);
        let input = ControlInput { sensors: &sensors_before, reference: tracked.as_deref(), velocity_cmd, base_height_cmd };
        let act_started = Instant::now();
        let (targets, inference_abandoned) = self.act_active(&input, tracked.clone());
        self.watchdog(act_started.elapsed());
        let mut targets = self.act_with_delegate(self.book.active_controller, &input, targets);
        // A guarded switch made this tick: the outgoing controller acts too (once: a
        // cross-fade reuses it); too far a jump undoes the switch.
        let mut outgoing = None;
        if let Some(from) = self.book.switch_check.take() {
            let old = self.controllers[from].act(&input);
            let old = self.act_with_delegate(from, &input, old);
            if self.refuse_far_switch(from, &targets, &old) {
                targets = old;
                info_changed = true;
            } else {
                outgoing = Some((from, old));
            }
        }
        // A failing policy hands over to the standing controller, in this very tick.
        let active = self.book.active_controller;
        let delegate_failed = self.delegate_of(active).is_some_and(|(d, _)| self.controllers[d].needs_fallback());
        let fallback = if self.controllers[active].needs_fallback() || delegate_failed {
            self.controllers.iter().position(|c| c.name() == FALLBACK_CONTROLLER).filter(|i| *i != self.book.active_controller)
        } else {
            None
        };
        // A cross-fade in progress: the old controller acts too; targets and gains are mixed.
        if fallback.is_none()
            && let Some(mut b) = self.book.switch_blend
        {
            b.done += 1;
            let w = smoothstep(f64::from(b.done) / f64::from(b.total));
            let old = match outgoing {
                Some((from, old)) if from == b.from => old,
                _ => {
                    let old = self.controllers[b.from].act(&input);
                    self.act_with_delegate(b.from, &input, old)
                }
            };
            for (t, o) in targets.iter_mut().zip(old) {
                *t = o + w * (*t - o);
            }
            let gains = mix_gains(&self.controllers[b.from].gains(), &self.controllers[self.book.active_controller].gains(), w);
            self.twin.set_gains(gains);
            self.book.switch_blend = (b.done < b.total).then_some(b);
            if b.done >= b.total {
                tracing::info!(tick = self.book.tick, to = &*self.book.controller_name, "controller switch: done");
                info_changed = true;
            }
        }
        if let Some(i) = fallback {
            tracing::error!(
                tick = self.book.tick,
                failed = self.controllers[self.book.active_controller].name(),
                "controller failed: falling back to {FALLBACK_CONTROLLER}"
            );
            self.activate_controller(i);
            info_changed = true;
            let input = ControlInput { sensors: &sensors_before, reference: tracked.as_deref(), velocity_cmd, base_height_cmd };
            targets = self.controllers[i].act(&input);
        }
        if !self.book.paused {
            // Wrists the twin simulates follow the active controller (or hold their default).
            if self.twin.has_wrists() {
                let wrists = self.controllers[self.book.active_controller].wrist_command();
                self.twin.set_wrist_command(wrists.as_ref());
            }
            self.twin.step(&targets);
            self.book.last_targets = Some(targets);
        }
        let sensors = self.twin.sensors();

        // A fall: count it, and after a second on the ground put the twin back up.
        let fallen = if self.options.falls_by_reference {
            exbody_twin::sensors::fall_check(&sensors, tracked.as_deref(), self.twin.config()).fell
        } else {
            sensors.fallen
        };
        if fallen {
            if self.book.fallen_ticks == 0 {
                self.book.falls += 1;
                tracing::warn!(tick = self.book.tick, "the twin fell");
            }
            self.book.fallen_ticks += 1;
            if f64::from(self.book.fallen_ticks) >= self.control_hz {
                self.reset_twin();
                self.book.fallen_ticks = 0;
            }
        } else {
            self.book.fallen_ticks = 0;
        }

        let record = Arc::new(TickRecord {
            tick: self.book.tick,
            sim_time_secs: sim_time,
            sensors,
            targets_rad: targets,
            reference: self.book.last_reference.clone(),
            tracked,
            reference_mode,
            reference_changed,
            reference_stale: stale,
            velocity_cmd,
            base_height_cmd,
            source: Arc::clone(&self.book.active_source),
            controller: Arc::clone(&self.book.controller_name),
            paused: self.book.paused,
            rejected_msgs: self.inputs.rejected(),
            compute_us: t0.elapsed().as_secs_f64() * 1e6,
            start_late_us: self.book.start_late_us.take(),
            inference_abandoned,
            reference_age_ms: self.book.last_reference.as_deref().and_then(|r| self.inputs.reference_age_ms(r)),
            controls,
            info_changed,
            clip_from_tick: self.book.clip_from,
            selection: self.book.selection.clone(),
            recognised: self.book.recognised.clone(),
            switch_blend: self.book.switch_blend.map(|b| f64::from(b.done) / f64::from(b.total.max(1))),
        });
        if !self.muted {
            for s in &self.sinks {
                s.push(&record);
            }
        }
        self.book.tick += 1;
        record
    }
}
