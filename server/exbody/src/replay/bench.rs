//! `exbody replay --bench-seeks`: seek timings without and with checkpoints.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use std::time::Instant;

use exbody_twin::TwinConfig;

use super::{ReplaySetup, first_difference};
use crate::recording::Recording;

/// Resident memory of this process (MiB), from `/proc/self/status`; `None` elsewhere.
fn rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = status.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// `exbody replay <rec> --bench-seeks N`: the same N seek targets (a fixed pseudo-random order
/// over the whole recording) without checkpoints, then with them; every shown state is checked
/// against the recording. Returns the markdown table.
pub fn bench_seeks(rec: &Recording, twin_config: Option<TwinConfig>, controller: Option<&str>, urdf: Option<&Path>, n: usize) -> Result<String> {
    let setup = ReplaySetup::new(rec, twin_config, urdf)?;
    let total = rec.ticks.len() as u64;
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let targets: Vec<u64> = (0..n)
        .map(|_| {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            (x >> 33) % total
        })
        .collect();
    let secs = total as f64 / rec.header.control_hz;
    let mut s = String::new();
    let _ = writeln!(s, "`{}`: {total} ticks ({secs:.0} s), {n} seeks; every shown state checked against the recording.\n", rec.path.display());
    let _ = writeln!(s, "| mode | first pass (s) | RSS after it (MiB) | seek mean (ms) | p50 | max | checkpoints | restores | rebuilds |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    let mut means = Vec::new();
    for checkpoints in [false, true] {
        let mode = if checkpoints { "checkpoints" } else { "replay from the start" };
        eprintln!("[bench] seeks: {mode}");
        let mut sc = setup.scrubber(rec, controller, vec![])?;
        if !checkpoints {
            sc.disable_checkpoints();
        }
        let t0 = Instant::now();
        let bar = crate::cli::progress_bar(total, "ticks (first pass)");
        while sc.step(false) {
            bar.inc(1);
        }
        bar.finish_and_clear();
        let first_pass = t0.elapsed().as_secs_f64();
        let rss = rss_mib();
        let mut ms = Vec::with_capacity(n);
        let bar = crate::cli::progress_bar(n as u64, "seeks");
        for (i, &t) in targets.iter().enumerate() {
            bar.inc(1);
            let t0 = Instant::now();
            let shown = sc.seek(t)?;
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
            let st = sc.last().map(|r| r.twin_state()).context("a state after the seek")?;
            if let Some(d) = first_difference(&rec.ticks[shown as usize].state, &st) {
                bail!("{mode}: seek {i} to tick {t} shows a state that differs from the recording: {d}");
            }
        }
        bar.finish_and_clear();
        let mut sorted = ms.clone();
        sorted.sort_by(f64::total_cmp);
        let mean = ms.iter().sum::<f64>() / n.max(1) as f64;
        means.push(mean);
        let _ = writeln!(
            s,
            "| {mode} | {first_pass:.1} | {} | {mean:.1} | {:.1} | {:.1} | {} | {} | {} |",
            rss.map_or("-".into(), |r| format!("{r:.0}")),
            sorted.get(n / 2).copied().unwrap_or(0.0),
            sorted.last().copied().unwrap_or(0.0),
            sc.checkpoint_ticks().len(),
            sc.restores(),
            sc.rebuilds()
        );
    }
    if let [without, with] = means[..] {
        let _ = writeln!(s, "\nMean seek with checkpoints / without: **{:.3}** ({:.0}× faster).", with / without, without / with.max(1e-9));
    }
    Ok(s)
}

