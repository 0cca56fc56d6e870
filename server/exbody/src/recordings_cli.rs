//! `exbody recordings`: list, inspect, verify, trim and export recordings.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Subcommand;

use exbody_schema::ControlCommand;
use exbody_twin::TwinConfig;

use crate::recording::{self, Recording};
use crate::session::load_model;
use crate::viewer::{self};

#[derive(Debug, Clone, Subcommand)]
pub enum RecordingsCommand {
    /// List recordings in a folder with duration, sources, labels and falls.
    List {
        #[arg(default_value = "recordings")]
        dir: PathBuf,
    },
    /// Header and statistics of one recording.
    Inspect { recording: PathBuf },
    /// Keep ticks [from, to) seconds of a recording in a new file (a cut that does not start
    /// at 0 can be viewed, not replayed exactly: the twin's state at the cut is not an input).
    Trim {
        recording: PathBuf,
        #[arg(long, default_value_t = 0.0)]
        from_secs: f64,
        #[arg(long)]
        to_secs: f64,
        #[arg(long, short)]
        output: PathBuf,
    },
    /// The whole recording as one CBOR map `{header, ticks, footer, truncated}` (the Rust
    /// reader's result: the checksums checked, a truncated tail cut and named), for other
    /// languages to read without a second reader of the block format (`tests/exrec.py`).
    Dump {
        recording: PathBuf,
        /// Where to write (`-`: standard output).
        #[arg(long, short, default_value = "-")]
        output: PathBuf,
    },
    /// The loop's compute time per tick over the session, window by window (p50, p99, max µs,
    /// ticks over a budget): is a long session's loop as fast at the end as at the start?
    Timing {
        recording: PathBuf,
        /// Window length (s).
        #[arg(long, default_value_t = 60.0)]
        window_secs: f64,
        /// A tick over this many µs counts as over budget (default: the tick period).
        #[arg(long)]
        budget_us: Option<f64>,
        /// One JSON object a window instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write the recorded twin states to a rerun `.rrd` (open with `rerun FILE`).
    Export {
        recording: PathBuf,
        #[arg(long, short)]
        output: PathBuf,
        #[arg(long)]
        g1_urdf: Option<PathBuf>,
    },
}

struct Summary {
    senders: Vec<String>,
    sources: Vec<String>,
    labels: Vec<String>,
    controllers: Vec<String>,
    falls: u64,
    controls: usize,
    /// Clips marked in the session (`start_recording` … `stop_recording`): [from, to) ticks.
    clips: Vec<(u64, u64)>,
}

fn summarize(rec: &Recording) -> Summary {
    let mut sources = Vec::new();
    let mut labels = Vec::new();
    let mut controllers = Vec::new();
    let mut falls = 0;
    let mut was = false;
    let mut controls = 0;
    let mut senders = Vec::new();
    let mut clips = Vec::new();
    let mut clip_from: Option<u64> = None;
    let push = |v: &mut Vec<String>, s: &str| {
        if !v.iter().any(|x| x == s) {
            v.push(s.to_owned());
        }
    };
    for t in &rec.ticks {
        push(&mut sources, &t.state.source);
        push(&mut controllers, &t.state.controller);
        if let Some(l) = &t.state.label {
            push(&mut labels, l);
        }
        if t.state.fallen && !was {
            falls += 1;
        }
        was = t.state.fallen;
        controls += t.controls.len();
        for c in &t.controls {
            push(&mut senders, &c.sender);
            // As the loop applies them: a second start or a stray stop changes nothing.
            match (&c.command, clip_from) {
                (ControlCommand::StartRecording, None) => clip_from = Some(t.tick),
                (ControlCommand::StopRecording, Some(from)) => {
                    clips.push((from, t.tick));
                    clip_from = None;
                }
                _ => {}
            }
        }
    }
    if let (Some(from), Some(last)) = (clip_from, rec.ticks.last()) {
        clips.push((from, last.tick + 1));
    }
    Summary { senders, sources, labels, controllers, falls, controls, clips }
}

/// One window's compute-time statistics.
struct TimingWindow {
    p50: f64,
    p99: f64,
    max: f64,
    over: usize,
}

/// The ticks' compute-time percentiles (the benchmarks' definition, [`crate::bench::percentiles`]).
fn timing_window(ticks: &[recording::TickEntry], budget_us: f64) -> TimingWindow {
    let us: Vec<f64> = ticks.iter().map(|t| t.compute_us).collect();
    let over = us.iter().filter(|&&u| u > budget_us).count();
    let (p50, p99, max) = crate::bench::percentiles(us);
    TimingWindow { p50, p99, max, over }
}

pub fn recordings(cmd: &RecordingsCommand) -> Result<()> {
    match cmd {
        RecordingsCommand::List { dir } => {
            let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("listing {}", dir.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "exrec"))
                .collect();
            paths.sort();
            println!("| recording | duration (s) | sources | labels | falls | ended |");
            println!("|---|---|---|---|---|---|");
            for p in paths {
                match recording::read_recording(&p) {
                    Ok(rec) => {
                        let s = summarize(&rec);
                        println!(
                            "| {} | {:.1} | {} | {} | {} | {} |",
                            p.display(),
                            rec.duration_secs(),
                            s.sources.join(", "),
                            s.labels.join(", "),
                            s.falls,
                            if rec.footer.is_some() { "cleanly" } else { "abruptly" }
                        );
                    }
                    Err(e) => println!("| {} | unreadable: {e:#} | | | | |", p.display()),
                }
            }
        }
        RecordingsCommand::Inspect { recording: path } => {
            let rec = recording::read_recording(path)?;
            let s = summarize(&rec);
            let h = &rec.header;
            println!("recording   : {}", path.display());
            println!("session     : {} (started {:.0} unix s) on {}", h.session_id, h.started_unix_secs, h.host);
            println!("format      : v{} (schema v{}), exbody {}", h.format_version, h.schema_version, h.exbody_version);
            println!("duration    : {:.2} s, {} ticks at {} Hz (physics {} Hz)", rec.duration_secs(), rec.ticks.len(), h.control_hz, h.physics_hz);
            println!("sources     : {}", s.sources.join(", "));
            println!("labels      : {}", s.labels.join(", "));
            println!("controllers : {} (available: {})", s.controllers.join(", "), h.controllers.iter().map(|c| format!("{} [{}]", c.name, c.hash)).collect::<Vec<_>>().join(", "));
            println!("controls    : {}", s.controls);
            println!("senders     : {}", s.senders.join(", "));
            println!("falls       : {}", s.falls);
            println!("model       : urdf {}", h.urdf_hash);
            match (&rec.footer, &rec.truncated) {
                (Some(f), _) => println!("ended       : cleanly, {} records dropped by the recorder", f.dropped_records),
                (None, Some(why)) => println!("ended       : abruptly ({why})"),
                (None, None) => println!("ended       : abruptly (no footer)"),
            }
            if let Some(t) = &h.trimmed_from {
                println!("trimmed from: {t}");
            }
            let hz = h.control_hz;
            if let Some(from) = h.clip_from_tick {
                let to = rec.ticks.len() as u64;
                println!(
                    "clip        : ticks [{from}, {to}) = {:.2} s to {:.2} s ({:.2} s; replay steps ticks 0..{from} unseen, then plays)",
                    from as f64 / hz,
                    to as f64 / hz,
                    to.saturating_sub(from) as f64 / hz
                );
            }
            if !s.clips.is_empty() && h.clip_from_tick.is_none() {
                let list: Vec<String> = s.clips.iter().map(|(a, b)| format!("[{a}, {b}) = {:.2}-{:.2} s", *a as f64 / hz, *b as f64 / hz)).collect();
                println!("clips marked: {}", list.join(", "));
            }
        }
        RecordingsCommand::Trim { recording: path, from_secs, to_secs, output } => {
            let mut rec = recording::read_recording(path)?;
            let hz = rec.header.control_hz;
            let (a, b) = ((from_secs * hz).round() as u64, (to_secs * hz).round() as u64);
            if b <= a {
                bail!("--to-secs must be after --from-secs");
            }
            rec.ticks.retain(|t| t.tick >= a && t.tick < b);
            if rec.ticks.is_empty() {
                bail!("no ticks in [{from_secs}, {to_secs}) s");
            }
            rec.header.trimmed_from = Some(format!("{} [{from_secs}, {to_secs}) s", path.display()));
            if let Some(f) = rec.footer.as_mut() {
                f.ticks = rec.ticks.len() as u64;
            }
            recording::write_recording(output, &rec)?;
            println!("wrote {} ({} ticks)", output.display(), rec.ticks.len());
        }
        RecordingsCommand::Dump { recording: path, output } => {
            let rec = recording::read_recording(path)?;
            let out: Box<dyn std::io::Write> = if output.as_os_str() == "-" {
                Box::new(std::io::stdout().lock())
            } else {
                Box::new(std::fs::File::create(output).with_context(|| format!("creating {}", output.display()))?)
            };
            let mut out = std::io::BufWriter::new(out);
            ciborium::into_writer(&recording::Dump::of(&rec), &mut out).with_context(|| format!("writing {}", output.display()))?;
            std::io::Write::flush(&mut out).with_context(|| format!("writing {}", output.display()))?;
        }
        RecordingsCommand::Timing { recording: path, window_secs, budget_us, json } => {
            let rec = recording::read_recording(path)?;
            let hz = rec.header.control_hz;
            if !(window_secs.is_finite() && *window_secs * hz >= 1.0) {
                bail!("--window-secs must cover at least one tick ({} s at {hz} Hz)", 1.0 / hz);
            }
            let budget = budget_us.unwrap_or(1e6 / hz);
            let per = (window_secs * hz).round() as usize;
            if !json {
                println!("{}: loop compute time per tick, {window_secs} s windows (budget {budget:.0} µs)", path.display());
                println!("| from (s) | ticks | p50 (µs) | p99 (µs) | max (µs) | over budget |");
                println!("|---:|---:|---:|---:|---:|---:|");
            }
            for chunk in rec.ticks.chunks(per) {
                let w = timing_window(chunk, budget);
                let from = chunk[0].tick as f64 / hz;
                if *json {
                    println!(
                        "{}",
                        serde_json::json!({"from_secs": from, "ticks": chunk.len(), "p50_us": w.p50, "p99_us": w.p99, "max_us": w.max, "over_budget": w.over})
                    );
                } else {
                    println!("| {from:.0} | {} | {:.0} | {:.0} | {:.0} | {} |", chunk.len(), w.p50, w.p99, w.max, w.over);
                }
            }
        }
        RecordingsCommand::Export { recording: path, output, g1_urdf } => {
            let rec = recording::read_recording(path)?;
            let config = TwinConfig::from_toml(&rec.header.twin_config_toml)?;
            let (model, mesh_dir, _) = load_model(&config, g1_urdf.as_deref())?;
            let vw = viewer::open(&rec.header.session_id, output, viewer::RrdFile::Indexed, None, || 0)?;
            viewer::log_static_scene(&vw.rec, &model, &mesh_dir, false)?;
            viewer::log_states(&vw.rec, &model, config.control_hz(), rec.ticks.iter().map(|t| &t.state))?;
            vw.rec.flush_blocking()?;
            println!("wrote {} ({} ticks)", output.display(), rec.ticks.len());
        }
    }
    Ok(())
}


#[cfg(test)]
mod tests {
    use super::*;

    fn entries(us: &[f64]) -> Vec<recording::TickEntry> {
        us.iter()
            .enumerate()
            .map(|(i, &u)| recording::TickEntry {
                tick: i as u64,
                controls: vec![],
                reference: None,
                reference_changed: false,
                reference_stale: false,
                velocity_cmd: [0.0; 3],
                base_height_cmd: None,
                state: exbody_schema::samples::twin_state(),
                compute_us: u,
                start_late_us: None,
                reference_age_ms: None,
                inference_abandoned: false,
            })
            .collect()
    }

    #[test]
    fn timing_windows_use_the_benchmarks_percentiles() {
        // 1..=100 µs, unsorted: p50 at index round(99 x 0.5) = 50 (the value 51), p99 at
        // round(99 x 0.99) = 98 (the value 99); two over a 98 µs budget.
        let ticks = entries(&(1..=100).map(f64::from).rev().collect::<Vec<_>>());
        let w = timing_window(&ticks, 98.0);
        assert_eq!((w.p50, w.p99, w.max, w.over), (51.0, 99.0, 100.0, 2));
        let w = timing_window(&entries(&[7.0]), 5.0);
        assert_eq!((w.p50, w.p99, w.max, w.over), (7.0, 7.0, 7.0, 1));
    }
}
