//! `exbody replay`: recorded inputs drive the same real-time loop
//! (a replay source on a simulated or real clock), the states are compared with the recorded
//! ones, and counterfactual replays (another controller or twin config) get a diff report.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use clap::Args;
use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;
use exbody_schema::{ACTION_DIM, Control, ControlCommand, ReplayStatus, TwinState, decode};
use zenoh::Wait;
use exbody_twin::{Twin, TwinConfig};

use crate::bus::{self, SessionMeta, SharedInfo};
use crate::cli::ZenohArgs;
use exbody_schema::keys::Keys;
use crate::recording::{self, Recording, ReplayInputs};
use crate::rt::{Inputs, RtLoop, SinkQueue};
use crate::session::{self, controllers, load_model};
use crate::viewer::{self, ViewerOptions};

mod bench;
mod scrubber;

pub use crate::recordings_cli::{RecordingsCommand, recordings};
pub use bench::bench_seeks;
pub use scrubber::{CHECKPOINT_EVERY, MAX_CHECKPOINTS, SEEK_BEAT, Scrubber};

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// The `.exrec` recording.
    pub recording: PathBuf,
    /// As fast as possible (default: real time).
    #[arg(long)]
    pub fast: bool,
    /// Serve the browser viewer while replaying (real time makes sense with it).
    #[arg(long)]
    pub viewer: bool,
    #[arg(long, default_value_t = 9090)]
    pub web_port: u16,
    #[arg(long, default_value_t = 9876)]
    pub grpc_port: u16,
    /// Counterfactual: run this controller instead of the recorded ones.
    #[arg(long)]
    pub controller: Option<String>,
    /// Counterfactual branch: replay as recorded up to this tick, then switch to --controller
    /// (the same twin state and inputs, another controller from there on).
    #[arg(long, value_name = "TICK", requires = "controller")]
    pub from_tick: Option<u64>,
    /// Counterfactual: use this twin config instead of the recorded one.
    #[arg(long)]
    pub twin_config: Option<PathBuf>,
    /// Publish the replayed twin states on zenoh (`<prefix>/twin/state`, session info), so
    /// browser viewers (the viser app) can watch the replay. Uses the shared zenoh flags.
    #[arg(long)]
    pub publish: bool,
    /// With --publish: at the end, hold the last state (paused) for viewers to seek, instead
    /// of ending the replay.
    #[arg(long)]
    pub hold: bool,
    /// With --publish: start paused at the first tick (a viewer plays or seeks).
    #[arg(long)]
    pub paused: bool,
    /// Write the comparison report (markdown) here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    #[arg(long)]
    pub g1_urdf: Option<PathBuf>,
    /// Benchmark instead of replaying: N seeks to ticks spread over the recording, with the
    /// scrubber's checkpoints and without them (a seek back then replays from the start).
    #[arg(long, value_name = "N")]
    pub bench_seeks: Option<usize>,
}

/// How a replay compared with its recording.
#[derive(Debug, Clone)]
pub struct ReplayOutcome {
    pub ticks: usize,
    /// First tick whose state differs (exact comparison), if any.
    pub first_divergence: Option<(u64, String)>,
    pub recorded: RunStats,
    pub replayed: RunStats,
    /// A branch (`--from-tick`): the tick, and the recorded and replayed statistics from it on.
    pub after_branch: Option<(u64, RunStats, RunStats)>,
}

#[derive(Debug, Clone, Default)]
pub struct RunStats {
    pub falls: u64,
    /// Mean |reference − actual| joint error (rad): all, upper body, lower body.
    pub mpjpe_rad: [f64; 3],
    pub mean_base_height_m: f64,
}

fn stats(states: &[TwinState]) -> RunStats {
    let mut sums = [0.0; 3];
    let mut counts = [0usize; 3];
    let mut falls = 0;
    let mut was_fallen = false;
    let mut height = 0.0;
    for s in states {
        for j in 0..ACTION_DIM.min(s.joint_pos_rad.len()) {
            let e = (s.ref_joint_pos_rad[j] - s.joint_pos_rad[j]).abs();
            let group = if j < 12 { 2 } else { 1 };
            sums[0] += e;
            counts[0] += 1;
            sums[group] += e;
            counts[group] += 1;
        }
        if s.fallen && !was_fallen {
            falls += 1;
        }
        was_fallen = s.fallen;
        height += s.base_pos_m[2];
    }
    let mean = |i: usize| if counts[i] > 0 { sums[i] / counts[i] as f64 } else { 0.0 };
    RunStats { falls, mpjpe_rad: [mean(0), mean(1), mean(2)], mean_base_height_m: height / states.len().max(1) as f64 }
}

/// The first field that differs between two states, bit for bit (every field of the state).
fn first_difference(a: &TwinState, b: &TwinState) -> Option<String> {
    let none: &[f64] = &[];
    let vecs: [(&str, &[f64], &[f64]); 11] = [
        ("sim_time_secs", std::slice::from_ref(&a.sim_time_secs), std::slice::from_ref(&b.sim_time_secs)),
        ("base_pos_m", &a.base_pos_m, &b.base_pos_m),
        ("base_quat_wxyz", &a.base_quat_wxyz, &b.base_quat_wxyz),
        ("base_lin_vel_mps", &a.base_lin_vel_mps, &b.base_lin_vel_mps),
        ("base_ang_vel_radps", &a.base_ang_vel_radps, &b.base_ang_vel_radps),
        ("joint_pos_rad", &a.joint_pos_rad, &b.joint_pos_rad),
        ("joint_vel_radps", &a.joint_vel_radps, &b.joint_vel_radps),
        ("joint_torque_nm", &a.joint_torque_nm, &b.joint_torque_nm),
        ("joint_target_rad", &a.joint_target_rad, &b.joint_target_rad),
        ("ref_joint_pos_rad", &a.ref_joint_pos_rad, &b.ref_joint_pos_rad),
        ("wrist_pos_rad", a.wrist_pos_rad.as_deref().unwrap_or(none), b.wrist_pos_rad.as_deref().unwrap_or(none)),
    ];
    for (name, x, y) in vecs {
        if x.len() != y.len() {
            return Some(format!("{name}: length {} vs {}", x.len(), y.len()));
        }
        if let Some(i) = x.iter().zip(y).position(|(p, q)| p.to_bits() != q.to_bits()) {
            return Some(format!("{name}[{i}]: recorded {} vs replayed {}", x[i], y[i]));
        }
    }
    if a.foot_contact != b.foot_contact || a.source != b.source || a.controller != b.controller || a.paused != b.paused || a.fallen != b.fallen {
        return Some(format!(
            "status: recorded {:?}/{}/{}/{}/{} vs replayed {:?}/{}/{}/{}/{}",
            a.foot_contact, a.source, a.controller, a.paused, a.fallen, b.foot_contact, b.source, b.controller, b.paused, b.fallen
        ));
    }
    if a.tick != b.tick {
        return Some(format!("tick: recorded {} vs replayed {}", a.tick, b.tick));
    }
    if a.label != b.label || a.reference_mode != b.reference_mode {
        return Some(format!(
            "reference: recorded {:?}/{:?} vs replayed {:?}/{:?}",
            a.label, a.reference_mode, b.label, b.reference_mode
        ));
    }
    // Not compared: `rejected_msgs` counts payloads the bus refused; a replay has no bus and
    // takes the count from the recording (an input, equal by construction).
    None
}

/// Replays a recording headless and compares (the core of `exbody replay`, used by tests).
pub fn replay_headless(rec: &Recording, twin_config: Option<TwinConfig>, controller: Option<&str>, urdf: Option<&Path>) -> Result<(ReplayOutcome, Vec<TwinState>)> {
    run_replay(rec, twin_config, controller, urdf, None, None, true, false, false, None)
}

/// [`replay_headless`] as a branch: as recorded up to `from_tick`, then `controller`.
pub fn replay_branch_headless(rec: &Recording, controller: &str, from_tick: u64) -> Result<(ReplayOutcome, Vec<TwinState>)> {
    run_replay(rec, None, Some(controller), None, None, None, true, false, false, Some(from_tick))
}

/// What every loop of one replay is built from: the recorded (or counterfactual) twin config,
/// the G1 model, the recorded policies.
pub struct ReplaySetup {
    pub config: TwinConfig,
    pub model: Arc<exbody_twin::G1Model>,
    pub mesh_dir: PathBuf,
    pub recorded_policies: Vec<PathBuf>,
    pub controller_names: Vec<String>,
    /// With a counterfactual controller: the tick it takes over at (0: from the start).
    pub switch_at: u64,
    /// The action recogniser the recording's selection ran, loaded once (shared by every
    /// loop the scrubber builds).
    pub recogniser: Option<exbody_policy::Recogniser>,
}

impl ReplaySetup {
    /// Loads what `rec` needs (another twin config for a counterfactual); warns when the model
    /// or a controller differs from the recorded one.
    pub fn new(rec: &Recording, twin_config: Option<TwinConfig>, urdf: Option<&Path>) -> Result<Self> {
        if rec.ticks.is_empty() {
            bail!("{}: the recording holds no ticks", rec.path.display());
        }
        let config = match twin_config {
            Some(c) => c,
            None => TwinConfig::from_toml(&rec.header.twin_config_toml).context("the recorded twin config")?,
        };
        let (model, mesh_dir, urdf_hash) = load_model(&config, urdf)?;
        if urdf_hash != rec.header.urdf_hash {
            tracing::warn!("the G1 description differs from the recording's ({} vs {}): states will differ", urdf_hash, rec.header.urdf_hash);
        }
        let recorded_policies: Vec<PathBuf> = rec.header.controllers.iter().filter_map(|c| c.manifest.as_ref().map(PathBuf::from)).collect();
        let (ctrls, _) = controllers(&config, &model, &recorded_policies)?;
        for (c, info) in ctrls.iter().zip(&rec.header.controllers) {
            if c.content_hash() != info.hash {
                tracing::warn!(controller = c.name(), "controller differs from the recorded one ({} vs {})", c.content_hash(), info.hash);
            }
        }
        let controller_names = ctrls.iter().map(|c| c.name().to_owned()).collect();
        let recogniser = crate::session::recorded_recogniser(&rec.header.loop_options)?;
        Ok(Self { config, model, mesh_dir, recorded_policies, controller_names, switch_at: 0, recogniser })
    }

    /// A scrubber over `rec` whose shown records go to `sinks` (`controller`: counterfactual).
    pub fn scrubber<'r>(&'r self, rec: &'r Recording, controller: Option<&'r str>, sinks: Vec<SinkQueue>) -> Result<Scrubber<'r>> {
        let build = move || -> Result<RtLoop> {
            let twin = Twin::new(Arc::clone(&self.model), self.config.clone())?;
            let (ctrls, _) = controllers(&self.config, &self.model, &self.recorded_policies)?;
            let mut inputs = ReplayInputs::new(rec);
            if let Some(name) = controller {
                // The counterfactual controller replaces the recorded policy choices (from the
                // branch tick on, where it is selected like a viewer would).
                inputs.drop_commands(self.switch_at, |c| matches!(c, ControlCommand::SelectPolicy { .. }));
                if self.switch_at > 0 {
                    inputs.add_control(self.switch_at, Control { sender: "counterfactual".into(), seq: 0, command: ControlCommand::SelectPolicy { name: name.into() } });
                }
            }
            let mut rt = RtLoop::new(twin, ctrls, &rec.header.initial_source, Box::new(inputs), sinks.clone())?;
            if let Some(r) = &self.recogniser {
                rt.set_recogniser(r.clone());
            }
            rt.set_options(rec.header.loop_options.clone())?;
            // The counterfactual controller (from the start), else the one the session started with.
            let first = if self.switch_at == 0 { controller } else { None };
            if let Some(name) = first.or(rec.header.initial_controller.as_deref()) {
                rt.select_controller(name)?;
            }
            Ok(rt)
        };
        Scrubber::new(rec, Box::new(build))
    }
}

/// Seconds a paused replay waits between re-sending its state (viewers stay connected).
const PAUSED_REFRESH: Duration = Duration::from_millis(100);

#[allow(clippy::too_many_arguments)]
fn run_replay(
    rec: &Recording,
    twin_config: Option<TwinConfig>,
    controller: Option<&str>,
    urdf: Option<&Path>,
    viewer: Option<&ViewerOptions>,
    publish: Option<&ZenohArgs>,
    fast: bool,
    hold: bool,
    start_paused: bool,
    from_tick: Option<u64>,
) -> Result<(ReplayOutcome, Vec<TwinState>)> {
    let mut setup = ReplaySetup::new(rec, twin_config, urdf)?;
    if let Some(name) = controller {
        if !setup.controller_names.iter().any(|n| n == name) {
            bail!("unknown controller `{name}` (this recording offers: {})", setup.controller_names.join(", "));
        }
    }
    setup.switch_at = from_tick.unwrap_or(0);
    let (model, mesh_dir) = (Arc::clone(&setup.model), setup.mesh_dir.clone());
    let control_hz = setup.config.control_hz();
    let controller_names = setup.controller_names.clone();
    let mut sinks = Vec::new();
    let mut logger = None;
    let viewer_handle = match viewer {
        Some(v) => {
            let tmp = std::env::temp_dir().join(format!("exbody-replay-{}.rrd", std::process::id()));
            let vw = viewer::open(&format!("replay-{}", rec.header.session_id), &tmp, viewer::RrdFile::Streamed, Some(v), || viewer::static_scene_bytes(&model, &mesh_dir))?;
            vw.log_static_scene(&model, &mesh_dir)?;
            let q = SinkQueue::new("rerun", 256);
            logger = Some(viewer::spawn_logger(vw.streams().into_iter().cloned().collect(), Arc::clone(&model), control_hz, q.receiver(), None)?);
            sinks.push(q);
            if let Some(url) = &vw.url {
                println!("  browser viewer: {url}");
            }
            Some(vw)
        }
        None => None,
    };
    let dynamic = SharedInfo::default();
    let mut publisher = None;
    let mut control_rx = None;
    let mut control_sub = None;
    let zsession = match publish {
        Some(z) => {
            let session = bus::open_session(z.to_config()?)?;
            let keys = Keys::new(z.prefix.clone());
            let meta = SessionMeta {
                session_id: format!("replay-{}", rec.header.session_id),
                started_unix_secs: session::unix_now_secs(),
                controllers: controller_names.clone(),
                control_hz: rec.header.control_hz,
                physics_hz: rec.header.physics_hz,
                recording_path: Some(rec.path.display().to_string()),
                viewer_url: None,
                dynamic: Arc::clone(&dynamic),
            };
            let q = SinkQueue::new("zenoh", 64);
            publisher = Some(bus::spawn_publisher(session.clone(), keys.clone(), meta, Arc::new(Inputs::default()), Arc::clone(&model), q.receiver())?);
            sinks.push(q);
            // Viewers scrub the replay through the same control key as a live session.
            let (tx, rx) = crossbeam_channel::bounded::<Control>(256);
            let key = keys.control();
            control_sub = Some(
                session
                    .declare_subscriber(key.as_str())
                    .callback(move |sample| match decode::<Control>(&sample.payload().to_bytes()) {
                        Ok(c) => {
                            if tx.try_send(c).is_err() {
                                tracing::warn!("replay control queue full: request dropped");
                            }
                        }
                        Err(e) => tracing::warn!("refused control payload: {e}"),
                    })
                    .wait()
                    .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?,
            );
            control_rx = Some(rx);
            println!("  publishing on {}", keys.twin_state());
            if !fast {
                println!("  controls on {}: pause, resume, seek, set_speed", keys.control());
            }
            Some(session)
        }
        None => None,
    };
    let mut sc = setup.scrubber(rec, controller, sinks)?;
    let stop = Arc::new(AtomicBool::new(false));
    if !fast {
        let s = Arc::clone(&stop);
        // A second handler install fails in tests that replay twice; Ctrl-C then just kills.
        let _ = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed));
    }
    // A clip: step to its start unseen, then play.
    let first_tick = sc.first_tick();
    while sc.rt.tick() < first_tick && sc.step(false) {}
    if fast {
        let bar = crate::cli::progress_bar(sc.total_ticks(), "ticks");
        bar.set_position(sc.rt.tick());
        while !stop.load(Ordering::Relaxed) && sc.step(true) {
            bar.inc(1);
        }
        bar.finish_and_clear();
    } else {
        let start_paused = start_paused && control_rx.is_some();
        play_real_time(&mut sc, control_rx.as_ref(), &dynamic, &stop, rec.header.control_hz, hold, start_paused)?;
    }
    let (rebuilds, restores) = (sc.rebuilds(), sc.restores());
    let (replayed, first_divergence) = sc.finish();
    drop(control_sub);
    if let Some(l) = logger {
        let _ = l.join();
    }
    if let Some(p) = publisher {
        let _ = p.join();
    }
    drop(zsession);
    drop(viewer_handle);
    if rebuilds > 0 {
        tracing::info!(rebuilds, "replayed from the start for backward seeks");
    }
    if restores > 0 {
        tracing::info!(restores, "seeks started from checkpoints");
    }
    let recorded: Vec<TwinState> = rec.ticks.iter().map(|t| t.state.clone()).collect();
    let first_divergence = first_divergence
        .or_else(|| (recorded.len() != replayed.len()).then(|| (replayed.len() as u64, format!("{} ticks recorded, {} replayed", recorded.len(), replayed.len()))));
    let after_branch = from_tick.map(|n| {
        let from = |v: &[TwinState]| stats(&v[(n as usize).min(v.len())..]);
        (n, from(&recorded), from(&replayed))
    });
    let outcome = ReplayOutcome { ticks: replayed.len(), first_divergence, recorded: stats(&recorded), replayed: stats(&replayed), after_branch };
    Ok((outcome, replayed))
}

/// The replay's state for `SessionInfo.replay`, and a nudge for the publisher.
fn set_status(dynamic: &SharedInfo, sc: &Scrubber<'_>, speed: f64, paused: bool, changed: bool) {
    let tick = sc.shown_tick().unwrap_or(sc.first_tick());
    write_status(dynamic, ReplayStatus { tick, first_tick: sc.first_tick(), total_ticks: sc.total_ticks(), speed, paused, seeking_to: None }, changed);
}

fn write_status(dynamic: &SharedInfo, status: ReplayStatus, changed: bool) {
    let mut d = bus::lock_info(dynamic);
    d.replay = Some(status);
    d.changed |= changed;
}

/// Real-time playback (times `set_speed`), with the viewers' controls applied between ticks:
/// pause, resume, seek, set_speed (shutdown ends it). With `hold`, the end pauses instead of
/// ending the replay (a viewer can seek back; resume plays again from the start).
fn play_real_time(
    sc: &mut Scrubber<'_>,
    controls: Option<&Receiver<Control>>,
    dynamic: &SharedInfo,
    stop: &AtomicBool,
    control_hz: f64,
    hold: bool,
    start_paused: bool,
) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / control_hz);
    let (mut speed, mut paused) = (1.0_f64, start_paused);
    if start_paused {
        sc.step(true); // the first state, for the viewers to show
    }
    let mut next = Instant::now();
    let mut last_push = Instant::now();
    set_status(dynamic, sc, speed, paused, true);
    while !stop.load(Ordering::Relaxed) {
        let wait = if paused { PAUSED_REFRESH } else { next.saturating_duration_since(Instant::now()) };
        let got = match controls {
            Some(rx) => rx.recv_timeout(wait).ok(),
            None => {
                std::thread::sleep(wait);
                None
            }
        };
        if let Some(c) = got {
            match c.command {
                ControlCommand::Pause => paused = true,
                ControlCommand::Resume => {
                    if sc.finished() {
                        sc.seek(sc.first_tick())?;
                    }
                    paused = false;
                }
                ControlCommand::SetSpeed { factor } => speed = factor,
                ControlCommand::Seek { tick } => {
                    let (first_tick, total_ticks) = (sc.first_tick(), sc.total_ticks());
                    let seeking_to = Some(tick.clamp(first_tick, total_ticks.saturating_sub(1)));
                    let shown = sc.seek_with(tick, &mut |at| {
                        write_status(dynamic, ReplayStatus { tick: at, first_tick, total_ticks, speed, paused, seeking_to }, true);
                    })?;
                    tracing::info!(sender = c.sender, requested = tick, shown, "seek");
                }
                ControlCommand::Shutdown => break,
                other => {
                    tracing::warn!(sender = c.sender, op = ?other, "a replay takes pause, resume, seek, set_speed, shutdown: request ignored");
                    continue;
                }
            }
            next = Instant::now() + period.div_f64(speed);
            set_status(dynamic, sc, speed, paused, true);
            continue;
        }
        if paused {
            if last_push.elapsed() >= PAUSED_REFRESH {
                if let Some(r) = sc.last() {
                    sc.rt.push_to_sinks(r);
                }
                last_push = Instant::now();
            }
            continue;
        }
        if Instant::now() < next {
            continue;
        }
        if !sc.step(true) {
            if hold && controls.is_some() {
                paused = true;
                set_status(dynamic, sc, speed, paused, true);
                println!("replay at its end (tick {}): holding; seek or resume to play again, Ctrl-C to stop", sc.shown_tick().unwrap_or(0));
                continue;
            }
            break;
        }
        last_push = Instant::now();
        next += period.div_f64(speed);
        if Instant::now() > next + Duration::from_millis(250) {
            next = Instant::now(); // far behind (a stall): do not race to catch up
        }
        set_status(dynamic, sc, speed, paused, false);
    }
    Ok(())
}

fn report_markdown(rec: &Recording, outcome: &ReplayOutcome, what: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Replay of `{}`\n", rec.path.display());
    let _ = writeln!(s, "- session {} recorded on {}", rec.header.session_id, rec.header.host);
    let _ = writeln!(s, "- replay: {what}; {} ticks ({:.1} s)", outcome.ticks, outcome.ticks as f64 / rec.header.control_hz);
    match &outcome.first_divergence {
        None => {
            let _ = writeln!(s, "- states: bit-identical to the recording");
        }
        Some((t, d)) => {
            let _ = writeln!(s, "- states: first difference at tick {t}: {d}");
        }
    }
    let _ = writeln!(s, "\n| run | falls | MPJPE all (rad) | upper | lower | mean base height (m) |\n|---|---|---|---|---|---|");
    let mut rows = vec![("recorded".to_owned(), &outcome.recorded), ("replayed".to_owned(), &outcome.replayed)];
    if let Some((n, rec_after, rep_after)) = &outcome.after_branch {
        rows.push((format!("recorded, ticks ≥ {n}"), rec_after));
        rows.push((format!("replayed, ticks ≥ {n}"), rep_after));
    }
    for (name, st) in rows {
        let _ = writeln!(
            s,
            "| {name} | {} | {:.4} | {:.4} | {:.4} | {:.3} |",
            st.falls, st.mpjpe_rad[0], st.mpjpe_rad[1], st.mpjpe_rad[2], st.mean_base_height_m
        );
    }
    s
}

pub fn replay(z: &ZenohArgs, args: &ReplayArgs) -> Result<()> {
    let rec = recording::read_recording(&args.recording)?;
    if let Some(why) = &rec.truncated {
        println!("note: the recording ends early ({why}); replaying the {} complete ticks", rec.ticks.len());
    }
    let config = args.twin_config.as_deref().map(|p| session::load_twin_config(Some(p))).transpose()?;
    if let Some(n) = args.bench_seeks {
        anyhow::ensure!(n > 0, "--bench-seeks needs at least one seek");
        print!("{}", bench_seeks(&rec, config, args.controller.as_deref(), args.g1_urdf.as_deref(), n)?);
        return Ok(());
    }
    let counterfactual = config.is_some() || args.controller.is_some();
    let what = match (&args.controller, &args.twin_config) {
        (None, None) => "same inputs, same controller, same twin".to_owned(),
        (c, t) => format!(
            "counterfactual: controller {}{}, twin config {}",
            c.as_deref().unwrap_or("as recorded"),
            args.from_tick.map_or(String::new(), |n| format!(" from tick {n} (as recorded before)")),
            t.as_ref().map_or("as recorded".to_owned(), |p| p.display().to_string())
        ),
    };
    let viewer = args.viewer.then(|| ViewerOptions { web_port: args.web_port, grpc_port: args.grpc_port });
    let t0 = std::time::Instant::now();
    let (outcome, _) = run_replay(&rec, config, args.controller.as_deref(), args.g1_urdf.as_deref(), viewer.as_ref(), args.publish.then_some(z), args.fast, args.hold, args.paused, args.from_tick)?;
    let wall = t0.elapsed().as_secs_f64();
    let report = report_markdown(&rec, &outcome, &what);
    print!("{report}");
    println!("\nreplayed {:.1} s of session in {wall:.1} s ({:.1}× real time)", outcome.ticks as f64 / rec.header.control_hz, outcome.ticks as f64 / rec.header.control_hz / wall);
    if let Some(p) = &args.report {
        std::fs::write(p, &report).with_context(|| format!("writing {}", p.display()))?;
    }
    if !counterfactual {
        if let Some((t, d)) = &outcome.first_divergence {
            bail!("the replay diverged from the recording at tick {t}: {d}");
        }
    }
    Ok(())
}
