//! `exbody bench`: twin speed (µs per physics step, real-time factor) for the shipped config and
//! for the settings tried, next to MuJoCo on the same G1 in the same run.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use exbody_twin::config::FootCollider;
use exbody_twin::{Twin, TwinConfig};

use crate::assets;

#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Simulated seconds per variant.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[command(flatten)]
    pub twin: crate::cli::TwinArgs,
    #[command(flatten)]
    pub mujoco: crate::cli::MujocoArgs,
    /// Only the shipped config (no variants).
    #[arg(long)]
    pub quick: bool,
    /// Also time whole loop ticks (controller + twin) with these policy manifests.
    #[arg(long = "policy")]
    pub policies: Vec<PathBuf>,
    /// Instead: the mimicry loop. This tracker (29-DoF, wrists simulated, reference shaping
    /// on) follows `--clip` in the loop, reference_pd on the same clip in the same run as the
    /// reference, and the live retargeter's time per frame on the clip's human motion.
    #[arg(long)]
    pub tracking: Option<PathBuf>,
    /// The clip for `--tracking` (a human motion file).
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// Repeats for `--tracking` (alternated: tracker, reference_pd, retargeter) and
    /// `--guard-cost` (alternated: without the hang guard, with it).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Instead: what the hang guard costs a tick. This policy in the headless loop without an
    /// inference budget (acting on the loop's thread) and with the serve default of 20 ms
    /// (acting on the guard's worker thread), alternated, `--repeats` times each.
    #[arg(long)]
    pub guard_cost: Option<PathBuf>,
}

/// (p50, p99, max) of loop times: the sample at the rounded linear index (one definition for
/// the benchmarks and `exbody recordings timing`).
pub(crate) fn percentiles(mut us: Vec<f64>) -> (f64, f64, f64) {
    us.sort_by(f64::total_cmp);
    let pct = |p: f64| us.get(((us.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(0.0);
    (pct(0.5), pct(0.99), us.last().copied().unwrap_or(0.0))
}

/// Loop tick compute time (µs) percentiles over a headless run with the given controller:
/// on the built-in program as shipped, or following `clip` with reference shaping on.
fn loop_ticks(
    cfg: &TwinConfig,
    controller: &str,
    policies: &[PathBuf],
    clip: Option<&exbody_motion::player::ClipPlayer>,
    seconds: f64,
) -> Result<(f64, f64, f64)> {
    loop_ticks_with_budget(cfg, controller, policies, clip, seconds, None)
}

/// [`loop_ticks`] with an inference budget (`Some`: the watchdog and the hang guard on, as
/// `serve` runs).
fn loop_ticks_with_budget(
    cfg: &TwinConfig,
    controller: &str,
    policies: &[PathBuf],
    clip: Option<&exbody_motion::player::ClipPlayer>,
    seconds: f64,
    budget: Option<std::time::Duration>,
) -> Result<(f64, f64, f64)> {
    use crate::rt::{Inputs, LiveInputs, LoopOptions, RtLoop, SimClock, SinkQueue};
    let (model, _, _) = crate::session::load_model(cfg, None)?;
    let (ctrls, _) = crate::session::controllers(cfg, &model, policies)?;
    let twin = Twin::new(model, cfg.clone())?;
    let builtin = exbody_motion::BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m)?;
    let ticks = (seconds * cfg.control_hz()).round() as u64;
    let q = SinkQueue::new("bench", ticks as usize + 1);
    let rx = q.receiver();
    let mut live = LiveInputs::new(std::sync::Arc::new(Inputs::default()), builtin);
    let source = match clip {
        Some(p) => {
            live.add_clip("clip:bench", p.clone());
            "clip:bench"
        }
        None => crate::rt::BUILTIN_SOURCE,
    };
    let mut rt = RtLoop::new(twin, ctrls, source, Box::new(live), vec![q])?;
    if clip.is_some() {
        rt.set_options(LoopOptions { shaper: Some(Default::default()), ..Default::default() })?;
    }
    rt.select_controller(controller)?;
    rt.set_policy_budget(budget);
    let summary = rt.run(&mut SimClock::default(), &std::sync::atomic::AtomicBool::new(false), Some(ticks));
    if summary.falls > 0 {
        eprintln!("[bench] note: {controller} fell {} times", summary.falls);
    }
    Ok(percentiles(rx.try_iter().skip(1).map(|r| r.compute_us).collect()))
}

fn fmt_spread(v: &[f64]) -> String {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    format!("{:.0} ({:.0}-{:.0})", s[s.len() / 2], s[0], s[s.len() - 1])
}

/// `exbody bench --guard-cost <manifest>`: the loop's tick with the policy on the loop's
/// thread and on the hang guard's worker, alternated; medians of the repeats and their ratio.
fn bench_guard_cost(args: &BenchArgs, manifest: &std::path::Path) -> Result<()> {
    let cfg = args.twin.config()?;
    let policy = assets::load_policy(manifest)?;
    let name = exbody_twin::Controller::name(&policy).to_owned();
    let budget = std::time::Duration::from_millis(20);
    let (mut off, mut on) = (Vec::new(), Vec::new());
    for k in 0..args.repeats.max(1) {
        eprintln!("[bench] repeat {}/{}: {name} without the hang guard, then with it", k + 1, args.repeats);
        off.push(loop_ticks_with_budget(&cfg, &name, std::slice::from_ref(&manifest.to_path_buf()), None, args.seconds, None)?);
        on.push(loop_ticks_with_budget(&cfg, &name, std::slice::from_ref(&manifest.to_path_buf()), None, args.seconds, Some(budget))?);
    }
    println!("| {name}, {} s headless, {} repeats | p50 µs median (min-max) | p99 µs median (min-max) | max µs (largest) |", args.seconds, args.repeats);
    println!("|---|---|---|---|");
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    for (what, runs) in [("on the loop's thread (no budget)", &off), ("on the hang guard's worker (budget 20 ms)", &on)] {
        let p50: Vec<f64> = runs.iter().map(|r| r.0).collect();
        let p99: Vec<f64> = runs.iter().map(|r| r.1).collect();
        let max = runs.iter().map(|r| r.2).fold(0.0, f64::max);
        println!("| {what} | {} | {} | {max:.0} |", fmt_spread(&p50), fmt_spread(&p99));
    }
    let ratio = |i: usize| median(&on.iter().map(|r| [r.0, r.1][i]).collect::<Vec<_>>()) / median(&off.iter().map(|r| [r.0, r.1][i]).collect::<Vec<_>>());
    println!("\nWith the guard / without, medians: p50 x{:.3}, p99 x{:.3}.", ratio(0), ratio(1));
    Ok(())
}

/// `exbody bench --tracking <manifest> --clip <file>`.
fn bench_tracking(args: &BenchArgs, manifest: &std::path::Path) -> Result<()> {
    let clip = args.clip.as_deref().context("--tracking needs --clip <human motion file>")?;
    let cfg = crate::session::with_wrists(args.twin.config()?, Some(exbody_twin::config::WristMode::Pd))?;
    let rmodel = crate::motion_cli::robot_model(args.twin.urdf())?;
    let track = crate::motion_cli::load_track(clip, &rmodel, &crate::motion_cli::default_cache_dir())?;
    let player = exbody_motion::player::ClipPlayer::new(track, Default::default()).map_err(anyhow::Error::msg)?;
    let positions = crate::motion_cli::load_human_positions(clip)?;
    let policy = assets::load_policy(manifest)?;
    let name = exbody_twin::Controller::name(&policy).to_owned();
    let (mut tr, mut pd, mut rt) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..args.repeats.max(1) {
        eprintln!("[bench] repeat {}/{}: {name}, reference_pd, live retargeter", k + 1, args.repeats);
        tr.push(loop_ticks(&cfg, &name, std::slice::from_ref(&manifest.to_path_buf()), Some(&player), args.seconds)?);
        pd.push(loop_ticks(&cfg, "reference_pd", &[], Some(&player), args.seconds)?);
        let map = positions.canonical();
        let mut r = exbody_motion::Retargeter::new(&rmodel, map, positions.fps, exbody_motion::RetargetConfig::default())?;
        let mut us = Vec::new();
        for f in &positions.positions_m {
            let t0 = Instant::now();
            r.push(f)?;
            us.push(t0.elapsed().as_secs_f64() * 1e6);
        }
        rt.push(percentiles(us));
    }
    let col = |v: &[(f64, f64, f64)], i: usize| -> Vec<f64> { v.iter().map(|t| [t.0, t.1, t.2][i]).collect() };
    println!(
        "| {} s headless, {} repeats, clip {} | p50 µs median (min-max) | p99 µs median (min-max) | max µs | p99 / reference_pd p99 |",
        args.seconds,
        args.repeats,
        clip.display()
    );
    println!("|---|---|---|---|---|");
    let ratios: Vec<f64> = tr.iter().zip(&pd).map(|(a, b)| a.1 / b.1).collect();
    println!(
        "| loop tick: {name} (wrists simulated, shaping on) | {} | {} | {} | {} |",
        fmt_spread(&col(&tr, 0)),
        fmt_spread(&col(&tr, 1)),
        fmt_spread(&col(&tr, 2)),
        {
            let mut r = ratios.clone();
            r.sort_by(f64::total_cmp);
            format!("{:.2} ({:.2}-{:.2})", r[r.len() / 2], r[0], r[r.len() - 1])
        }
    );
    println!(
        "| loop tick: reference_pd (same loop, same clip) | {} | {} | {} | 1.00 |",
        fmt_spread(&col(&pd, 0)),
        fmt_spread(&col(&pd, 1)),
        fmt_spread(&col(&pd, 2))
    );
    println!(
        "| live retargeter, per human frame ({} fps source; own thread, not in the tick) | {} | {} | {} | |",
        positions.fps,
        fmt_spread(&col(&rt, 0)),
        fmt_spread(&col(&rt, 1)),
        fmt_spread(&col(&rt, 2))
    );
    let under = tr.iter().filter(|t| t.1 <= TRACKING_P99_TARGET_US).count();
    println!(
        "\nTarget: tracker loop tick p99 ≤ {:.0} ms: met in {under} of {} repeats.",
        TRACKING_P99_TARGET_US / 1000.0,
        tr.len()
    );
    Ok(())
}

/// The mimicry loop's tick p99 target (issue: tracker + live retargeting).
const TRACKING_P99_TARGET_US: f64 = 5000.0;

struct Row {
    name: String,
    us_per_step: f64,
    rtf: f64,
    stood: bool,
}

fn run_variant(name: &str, urdf: &str, cfg: &TwinConfig, seconds: f64) -> Result<Row> {
    let model = Arc::new(exbody_twin::prepare_model(urdf, cfg)?);
    let mut twin = Twin::new(model, cfg.clone())?;
    twin.set_gains(cfg.reference_gains());
    let targets = *twin.default_pose();
    let ticks = (seconds * cfg.control_hz()).round() as u64;
    // Warm up one tick (first-step allocations), then time the rest.
    twin.step(&targets);
    let steps0 = twin.physics_steps();
    let t0 = Instant::now();
    let mut stood = true;
    for _ in 1..ticks {
        twin.step(&targets);
        stood &= !twin.sensors().fallen;
    }
    let wall = t0.elapsed().as_secs_f64();
    let steps = (twin.physics_steps() - steps0) as f64;
    let us = wall * 1e6 / steps;
    Ok(Row { name: name.into(), us_per_step: us, rtf: cfg.sim.dt_secs * 1e6 / us, stood })
}

pub fn bench(args: &BenchArgs) -> Result<()> {
    if let Some(m) = &args.tracking {
        return bench_tracking(args, m);
    }
    if let Some(m) = &args.guard_cost {
        return bench_guard_cost(args, m);
    }
    let base = args.twin.config()?;
    let urdf_path = assets::find_g1_urdf(args.twin.urdf())?;
    let urdf = assets::read_text(&urdf_path)?;
    let mut variants: Vec<(String, TwinConfig)> = vec![("shipped config".into(), base.clone())];
    if !args.quick {
        let mut c = base.clone();
        c.sim.solver_iterations = 2;
        variants.push(("solver iterations 2".into(), c));
        let mut c = base.clone();
        c.sim.solver_iterations = 4;
        variants.push(("solver iterations 4".into(), c));
        let mut c = base.clone();
        c.contact.foot_collider = FootCollider::Urdf;
        variants.push(("URDF feet (7 cylinders each)".into(), c));
        let mut c = base.clone();
        c.model.merge_fixed_links = false;
        c.contact.foot_collider = FootCollider::Urdf;
        variants.push(("as loaded: welded links kept, URDF feet".into(), c));
        let mut c = base.clone();
        c.sim.joint_limits = false;
        variants.push(("joint limits off".into(), c));
    }
    let mut rows = Vec::new();
    for (name, cfg) in &variants {
        eprintln!("[bench] rapier: {name} ({:.0} s simulated)", args.seconds);
        rows.push(run_variant(name, &urdf, cfg, args.seconds).with_context(|| name.clone())?);
    }

    let mut loop_rows = vec![("reference_pd".to_owned(), loop_ticks(&base, "reference_pd", &[], None, args.seconds)?)];
    for p in &args.policies {
        let policy = assets::load_policy(p)?;
        let name = exbody_twin::Controller::name(&policy).to_owned();
        eprintln!("[bench] loop ticks with {name}");
        loop_rows.push((name.clone(), loop_ticks(&base, &name, std::slice::from_ref(p), None, args.seconds)?));
    }

    let python = args.mujoco.python();
    eprintln!("[bench] mujoco: same G1, same gains, same dt");
    let out = Command::new(&python)
        .arg("tests/bench/mujoco_g1.py")
        .args(["--seconds", &args.seconds.to_string()])
        .output()
        .with_context(|| format!("running {} tests/bench/mujoco_g1.py", python.display()))?;
    anyhow::ensure!(out.status.success(), "mujoco benchmark failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{')).context("no JSON from the mujoco benchmark")?;
    let mj: serde_json::Value = serde_json::from_str(line).context("mujoco benchmark output")?;
    let mj_us = mj["us_per_step"].as_f64().context("`us_per_step` missing in the mujoco output")?;

    println!("| setup | µs / physics step | real-time factor (dt {} ms) | stands | rapier / MuJoCo |", base.sim.dt_secs * 1e3);
    println!("|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| rapier: {} | {:.1} | {:.1}× | {} | {:.2} |",
            r.name,
            r.us_per_step,
            r.rtf,
            if r.stood { "yes" } else { "no" },
            r.us_per_step / mj_us
        );
    }
    println!(
        "| MuJoCo {} (same MJCF, PD as position actuators) | {:.1} | {:.1}× | {} | 1.00 |",
        mj["mujoco_version"].as_str().unwrap_or("?"),
        mj_us,
        base.sim.dt_secs * 1e6 / mj_us,
        if mj["stood"].as_bool().unwrap_or(false) { "yes" } else { "no" }
    );
    println!("\n| loop tick (controller + 10 physics steps), {} s headless | p50 µs | p99 µs | max µs | budget at 50 Hz |", args.seconds);
    println!("|---|---|---|---|---|");
    for (name, (p50, p99, max)) in &loop_rows {
        println!("| {name} | {p50:.0} | {p99:.0} | {max:.0} | 20000 |");
    }
    Ok(())
}
