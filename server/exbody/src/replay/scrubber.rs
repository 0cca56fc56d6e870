//! The scrubber: a replay loop that compares every state with the recorded one and seeks
//! (checkpoints on its first pass, restored for seeks back).

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use exbody_schema::TwinState;

use super::first_difference;
use crate::recording::Recording;
use crate::rt::{LoopCheckpoint, RtLoop, TickRecord};

/// Ticks between the scrubber's checkpoints at first (5 s at 50 Hz): a seek steps at most
/// about this many ticks unseen.
pub const CHECKPOINT_EVERY: u64 = 250;
/// Checkpoints kept at most; past it every other one goes and the spacing doubles, so a long
/// recording costs a bounded amount of memory.
pub const MAX_CHECKPOINTS: usize = 64;

/// How often a long seek shows where it got to.
pub const SEEK_BEAT: Duration = Duration::from_millis(200);

/// Steps a replay loop, compares every state it steps with the recorded one, and seeks. On its
/// first pass it keeps a [`LoopCheckpoint`] every [`CHECKPOINT_EVERY`] ticks; a seek (back, or
/// far forward) restores the last checkpoint at or before the target and steps unseen (muted)
/// from there. Where the loop cannot be checkpointed (a controller without a copy), a seek back
/// builds a fresh loop on the same recorded inputs and steps from tick 0. The loop is
/// deterministic, so the state shown after a seek is the recorded state at that tick, bit for bit.
pub struct Scrubber<'r> {
    rec: &'r Recording,
    build: Box<dyn FnMut() -> Result<RtLoop> + 'r>,
    pub(super) rt: RtLoop,
    /// First-pass checkpoints, by tick; `None` once the loop turned out not copyable.
    checkpoints: Option<Vec<LoopCheckpoint>>,
    checkpoint_every: u64,
    restores: u32,
    seek_beat: Duration,
    /// Each tick's state the first time it was stepped, in order.
    replayed: Vec<TwinState>,
    first_divergence: Option<(u64, String)>,
    last: Option<Arc<TickRecord>>,
    rebuilds: u32,
}

impl<'r> Scrubber<'r> {
    pub fn new(rec: &'r Recording, mut build: Box<dyn FnMut() -> Result<RtLoop> + 'r>) -> Result<Self> {
        let rt = build()?;
        Ok(Self {
            rec,
            build,
            rt,
            checkpoints: Some(Vec::new()),
            checkpoint_every: CHECKPOINT_EVERY,
            restores: 0,
            seek_beat: SEEK_BEAT,
            replayed: Vec::new(),
            first_divergence: None,
            last: None,
            rebuilds: 0,
        })
    }

    /// Ticks in the recording.
    pub fn total_ticks(&self) -> u64 {
        self.rec.ticks.len() as u64
    }

    /// Where a viewer may seek from: a clip's start, else 0.
    pub fn first_tick(&self) -> u64 {
        self.rec.header.clip_from_tick.unwrap_or(0).min(self.total_ticks().saturating_sub(1))
    }

    /// The tick of the state stepped last.
    pub fn shown_tick(&self) -> Option<u64> {
        self.last.as_ref().map(|r| r.tick)
    }

    pub fn last(&self) -> Option<&Arc<TickRecord>> {
        self.last.as_ref()
    }

    pub fn finished(&self) -> bool {
        self.rt.finished()
    }

    /// Loops built for backward seeks so far (only where the loop has no checkpoints).
    pub fn rebuilds(&self) -> u32 {
        self.rebuilds
    }

    /// Seeks started from a checkpoint so far.
    pub fn restores(&self) -> u32 {
        self.restores
    }

    /// Ticks of the checkpoints kept (empty when the loop cannot be checkpointed).
    pub fn checkpoint_ticks(&self) -> Vec<u64> {
        self.checkpoints.iter().flatten().map(LoopCheckpoint::tick).collect()
    }

    /// No checkpoints from here on (benchmarks: seeking back then replays from the start).
    pub fn disable_checkpoints(&mut self) {
        self.checkpoints = None;
    }

    /// On the first pass, every `checkpoint_every` ticks: a copy of the loop before it steps.
    fn keep_checkpoint(&mut self) {
        let tick = self.rt.tick();
        let Some(cps) = &mut self.checkpoints else { return };
        if tick != self.replayed.len() as u64 || tick % self.checkpoint_every != 0 {
            return;
        }
        match self.rt.checkpoint() {
            Some(cp) => {
                cps.push(cp);
                if cps.len() > MAX_CHECKPOINTS {
                    self.checkpoint_every *= 2;
                    let every = self.checkpoint_every;
                    cps.retain(|c| c.tick() % every == 0);
                }
            }
            None => {
                tracing::info!("this loop cannot be checkpointed: seeking back replays from the start");
                self.checkpoints = None;
            }
        }
    }

    pub fn first_divergence(&self) -> Option<&(u64, String)> {
        self.first_divergence.as_ref()
    }

    /// Steps one tick (handed to the sinks when `show`); false at the recording's end.
    pub fn step(&mut self, show: bool) -> bool {
        if self.rt.finished() {
            return false;
        }
        self.keep_checkpoint();
        self.rt.set_muted(!show);
        let r = self.rt.step_once();
        let first_pass = r.tick == self.replayed.len() as u64;
        if self.first_divergence.is_some() && !first_pass {
            // A tick seen before (a backward seek replays from the start): nothing to check or keep.
            self.last = Some(r);
            return true;
        }
        let st = r.twin_state();
        if self.first_divergence.is_none() {
            let recorded = usize::try_from(r.tick).ok().and_then(|i| self.rec.ticks.get(i));
            match recorded {
                Some(t) => {
                    if let Some(d) = first_difference(&t.state, &st) {
                        self.first_divergence = Some((r.tick, d));
                    }
                }
                None => self.first_divergence = Some((r.tick, "no such tick in the recording".into())),
            }
        }
        if first_pass {
            self.replayed.push(st);
        }
        self.last = Some(r);
        true
    }

    /// Shows the state at `target` (clamped to [`Self::first_tick`], last tick]); the ticks
    /// before it are stepped unseen.
    pub fn seek(&mut self, target: u64) -> Result<u64> {
        self.seek_inner(target, None)
    }

    /// How often a long seek shows where it got to (default [`SEEK_BEAT`]).
    pub fn set_seek_beat(&mut self, beat: Duration) {
        self.seek_beat = beat;
    }

    /// [`Self::seek`], for viewers: while the unseen stepping lasts, every [`SEEK_BEAT`] the
    /// state reached so far goes to the sinks (a fast-forward preview; viewers stay connected)
    /// and `progress` hears its tick.
    pub fn seek_with(&mut self, target: u64, progress: &mut dyn FnMut(u64)) -> Result<u64> {
        self.seek_inner(target, Some(progress))
    }

    fn seek_inner(&mut self, target: u64, mut progress: Option<&mut dyn FnMut(u64)>) -> Result<u64> {
        let target = target.clamp(self.first_tick(), self.total_ticks().saturating_sub(1));
        if self.shown_tick() == Some(target) {
            if let Some(r) = &self.last {
                self.rt.push_to_sinks(r);
            }
            return Ok(target);
        }
        let now = self.rt.tick();
        let from = self.checkpoints.as_ref().and_then(|cps| cps.iter().rev().find(|c| c.tick() <= target));
        match from {
            // Back, or ahead past a checkpoint: start from the nearest one at or before it.
            Some(cp) if target < now || cp.tick() > now => {
                if !self.rt.restore(cp) {
                    anyhow::bail!("restoring the checkpoint at tick {} failed", cp.tick());
                }
                self.restores += 1;
            }
            _ if target < now => {
                // Back without checkpoints: replay the inputs from the start.
                self.rt = (self.build)()?;
                self.rebuilds += 1;
            }
            _ => {}
        }
        let mut beat = Instant::now();
        while self.rt.tick() < target && self.step(false) {
            if let (Some(progress), Some(r)) = (progress.as_mut(), &self.last) {
                if beat.elapsed() >= self.seek_beat {
                    progress(r.tick); // first: the publisher sends the status with the record
                    self.rt.push_to_sinks(r);
                    beat = Instant::now();
                }
            }
        }
        self.step(true);
        Ok(target)
    }

    /// The replayed states (first pass of each tick) and the first divergence.
    pub fn finish(self) -> (Vec<TwinState>, Option<(u64, String)>) {
        (self.replayed, self.first_divergence)
    }
}

