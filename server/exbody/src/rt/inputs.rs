//! Where the bus leaves inputs for the loop ([`Inputs`]), and the sources the loop reads
//! through [`InputSource`]: live ([`LiveInputs`]: bus slots, the built-in program, file
//! clips) or a recording (`crate::recording::ReplayInputs`).

use super::*;

pub struct Inputs {
    frames: Mutex<BTreeMap<String, (Arc<MotionFrame>, Instant)>>,
    /// Per source, the first of a run of frames refused as from the future that agree with
    /// each other (its stamp and arrival): a clock that jumped ahead, taken once the run has
    /// lasted [`STALE_AFTER_SECS`] with the old clock silent.
    future_runs: Mutex<BTreeMap<String, (f64, Instant)>>,
    /// The latest velocity command, its base height command, and when it came.
    velocity_cmd: Mutex<([f64; 3], Option<f64>, Option<Instant>)>,
    control_tx: Sender<Control>,
    control_rx: Receiver<Control>,
    rejected: AtomicU64,
    last_reject_log: Mutex<Option<Instant>>,
    suppressed_logs: AtomicU64,
    /// How long a source must have been silent to be forgotten for a new one.
    forget_after: Duration,
}

impl Default for Inputs {
    fn default() -> Self {
        let (control_tx, control_rx) = crossbeam_channel::bounded(256);
        Self {
            frames: Mutex::new(BTreeMap::new()),
            future_runs: Mutex::new(BTreeMap::new()),
            velocity_cmd: Mutex::new(([0.0; 3], None, None)),
            control_tx,
            control_rx,
            rejected: AtomicU64::new(0),
            last_reject_log: Mutex::new(None),
            suppressed_logs: AtomicU64::new(0),
            forget_after: Duration::from_secs_f64(FORGET_SOURCE_AFTER_SECS),
        }
    }
}

impl Inputs {
    /// [`Inputs::default`] with another silence after which a source can be forgotten (tests).
    pub fn with_forget_after(mut self, after: Duration) -> Self {
        self.forget_after = after;
        self
    }

    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }

    /// Counts a refused payload and logs it (at most once a second, with the count of the
    /// ones not logged): a flood of bad input cannot flood the log.
    pub fn reject(&self, key: &str, err: &SchemaError) {
        let n = self.rejected.fetch_add(1, Ordering::Relaxed) + 1;
        let now = Instant::now();
        let mut last = self.last_reject_log.lock().unwrap_or_else(|p| p.into_inner());
        if last.is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1)) {
            let suppressed = self.suppressed_logs.swap(0, Ordering::Relaxed);
            tracing::error!(key, rejected_total = n, suppressed, "refused payload: {err}");
            *last = Some(now);
        } else {
            self.suppressed_logs.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A motion payload from the bus.
    pub fn offer_motion(&self, key: &str, payload: &[u8]) {
        match decode::<MotionFrame>(payload).and_then(|f| self.check_source(key, &f.source).map(|()| f)) {
            Ok(frame) => {
                self.put_frame(frame);
            }
            Err(e) => self.reject(key, &e),
        }
    }

    /// A payload's source must be its key's last segment (no peer speaks for another), short,
    /// and either known or within the bound on sources (a source silent for
    /// [`FORGET_SOURCE_AFTER_SECS`] makes room: it is forgotten).
    pub fn check_source(&self, key: &str, source: &str) -> Result<(), SchemaError> {
        let from_key = key.rsplit('/').next().unwrap_or_default();
        if source != from_key {
            return Err(SchemaError::Invalid {
                field: "source",
                reason: format!("`{source}` does not match its key `{key}` (spoofed source)"),
            });
        }
        if source.len() > MAX_SOURCE_NAME_LEN {
            return Err(SchemaError::Invalid { field: "source", reason: format!("longer than {MAX_SOURCE_NAME_LEN} bytes") });
        }
        let mut frames = self.frames.lock().unwrap_or_else(|p| p.into_inner());
        if !frames.contains_key(source) && frames.len() >= MAX_SOURCES {
            // Room for a new name: the longest-silent source, when it has been silent long enough.
            let now = Instant::now();
            let oldest = frames.iter().min_by_key(|(_, (_, at))| *at).map(|(name, (_, at))| (name.clone(), now.duration_since(*at)));
            match oldest {
                Some((name, quiet)) if quiet >= self.forget_after => {
                    frames.remove(&name);
                    drop(frames);
                    self.future_runs.lock().unwrap_or_else(|p| p.into_inner()).remove(&name);
                    tracing::info!(
                        "source `{name}` (silent {:.0} s) forgotten to make room for `{source}` ({MAX_SOURCES} sources at most)",
                        quiet.as_secs_f64()
                    );
                }
                _ => {
                    return Err(SchemaError::Invalid {
                        field: "source",
                        reason: format!("more than {MAX_SOURCES} sources, none silent for {:.0} s", self.forget_after.as_secs_f64()),
                    });
                }
            }
        }
        Ok(())
    }

    /// Keeps the frame when it is newer than the source's last (a repeat or an older,
    /// reordered frame is dropped: a source that repeats itself is stalled, not alive). Two
    /// clock faults are handled: a stamp further ahead of the last than the time since it (plus
    /// [`FUTURE_TOLERANCE_SECS`]) is refused and counted (one frame from the future would
    /// otherwise make every later frame look old: the source frozen for good); a stamp more
    /// than [`CLOCK_RESET_SECS`] behind the last, after the source was quiet for
    /// [`STALE_AFTER_SECS`], is a restarted publisher whose clock began again, and is taken.
    /// Returns whether the frame was kept.
    pub fn put_frame(&self, frame: MotionFrame) -> bool {
        let now = Instant::now();
        let mut frames = self.frames.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((last, at)) = frames.get(&frame.source) {
            let quiet = now.duration_since(*at).as_secs_f64();
            let ahead = frame.stamp_secs - last.stamp_secs;
            if ahead > quiet + FUTURE_TOLERANCE_SECS {
                if !self.clock_jumped_ahead(&frame, now, quiet) {
                    drop(frames);
                    let reason = format!("{ahead:.3} s ahead of the source's last frame, {quiet:.3} s ago (a time stamp from the future)");
                    self.reject(&frame.source, &SchemaError::Invalid { field: "stamp_secs", reason });
                    return false;
                }
                tracing::warn!(
                    source = frame.source,
                    "the source's clock is {ahead:.2} s ahead after {quiet:.2} s of quiet, steadily for {STALE_AFTER_SECS} s: taken (a connection that stalled and resumed)"
                );
            }
            if ahead <= 0.0 {
                if !(ahead < -CLOCK_RESET_SECS && quiet >= STALE_AFTER_SECS) {
                    return false;
                }
                tracing::warn!(source = frame.source, "the source's clock went back {:.2} s after {quiet:.2} s of quiet: a restart", -ahead);
            }
        }
        frames.insert(frame.source.clone(), (Arc::new(frame), now));
        true
    }

    /// A frame from the future by the source's kept clock: part of a run that agrees with
    /// itself (stamps advancing as time does, within [`FUTURE_TOLERANCE_SECS`]) for
    /// [`STALE_AFTER_SECS`] while the kept clock has been silent as long? Then it is a clock
    /// that jumped (frames lost in a stalled connection) and is taken; a flood of future
    /// stamps beside a live source never is (the kept clock is not silent).
    fn clock_jumped_ahead(&self, frame: &MotionFrame, now: Instant, quiet: f64) -> bool {
        let mut runs = self.future_runs.lock().unwrap_or_else(|p| p.into_inner());
        let consistent = runs.get(&frame.source).is_some_and(|(stamp0, at0)| {
            let drift = (frame.stamp_secs - stamp0) - now.duration_since(*at0).as_secs_f64();
            drift.abs() <= FUTURE_TOLERANCE_SECS
        });
        if !consistent {
            runs.insert(frame.source.clone(), (frame.stamp_secs, now));
            return false;
        }
        let lasted = runs.get(&frame.source).map_or(0.0, |(_, at0)| now.duration_since(*at0).as_secs_f64());
        if lasted >= STALE_AFTER_SECS && quiet >= STALE_AFTER_SECS {
            runs.remove(&frame.source);
            return true;
        }
        false
    }

    pub fn offer_velocity(&self, key: &str, payload: &[u8]) {
        match decode::<VelocityCommand>(payload) {
            Ok(v) => {
                *self.velocity_cmd.lock().unwrap_or_else(|p| p.into_inner()) =
                    ([v.vx_mps, v.vy_mps, v.wz_radps], v.base_height_m, Some(Instant::now()));
            }
            Err(e) => self.reject(key, &e),
        }
    }

    pub fn offer_control(&self, key: &str, payload: &[u8]) {
        match decode::<Control>(payload) {
            Ok(c) => self.push_control(c),
            Err(e) => self.reject(key, &e),
        }
    }

    pub fn push_control(&self, c: Control) {
        if let Err(TrySendError::Full(c)) = self.control_tx.try_send(c) {
            tracing::warn!(sender = c.sender, "control queue full: request dropped");
        }
    }

    /// Names of every source heard from so far (less those forgotten to make room).
    pub fn source_names(&self) -> Vec<String> {
        self.frames.lock().unwrap_or_else(|p| p.into_inner()).keys().cloned().collect()
    }

    /// The time stamp of a source's latest kept frame.
    pub fn latest_stamp(&self, source: &str) -> Option<f64> {
        self.latest(source).map(|(f, _)| f.stamp_secs)
    }

    fn latest(&self, source: &str) -> Option<(Arc<MotionFrame>, Instant)> {
        self.frames.lock().unwrap_or_else(|p| p.into_inner()).get(source).cloned()
    }
}

/// What the loop reads each tick. Live sessions read the bus and the built-in program
/// ([`LiveInputs`]); replays read a recording (`crate::recording::ReplayInputs`): the same loop
/// either way.
pub trait InputSource: Send {
    /// Control requests to apply before tick `tick`.
    fn controls(&mut self, tick: u64) -> Vec<Control>;
    /// The reference for the active source at this tick, and whether it is stale.
    fn reference(&mut self, tick: u64, sim_time_secs: f64, source: &str) -> (Option<Arc<MotionFrame>>, bool);
    /// Base velocity command (vx, vy, wz).
    fn velocity_cmd(&mut self, tick: u64) -> [f64; 3];
    /// The base height command that came with it (`None`: the policy's default); it expires
    /// with the velocity command.
    fn base_height_cmd(&mut self, _tick: u64) -> Option<f64> {
        None
    }
    /// Refused payloads so far.
    fn rejected(&self) -> u64;
    /// How old `frame` (this tick's reference) is, capture to now, ms, where that is known
    /// (live bus sources, whose stamps are Unix time; a replay gives the recorded value).
    fn reference_age_ms(&self, _frame: &MotionFrame) -> Option<f64> {
        None
    }
    /// A replay ends when its recording does.
    fn finished(&self, _tick: u64) -> bool {
        false
    }
    /// A copy at the same position, for loop checkpoints; `None`: live inputs (they cannot
    /// be rewound).
    fn boxed_clone(&self) -> Option<Box<dyn InputSource>> {
        None
    }
    /// A control the loop itself sends (its watchdog), applied before the next tick and
    /// recorded like any other; inputs that cannot take one (a replay, which has the
    /// recorded one) ignore it.
    fn inject_control(&mut self, _c: Control) {}
    /// The recorded session abandoned the active controller's inference at `tick` (replays).
    fn inference_abandoned(&self, _tick: u64) -> bool {
        false
    }
}

/// Where [`LiveInputs`] asks for file sources it does not have yet, and gets them.
#[derive(Default)]
pub struct ClipLoader {
    pub requests: Option<Sender<String>>,
    pub done: Option<Receiver<(String, Result<ClipPlayer, String>)>>,
}

impl ClipLoader {
    pub fn none() -> Self {
        Self::default()
    }
}

/// Live inputs: the bus slots, the in-process built-in program and file sources.
pub struct LiveInputs {
    inputs: Arc<Inputs>,
    builtin: BuiltinProgram,
    stale_logged: bool,
    /// File sources (`clip:<path>`), played from the tick they were selected.
    clips: BTreeMap<String, ClipPlayer>,
    clip_started: Option<(String, f64)>,
    timeout_secs: f64,
    cmd_expired_logged: bool,
    loader: ClipLoader,
    /// File sources asked for (loading, or failed: not asked again).
    requested: std::collections::BTreeSet<String>,
}

impl LiveInputs {
    pub fn new(inputs: Arc<Inputs>, builtin: BuiltinProgram) -> Self {
        Self {
            inputs,
            builtin,
            stale_logged: false,
            clips: BTreeMap::new(),
            clip_started: None,
            timeout_secs: STALE_AFTER_SECS,
            cmd_expired_logged: false,
            loader: ClipLoader::none(),
            requested: std::collections::BTreeSet::new(),
        }
    }

    pub fn set_clip_loader(&mut self, loader: ClipLoader) {
        self.loader = loader;
    }

    /// Offers a file source under `name` (`clip:<path>`).
    pub fn add_clip(&mut self, name: &str, player: ClipPlayer) {
        self.clips.insert(name.to_owned(), player);
    }

    /// Lifetime of source frames and velocity commands.
    pub fn set_timeout_secs(&mut self, secs: f64) {
        self.timeout_secs = secs;
    }

    fn clip_frame(&mut self, tick: u64, sim_time_secs: f64, source: &str) -> Option<(Option<Arc<MotionFrame>>, bool)> {
        if let Some(done) = &self.loader.done {
            while let Ok((name, result)) = done.try_recv() {
                match result {
                    Ok(player) => {
                        tracing::info!(source = name, "file source loaded");
                        self.clips.insert(name, player);
                    }
                    Err(e) => tracing::error!(source = name, "file source failed to load: {e}"),
                }
            }
        }
        if !self.clips.contains_key(source) && source.starts_with(CLIP_PREFIX) {
            if self.requested.insert(source.to_owned()) {
                match &self.loader.requests {
                    Some(tx) if tx.try_send(source.to_owned()).is_ok() => tracing::info!(source, "loading file source"),
                    _ => tracing::error!(source, "file source not loaded: no loader"),
                }
            }
            // Loading (or failed): nothing to track yet, the twin stands.
            return Some((None, true));
        }
        let player = self.clips.get(source)?;
        let start = match &self.clip_started {
            Some((s, t)) if s == source => *t,
            _ => {
                self.clip_started = Some((source.to_owned(), sim_time_secs));
                sim_time_secs
            }
        };
        let t = sim_time_secs - start;
        // A clip played once ends: its source goes stale (the loop stands).
        let finished = player.finished(t);
        Some((Some(Arc::new(player.frame(source, tick, t))), finished))
    }
}

impl InputSource for LiveInputs {
    fn controls(&mut self, _tick: u64) -> Vec<Control> {
        let mut out = Vec::new();
        while let Ok(c) = self.inputs.control_rx.try_recv() {
            out.push(c);
        }
        if !out.is_empty() {
            self.stale_logged = false;
        }
        out
    }

    fn reference(&mut self, tick: u64, sim_time_secs: f64, source: &str) -> (Option<Arc<MotionFrame>>, bool) {
        if source == BUILTIN_SOURCE {
            return (Some(Arc::new(self.builtin.frame(BUILTIN_SOURCE, tick, sim_time_secs))), false);
        }
        if let Some(out) = self.clip_frame(tick, sim_time_secs, source) {
            return out;
        }
        let (frame, stale) = match self.inputs.latest(source) {
            Some((frame, at)) => (Some(frame), at.elapsed().as_secs_f64() > self.timeout_secs),
            None => (None, true),
        };
        if stale && !self.stale_logged {
            tracing::warn!(source, "source is silent: holding its last frame");
            self.stale_logged = true;
        } else if !stale {
            self.stale_logged = false;
        }
        (frame, stale)
    }

    fn base_height_cmd(&mut self, _tick: u64) -> Option<f64> {
        let (_, height, at) = *self.inputs.velocity_cmd.lock().unwrap_or_else(|p| p.into_inner());
        height.filter(|_| at.is_some_and(|at| at.elapsed().as_secs_f64() <= self.timeout_secs))
    }

    fn velocity_cmd(&mut self, _tick: u64) -> [f64; 3] {
        let (cmd, _, at) = *self.inputs.velocity_cmd.lock().unwrap_or_else(|p| p.into_inner());
        // The dead-man's rule: a command lives `timeout_secs` after its last message.
        match at {
            Some(at) if at.elapsed().as_secs_f64() <= self.timeout_secs => {
                self.cmd_expired_logged = false;
                cmd
            }
            Some(_) => {
                if !self.cmd_expired_logged && cmd != [0.0; 3] {
                    tracing::warn!("velocity command expired (no message for {:.2} s): zero", self.timeout_secs);
                    self.cmd_expired_logged = true;
                }
                [0.0; 3]
            }
            None => [0.0; 3],
        }
    }

    fn rejected(&self) -> u64 {
        self.inputs.rejected()
    }

    fn reference_age_ms(&self, frame: &MotionFrame) -> Option<f64> {
        if frame.source == BUILTIN_SOURCE || frame.source.starts_with(CLIP_PREFIX) {
            return None;
        }
        // Only a stamp that reads as Unix time near now is an age (a source may use its own
        // clock: a mocap player's seconds since start).
        let age = crate::session::unix_now_secs() - frame.stamp_secs;
        (-1.0..=60.0).contains(&age).then_some(age * 1e3)
    }

    fn inject_control(&mut self, c: Control) {
        self.inputs.push_control(c);
    }
}
