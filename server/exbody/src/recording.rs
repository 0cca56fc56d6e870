//! Session recordings (`.exrec`) on disk: the recorder sink, whole-file writes and reads, clips,
//! and the replay of a recording's inputs. The format itself (records, blocks, the reader of
//! bytes) is `exbody-recording`'s. Each block is flushed to the OS when written, so a crash
//! (even `kill -9`) loses at most the last second; the reader stops at the first truncated or
//! corrupt block and says so.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result, bail};
use crossbeam_channel::Receiver;
use exbody_schema::{Control, MotionFrame};
pub use exbody_recording::{
    BLOCK_FOOTER, BLOCK_HEADER, BLOCK_TICKS, ControllerInfo, Dump, FORMAT_VERSION, MAGIC, Recording, RecordingFooter, RecordingHeader,
    TICKS_PER_BLOCK, TickEntry, encode_block, encode_body, encode_recording, fnv1a64, parse_recording,
};

use crate::rt::{InputSource, TickRecord};

/// Writes one block and flushes it to the OS (a crash loses at most the block being made).
fn write_block(w: &mut impl Write, kind: u8, body: &[u8]) -> Result<()> {
    w.write_all(&encode_block(kind, body)?)?;
    w.flush()?;
    Ok(())
}

impl TickRecord {
    /// What the recording keeps of this tick.
    pub fn entry(&self) -> TickEntry {
        let r = self;
        TickEntry {
            tick: r.tick,
            controls: r.controls.clone(),
            reference: if r.reference_changed { r.reference.as_deref().cloned() } else { None },
            reference_changed: r.reference_changed,
            reference_stale: r.reference_stale,
            velocity_cmd: r.velocity_cmd,
            base_height_cmd: r.base_height_cmd,
            state: r.twin_state(),
            compute_us: r.compute_us,
            start_late_us: r.start_late_us,
            reference_age_ms: r.reference_age_ms,
            inference_abandoned: r.inference_abandoned,
        }
    }
}

/// Called with a clip's path once its file is complete.
pub type OnClip = Arc<dyn Fn(PathBuf) + Send + Sync>;

/// Where clip `n` of a session goes: next to the session's recording.
pub fn clip_path(recording: &Path, session_id: &str, n: u32) -> PathBuf {
    recording.with_file_name(format!("{session_id}-clip{n}.exrec"))
}

/// Writes a clip of `source` (a session recording, possibly still being written): ticks
/// `0..to` with `clip_from_tick = from`. Written to a temporary name, then renamed.
pub fn write_clip(source: &Path, from: u64, to: u64, out: &Path) -> Result<u64> {
    let mut rec = read_recording(source)?;
    rec.ticks.retain(|t| t.tick < to);
    let contiguous = rec.ticks.iter().enumerate().all(|(i, t)| t.tick == i as u64);
    if rec.ticks.len() as u64 != to || !contiguous {
        bail!("{}: ticks 0..{to} are not all in the recording (the recorder dropped some?)", source.display());
    }
    rec.header.clip_from_tick = Some(from);
    rec.footer = Some(RecordingFooter { ticks: to, ended_unix_secs: crate::session::unix_now_secs(), dropped_records: 0 });
    let part = out.with_extension("exrec.part");
    write_recording(&part, &rec)?;
    std::fs::rename(&part, out).with_context(|| format!("renaming {} to {}", part.display(), out.display()))?;
    Ok(to)
}

fn spawn_clip_writer(source: PathBuf, from: u64, to: u64, out: PathBuf, on_clip: OnClip) -> Option<JoinHandle<()>> {
    let spawned = std::thread::Builder::new().name("clip-writer".into()).spawn(move || match write_clip(&source, from, to, &out) {
        Ok(_) => {
            tracing::info!(clip = %out.display(), from, to, "clip written");
            on_clip(out);
        }
        Err(e) => tracing::error!("writing clip {}: {e:#}", out.display()),
    });
    match spawned {
        Ok(h) => Some(h),
        Err(e) => {
            tracing::error!("starting the clip writer: {e}");
            None
        }
    }
}

/// Starts the recorder sink: writes the header now, then blocks as records arrive, and the
/// footer when the queue closes. Returns the thread; its result says whether all went well.
///
/// With `on_clip`, the recorder also writes clips: when a record's `clip_from_tick` ends (a
/// `stop_recording`, or the session's end), ticks `0..stop` of this recording go to
/// [`clip_path`] (`<session>-clip<N>.exrec`) with the clip's start in the header.
pub fn spawn_recorder(
    path: &Path,
    header: &RecordingHeader,
    rx: Receiver<Arc<TickRecord>>,
    dropped: impl Fn() -> u64 + Send + 'static,
    on_clip: Option<OnClip>,
) -> Result<JoinHandle<Result<u64>>> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::new(file);
    w.write_all(MAGIC)
        .and_then(|()| w.flush())
        .map_err(anyhow::Error::from)
        .and_then(|()| write_block(&mut w, BLOCK_HEADER, &encode_body(header)?))
        .with_context(|| format!("writing the recording header to {} (is its disk full?)", path.display()))?;
    let path = path.to_path_buf();
    let session_id = header.session_id.clone();
    Ok(std::thread::Builder::new().name("recorder".into()).spawn(move || {
        let mut buf: Vec<TickEntry> = Vec::with_capacity(TICKS_PER_BLOCK);
        let mut ticks = 0u64;
        let mut clip_from: Option<u64> = None;
        let mut clips = 0u32;
        let mut writers = Vec::new();
        let mut last_tick = None;
        let flush = |buf: &mut Vec<TickEntry>, w: &mut BufWriter<File>| -> Result<()> {
            if !buf.is_empty() {
                write_block(w, BLOCK_TICKS, &encode_body(&*buf)?)?;
                buf.clear();
            }
            Ok(())
        };
        // A write that fails (a full disk) stops the recording where it is, says so at once,
        // and the thread keeps taking the loop's records (never making it wait), counting them.
        let mut failed: Option<(u64, String)> = None;
        let mut lost = 0u64;
        let fail = |at: u64, e: anyhow::Error, failed: &mut Option<(u64, String)>| {
            let why = format!("{e:#}");
            tracing::error!(
                recording = %path.display(),
                "the recording stopped at tick {at}: {why}; the session goes on unrecorded (free space and start a new session to record again)"
            );
            *failed = Some((at, why));
        };
        for r in rx.iter() {
            if failed.is_some() {
                lost += 1;
                continue;
            }
            if let (Some(from), Some(on_clip)) = (clip_from, on_clip.as_ref()) {
                if r.clip_from_tick != Some(from) {
                    // The clip ended before this tick: its ticks must be on disk for the writer.
                    if let Err(e) = flush(&mut buf, &mut w).with_context(|| format!("writing {}", path.display())) {
                        lost += buf.len() as u64 + 1;
                        fail(r.tick, e, &mut failed);
                        continue;
                    }
                    clips += 1;
                    let out = clip_path(&path, &session_id, clips);
                    writers.extend(spawn_clip_writer(path.clone(), from, r.tick, out, Arc::clone(on_clip)));
                }
            }
            clip_from = r.clip_from_tick;
            last_tick = Some(r.tick);
            buf.push(r.entry());
            ticks += 1;
            if buf.len() >= TICKS_PER_BLOCK
                && let Err(e) = flush(&mut buf, &mut w).with_context(|| format!("writing {}", path.display()))
            {
                let first = buf.first().map_or(r.tick, |t| t.tick);
                lost += buf.len() as u64;
                ticks -= buf.len() as u64;
                fail(first, e, &mut failed);
            }
        }
        if let Some((at, why)) = failed {
            anyhow::bail!("the recording stopped at tick {at} ({why}); {lost} ticks after it were not recorded");
        }
        flush(&mut buf, &mut w).with_context(|| format!("writing {}", path.display()))?;
        let footer = RecordingFooter {
            ticks,
            ended_unix_secs: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs_f64())
                .unwrap_or_default(),
            dropped_records: dropped(),
        };
        write_block(&mut w, BLOCK_FOOTER, &encode_body(&footer)?)?;
        w.into_inner().map_err(|e| anyhow::anyhow!("closing {}: {e}", path.display()))?.sync_all()?;
        // A clip still recording when the session ends ends with it.
        if let (Some(from), Some(on_clip), Some(last)) = (clip_from, on_clip.as_ref(), last_tick) {
            let out = clip_path(&path, &session_id, clips + 1);
            writers.extend(spawn_clip_writer(path.clone(), from, last + 1, out, Arc::clone(on_clip)));
        }
        for h in writers {
            if h.join().is_err() {
                tracing::error!("a clip writer panicked");
            }
        }
        Ok(ticks)
    })?)
}

/// Writes a whole recording at once (trim, tests).
pub fn write_recording(path: &Path, rec: &Recording) -> Result<()> {
    std::fs::write(path, encode_recording(rec)?).with_context(|| format!("writing {}", path.display()))
}

/// Reads a recording; a truncated or corrupt tail ends the read with `truncated` set.
pub fn read_recording(path: &Path) -> Result<Recording> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .with_context(|| format!("reading {}", path.display()))?;
    Ok(parse_recording(path, &bytes)?)
}

/// Replays a recording's inputs into the loop: a source with the recording's clock. Copies
/// (checkpoints) share the recorded ticks.
#[derive(Clone)]
pub struct ReplayInputs {
    ticks: Arc<Vec<TickEntry>>,
    first_tick: u64,
    current: usize,
}

impl ReplayInputs {
    pub fn new(rec: &Recording) -> Self {
        Self::from_ticks(rec.ticks.clone())
    }

    /// The inputs of these recorded ticks (a recording's, or a loop's records made into entries).
    pub fn from_ticks(ticks: Vec<TickEntry>) -> Self {
        Self { first_tick: ticks.first().map_or(0, |t| t.tick), ticks: Arc::new(ticks), current: 0 }
    }

    /// Removes recorded control requests matching `pred` from tick `from_tick` on (a
    /// counterfactual overrides them).
    pub fn drop_commands(&mut self, from_tick: u64, pred: impl Fn(&exbody_schema::ControlCommand) -> bool) {
        for t in Arc::make_mut(&mut self.ticks).iter_mut().filter(|t| t.tick >= from_tick) {
            t.controls.retain(|c| !pred(&c.command));
        }
    }

    /// Adds a control request, applied before tick `tick` after the recorded ones (a
    /// counterfactual branch); ignored past the recording's end.
    pub fn add_control(&mut self, tick: u64, control: Control) {
        let i = tick.checked_sub(self.first_tick).and_then(|i| usize::try_from(i).ok());
        if let Some(t) = i.and_then(|i| Arc::make_mut(&mut self.ticks).get_mut(i)) {
            t.controls.push(control);
        }
    }

    fn entry(&self, tick: u64) -> Option<&TickEntry> {
        let i = usize::try_from(tick.checked_sub(self.first_tick)?).ok()?;
        self.ticks.get(i)
    }
}

impl InputSource for ReplayInputs {
    fn controls(&mut self, tick: u64) -> Vec<Control> {
        self.current = usize::try_from(tick.saturating_sub(self.first_tick)).unwrap_or(usize::MAX);
        self.entry(tick).map(|e| e.controls.clone()).unwrap_or_default()
    }

    fn reference(&mut self, tick: u64, _sim_time_secs: f64, _source: &str) -> (Option<Arc<MotionFrame>>, bool) {
        match self.entry(tick) {
            Some(e) if e.reference_changed => (e.reference.clone().map(Arc::new), e.reference_stale),
            Some(e) => (None, e.reference_stale),
            None => (None, true),
        }
    }

    fn velocity_cmd(&mut self, tick: u64) -> [f64; 3] {
        self.entry(tick).map_or([0.0; 3], |e| e.velocity_cmd)
    }

    fn base_height_cmd(&mut self, tick: u64) -> Option<f64> {
        self.entry(tick).and_then(|e| e.base_height_cmd)
    }

    fn rejected(&self) -> u64 {
        self.ticks.get(self.current).map_or(0, |e| e.state.rejected_msgs)
    }

    fn reference_age_ms(&self, _frame: &MotionFrame) -> Option<f64> {
        self.ticks.get(self.current).and_then(|e| e.reference_age_ms)
    }

    fn finished(&self, tick: u64) -> bool {
        self.entry(tick).is_none()
    }

    fn boxed_clone(&self) -> Option<Box<dyn InputSource>> {
        Some(Box::new(self.clone()))
    }

    fn inference_abandoned(&self, tick: u64) -> bool {
        self.entry(tick).is_some_and(|e| e.inference_abandoned)
    }
}
