//! `exbody motion`: import human/G1 motion files, retarget them onto the G1 into the motion
//! library (`.exmotion`, with a content-addressed cache), and inspect a clip in rerun.

use std::collections::BTreeMap;
use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Subcommand, ValueEnum};
use exbody_motion::retarget::Reference;
use exbody_motion::retarget::metrics::{self, ClipMetrics};
use exbody_motion::{
    BvhOptions, CMU_FPS, ClipInfo, LengthUnit, UpAxis, ClipMeta, HumanPositions, LAFAN1_G1_FPS, Label, RetargetConfig, RetargetedClip,
    RobotModel, RobotMotion, SmplOptions, label_from_metadata, library,
};
use exbody_twin::{G1Model, Kinematics};

use crate::{assets, session, viewer};

#[derive(Debug, Subcommand)]
pub enum MotionCommand {
    /// Parse motion files and print a summary of each.
    Import(ImportArgs),
    /// Retarget human clips onto the G1 and write `.exmotion` library files.
    Retarget(RetargetArgs),
    /// Log a clip (human skeleton + retargeted G1, or a library clip) to rerun.
    Inspect(InspectArgs),
    /// Run the action recogniser over clips played once at the control rate, as the loop
    /// would: one line per run (tick, label, probability), then each clip's summary.
    Recognise(RecogniseArgs),
    /// Stream the built-in motion program's frames on stdout, for a publisher in another
    /// language (`motion_sources/builtin_source.py`): frame k is the program at t = k / rate,
    /// with its look-ahead, as `serve`'s in-process source makes it; each is a wire payload
    /// (a `MotionFrame`, `seq` = k) behind its length (u32 little-endian). Writes until
    /// `--frames` or until the reader closes the pipe (the pipe paces it).
    Builtin(BuiltinArgs),
    /// Write each human clip's canonical joint positions as the importer sees them (world
    /// frame: metres, Z up, X forward; the source's own rate) to `<out>/<name>.human.json`,
    /// for tools outside this project: the retargeting benchmark's metrics and its peer
    /// retargeter read them.
    ExportHuman(ExportHumanArgs),
}

#[derive(Debug, Args)]
pub struct ExportHumanArgs {
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Output folder.
    #[arg(short, long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub source: SourceArgs,
}

#[derive(Debug, Args)]
pub struct BuiltinArgs {
    /// Include the stepping clips (the walk): for a controller that can step.
    #[arg(long)]
    pub walk: bool,
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
    /// The frames' source name.
    #[arg(long, default_value = "builtin")]
    pub source: String,
    /// Stop after this many frames (default: until the reader closes the pipe).
    #[arg(long)]
    pub frames: Option<u64>,
    /// A motions TOML instead of the embedded `motion_sources/builtin_motions.toml`.
    #[arg(long)]
    pub motions: Option<PathBuf>,
    /// A twin TOML for the default pose and spawn height (default: the embedded one).
    #[arg(long)]
    pub twin_config: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct RecogniseArgs {
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// The recogniser manifest.
    #[arg(long, default_value = session::DEFAULT_RECOGNISER)]
    pub recogniser: PathBuf,
    /// One JSON object a run (with every class's probability) instead of text.
    #[arg(long)]
    pub json: bool,
    /// G1 URDF for clips that need retargeting (default: the installed description).
    #[arg(long)]
    pub urdf: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum Format {
    #[default]
    Auto,
    Cmu,
    Bvh,
    Deepmimic,
    Smpl,
    G1csv,
    G1npz,
    /// A motion library clip (`.exmotion`).
    Exmotion,
}

#[derive(Debug, Clone, Default, Args)]
pub struct SourceArgs {
    /// Input format (auto: from the extension and content).
    #[arg(long, value_enum, default_value_t = Format::Auto)]
    pub format: Format,
    /// CMU skeleton (default: `<subject>.asf` beside the AMC).
    #[arg(long)]
    pub asf: Option<PathBuf>,
    /// DeepMimic character (default: `character_humanoid3d.txt` beside the clip).
    #[arg(long)]
    pub character: Option<PathBuf>,
    /// Frame rate override (CMU default 120, G1 CSV default 30).
    #[arg(long)]
    pub fps: Option<f64>,
    /// CMU `clips.csv` for labels (default: a `clips.csv` found above a CMU clip).
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// BVH length unit (default: guessed from the skeleton's size, and said so).
    #[arg(long, value_enum)]
    pub units: Option<Units>,
    /// BVH up axis (default: guessed from the rest pose, and said so).
    #[arg(long, value_enum)]
    pub up_axis: Option<Up>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Units {
    M,
    Cm,
    Mm,
    In,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Up {
    Y,
    Z,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub source: SourceArgs,
}

#[derive(Debug, Args)]
pub struct RetargetArgs {
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Output folder for `<name>.exmotion`.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Cache folder (default: `<out>/.cache`).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// G1 URDF (default: the installed description).
    #[arg(long)]
    pub urdf: Option<PathBuf>,
    #[command(flatten)]
    pub source: SourceArgs,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    pub file: PathBuf,
    /// Write the recording to this `.rrd` (default: a file in the temp folder).
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Serve the web viewer and wait for Ctrl-C.
    #[arg(long)]
    pub viewer: bool,
    #[arg(long, default_value_t = 9090)]
    pub web_port: u16,
    #[arg(long, default_value_t = 9876)]
    pub grpc_port: u16,
    /// G1 URDF (default: the installed description).
    #[arg(long)]
    pub urdf: Option<PathBuf>,
    #[command(flatten)]
    pub source: SourceArgs,
}

impl MotionCommand {
    /// Reads files and prints (no server, no child process): a closed stdout may end it.
    pub fn only_prints(&self) -> bool {
        match self {
            MotionCommand::Import(_) | MotionCommand::Retarget(_) | MotionCommand::Recognise(_) | MotionCommand::ExportHuman(_) => true,
            MotionCommand::Inspect(a) => !a.viewer,
            MotionCommand::Builtin(_) => false, // it handles a closed pipe itself (the reader is done)
        }
    }
}

pub fn run(cmd: &MotionCommand) -> Result<()> {
    match cmd {
        MotionCommand::Import(a) => import(a),
        MotionCommand::Retarget(a) => retarget(a),
        MotionCommand::Inspect(a) => inspect(a),
        MotionCommand::Recognise(a) => recognise(a),
        MotionCommand::Builtin(a) => builtin(a),
        MotionCommand::ExportHuman(a) => export_human(a),
    }
}

fn builtin(a: &BuiltinArgs) -> Result<()> {
    use std::io::Write as _;
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0) {
        bail!("--rate-hz must be a positive number, not {}", a.rate_hz);
    }
    if a.source.is_empty() || a.source.contains(['/', '*', '$', '?', '#']) {
        bail!("--source must be a non-empty key segment (no / * $ ? #), not `{}`", a.source);
    }
    let twin_toml = match &a.twin_config {
        Some(p) => std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        None => exbody_twin::DEFAULT_CONFIG_TOML.to_owned(),
    };
    let cfg = exbody_twin::TwinConfig::from_toml(&twin_toml)?;
    let motions = match &a.motions {
        Some(p) => std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        None => exbody_motion::builtin::BUILTIN_MOTIONS_TOML.to_owned(),
    };
    let program = exbody_motion::builtin::BuiltinProgram::from_toml_with(&motions, cfg.default_pose(), cfg.sim.spawn_height_m, a.walk)
        .map_err(|e| anyhow!("the motion program: {e}"))?;
    let mut out = std::io::stdout().lock();
    let mut k: u64 = 0;
    while a.frames.is_none_or(|n| k < n) {
        let payload = exbody_schema::encode(&program.frame(&a.source, k, k as f64 / a.rate_hz));
        let len = u32::try_from(payload.len()).context("frame too large")?.to_le_bytes();
        match out.write_all(&len).and_then(|_| out.write_all(&payload)) {
            Ok(()) => {}
            // The reader has what it wanted: its end of the pipe is closed.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
            Err(e) => return Err(e).context("writing frames to stdout"),
        }
        k += 1;
    }
    match out.flush() {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e).context("writing frames to stdout"),
        _ => Ok(()),
    }
}

fn recognise(args: &RecogniseArgs) -> Result<()> {
    let path = if args.recogniser.is_relative() && !args.recogniser.exists() {
        assets::repo_file(&args.recogniser.display().to_string())
    } else {
        args.recogniser.clone()
    };
    let recogniser = assets::load_recogniser(&path)?;
    let model = robot_model(args.urdf.as_deref())?;
    let hz = recogniser.manifest().control_hz;
    for file in &args.files {
        let track = load_track(file, &model, &default_cache_dir())?;
        let label = track.label.clone();
        let options = exbody_motion::player::PlayOptions { looping: false, ..Default::default() };
        let player = exbody_motion::player::ClipPlayer::new(track, options).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
        let ticks = (player.pass_secs() * hz).floor() as u64 + 1;
        let mut state = recogniser.state();
        let (mut runs, mut agree) = (0_u64, 0_u64);
        for tick in 0..ticks {
            let f = player.frame("recognise", tick, tick as f64 / hz);
            let joint_pos_rad = <[f64; exbody_schema::ACTION_DIM]>::try_from(f.joint_pos_rad.as_slice())
                .map_err(|_| anyhow::anyhow!("{}: a frame with {} joints", file.display(), f.joint_pos_rad.len()))?;
            let pose = exbody_policy::RecogniserPose { root_pos_m: f.root_pos_m, root_quat_wxyz: f.root_quat_wxyz, joint_pos_rad };
            let Some(r) = state.push(&recogniser, tick, pose).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))? else {
                continue;
            };
            runs += 1;
            agree += u64::from(label.as_deref() == Some(r.label.as_str()));
            if args.json {
                let line = serde_json::json!({"file": file.display().to_string(), "tick": tick, "label": r.label,
                    "confidence": r.confidence, "probs": r.probs});
                println!("{line}");
            } else {
                println!("{}  tick {tick:5}  {:<10} p {:.3}", file.display(), r.label, r.confidence);
            }
        }
        let share = if runs > 0 { agree as f64 / runs as f64 } else { 0.0 };
        if args.json {
            println!("{}", serde_json::json!({"file": file.display().to_string(), "clip_label": label, "runs": runs, "agree": share}));
        } else {
            println!("{}: label {}, {runs} runs, {:.0}% agree", file.display(), label.as_deref().unwrap_or("-"), 100.0 * share);
        }
    }
    Ok(())
}

// ---------------------------------------------------------------- loading

enum Loaded {
    Human(HumanPositions),
    Robot(RobotMotion),
    Library(RetargetedClip),
}

struct Source {
    path: PathBuf,
    format: Format,
    name: String,
    label: Label,
    /// Where the label came from: a CMU `clips.csv`, a library clip, or the file name (a guess).
    label_from: &'static str,
    loaded: Loaded,
    /// Every input byte stream (clip plus skeleton/character): the cache key's sources.
    bytes: Vec<Vec<u8>>,
}

impl Source {
    fn frames(&self) -> usize {
        match &self.loaded {
            Loaded::Human(p) => p.num_frames(),
            Loaded::Robot(r) => r.num_frames(),
            Loaded::Library(c) => c.num_frames(),
        }
    }
    fn fps(&self) -> f64 {
        match &self.loaded {
            Loaded::Human(p) => p.fps,
            Loaded::Robot(r) => r.fps,
            Loaded::Library(c) => c.fps,
        }
    }
    fn joints(&self) -> usize {
        match &self.loaded {
            Loaded::Human(p) => p.joint_names.len(),
            Loaded::Robot(_) => exbody_motion::G1_NUM_JOINTS,
            Loaded::Library(_) => exbody_schema::ACTION_DIM,
        }
    }
}

fn stem(path: &Path) -> String {
    path.file_stem().and_then(|s| s.to_str()).unwrap_or("clip").to_owned()
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))
}

fn detect(path: &Path, bytes: &[u8]) -> Result<Format> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    Ok(match ext.as_str() {
        "amc" => Format::Cmu,
        "bvh" => Format::Bvh,
        "csv" => Format::G1csv,
        "exmotion" => Format::Exmotion,
        "npz" => {
            let names = exbody_motion::import::npy::Npz::new(bytes, &path.display().to_string())
                .map(|z| z.names())
                .unwrap_or_default();
            let g1 = ["joint_pos", "dof_pos", "body_pos_w", "qpos"];
            if names.iter().any(|n| g1.iter().any(|g| n.trim_end_matches(".npy") == *g)) {
                Format::G1npz
            } else {
                Format::Smpl
            }
        }
        "txt" | "json" => {
            // A DeepMimic motion is a JSON object with a `Frames` array; other JSON (an
            // annotation file, a config) is not taken for one.
            let text = String::from_utf8_lossy(bytes);
            let json: Option<serde_json::Value> = serde_json::from_str(&text).ok();
            match json.as_ref().and_then(|v| v.get("Frames")) {
                Some(serde_json::Value::Array(_)) => Format::Deepmimic,
                _ if text.trim_start().starts_with('{') => bail!(
                    "{}: JSON without a `Frames` array: not a DeepMimic motion (pass --format for another format)",
                    path.display()
                ),
                _ => bail!("{}: cannot tell the format (pass --format)", path.display()),
            }
        }
        _ => bail!("{}: cannot tell the format from the extension `{ext}` (pass --format)", path.display()),
    })
}

/// CMU label metadata: from `--labels` (an error when it cannot be read or parsed), else the
/// first `clips.csv` found up to 3 folders above (skipped when unreadable).
fn cmu_labels(path: &Path, explicit: Option<&Path>, cache: &mut BTreeMap<PathBuf, Vec<ClipMeta>>) -> Result<Option<ClipMeta>> {
    let csv = match explicit {
        Some(p) => p.to_path_buf(),
        None => match path.ancestors().skip(1).take(3).map(|d| d.join("clips.csv")).find(|p| p.exists()) {
            Some(p) => p,
            None => return Ok(None),
        },
    };
    if !cache.contains_key(&csv) {
        let parsed = std::fs::read_to_string(&csv)
            .map_err(|e| anyhow!("--labels {}: {e}", csv.display()))
            .and_then(|t| exbody_motion::parse_cmu_clips_csv(&t, &csv.display().to_string()).map_err(|e| anyhow!("{e}")));
        let metas = match (parsed, explicit.is_some()) {
            (Ok(m), _) => m,
            (Err(e), true) => return Err(e),
            (Err(_), false) => Vec::new(),
        };
        cache.insert(csv.clone(), metas);
    }
    let s = stem(path);
    Ok(cache.get(&csv).and_then(|m| m.iter().find(|m| m.clip == s).cloned()))
}

struct Loader {
    labels: BTreeMap<PathBuf, Vec<ClipMeta>>,
}

impl Loader {
    fn new() -> Self {
        Self { labels: BTreeMap::new() }
    }

    fn load(&mut self, path: &Path, a: &SourceArgs) -> Result<Source> {
        let bytes = read_bytes(path)?;
        let format = if a.format == Format::Auto { detect(path, &bytes)? } else { a.format };
        let src = path.display().to_string();
        let text = || String::from_utf8(bytes.clone()).map_err(|_| anyhow!("{src}: not UTF-8 text"));
        let file_name = path.file_name().and_then(|n| n.to_str()).unwrap_or("").to_owned();
        let mut name = stem(path);
        let mut label = label_from_metadata(None, None, &file_name);
        let mut label_from = "guessed from the file name";
        let mut all_bytes = vec![bytes.clone()];
        if (a.units.is_some() || a.up_axis.is_some()) && format != Format::Bvh {
            bail!("{src}: --units and --up-axis apply to BVH files; a {} file states its own", format_name(format));
        }
        if a.labels.is_some() && format != Format::Cmu {
            bail!(
                "{src}: --labels (a CMU clips.csv) applies to CMU clips only; a {} file's label is guessed from its name",
                format_name(format)
            );
        }
        let loaded = match format {
            Format::Auto => unreachable!("resolved above"),
            Format::Cmu => {
                let asf_path = match &a.asf {
                    Some(p) => p.clone(),
                    None => find_asf(path)?,
                };
                let asf_bytes = read_bytes(&asf_path)?;
                let asf_text =
                    String::from_utf8(asf_bytes.clone()).map_err(|_| anyhow!("{}: not UTF-8", asf_path.display()))?;
                let asf = exbody_motion::parse_asf(&asf_text, &asf_path.display().to_string())?;
                let m = exbody_motion::parse_amc(&text()?, &asf, &src, a.fps.unwrap_or(CMU_FPS))?;
                all_bytes.push(asf_bytes);
                if let Some(meta) = cmu_labels(path, a.labels.as_deref(), &mut self.labels)? {
                    label = meta.label();
                    label_from = "from clips.csv";
                }
                Loaded::Human(m.to_positions())
            }
            Format::Bvh => {
                let options = BvhOptions {
                    units: a.units.map(|u| match u {
                        Units::M => LengthUnit::Metres,
                        Units::Cm => LengthUnit::Centimetres,
                        Units::Mm => LengthUnit::Millimetres,
                        Units::In => LengthUnit::Inches,
                    }),
                    up: a.up_axis.map(|u| match u {
                        Up::Y => UpAxis::Y,
                        Up::Z => UpAxis::Z,
                    }),
                };
                let b = exbody_motion::parse_bvh(&text()?, &src, &options)?;
                let guessed: Vec<String> = [
                    a.units.is_none().then(|| format!("units {:?} (--units to set)", b.units)),
                    a.up_axis.is_none().then(|| format!("up axis {:?} (--up-axis to set)", b.up)),
                ]
                .into_iter()
                .flatten()
                .collect();
                if !guessed.is_empty() {
                    eprintln!("{src}: guessed {}", guessed.join(", "));
                }
                // The conventions are part of what the clip means: a changed flag is another clip.
                all_bytes.push(format!("bvh units={:?} up={:?}", b.units, b.up).into_bytes());
                let mut p = b.motion.to_positions();
                if let Some(f) = a.fps {
                    p.fps = f;
                }
                Loaded::Human(p)
            }
            Format::Deepmimic => {
                let ch_path = match &a.character {
                    Some(p) => p.clone(),
                    None => path.with_file_name("character_humanoid3d.txt"),
                };
                if !ch_path.exists() {
                    bail!("{src}: DeepMimic character {} not found (pass --character)", ch_path.display());
                }
                let ch_bytes = read_bytes(&ch_path)?;
                let ch_text =
                    String::from_utf8(ch_bytes.clone()).map_err(|_| anyhow!("{}: not UTF-8", ch_path.display()))?;
                let ch = exbody_motion::parse_deepmimic_character(&ch_text, &ch_path.display().to_string())?;
                let m = exbody_motion::parse_deepmimic_motion(&text()?, &ch, &src)?;
                all_bytes.push(ch_bytes);
                let mut p = m.to_positions();
                if let Some(f) = a.fps {
                    p.fps = f;
                }
                Loaded::Human(p)
            }
            Format::Smpl => {
                let opts = SmplOptions { fps: a.fps, ..Default::default() };
                Loaded::Human(exbody_motion::parse_smpl_npz(&bytes, &src, &opts)?.into_positions())
            }
            Format::G1csv => Loaded::Robot(exbody_motion::parse_g1_csv(&text()?, &src, a.fps.unwrap_or(LAFAN1_G1_FPS))?),
            Format::G1npz => Loaded::Robot(exbody_motion::parse_g1_npz(&bytes, &src, a.fps)?),
            Format::Exmotion => {
                let c = library::decode(&bytes).map_err(|e| anyhow!("{src}: {e}"))?;
                name = c.name.clone();
                label = c.label;
                label_from = "from the library clip";
                Loaded::Library(c)
            }
        };
        if let Loaded::Human(p) = &loaded {
            p.check_plausible().map_err(|e| anyhow!("{src}: {e}"))?;
        }
        Ok(Source { path: path.to_path_buf(), format, name, label, label_from, loaded, bytes: all_bytes })
    }
}

/// `<subject>.asf` beside the AMC (subject = the file name up to `_`), else the only `.asf` there.
fn find_asf(amc: &Path) -> Result<PathBuf> {
    let dir = amc.parent().unwrap_or(Path::new("."));
    let s = stem(amc);
    let subject = s.split('_').next().unwrap_or(&s);
    let p = dir.join(format!("{subject}.asf"));
    if p.exists() {
        return Ok(p);
    }
    let asfs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "asf")).collect())
        .unwrap_or_default();
    match asfs.as_slice() {
        [one] => Ok(one.clone()),
        _ => bail!("{}: skeleton {} not found (pass --asf)", amc.display(), p.display()),
    }
}

fn format_name(f: Format) -> &'static str {
    match f {
        Format::Auto => "auto",
        Format::Cmu => "cmu",
        Format::Bvh => "bvh",
        Format::Deepmimic => "deepmimic",
        Format::Smpl => "smpl",
        Format::G1csv => "g1csv",
        Format::G1npz => "g1npz",
        Format::Exmotion => "exmotion",
    }
}

// ---------------------------------------------------------------- import

fn import(a: &ImportArgs) -> Result<()> {
    let mut loader = Loader::new();
    let mut failed = 0usize;
    for path in &a.files {
        match loader.load(path, &a.source) {
            Ok(s) => {
                let fps = s.fps();
                let n = s.frames();
                println!(
                    "{}: format {}, {} frames, {:.2} fps, {:.2} s, {} joints, label {} ({})",
                    s.path.display(),
                    format_name(s.format),
                    n,
                    fps,
                    if fps > 0.0 { n as f64 / fps } else { 0.0 },
                    s.joints(),
                    s.label.as_str(),
                    s.label_from
                );
            }
            Err(e) => {
                failed += 1;
                eprintln!("error: {e:#}");
            }
        }
    }
    if failed > 0 {
        bail!("{failed} of {} files failed to import", a.files.len());
    }
    Ok(())
}

// ---------------------------------------------------------------- export-human

/// One clip's canonical joints per frame as JSON: `joints` names [`exbody_motion::Canon::ALL`]
/// in order, `positions_m[frame][joint]` is `[x, y, z]` or `null` where the format lacks the
/// joint (DeepMimic has no toes, spine or head).
fn human_json(s: &Source, p: &HumanPositions) -> Result<serde_json::Value> {
    let map = p.canonical();
    let joints: Vec<&str> = exbody_motion::Canon::ALL.iter().map(|c| c.as_str()).collect();
    let mut frames = Vec::with_capacity(p.num_frames());
    for (k, frame) in p.positions_m.iter().enumerate() {
        let mut row = Vec::with_capacity(joints.len());
        for c in exbody_motion::Canon::ALL {
            row.push(match map.get(c) {
                Some(i) => {
                    let v = frame.get(i).ok_or_else(|| anyhow!("{}: frame {k} has no joint {i}", s.path.display()))?;
                    if !v.iter().all(|x| x.is_finite()) {
                        bail!("{}: frame {k}: joint {} is not finite", s.path.display(), c.as_str());
                    }
                    serde_json::json!(v)
                }
                None => serde_json::Value::Null,
            });
        }
        frames.push(serde_json::Value::Array(row));
    }
    Ok(serde_json::json!({
        "name": s.name, "source": s.path.display().to_string(), "format": format_name(s.format),
        "fps": p.fps, "label": s.label.as_str(), "label_from": s.label_from, "joints": joints, "positions_m": frames,
    }))
}

fn export_human(a: &ExportHumanArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut loader = Loader::new();
    let mut failed = 0usize;
    for path in &a.files {
        let done = loader.load(path, &a.source).and_then(|s| {
            let Loaded::Human(p) = &s.loaded else {
                bail!("{}: robot-space motion ({}), no human joints to export", path.display(), format_name(s.format));
            };
            let out = a.out.join(format!("{}.human.json", s.name));
            write_atomic(&out, serde_json::to_string(&human_json(&s, p)?)?.as_bytes())?;
            println!("{}: {} frames at {:.2} fps -> {}", path.display(), p.num_frames(), p.fps, out.display());
            Ok(())
        });
        if let Err(e) = done {
            failed += 1;
            eprintln!("error: {e:#}");
        }
    }
    if failed > 0 {
        bail!("{failed} of {} files failed to export", a.files.len());
    }
    Ok(())
}

// ---------------------------------------------------------------- retarget

/// The G1 model the retargeter uses (`urdf`: default the installed description).
pub fn robot_model(urdf: Option<&Path>) -> Result<RobotModel> {
    let p = assets::find_g1_urdf(urdf)?;
    let text = assets::read_text(&p)?;
    RobotModel::from_urdf(&text).with_context(|| format!("G1 model from {}", p.display()))
}

fn info_of(s: &Source) -> ClipInfo {
    ClipInfo { name: s.name.clone(), label: s.label, source_file: s.path.display().to_string() }
}

struct Row {
    name: String,
    label: Label,
    frames: usize,
    metrics: Option<ClipMetrics>,
    cached: bool,
}

fn metrics_json(m: &ClipMetrics) -> String {
    serde_json::to_string(m).unwrap_or_default()
}

fn metrics_from_json(text: &str) -> Option<ClipMetrics> {
    serde_json::from_str(text).ok()
}

/// Writes via a temporary file and a rename, so a crash never leaves a half clip.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
}

/// The retargeted clip of a human source, from the cache when it holds a current one
/// (keyed by the input bytes and the config), else retargeted now and cached. Also returns
/// the metrics (when known) and whether it came from the cache.
fn retarget_cached(
    model: &RobotModel,
    config: &RetargetConfig,
    s: &Source,
    cache_dir: &Path,
) -> Result<(RetargetedClip, Vec<u8>, Option<ClipMetrics>, bool)> {
    let positions = match &s.loaded {
        Loaded::Human(p) => p,
        Loaded::Robot(_) | Loaded::Library(_) => {
            bail!("{}: already robot-space ({}); nothing to retarget", s.path.display(), format_name(s.format))
        }
    };
    let sources: Vec<&[u8]> = s.bytes.iter().map(Vec::as_slice).collect();
    let key = library::cache_key(&sources, config);
    let cached_path = cache_dir.join(format!("{key}.exmotion"));
    let metrics_path = cache_dir.join(format!("{key}.metrics.json"));
    if let Ok(bytes) = std::fs::read(&cached_path)
        && let Ok(mut clip) = library::decode(&bytes)
        && library::is_current(&clip)
    {
        let metrics = std::fs::read_to_string(&metrics_path).ok().and_then(|t| metrics_from_json(&t));
        // The key is the input's bytes: a renamed or relabelled copy hits the same entry, and
        // takes its own name, label and path (the frames do not depend on them).
        let info = info_of(s);
        if (clip.name.as_str(), clip.label, clip.source_file.as_str()) != (info.name.as_str(), info.label, info.source_file.as_str()) {
            clip.name = info.name;
            clip.label = info.label;
            clip.source_file = info.source_file;
            let bytes = library::encode(&clip).map_err(|e| anyhow!("{}: encode: {e}", s.path.display()))?;
            return Ok((clip, bytes, metrics, true));
        }
        return Ok((clip, bytes, metrics, true));
    }
    let map = positions.canonical();
    let (clip, _reference, m) = metrics::retarget_and_evaluate(model, positions, &map, &info_of(s), config)
        .map_err(|e| anyhow!("{}: retarget: {e}", s.path.display()))?;
    let bytes = library::encode(&clip).map_err(|e| anyhow!("{}: encode: {e}", s.path.display()))?;
    std::fs::create_dir_all(cache_dir).with_context(|| format!("creating {}", cache_dir.display()))?;
    write_atomic(&cached_path, &bytes)?;
    write_atomic(&metrics_path, metrics_json(&m).as_bytes())?;
    Ok((clip, bytes, Some(m), false))
}

fn retarget_one(
    model: &RobotModel,
    config: &RetargetConfig,
    s: &Source,
    out_dir: &Path,
    cache_dir: &Path,
) -> Result<Row> {
    let (clip, bytes, metrics, cached) = retarget_cached(model, config, s, cache_dir)?;
    write_atomic(&out_dir.join(format!("{}.exmotion", s.name)), &bytes)?;
    Ok(Row { name: s.name.clone(), label: s.label, frames: clip.num_frames(), metrics, cached })
}

/// Default folder of the retargeting cache for file sources (`serve --source clip:`, `eval`).
pub fn default_cache_dir() -> PathBuf {
    match std::env::var_os("XDG_CACHE_HOME") {
        Some(d) => PathBuf::from(d).join("exbody/library"),
        None => match std::env::var_os("HOME") {
            Some(h) => PathBuf::from(h).join(".cache/exbody/library"),
            None => PathBuf::from(".cache/library"),
        },
    }
}

/// Any importable motion file as a playable track: human motion is retargeted through the
/// cached library, G1 files and `.exmotion` clips are played as they are.
pub fn load_track(path: &Path, model: &RobotModel, cache_dir: &Path) -> Result<exbody_motion::player::ClipTrack> {
    use exbody_motion::player::ClipTrack;
    let s = Loader::new().load(path, &SourceArgs::default())?;
    Ok(match &s.loaded {
        Loaded::Human(_) => {
            let (clip, _, _, cached) = retarget_cached(model, &RetargetConfig::default(), &s, cache_dir)?;
            tracing::info!(clip = %path.display(), frames = clip.num_frames(), cached, "clip retargeted");
            ClipTrack::from_retargeted(&clip)
        }
        Loaded::Robot(m) => ClipTrack::from_robot(m, Some(s.label.as_str().to_owned())),
        Loaded::Library(c) => ClipTrack::from_retargeted(c),
    })
}

/// The human joint positions of a human motion file (for timing the live retargeter).
pub fn load_human_positions(path: &Path) -> Result<HumanPositions> {
    match Loader::new().load(path, &SourceArgs::default())?.loaded {
        Loaded::Human(p) => Ok(p),
        _ => bail!("{}: not a human motion file", path.display()),
    }
}


fn row_line(r: &Row) -> String {
    let m = match &r.metrics {
        Some(m) => format!(
            "key-body error {:.2} cm, {} limit violations, {:.0} frames/s",
            m.key_body_error_m * 100.0,
            m.joint_limit_violations,
            m.frames_per_sec
        ),
        None => "metrics not cached".into(),
    };
    format!("{}: {} frames ({}){}", r.name, r.frames, m, if r.cached { " [cached]" } else { "" })
}

fn retarget(a: &RetargetArgs) -> Result<()> {
    let model = robot_model(a.urdf.as_deref())?;
    let config = RetargetConfig::default();
    let cache_dir = a.cache_dir.clone().unwrap_or_else(|| a.out.join(".cache"));
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    std::fs::create_dir_all(&cache_dir).with_context(|| format!("creating {}", cache_dir.display()))?;

    let tty = std::io::stderr().is_terminal();
    let bar = tty.then(|| crate::cli::progress_bar(a.files.len() as u64, "clips"));
    let say = |line: String| match &bar {
        Some(pb) => pb.println(line),
        None => println!("{line}"),
    };

    let start = Instant::now();
    let mut loader = Loader::new();
    let mut rows = Vec::new();
    let mut failed = 0usize;
    for (i, path) in a.files.iter().enumerate() {
        if let Some(pb) = &bar {
            pb.set_message(stem(path));
        }
        let result =
            loader.load(path, &a.source).and_then(|s| retarget_one(&model, &config, &s, &a.out, &cache_dir));
        match result {
            Ok(r) => {
                if bar.is_none() {
                    say(format!("[{}/{}] {}", i + 1, a.files.len(), row_line(&r)));
                }
                rows.push(r);
            }
            Err(e) => {
                failed += 1;
                say(format!("error: {e:#}"));
            }
        }
        if let Some(pb) = &bar {
            pb.inc(1);
        }
    }
    if let Some(pb) = &bar {
        pb.finish_and_clear();
    }
    let wall = start.elapsed().as_secs_f64();

    println!();
    // The IK residual is the solver's distance to its own targets: a convergence diagnostic,
    // not fidelity to the human. The joint speed is measured on the output frames.
    println!("| clip | label | frames (50 Hz) | IK residual (cm, convergence) | max joint speed (rad/s) | / URDF limit | frames/s | cache |");
    println!("|---|---|---:|---:|---:|---:|---:|---|");
    for r in &rows {
        let (err, speed, ratio, fps) = match &r.metrics {
            Some(m) => (
                format!("{:.2}", m.key_body_error_m * 100.0),
                format!("{:.1}", m.max_joint_speed_radps),
                format!("{:.2}", m.max_joint_speed_ratio),
                format!("{:.0}", m.frames_per_sec),
            ),
            None => ("-".into(), "-".into(), "-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {} | {err} | {speed} | {ratio} | {fps} | {} |",
            r.name,
            r.label.as_str(),
            r.frames,
            if r.cached { "cached" } else { "new" }
        );
    }
    let ms: Vec<ClipMetrics> = rows.iter().filter_map(|r| r.metrics).collect();
    let agg = metrics::aggregate(&ms);
    let frames: usize = rows.iter().map(|r| r.frames).sum();
    let cached = rows.iter().filter(|r| r.cached).count();
    println!(
        "| **total** ({} clips, {cached} cached) | | {frames} | {:.2} | {:.1} | {:.2} | {:.0} (wall) | |",
        rows.len(),
        agg.key_body_error_m * 100.0,
        agg.max_joint_speed_radps,
        agg.max_joint_speed_ratio,
        if wall > 0.0 { frames as f64 / wall } else { 0.0 }
    );
    println!("wrote {} clips to {} (cache {})", rows.len(), a.out.display(), cache_dir.display());
    if failed > 0 {
        bail!("{failed} of {} files failed", a.files.len());
    }
    Ok(())
}

// ---------------------------------------------------------------- inspect

use crate::viewer::{body_path, iso, model_q, transform};

/// One G1 pose: body transforms under `world/g1/<body>` (where `log_static_scene` put the meshes).
fn log_g1(
    rec: &rerun::RecordingStream,
    model: &G1Model,
    kin: &mut Kinematics<'_>,
    root_pos: [f64; 3],
    root_quat_wxyz: [f64; 4],
    q_exbody: &[f64],
) -> Result<()> {
    kin.update(&iso(root_pos, root_quat_wxyz), &model_q(model, q_exbody));
    for (b, pose) in kin.body_poses().iter().enumerate() {
        rec.log(body_path(model, b).as_str(), &transform(pose))?;
    }
    Ok(())
}

/// Sideways offset of the human skeleton from the G1 (side by side).
const HUMAN_OFFSET_Y_M: f64 = 1.0;

/// Bones between the 12 key bodies (`exbody_schema::KEY_BODIES` order).
const KEY_BONES: [&[usize]; 5] = [&[2, 1, 0, 6, 7, 8], &[5, 4, 3, 9, 10, 11], &[0, 3], &[6, 9], &[0, 9]];

fn log_human(rec: &rerun::RecordingStream, keys: &[[f64; 3]]) -> Result<()> {
    let p: Vec<[f32; 3]> =
        keys.iter().map(|k| [k[0] as f32, (k[1] + HUMAN_OFFSET_Y_M) as f32, k[2] as f32]).collect();
    rec.log(
        "world/human/keypoints",
        &rerun::Points3D::new(p.clone()).with_radii([0.025]).with_colors([rerun::Color::from_rgb(60, 140, 255)]),
    )?;
    let strips: Vec<Vec<[f32; 3]>> =
        KEY_BONES.iter().map(|chain| chain.iter().filter_map(|i| p.get(*i).copied()).collect()).collect();
    rec.log(
        "world/human/bones",
        &rerun::LineStrips3D::new(strips).with_radii([0.01]).with_colors([rerun::Color::from_rgb(60, 140, 255)]),
    )?;
    Ok(())
}

fn inspect(a: &InspectArgs) -> Result<()> {
    let mut loader = Loader::new();
    let s = loader.load(&a.file, &a.source)?;
    let twin_config = session::load_twin_config(None)?;
    let (model, mesh_dir, _) = session::load_model(&twin_config, a.urdf.as_deref())?;

    // What to draw: per frame the G1 pose, and for human clips the scaled human key bodies.
    let mut reference: Option<Reference> = None;
    let clip: Option<RetargetedClip> = match &s.loaded {
        Loaded::Human(p) => {
            let rmodel = RobotModel::from_g1_model(&model).map_err(|e| anyhow!("G1 model: {e}"))?;
            let config = RetargetConfig::default();
            let (clip, r) =
                exbody_motion::retarget::retarget_clip_with_reference(&rmodel, p, &p.canonical(), &info_of(&s), &config)
                    .map_err(|e| anyhow!("{}: retarget: {e}", s.path.display()))?;
            let m = metrics::evaluate(&rmodel, &clip, &r);
            println!(
                "{}: retargeted {} frames, key-body error {:.2} cm, {} limit violations",
                s.path.display(),
                clip.num_frames(),
                m.key_body_error_m * 100.0,
                m.joint_limit_violations
            );
            reference = Some(r);
            Some(clip)
        }
        Loaded::Library(c) => Some(c.clone()),
        Loaded::Robot(_) => None,
    };

    let rrd = a.rrd.clone().unwrap_or_else(|| std::env::temp_dir().join(format!("exbody-inspect-{}.rrd", s.name)));
    let opts = a.viewer.then_some(viewer::ViewerOptions { web_port: a.web_port, grpc_port: a.grpc_port });
    let v = viewer::open(&format!("inspect-{}", s.name), &rrd, viewer::RrdFile::Indexed, opts.as_ref(), || viewer::static_scene_bytes(&model, &mesh_dir))?;
    let mut kin = Kinematics::new(&model);
    let mut frames = 0;
    for rec in v.streams() {
    viewer::log_static_scene(rec, &model, &mesh_dir, false)?;
    frames = match (&clip, &s.loaded) {
        (Some(c), _) => {
            for (i, f) in c.frames.iter().enumerate() {
                rec.set_time_sequence("frame", i as i64);
                rec.set_duration_secs("time", i as f64 / c.fps);
                log_g1(rec, &model, &mut kin, f.root_pos_m, f.root_quat_wxyz, &f.joint_pos_rad)?;
                if let Some(keys) = reference.as_ref().and_then(|r| r.keypoints_m.get(i)) {
                    log_human(rec, keys)?;
                }
            }
            c.frames.len()
        }
        (None, Loaded::Robot(r)) => {
            let q = r.exbody_joint_pos_rad();
            for (i, ((pos, quat), qi)) in r.root_pos_m.iter().zip(&r.root_quat_wxyz).zip(&q).enumerate() {
                rec.set_time_sequence("frame", i as i64);
                rec.set_duration_secs("time", i as f64 / r.fps);
                log_g1(rec, &model, &mut kin, *pos, *quat, qi)?;
            }
            r.num_frames()
        }
        (None, _) => 0,
    };
    }
    v.flush().map_err(|e| anyhow!("flushing {}: {e}", rrd.display()))?;
    println!("logged {frames} frames of {} to {}", s.name, rrd.display());
    if let Some(url) = &v.url {
        println!("viewer: {url}  (Ctrl-C to quit)");
        let (tx, rx) = crossbeam_channel::bounded::<()>(1);
        ctrlc::set_handler(move || {
            let _ = tx.try_send(());
        })
        .context("installing the Ctrl-C handler")?;
        let _ = rx.recv();
        v.flush().map_err(|e| anyhow!("flushing {}: {e}", rrd.display()))?;
    }
    Ok(())
}
