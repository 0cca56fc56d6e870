//! `exbody serve`: wires the twin, the loop, the bus and the viewer for one session.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Args;
use exbody_motion::BuiltinProgram;
use exbody_schema::keys::Keys;
use exbody_twin::{Controller, ReferencePd, Twin, TwinConfig};

use crate::assets;
use crate::bus::{self, SessionMeta, SharedInfo};
use crate::cli::ZenohArgs;
use crate::recording;
use crate::rt::{BUILTIN_SOURCE, Clock, Inputs, LiveInputs, RealClock, RtLoop, SimClock, SinkQueue};
use crate::viewer::{self, ViewerOptions};

mod setup;
mod thread;

pub use setup::*;
pub use thread::*;

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub twin: crate::cli::TwinArgs,
    /// Initial motion source: `builtin` (in-process), `clip:<file>` (any importable motion
    /// file, retargeted through the cached library) or the name of a bus source.
    #[arg(long, default_value = BUILTIN_SOURCE)]
    pub source: String,
    /// File sources play once, then the twin stands (default: they loop).
    #[arg(long)]
    pub clip_once: bool,
    /// The built-in program includes its walk (clips marked `stepping`): for a controller that
    /// can take steps (a tracking policy; a PD puppet falls over it).
    #[arg(long)]
    pub builtin_walk: bool,
    /// Playback speed of file sources.
    #[arg(long, default_value_t = 1.0)]
    pub clip_speed: f64,
    /// A controller that takes over while a tracking policy is about to fall (e.g. a
    /// velocity policy with a zero command), then hands back once the twin is upright.
    #[arg(long)]
    pub balance: Option<String>,
    /// Seconds over which the reference blends from the robot's pose into a new motion (at
    /// the start, at every source switch, into standing when a source goes silent).
    #[arg(long, default_value_t = 0.5)]
    pub blend_secs: f64,
    /// A motion source or velocity command silent (or stalled) for longer is stale: the
    /// twin stands, the command is zero.
    #[arg(long, default_value_t = crate::rt::STALE_AFTER_SECS)]
    pub source_timeout_secs: f64,
    /// Seconds over which a `select_policy` cross-fades the PD targets and gains from the
    /// running controller to the new one (0: instant).
    #[arg(long, default_value_t = 0.5)]
    pub switch_blend_secs: f64,
    /// Pass references through as the sources send them (no blends, jump guard or standing).
    #[arg(long)]
    pub no_shaping: bool,
    /// Port of the browser viewer (HTTP).
    #[arg(long, default_value_t = 9090)]
    pub web_port: u16,
    /// Port of the rerun gRPC stream the viewer reads.
    #[arg(long, default_value_t = 9876)]
    pub grpc_port: u16,
    /// No browser viewer: only the .rrd recording.
    #[arg(long)]
    pub no_viewer: bool,
    /// Folder for session recordings.
    #[arg(long, default_value = "recordings")]
    pub recordings_dir: PathBuf,
    /// An ONNX policy to offer (its TOML manifest; repeatable). Select it with a
    /// `select_policy` control or `--controller`.
    #[arg(long = "policy")]
    pub policies: Vec<PathBuf>,
    /// The controller to start with (default: reference_pd; with --registry its generalist).
    #[arg(long)]
    pub controller: Option<String>,
    /// A policy registry (`policies/registry.toml`): its policies are offered, and the
    /// reference's action label selects among them (a specialist while its label holds, the
    /// generalist otherwise); `select_policy <name>` overrides, `select_policy ""` resumes.
    #[arg(long)]
    pub registry: Option<PathBuf>,
    /// A specialist's label must hold this long before it takes over (s).
    #[arg(long, default_value_t = 0.5)]
    pub select_dwell_secs: f64,
    /// No label must hold this long before a specialist hands back (s); a label the
    /// specialist does not serve hands it back after the dwell.
    #[arg(long, default_value_t = 1.0)]
    pub select_release_secs: f64,
    /// The action recogniser that labels references without a label of their own (with
    /// --registry; default `policies/recogniser/recogniser.toml` when it is there).
    #[arg(long)]
    pub recogniser: Option<PathBuf>,
    /// The inference watchdog: a policy whose inference takes longer than this (ms; the
    /// default is the whole 50 Hz tick) three ticks in a row, or ten times this once, is
    /// replaced by the standing controller from the next tick (0: no watchdog).
    #[arg(long, default_value_t = 20.0)]
    pub policy_budget_ms: f64,
    /// Automatic switches without their guards (no waiting for a safe phase, no refusal of
    /// a far first action, no fall-risk handover to the generalist): for comparisons.
    #[arg(long)]
    pub no_switch_guards: bool,
    /// No action recogniser: only the sources' own labels select.
    #[arg(long, conflicts_with = "recogniser")]
    pub no_recogniser: bool,
    /// Whose label selects: `source`, the source's when its frames carry one (else the
    /// recogniser's), or `recogniser`, the recogniser's alone.
    #[arg(long, default_value_t = crate::rt::LabelFrom::Source)]
    pub label_from: crate::rt::LabelFrom,
    /// Stop after this much simulated time (default: run until Ctrl-C).
    #[arg(long)]
    pub duration_secs: Option<f64>,
    /// Run as fast as possible instead of in real time (headless work).
    #[arg(long)]
    pub fast: bool,
    /// The twin's wrists: `welded` (23 DoF, the config's default) or `pd` (simulated under PD;
    /// 29-DoF policies with wrists = "actuated" drive them).
    #[arg(long)]
    pub wrists: Option<exbody_twin::config::WristMode>,
    /// Run the control loop's thread (only it) with real-time scheduling, SCHED_FIFO at this
    /// priority (1-99; needs root or CAP_SYS_NICE, else a warning and normal scheduling).
    /// Browsers and viewers on the same machine then cannot delay a tick.
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: Option<i32>,
    /// Pin the control loop's thread to this CPU (with --rt-priority: keep other work off it).
    #[arg(long, value_name = "CPU")]
    pub loop_cpu: Option<usize>,
}

fn session_id() -> String {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let secs = now.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (proleptic Gregorian).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}-{:04x}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60,
        now.subsec_nanos() >> 16 & 0xffff
    )
}

/// How often the registry file is looked at for changes.
const REGISTRY_POLL: std::time::Duration = std::time::Duration::from_secs(1);

/// Watches the registry file: when it changes, its text goes to the loop as a
/// `set_registry` control (checked there; recorded, so replays select the same way). An
/// unreadable file is reported once per change and the running registry stays.
fn watch_registry(path: PathBuf, inputs: Arc<Inputs>) -> Result<()> {
    let stamp = |p: &std::path::Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let mut last = stamp(&path);
    std::thread::Builder::new()
        .name("registry-watch".into())
        .spawn(move || {
            let mut seq = 0;
            loop {
                std::thread::sleep(REGISTRY_POLL);
                let now = stamp(&path);
                if now == last {
                    continue;
                }
                last = now;
                match std::fs::read_to_string(&path) {
                    Ok(toml) => {
                        seq += 1;
                        tracing::info!(registry = %path.display(), "registry file changed: handing it to the loop");
                        inputs.push_control(exbody_schema::Control {
                            sender: "registry-file".into(),
                            seq,
                            command: exbody_schema::ControlCommand::SetRegistry { toml },
                        });
                    }
                    Err(e) => tracing::warn!(registry = %path.display(), "registry file changed but does not read ({e}): the running registry stays"),
                }
            }
        })
        .context("starting the registry watcher")?;
    Ok(())
}

pub fn host_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_owned()))
        .unwrap_or_else(|| "unknown cpu".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{} {} / {cpu} / {cores} cores / exbody {}", std::env::consts::OS, std::env::consts::ARCH, env!("CARGO_PKG_VERSION"))
}

pub fn unix_now_secs() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or_default()
}

/// The simulated clock of a headless run, moving a progress bar to each tick it reaches.
struct ProgressClock {
    clock: SimClock,
    bar: indicatif::ProgressBar,
    hz: f64,
}

impl Clock for ProgressClock {
    fn wait_until(&mut self, deadline_secs: f64) {
        self.clock.wait_until(deadline_secs);
        self.bar.set_position((deadline_secs * self.hz).round() as u64);
    }
    fn now_secs(&self) -> f64 {
        self.clock.now_secs()
    }
}

/// A file source's player: the file loaded (and retargeted, through the cache).
pub fn load_clip_player(
    file: &std::path::Path,
    args: &ServeArgs,
    model: &exbody_motion::RobotModel,
) -> Result<exbody_motion::player::ClipPlayer> {
    let track = crate::motion_cli::load_track(file, model, &crate::motion_cli::default_cache_dir())
        .with_context(|| format!("file source {}", file.display()))?;
    let options = exbody_motion::player::PlayOptions {
        looping: !args.clip_once,
        speed: args.clip_speed,
        ..Default::default()
    };
    let player = exbody_motion::player::ClipPlayer::new(track, options).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    println!(
        "  file source   : {} ({:.1} s, {}, speed {})",
        file.display(),
        player.track().duration_secs(),
        if args.clip_once { "once" } else { "looping" },
        args.clip_speed
    );
    Ok(player)
}

/// Loads file sources selected at run time (`select_source clip:<file>`) on a thread of
/// their own, so the loop never waits for a retarget.
fn clip_loader(args: &ServeArgs, model: exbody_motion::RobotModel) -> crate::rt::ClipLoader {
    let (req_tx, req_rx) = crossbeam_channel::bounded::<String>(8);
    let (done_tx, done_rx) = crossbeam_channel::bounded(8);
    let args = args.clone();
    std::thread::Builder::new()
        .name("clip-loader".into())
        .spawn(move || {
            for name in req_rx {
                let Some(file) = name.strip_prefix(crate::rt::CLIP_PREFIX) else { continue };
                let result = load_clip_player(std::path::Path::new(file), &args, &model).map_err(|e| format!("{e:#}"));
                if done_tx.send((name, result)).is_err() {
                    return;
                }
            }
        })
        .map_or_else(
            |e| {
                tracing::error!("cannot start the clip loader: {e}");
                crate::rt::ClipLoader::none()
            },
            |_| crate::rt::ClipLoader { requests: Some(req_tx), done: Some(done_rx) },
        )
}

pub fn serve(z: &ZenohArgs, args: &ServeArgs) -> Result<()> {
    let (config_text, config) = load_twin_config_text(args.twin.twin_config.as_deref())?;
    // A config changed on the command line is recorded as it was used.
    let (config_text, config) = match args.wrists {
        None => (config_text, config),
        w => {
            let c = with_wrists(config, w)?;
            (c.to_toml()?, c)
        }
    };
    let (model, mesh_dir, urdf_hash) = load_model(&config, args.twin.urdf())?;

    let control_hz = config.control_hz();
    let physics_hz = 1.0 / config.sim.dt_secs;
    let twin = Twin::new(Arc::clone(&model), config.clone())?;
    let (mut selection, registry_manifests) = match &args.registry {
        Some(path) => load_registry(path, args.select_dwell_secs, args.select_release_secs)?,
        None => (None, Vec::new()),
    };
    if let (Some(sel), true) = (&mut selection, args.no_switch_guards) {
        sel.guards = None;
    }
    let recogniser = match (&mut selection, &args.recogniser) {
        (None, Some(_)) => anyhow::bail!("--recogniser needs --registry (it labels the references automatic selection reads)"),
        (Some(sel), explicit) if !args.no_recogniser => {
            let default = crate::assets::repo_file(DEFAULT_RECOGNISER);
            let path = explicit.clone().or_else(|| default.is_file().then_some(default));
            match path {
                Some(path) => {
                    let r = crate::assets::load_recogniser(&path)?;
                    tracing::info!(recogniser = %path.display(), labels = ?r.manifest().labels, "action recogniser loaded");
                    sel.recogniser = Some(crate::rt::RecogniserOptions {
                        manifest_path: path.display().to_string(),
                        onnx_hash: r.content_hash().to_owned(),
                        label_from: args.label_from,
                    });
                    Some(r)
                }
                None => {
                    anyhow::ensure!(args.label_from == crate::rt::LabelFrom::Source, "--label-from recogniser: no recogniser ({DEFAULT_RECOGNISER} is absent; name one with --recogniser)");
                    None
                }
            }
        }
        _ => None,
    };
    let mut manifest_paths = args.policies.clone();
    manifest_paths.extend(registry_manifests.into_iter().filter(|p| !args.policies.contains(p)));
    let (controllers, manifests) = controllers(&config, &model, &manifest_paths)?;
    // With a registry the session starts on its generalist (unless --controller says otherwise).
    let initial_controller = args.controller.clone().or_else(|| {
        selection.as_ref().and_then(|s: &crate::rt::SelectionOptions| {
            exbody_policy::Registry::parse(&s.registry_toml).ok().map(|r| r.generalist().name.clone())
        })
    });
    let builtin = BuiltinProgram::embedded_with(config.default_pose(), config.sim.spawn_height_m, args.builtin_walk)?;
    if args.builtin_walk && initial_controller.as_deref().is_none_or(|c| c == ReferencePd::NAME) {
        tracing::warn!("--builtin-walk with reference_pd: the puppet cannot step and will fall in the walk");
    }
    anyhow::ensure!(
        args.clip_speed.is_finite() && args.clip_speed > 0.0 && args.clip_speed <= 10.0,
        "--clip-speed {} is not in (0, 10]",
        args.clip_speed
    );
    anyhow::ensure!(args.blend_secs >= 0.0 && args.blend_secs <= 10.0, "--blend-secs {} is not in [0, 10]", args.blend_secs);
    anyhow::ensure!(
        args.switch_blend_secs >= 0.0 && args.switch_blend_secs <= 10.0,
        "--switch-blend-secs {} is not in [0, 10]",
        args.switch_blend_secs
    );
    anyhow::ensure!(
        args.source_timeout_secs > 0.0 && args.source_timeout_secs <= 60.0,
        "--source-timeout-secs {} is not in (0, 60]",
        args.source_timeout_secs
    );
    let loop_options = crate::rt::LoopOptions {
        shaper: (!args.no_shaping).then(|| exbody_motion::shaper::ShaperConfig {
            blend_secs: args.blend_secs,
            ..Default::default()
        }),
        balance_controller: args.balance.clone(),
        switch_blend_secs: args.switch_blend_secs,
        selection,
        warm_switch: true,
        falls_by_reference: true,
    };
    // The retargeter's G1 model, parsed once: file sources and human pose frames share it.
    let retarget_model = crate::motion_cli::robot_model(args.twin.urdf())?;
    // A file source named on the command line must load before the session starts.
    let initial_clip = match args.source.strip_prefix(crate::rt::CLIP_PREFIX) {
        Some(file) => Some(load_clip_player(std::path::Path::new(file), args, &retarget_model)?),
        None => None,
    };

    let keys = Keys::new(z.prefix.clone());
    let zsession = bus::open_session(z.to_config()?)?;
    let inputs = Arc::new(Inputs::default());
    let _subs = bus::subscribe(&zsession, &keys, &inputs)?;
    // Human pose frames (RGB pose estimation, VR) are retargeted live, off the loop's thread.
    let (human_q, _human_thread) = bus::spawn_human_retargeter(Arc::clone(&inputs), retarget_model.clone(), 30.0)?;
    let _human_subs = bus::subscribe_human(&zsession, &keys, &inputs, human_q)?;
    if let Some(path) = &args.registry {
        watch_registry(path.clone(), Arc::clone(&inputs))?;
    }

    let id = session_id();
    let rrd_path = args.recordings_dir.join(format!("{id}.rrd"));
    let rec_path = args.recordings_dir.join(format!("{id}.exrec"));
    let viewer_opts = (!args.no_viewer).then(|| ViewerOptions { web_port: args.web_port, grpc_port: args.grpc_port });
    let viewer = viewer::open(&id, &rrd_path, viewer::RrdFile::Streamed, viewer_opts.as_ref(), || viewer::static_scene_bytes(&model, &mesh_dir))?;
    viewer.log_static_scene(&model, &mesh_dir)?;
    // On disk now, not at the file stream's first 4 s flush: a session killed early still
    // leaves an .rrd that shows the robot. A stream that cannot be written (a full disk) is
    // reported and the session goes on: the loop and the .exrec do not depend on the .rrd.
    let mut rrd_ok = true;
    if let Err(e) = viewer.flush() {
        rrd_ok = false;
        tracing::error!(rrd = %rrd_path.display(), "{e:#}: the session goes on without it");
        // rerun's stream waits for its dead file writer without end when its last handle is
        // dropped: one handle is leaked on purpose so that never happens (and the process exits).
        std::mem::forget(viewer.rec.clone());
    }

    let meta = SessionMeta {
        session_id: id.clone(),
        started_unix_secs: unix_now_secs(),
        controllers: controllers.iter().map(|c| c.name().to_owned()).collect(),
        control_hz,
        physics_hz,
        recording_path: Some(rec_path.display().to_string()),
        viewer_url: viewer.url.clone(),
        dynamic: SharedInfo::default(),
    };
    let _health_sub = bus::subscribe_health(&zsession, &keys, &inputs, &meta.dynamic)?;
    let header = recording::RecordingHeader {
        format_version: recording::FORMAT_VERSION,
        schema_version: exbody_schema::SCHEMA_VERSION,
        exbody_version: env!("CARGO_PKG_VERSION").to_owned(),
        session_id: id.clone(),
        started_unix_secs: meta.started_unix_secs,
        twin_config_toml: config_text,
        urdf_hash,
        controllers: controllers
            .iter()
            .zip(&manifests)
            .map(|(c, m)| recording::ControllerInfo { name: c.name().to_owned(), hash: c.content_hash(), manifest: m.clone() })
            .collect(),
        initial_source: args.source.clone(),
        initial_controller: initial_controller.clone(),
        control_hz,
        physics_hz,
        host: host_description(),
        trimmed_from: None,
        clip_from_tick: None,
        loop_options: loop_options.clone(),
    };
    let rerun_q = SinkQueue::new("rerun", 256);
    let zenoh_q = SinkQueue::new("zenoh", 64);
    // The recorder must not lose data: a minute of headroom before it would drop.
    let record_q = SinkQueue::new("recorder", 3000);
    let record_dropped = record_q.drop_counter();
    let dynamic = Arc::clone(&meta.dynamic);
    let on_clip: recording::OnClip = Arc::new(move |path: PathBuf| {
        println!("clip written: {}", path.display());
        let mut d = bus::lock_info(&dynamic);
        d.clips.push(path.display().to_string());
        d.changed = true;
    });
    let recorder = recording::spawn_recorder(
        &rec_path,
        &header,
        record_q.receiver(),
        move || record_dropped.load(std::sync::atomic::Ordering::Relaxed),
        Some(on_clip),
    )?;
    let health_info = Arc::clone(&meta.dynamic);
    let health: viewer::HealthFn = Box::new(move || bus::source_health(&health_info));
    let logger = viewer::spawn_logger(viewer.streams().into_iter().cloned().collect(), Arc::clone(&model), control_hz, rerun_q.receiver(), Some(health))?;
    let publisher = bus::spawn_publisher(zsession.clone(), keys.clone(), meta, Arc::clone(&inputs), Arc::clone(&model), zenoh_q.receiver())?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    }
    let mut live = LiveInputs::new(Arc::clone(&inputs), builtin);
    live.set_timeout_secs(args.source_timeout_secs);
    live.set_clip_loader(clip_loader(args, retarget_model));
    if let Some(player) = initial_clip {
        live.add_clip(&args.source, player);
    }
    let mut rt = RtLoop::new(twin, controllers, &args.source, Box::new(live), vec![rerun_q.clone(), zenoh_q.clone(), record_q.clone()])?;
    if let Some(r) = recogniser {
        rt.set_recogniser(r);
    }
    anyhow::ensure!(
        args.policy_budget_ms.is_finite() && (0.0..=10_000.0).contains(&args.policy_budget_ms),
        "--policy-budget-ms {} is not in [0, 10000]",
        args.policy_budget_ms
    );
    rt.set_policy_budget((args.policy_budget_ms > 0.0).then(|| std::time::Duration::from_secs_f64(args.policy_budget_ms / 1e3)));
    rt.set_options(loop_options)?;
    if let Some(name) = &initial_controller {
        rt.select_controller(name)?;
    }
    println!("exbody session {id}");
    println!("  zenoh prefix  : {}/ (motion in: {}, state out: {})", keys.prefix, keys.motion_all(), keys.twin_state());
    println!("  recording     : {} (+ {})", rec_path.display(), rrd_path.display());
    if let Some(url) = &viewer.url {
        println!("  browser viewer: {url}");
    }
    // The loop runs on this thread; every other thread of the server was started above and
    // keeps normal scheduling.
    for note in tune_loop_thread(args.rt_priority, args.loop_cpu) {
        println!("  {note}");
    }
    println!("  Ctrl-C to stop");

    let max_ticks = args.duration_secs.map(|s| (s * control_hz).round() as u64);
    let summary = if args.fast {
        // Headless: a progress bar on a terminal when the length is known.
        let bar = max_ticks.map_or_else(indicatif::ProgressBar::hidden, |n| crate::cli::progress_bar(n, "ticks"));
        let summary = rt.run(&mut ProgressClock { clock: SimClock::default(), bar: bar.clone(), hz: control_hz }, &stop, max_ticks);
        bar.finish_and_clear();
        summary
    } else {
        rt.run(&mut RealClock::new(), &stop, max_ticks)
    };
    let dropped = (rerun_q.dropped(), zenoh_q.dropped(), record_q.dropped());
    drop(rt);
    drop((rerun_q, zenoh_q, record_q));
    let recorded = match recorder.join() {
        Ok(Ok(n)) => {
            tracing::info!(ticks = n, "recording closed");
            true
        }
        Ok(Err(e)) => {
            tracing::error!("the recorder failed: {e:#}");
            false
        }
        Err(_) => {
            tracing::error!("the recorder thread panicked");
            false
        }
    };
    if publisher.join().is_err() {
        tracing::error!("the zenoh publisher thread panicked");
    }
    if logger.join().is_err() {
        tracing::error!("the rerun logger thread panicked");
    }
    drop(viewer);
    if rrd_ok {
        // Streamed without rerun's footer (its index would grow in memory all session): added now.
        let t0 = std::time::Instant::now();
        match viewer::index_rrd(&rrd_path) {
            Ok(n) => tracing::info!(rrd = %rrd_path.display(), messages = n, secs = t0.elapsed().as_secs_f64(), "rerun recording indexed"),
            Err(e) => tracing::warn!(rrd = %rrd_path.display(), "{e:#}: the .rrd is left without its index (it still opens)"),
        }
    }
    if let Err(e) = zsession.close().wait_close() {
        tracing::debug!("closing zenoh: {e}");
    }
    println!(
        "session {id} ended: {} ticks ({:.1} s), {} falls, {} rejected messages, {} late ticks, dropped records rerun/zenoh/recorder {}/{}/{}",
        summary.ticks, summary.sim_time_secs, summary.falls, summary.rejected_msgs, summary.late_ticks, dropped.0, dropped.1, dropped.2
    );
    if recorded {
        println!("recording written: {} and {}", rec_path.display(), rrd_path.display());
    } else {
        println!("recording INCOMPLETE: {} holds the ticks before the recorder failed (see the error above); {}", rec_path.display(), rrd_path.display());
    }
    Ok(())
}

trait WaitClose {
    fn wait_close(self) -> zenoh::Result<()>;
}

impl<T: zenoh::Wait<To = zenoh::Result<()>>> WaitClose for T {
    fn wait_close(self) -> zenoh::Result<()> {
        self.wait()
    }
}
