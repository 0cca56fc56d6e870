//! `exbody eval <policy> <clips...>`: the ExBody2 tracking protocol for any reference-tracking
//! policy, in the twin and in MuJoCo with the same policy code.
//!
//! Each clip (any importable file, retargeted through the cached library; or a folder of
//! them) is played `--loops` times (paper: 10). Each loop is an episode: the simulator starts
//! upright at rest in the clip's first pose (loops after the first with a small seeded
//! perturbation of the joints, ±0.02 rad, so the repeats of a deterministic simulator are not
//! copies), the policy tracks the clip frame by frame (with the clip's look-ahead), and the
//! episode ends at the clip's end or at a fall. Per step, after the physics:
//!
//! - `E_vel` (m/s): |robot − reference| root linear velocity, horizontal, heading frame;
//! - MPKPE (m): mean key-body distance, upper (shoulders, elbows, hands) and lower (hips,
//!   knees, ankles), both sides from the same forward kinematics in the heading frame;
//! - MPJPE (rad): mean |q − q_ref| over the 23 body joints, upper (waist, arms) and lower (legs).
//!
//! The errors are per-step averages over every step of every loop (the paper's "per-step
//! average over all repetitions"); falls are counted per loop with the time they happened.
//!
//! Rooms: [`metrics`] (the per-step errors and their sums), [`report`] (the report, its
//! tables and the markdown); the protocol's runs are here.

mod metrics;
mod report;

pub use metrics::*;
pub use report::*;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use clap::Args;
use exbody_motion::player::{ClipPlayer, ClipTrack, PlayOptions};
use exbody_schema::{ACTION_DIM, MotionFrame, NUM_KEY_BODIES};
use exbody_twin::config::WristMode;
use exbody_twin::{ControlInput, Controller, KeypointFk, RawState, Sensors, TwinConfig};
use serde::{Deserialize, Serialize};

use crate::assets;
use crate::fidelity::{MujocoSim, RapierSim, Sim};
use crate::session::load_model;

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The policy manifest (TOML) of a reference-tracking policy.
    pub policy: PathBuf,
    /// Motion files or folders (searched for importable files: .amc, .bvh, DeepMimic .txt,
    /// .npz, .csv, .exmotion).
    #[arg(required_unless_present = "report_from")]
    pub clips: Vec<PathBuf>,
    /// Do not run: make the tables (and the plot) again from a JSON report an earlier
    /// `--json` wrote.
    #[arg(long)]
    pub report_from: Option<PathBuf>,
    /// Loops (episodes) per clip.
    #[arg(long, default_value_t = 10)]
    pub loops: usize,
    /// Simulators: twin, mujoco (comma separated).
    #[arg(long, default_value = "twin,mujoco", value_delimiter = ',')]
    pub sims: Vec<String>,
    /// Parallel workers (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Clips longer than this are cut (seconds; default: whole clips).
    #[arg(long)]
    pub max_clip_secs: Option<f64>,
    /// Write the results (every clip, every simulator) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the summary tables into this markdown file (e.g. policies/TRACKING.md).
    #[arg(long)]
    pub write: Option<PathBuf>,
    /// Write the per-clip error CDF plot (PNG; made by policies/tools/tracking_plot.py).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Record the first loop of the first clip in the twin, tick by tick (states, reference,
    /// last action, observation) as JSON lines, for an independent check of the observation.
    #[arg(long)]
    pub trace_obs: Option<PathBuf>,
    /// Ticks of the trace (default 200).
    #[arg(long, default_value_t = 200)]
    pub trace_ticks: usize,
    #[command(flatten)]
    pub twin: crate::cli::TwinArgs,
    #[command(flatten)]
    pub mujoco: crate::cli::MujocoArgs,
    /// Folder of the retargeting cache.
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Category of a clip from its label (walk, dance, ...); `--category-from dir` uses the
    /// parent folder name.
    #[arg(long, default_value = "label")]
    pub category_from: String,
}

/// Key bodies of the upper body ([`exbody_schema::KEY_BODIES`] indices).
pub const UPPER_KEY_BODIES: [usize; 6] = [3, 4, 5, 9, 10, 11];
pub const LOWER_KEY_BODIES: [usize; 6] = [0, 1, 2, 6, 7, 8];

/// One clip in one simulator, every loop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClipResult {
    pub clip: String,
    pub file: String,
    pub category: String,
    pub sim: String,
    pub clip_secs: f64,
    pub loops: usize,
    /// Time of the fall in each loop that fell (seconds into the loop).
    pub falls_at_secs: Vec<f64>,
    pub errors: ErrorSums,
    /// The loop's mean errors, one per loop.
    pub loop_means: Vec<StepErrors>,
    /// What the reference asked for before the first fall ([`crate::feasibility`]), when
    /// a loop fell and the clip could be checked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_at_fall: Option<String>,
    /// Loops in which the twin's fall rule tripped while the reference itself was as low or as
    /// tilted (a deep squat, a bow): not counted as falls ([`fall_check`]). Older reports did
    /// not count them: `None`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_low_loops: Option<usize>,
}

pub use exbody_twin::sensors::{FALL_HEIGHT_MARGIN_M, FALL_TILT_MARGIN_RAD, fall_check};

/// A seeded ±`amp` perturbation (xorshift: no dependency, the same on every machine).
fn perturbation(seed: u64, amp: f64) -> [f64; ACTION_DIM] {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut out = [0.0; ACTION_DIM];
    for v in &mut out {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *v = amp * (2.0 * ((x >> 11) as f64 / (1u64 << 53) as f64) - 1.0);
    }
    out
}

/// A trace line: what the policy saw and was given at one tick.
#[derive(Serialize)]
struct TraceLine<'a> {
    tick: u64,
    sensors: TraceSensors,
    reference: &'a MotionFrame,
    last_action: Vec<f32>,
    obs: Vec<f32>,
}

#[derive(Serialize)]
struct TraceSensors {
    base_quat_wxyz: [f64; 4],
    base_ang_vel_radps: [f64; 3],
    roll_pitch_yaw_rad: [f64; 3],
    joint_pos_rad: Vec<f64>,
    joint_vel_radps: Vec<f64>,
    wrist_pos_rad: Option<Vec<f64>>,
    wrist_vel_radps: Option<Vec<f64>>,
}

/// Runs every loop of one clip in `sim`. `trace`: write the first loop tick by tick.
#[allow(clippy::too_many_arguments)]
pub fn run_clip(
    sim: &mut dyn Sim,
    policy: &mut exbody_policy::OnnxPolicy,
    player: &ClipPlayer,
    fk: &KeypointFk,
    config: &TwinConfig,
    loops: usize,
    mut trace: Option<(&mut dyn std::io::Write, usize)>,
    mut on_loop: impl FnMut(),
) -> Result<ClipRun> {
    let hz = config.control_hz();
    let dt = 1.0 / hz;
    let ticks = (player.pass_secs() * hz).floor() as u64;
    // The reference of every tick and its key bodies, once for all loops (the perturbation
    // changes the start, not the reference).
    let frames: Vec<MotionFrame> = (0..=ticks).map(|t| player.frame("eval", t, t as f64 * dt)).collect();
    let ref_keys: Vec<[f64; 3 * NUM_KEY_BODIES]> = frames.iter().map(|f| reference_keypoints(f, fk, config)).collect();
    let mut falls = Vec::new();
    let mut total = ErrorSums::default();
    let mut per_loop = Vec::new();
    let mut reference_low_loops = 0;
    for k in 0..loops {
        let mut low_by_reference = false;
        let first = &frames[0];
        let mut q0 = [0.0; ACTION_DIM];
        q0.copy_from_slice(&first.joint_pos_rad[..ACTION_DIM]);
        if k > 0 {
            for (q, p) in q0.iter_mut().zip(perturbation(k as u64, 0.02)) {
                *q += p;
            }
        }
        policy.reset();
        let mut s = sim.reset(&q0, &policy.gains(), policy.wrist_command().as_ref())?;
        let mut sums = ErrorSums::default();
        for tick in 0..ticks {
            let f = &frames[tick as usize];
            let previous_action = if trace.is_some() { policy.last_action().to_vec() } else { Vec::new() };
            let targets = policy.act(&ControlInput { sensors: &s, reference: Some(f), velocity_cmd: [0.0; 3], base_height_cmd: None });
            if let Some((w, n)) = trace.as_mut()
                && k == 0
                && (tick as usize) < *n
            {
                let line = TraceLine {
                    tick,
                    sensors: TraceSensors {
                        base_quat_wxyz: s.base_quat_wxyz,
                        base_ang_vel_radps: s.base_ang_vel_radps,
                        roll_pitch_yaw_rad: s.roll_pitch_yaw_rad,
                        joint_pos_rad: s.joint_pos_rad.to_vec(),
                        joint_vel_radps: s.joint_vel_radps.to_vec(),
                        wrist_pos_rad: s.wrists.map(|w| w.pos_rad.to_vec()),
                        wrist_vel_radps: s.wrists.map(|w| w.vel_radps.to_vec()),
                    },
                    reference: f,
                    last_action: previous_action,
                    obs: policy.last_observation().to_vec(),
                };
                serde_json::to_writer(&mut *w, &line)?;
                writeln!(w)?;
            }
            let wrists = policy.wrist_command();
            s = sim.step(&targets, wrists.as_ref())?;
            let next = tick as usize + 1;
            let check = fall_check(&s, Some(&frames[next]), config);
            low_by_reference |= check.asked;
            if check.fell {
                falls.push((tick + 1) as f64 * dt);
                break;
            }
            sums.add(&errors_against(&s, &frames[next], &ref_keys[next], fk));
        }
        per_loop.push(sums.mean());
        total.merge(&sums);
        reference_low_loops += usize::from(low_by_reference);
        on_loop();
    }
    Ok(ClipRun { falls, errors: total, loop_means: per_loop, reference_low_loops })
}

/// What [`run_clip`] measured.
pub struct ClipRun {
    /// Time of each loop's fall (seconds into the loop), for the loops that fell.
    pub falls: Vec<f64>,
    pub errors: ErrorSums,
    pub loop_means: Vec<StepErrors>,
    /// Loops in which the fall rule tripped as the reference asked ([`fall_check`]).
    pub reference_low_loops: usize,
}

/// Every importable motion file under `paths` (folders searched recursively), sorted.
pub fn collect_clips(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn importable(p: &Path) -> bool {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "amc" | "bvh" | "npz" | "exmotion" => true,
            "csv" => name != "clips.csv",
            // DeepMimic motions, not their character file or licenses.
            "txt" => name.starts_with("humanoid3d_"),
            _ => false,
        }
    }
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
            let p = e?.path();
            if p.is_dir() {
                walk(&p, out)?;
            } else if importable(&p) {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found = Vec::new();
            walk(p, &mut found)?;
            found.sort();
            out.extend(found);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            bail!("{}: no such file or folder", p.display());
        }
    }
    if out.is_empty() {
        bail!("no motion files found in {:?}", paths);
    }
    Ok(out)
}

fn category_of(track: &ClipTrack, file: &Path, how: &str) -> String {
    let dir = file.parent().and_then(|d| d.file_name()).and_then(|n| n.to_str()).unwrap_or("").to_owned();
    match how {
        "dir" => dir,
        _ => {
            let label = track.label.clone().unwrap_or_else(|| "other".into());
            // DeepMimic clips are labelled by their file names; prefix the data set.
            if file.to_string_lossy().contains("deepmimic") {
                format!("deepmimic/{label}")
            } else if file.extension().is_some_and(|e| e == "csv" || e == "npz") {
                format!("g1/{label}")
            } else {
                format!("cmu/{label}")
            }
        }
    }
}

/// A line above the progress bar, or on stderr when there is none (not a terminal).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

struct Job {
    clip: usize,
    sim: String,
}

pub fn eval(args: &EvalArgs) -> Result<()> {
    if let Some(path) = &args.report_from {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let report: EvalReport = serde_json::from_str(&text).with_context(|| format!("{}: not an eval report", path.display()))?;
        return write_outputs(args, &report, Some(path));
    }
    anyhow::ensure!(args.loops >= 1, "--loops must be at least 1");
    for s in &args.sims {
        anyhow::ensure!(s == "twin" || s == "mujoco", "unknown simulator `{s}` (twin, mujoco)");
    }
    let mut policy = assets::load_policy(&args.policy)?;
    let manifest = policy.manifest().clone();
    // A 29-DoF policy that drives its wrists runs on a twin that simulates them.
    // A policy that acts on the wrists (29-DoF, 27-DoF) runs on a twin that simulates them.
    let wrists = manifest.joints.iter().any(|j| exbody_schema::G1_WRIST_JOINTS.contains(&j.name.as_str())).then_some(WristMode::Pd);
    let cfg = crate::session::with_wrists(args.twin.config()?, wrists)?;
    crate::session::check_rate(&manifest, &cfg)?;
    let (model, _, _) = load_model(&cfg, args.twin.urdf())?;
    // A teacher (keybody_diff) sees the robot's key bodies, from the same FK as in `serve`.
    crate::session::wire_keypoints(&mut policy, &model, &cfg)?;
    let rmodel = crate::motion_cli::robot_model(args.twin.urdf())?;
    let cache = args.cache_dir.clone().unwrap_or_else(crate::motion_cli::default_cache_dir);
    let files = collect_clips(&args.clips)?;

    eprintln!("[eval] {}: loading {} clips (retargeted through the cache {})", manifest.name, files.len(), cache.display());
    let bar = crate::cli::progress_bar(files.len() as u64, "clips loaded");
    let mut clips: Vec<(PathBuf, ClipPlayer, String)> = Vec::new();
    let mut skipped: Vec<(String, String)> = Vec::new();
    for f in &files {
        bar.set_message(f.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default());
        let loaded = crate::motion_cli::load_track(f, &rmodel, &cache).and_then(|mut t| {
            if let Some(max) = args.max_clip_secs {
                t.truncate((max * t.fps).floor() as usize + 1);
            }
            let cat = category_of(&t, f, &args.category_from);
            let p = ClipPlayer::new(t, PlayOptions { looping: false, ..Default::default() }).map_err(anyhow::Error::msg)?;
            Ok((p, cat))
        });
        match loaded {
            Ok((p, cat)) => clips.push((f.clone(), p, cat)),
            Err(e) => {
                say(&bar, format!("[eval] skipped {}: {e:#}", f.display()));
                skipped.push((f.display().to_string(), format!("{e:#}")));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    anyhow::ensure!(!clips.is_empty(), "no clip could be loaded");

    if let Some(path) = &args.trace_obs {
        let mut sim = RapierSim::new(Arc::clone(&model), cfg.clone());
        let fk = KeypointFk::new(Arc::clone(&model))?;
        let mut p = policy.clone_policy();
        let mut file = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
        run_clip(&mut sim, &mut p, &clips[0].1, &fk, &cfg, 1, Some((&mut file, args.trace_ticks)), || {})?;
        file.flush()?;
        eprintln!("[eval] wrote the observation trace of {} to {}", clips[0].0.display(), path.display());
    }

    let jobs: Vec<Job> =
        args.sims.iter().flat_map(|s| (0..clips.len()).map(move |c| Job { clip: c, sim: s.clone() })).collect();
    let total_loops = (jobs.len() * args.loops) as u64;
    let bar = crate::cli::progress_bar(total_loops, "loops");
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<ClipResult>> = Mutex::new(Vec::new());
    let started = std::time::Instant::now();
    let workers = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let python = args.mujoco.python();
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    // The policy is not shared between threads: each worker gets its own copy.
    let copies: Vec<exbody_policy::OnnxPolicy> = (0..workers.min(jobs.len())).map(|_| policy.clone_policy()).collect();
    std::thread::scope(|scope| {
        for mut policy in copies {
            let (model, jobs, clips, next, results, failure, bar, cfg, python) =
                (&model, &jobs, &clips, &next, &results, &failure, &bar, &cfg, &python);
            scope.spawn(move || {
                let mut work = || -> Result<()> {
                    let fk = KeypointFk::new(Arc::clone(model))?;
                    let policy = &mut policy;
                    let mut twin: Option<RapierSim> = None;
                    let mut mujoco: Option<MujocoSim> = None;
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { return Ok(()) };
                        let (file, player, category) = &clips[job.clip];
                        let sim: &mut dyn Sim = if job.sim == "twin" {
                            twin.get_or_insert_with(|| RapierSim::new(Arc::clone(model), cfg.clone()))
                        } else {
                            if mujoco.is_none() {
                                mujoco = Some(MujocoSim::spawn(python, Some("implicitfast"), cfg.clone())?);
                            }
                            mujoco.as_mut().context("mujoco")?
                        };
                        let ClipRun { falls, errors, loop_means, reference_low_loops } =
                            run_clip(sim, policy, player, &fk, cfg, args.loops, None, || bar.inc(1))?;
                        if !falls.is_empty() {
                            say(bar, format!(
                                "[eval] {} ({}): {} of {} loops fell (first at {:.1} s)",
                                player.track().name,
                                job.sim,
                                falls.len(),
                                args.loops,
                                falls[0]
                            ));
                        }
                        results.lock().unwrap_or_else(|p| p.into_inner()).push(ClipResult {
                            clip: player.track().name.clone(),
                            file: file.display().to_string(),
                            category: category.clone(),
                            sim: job.sim.clone(),
                            clip_secs: player.pass_secs(),
                            loops: args.loops,
                            falls_at_secs: falls,
                            reference_at_fall: None,
                            reference_low_loops: Some(reference_low_loops),
                            errors,
                            loop_means,
                        });
                    }
                };
                if let Err(e) = work() {
                    next.store(usize::MAX / 2, Ordering::Relaxed);
                    *failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                }
            });
        }
    });
    bar.finish_and_clear();
    if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e.context("eval worker failed"));
    }
    let mut results = results.into_inner().unwrap_or_else(|p| p.into_inner());
    results.sort_by(|a, b| (&a.category, &a.clip, &a.sim).cmp(&(&b.category, &b.clip, &b.sim)));

    let command = format!(
        "exbody eval {} {} --loops {}{}",
        args.policy.display(),
        args.clips.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "),
        args.loops,
        args.max_clip_secs.map(|s| format!(" --max-clip-secs {s}")).unwrap_or_default()
    );
    let report = EvalReport { policy: manifest.name.clone(), command, host: crate::session::host_description(), results, skipped, wall_secs: Some(started.elapsed().as_secs_f64()) };
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", p.display()))?;
        eprintln!("[eval] wrote {}", p.display());
    }
    write_outputs(args, &report, args.json.as_deref())
}

/// The markdown tables (printed, and into `--write`) and the plot, from the report alone.
/// Fills in [`ClipResult::reference_at_fall`] for every result with a fall that lacks it: the
/// clip is loaded again (through the cache) and its reference checked before the first fall.
/// A clip that cannot be loaded keeps none (the table says so).
fn attribute_falls(args: &EvalArgs, report: &mut EvalReport) -> Result<()> {
    let todo: Vec<usize> = (0..report.results.len())
        .filter(|i| !report.results[*i].falls_at_secs.is_empty() && report.results[*i].reference_at_fall.is_none())
        .collect();
    if todo.is_empty() {
        return Ok(());
    }
    let cfg = args.twin.config()?;
    let (model, _, _) = load_model(&cfg, args.twin.urdf())?;
    let bodies = crate::feasibility::Bodies::of(&model)?;
    let rmodel = crate::motion_cli::robot_model(args.twin.urdf())?;
    let cache = args.cache_dir.clone().unwrap_or_else(crate::motion_cli::default_cache_dir);
    let mut checked: std::collections::HashMap<String, Option<(f64, Vec<crate::feasibility::FrameCheck>)>> = Default::default();
    for i in todo {
        let file = report.results[i].file.clone();
        let entry = checked.entry(file.clone()).or_insert_with(|| {
            match crate::motion_cli::load_track(Path::new(&file), &rmodel, &cache) {
                Ok(t) => Some((t.fps, crate::feasibility::check_track(&model, &bodies, &t))),
                Err(e) => {
                    eprintln!("[eval] cannot check the reference of {file}: {e:#}");
                    None
                }
            }
        });
        if let Some((fps, checks)) = entry {
            let first = report.results[i].falls_at_secs.iter().copied().fold(f64::INFINITY, f64::min);
            report.results[i].reference_at_fall = Some(crate::feasibility::verdict(checks, *fps, first).describe());
        }
    }
    Ok(())
}

fn write_outputs(args: &EvalArgs, report: &EvalReport, json: Option<&Path>) -> Result<()> {
    let python = args.mujoco.python();
    let mut report = report.clone();
    attribute_falls(args, &mut report)?;
    // The JSON keeps the attributions (with --report-from: written only where --json asks).
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", p.display()))?;
    }
    let report = &report;
    let md = report.markdown();
    print!("{md}");
    if let Some(p) = &args.write {
        crate::fidelity::write_section(p, &report.policy, &md)?;
        eprintln!("[eval] wrote the `{}` section of {}", report.policy, p.display());
    }
    if let Some(png) = &args.plot {
        let json = match json {
            Some(p) => p.to_path_buf(),
            None => {
                let p = std::env::temp_dir().join(format!("exbody-eval-{}.json", std::process::id()));
                std::fs::write(&p, serde_json::to_string(&report)?)?;
                p
            }
        };
        let status = std::process::Command::new(&python)
            .arg(assets::repo_file("policies/tools/tracking_plot.py"))
            .arg(&json)
            .arg(png)
            .status()
            .with_context(|| format!("running {} policies/tools/tracking_plot.py", python.display()))?;
        anyhow::ensure!(status.success(), "the plot script failed");
        eprintln!("[eval] wrote {}", png.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A "simulator" that puts the robot exactly on the clip's next frame (plus a constant
    /// joint offset): the eval must report zero errors, or exactly that offset as MPJPE.
    struct Oracle {
        player: ClipPlayer,
        config: TwinConfig,
        tick: u64,
        offset_rad: f64,
    }

    impl Oracle {
        fn state(&self) -> Sensors {
            let mut f = self.player.frame("oracle", self.tick, self.tick as f64 / self.config.control_hz());
            for q in &mut f.joint_pos_rad {
                *q += self.offset_rad;
            }
            let mut s = reference_sensors(&f, &self.config);
            // The reference velocity (heading frame) back in the world frame.
            let v = f.root_lin_vel_mps.unwrap_or_default();
            let (sn, c) = exbody_twin::kinematics::heading_yaw(
                &nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(
                    f.root_quat_wxyz[0],
                    f.root_quat_wxyz[1],
                    f.root_quat_wxyz[2],
                    f.root_quat_wxyz[3],
                )),
            )
            .sin_cos();
            s.base_lin_vel_mps = [c * v[0] - sn * v[1], sn * v[0] + c * v[1], 0.0];
            s
        }
    }

    impl Sim for Oracle {
        fn label(&self) -> String {
            "oracle".into()
        }
        fn reset(&mut self, _q: &[f64; ACTION_DIM], _g: &exbody_twin::Gains, _w: Option<&exbody_twin::WristCommand>) -> Result<Sensors> {
            self.tick = 0;
            Ok(self.state())
        }
        fn step(&mut self, _t: &[f64; ACTION_DIM], _w: Option<&exbody_twin::WristCommand>) -> Result<Sensors> {
            self.tick += 1;
            Ok(self.state())
        }
    }

    /// A turning walk with moving joints, 2 s at 50 fps.
    fn clip() -> ClipPlayer {
        let n = 101;
        let track = ClipTrack {
            name: "turn".into(),
            label: Some("walk".into()),
            fps: 50.0,
            root_pos_m: (0..n).map(|i| [0.02 * i as f64, 0.005 * i as f64, 0.76]).collect(),
            root_rot: (0..n).map(|i| nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.05, 0.01 * i as f64)).collect(),
            joint_pos_rad: (0..n).map(|i| std::array::from_fn(|k| 0.3 * ((i + k) as f64 * 0.05).sin())).collect(),
            wrist_pos_rad: None,
            keypoints_m: None,
            contacts: None,
        };
        ClipPlayer::new(track, PlayOptions { looping: false, ..Default::default() }).expect("player")
    }

    fn oracle_run(offset_rad: f64) -> Option<StepErrors> {
        let config = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
        let Ok((model, _, _)) = load_model(&config, None) else {
            assert!(std::env::var("EXBODY_REQUIRE_SHARED").as_deref() != Ok("1"), "no G1 description");
            eprintln!("SKIP: the G1 description is not installed (./dev setup)");
            if let Some(log) = std::env::var_os("EXBODY_SKIP_LOG")
                && let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(log)
            {
                let _ = f.write_all(format!("exbody {}\tthe G1 description is not installed (./dev setup)\n", std::thread::current().name().unwrap_or("?")).as_bytes()); // one write: tests run in parallel
            }
            return None;
        };
        let fk = KeypointFk::new(model).expect("fk");
        let mut sim = Oracle { player: clip(), config: config.clone(), tick: 0, offset_rad };
        let manifest = crate::assets::repo_file("policies/exbody2_student.toml");
        let mut policy = crate::assets::load_policy(&manifest).expect("policy");
        let ClipRun { falls, errors: sums, loop_means: per_loop, .. } =
            run_clip(&mut sim, &mut policy, &clip(), &fk, &config, 2, None, || {}).expect("run");
        assert!(falls.is_empty());
        assert_eq!(per_loop.len(), 2);
        assert_eq!(sums.steps, 2 * 100, "every step of both loops is counted (2 s at 50 Hz)");
        Some(sums.mean())
    }

    #[test]
    fn a_reference_equal_to_the_robot_state_scores_zero() {
        let Some(e) = oracle_run(0.0) else { return };
        for (what, v) in [("E_vel", e.vel_mps), ("MPKPE", e.mpkpe_m()), ("MPJPE", e.mpjpe_rad())] {
            assert!(v.abs() < 1e-9, "{what} = {v} against the robot's own states");
        }
    }

    #[test]
    fn a_constant_joint_offset_scores_exactly_that_mpjpe() {
        let Some(e) = oracle_run(0.1) else { return };
        assert!((e.mpjpe_upper_rad - 0.1).abs() < 1e-9 && (e.mpjpe_lower_rad - 0.1).abs() < 1e-9, "{e:?}");
        assert!((e.mpjpe_rad() - 0.1).abs() < 1e-9);
        // The key bodies move too (a 0.1 rad offset on every joint): centimetres, not zero.
        assert!(e.mpkpe_m() > 0.01 && e.mpkpe_m() < 0.3, "MPKPE {}", e.mpkpe_m());
        assert!(e.vel_mps < 1e-9, "the root did not move differently: {}", e.vel_mps);
    }

    /// The fall rule against the reference: low or tilted as the reference asks is no fall;
    /// lower or more tilted than it by more than the margins is; a standing reference makes
    /// every trip a fall.
    #[test]
    fn a_squat_the_reference_asks_for_is_not_a_fall() {
        let config = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
        let h = config.sim.fallen_height_m;
        let tilt_quat = |a: f64| [(a / 2.0).cos(), (a / 2.0).sin(), 0.0, 0.0];
        let state = |height: f64, tilt: f64| {
            let raw = RawState {
                sim_time_secs: 0.0,
                base_pos_m: [0.0, 0.0, height],
                base_quat_wxyz: tilt_quat(tilt),
                base_lin_vel_world_mps: [0.0; 3],
                base_ang_vel_body_radps: [0.0; 3],
                joint_pos_rad: [0.0; ACTION_DIM],
                joint_vel_radps: [0.0; ACTION_DIM],
                joint_torque_nm: [0.0; ACTION_DIM],
                foot_contact: [true; 2],
                wrists: None,
            };
            Sensors::from_state(&raw, &config)
        };
        let reference = |height: f64, tilt: f64| {
            let mut f = exbody_motion::BuiltinProgram::from_toml_with(
                exbody_motion::BUILTIN_MOTIONS_TOML, config.default_pose(), config.sim.spawn_height_m, false)
            .expect("program")
            .frame("t", 0, 0.0);
            f.root_pos_m[2] = height;
            f.root_quat_wxyz = tilt_quat(tilt);
            f
        };
        let fc = |s: &Sensors, r: &MotionFrame, c: &TwinConfig| {
            let f = fall_check(s, Some(r), c);
            (f.fell, f.asked)
        };
        // Standing: no trip.
        assert_eq!(fc(&state(0.75, 0.0), &reference(0.75, 0.0), &config), (false, false));
        // Down to 0.40 m where the reference squats to 0.38 m: tripped, asked for, no fall.
        assert_eq!(fc(&state(h - 0.05, 0.1), &reference(h - 0.07, 0.1), &config), (false, true));
        // The same height while the reference stands, or squats 0.2 m less deep: a fall.
        assert_eq!(fc(&state(h - 0.05, 0.1), &reference(0.75, 0.0), &config), (true, false));
        assert_eq!(fc(&state(h - 0.05, 0.1), &reference(h - 0.05 + FALL_HEIGHT_MARGIN_M + 0.05, 0.1), &config), (true, false));
        // Tilted 1.2 rad: a fall under an upright reference, not under a bow of 1.0 rad.
        assert_eq!(fc(&state(0.6, 1.2), &reference(0.6, 0.0), &config), (true, false));
        assert_eq!(fc(&state(0.6, 1.2), &reference(0.6, 1.0), &config), (false, true));
        // Low as asked but tilted beyond the reference: a fall.
        assert_eq!(fc(&state(h - 0.05, 1.3), &reference(h - 0.05, 0.2), &config), (true, false));
        // A non-finite height is always a fall.
        assert_eq!(fc(&state(f64::NAN, 0.0), &reference(0.3, 0.0), &config), (true, false));
    }

    #[test]
    fn perturbations_are_small_seeded_and_differ() {
        let a = perturbation(1, 0.02);
        assert_eq!(a, perturbation(1, 0.02));
        assert_ne!(a, perturbation(2, 0.02));
        assert!(a.iter().all(|v| v.abs() <= 0.02));
    }

    #[test]
    fn groups_count_falls_and_survival() {
        let r = |falls: Vec<f64>| ClipResult {
            clip: "c".into(),
            file: "f".into(),
            category: "walk".into(),
            sim: "twin".into(),
            clip_secs: 3.0,
            loops: 10,
            falls_at_secs: falls,
            reference_at_fall: None,
            reference_low_loops: Some(0),
            errors: ErrorSums::default(),
            loop_means: vec![],
        };
        let rs = [r(vec![]), r(vec![1.0, 2.0])];
        let g = Group::of(rs.iter());
        assert_eq!((g.clips, g.loops, g.falls), (2, 20, 2));
        assert!((g.survival() - 0.9).abs() < 1e-12);
        assert_eq!(g.mean_fall_secs, Some(1.5));
    }
}
