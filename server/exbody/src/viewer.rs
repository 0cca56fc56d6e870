//! Rerun: the server hosts the web viewer itself (offline: the wasm ships in the crate) and
//! writes every session to an `.rrd` under `recordings/`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use crossbeam_channel::Receiver;
use exbody_schema::{EXBODY2_JOINTS, KEY_BODIES, SourceHealthSeen, TwinState};
use exbody_twin::{G1Model, Kinematics};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::rt::TickRecord;

/// Colour of the twin's meshes (a warm orange: easy to find in a screenshot).
pub const TWIN_RGBA: [u8; 4] = [235, 125, 40, 255];
const REFERENCE_RGBA: [u8; 4] = [40, 200, 90, 255];

/// Where the viewer listens.
#[derive(Debug, Clone)]
pub struct ViewerOptions {
    pub web_port: u16,
    pub grpc_port: u16,
}

pub struct Viewer {
    /// The `.rrd` file's stream: rows batched into seconds-long chunks (small files).
    pub rec: rerun::RecordingStream,
    /// The live web viewer's stream (gRPC), when there is one: rows sent as they come.
    pub live: Option<rerun::RecordingStream>,
    /// Present while the browser viewer is served.
    _web: Option<Box<dyn std::any::Any + Send>>,
    pub url: Option<String>,
    pub rrd_path: PathBuf,
}

/// How long the file stream gathers rows before it writes a chunk: long chunks amortise the
/// per-chunk schema (a chunk per entity per 0.2 s made 0.8 MB/s of mostly headers).
const FILE_FLUSH_SECS: u64 = 4;
/// The live stream's chunk length (ms): a browser viewer ingests a bounded number of chunks a
/// second (one per entity per flush), so rows are batched this long (the view lags by up to
/// this much). Measured with a headless Chromium joining late (tests/test_e2e_rerun_live.py).
const LIVE_FLUSH_MS: u64 = 1000;

impl Viewer {
    /// Every stream: the file's, then the live viewer's.
    pub fn streams(&self) -> Vec<&rerun::RecordingStream> {
        std::iter::once(&self.rec).chain(self.live.as_ref()).collect()
    }

    /// Logs the static scene ([`log_static_scene`]) to every stream; the live viewer's time
    /// panel follows the newest tick, so a browser opened late shows now.
    pub fn log_static_scene(&self, model: &G1Model, mesh_dir: &Path) -> Result<()> {
        log_static_scene(&self.rec, model, mesh_dir, false)?;
        if let Some(live) = &self.live {
            log_static_scene(live, model, mesh_dir, true)?;
        }
        Ok(())
    }

    /// Flushes every stream: blocks until written, for at most [`FLUSH_TIMEOUT`] (a file
    /// writer that died, of a full disk for example, is never waited for).
    pub fn flush(&self) -> Result<()> {
        for r in self.streams() {
            r.flush_with_timeout(FLUSH_TIMEOUT).map_err(|e| {
                anyhow::anyhow!("the rerun recording was not written within {} s ({e}); is its disk full?", FLUSH_TIMEOUT.as_secs())
            })?;
        }
        Ok(())
    }
}

/// The timeline of loop ticks (the other is `sim_time`).
pub const TICK_TIMELINE: &str = "tick";

/// The longest a flush of the rerun streams waits.
pub const FLUSH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// History the live viewer's server keeps beyond the static scene (bytes): about 5 s at
/// [`LIVE_VIEW_HZ`] (~50 KB/s), so that a viewer joining late is at "now" within seconds (it
/// gets the history before the live rows; 2 MB, 40 s, kept one opened a minute in on its
/// join time for over 45 s).
const LIVE_HISTORY_BYTES: u64 = 256 << 10;
/// Room in the live server's limit for the static data besides the meshes (blueprint, series
/// names, the ground; tens of KB) and the meshes' encoding.
const LIVE_STATIC_SLACK_BYTES: u64 = 256 << 10;

/// Bytes of the static scene [`log_static_scene`] sends, as rerun's gRPC server counts them
/// against its memory limit: each message is an lz4 block of its encoded data, and the meshes
/// are nearly all of it (the rest is in [`LIVE_STATIC_SLACK_BYTES`]). The limit must hold it,
/// or rerun drops static meshes to stay under it and a late viewer sees a robot with parts
/// missing; so each mesh is compressed here once, as rerun will (~55% of the STL bytes).
pub fn static_scene_bytes(model: &G1Model, mesh_dir: &Path) -> u64 {
    model
        .visuals
        .iter()
        .filter_map(|v| std::fs::read(mesh_dir.join(&v.filename)).ok())
        .map(|bytes| lz4_flex::block::compress(&bytes).len() as u64 + 1024)
        .sum()
}

/// How an `.rrd` file is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RrdFile {
    /// Streamed as the session goes, without rerun's footer (the manifest of every chunk,
    /// for random access): rerun keeps that manifest in memory until the file closes, so a
    /// session writing one grew without bound (~0.7 MB a minute, found with heaptrack; the
    /// soak benchmark). rerun's FileSink documents the trade (rerun issue #12623). A session
    /// that ends cleanly adds the footer then ([`index_rrd`]); one killed leaves the file
    /// without it (valid, opens by streaming).
    Streamed,
    /// Written at once (an export): with the footer.
    Indexed,
}

/// Rewrites a closed `.rrd` that was [`RrdFile::Streamed`] with rerun's footer (the chunk
/// index random access and `rerun rrd verify` want): every message decoded and encoded again
/// into `<file>.indexing`, then renamed over it. The index is built here once, for the length
/// of the rewrite (about a second for ten minutes of session), rather than in memory for the
/// whole session. On any error the streamed file is left as it was (still valid, unindexed).
/// Returns the messages copied.
pub fn index_rrd(path: &Path) -> Result<u64> {
    use rerun::external::re_log_encoding::{DecoderApp, Encoder, EncodingOptions};
    let tmp = path.with_extension("rrd.indexing");
    let copy = || -> Result<u64> {
        let input = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let output = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut enc = Encoder::new_eager(
            rerun::external::re_build_info::CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_COMPRESSED,
            std::io::BufWriter::new(output),
        )?;
        let mut n = 0u64;
        for msg in DecoderApp::decode_lazy(std::io::BufReader::new(input)) {
            enc.append(&msg.with_context(|| format!("reading {}", path.display()))?)?;
            n += 1;
        }
        enc.finish()?;
        let file = enc.into_inner()?.into_inner().map_err(|e| anyhow::anyhow!("writing {}: {}", tmp.display(), e.error()))?;
        file.sync_all()?;
        Ok(n)
    };
    match copy() {
        Ok(n) => {
            std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
            Ok(n)
        }
        Err(e) => {
            std::fs::remove_file(&tmp).ok();
            Err(e)
        }
    }
}

/// Opens the recording streams: an `.rrd` file always, and the web viewer unless `viewer` is
/// None. Both carry the `tick` and `sim_time` timelines the logger sets (no `log_time`).
/// `static_bytes`: what the static scene will take ([`static_scene_bytes`]); asked only when
/// there is a live viewer (it reads and compresses every mesh).
pub fn open(session_id: &str, rrd_path: &Path, file: RrdFile, viewer: Option<&ViewerOptions>, static_bytes: impl FnOnce() -> u64) -> Result<Viewer> {
    if let Some(dir) = rrd_path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let options = rerun::sink::FileSinkOptions { write_footer: file == RrdFile::Indexed };
    let file_sink = rerun::sink::FileSink::with_options(rrd_path, options)
        .with_context(|| format!("opening {}", rrd_path.display()))?;
    let batching = rerun::log::ChunkBatcherConfig {
        flush_tick: std::time::Duration::from_secs(FILE_FLUSH_SECS),
        flush_num_bytes: 16 << 20,
        flush_num_rows: u64::MAX,
        ..rerun::log::ChunkBatcherConfig::DEFAULT
    };
    let rec = rerun::RecordingStreamBuilder::new("exbody")
        .recording_id(session_id)
        .batcher_config(batching)
        .set_sinks((file_sink,))
        .context("starting the rerun recording")?;
    rec.set_log_time_enabled(false);
    let Some(v) = viewer else {
        return Ok(Viewer { rec, live: None, _web: None, url: None, rrd_path: rrd_path.to_path_buf() });
    };
    let grpc = rerun::grpc_server::GrpcServerSink::new(
        "127.0.0.1",
        v.grpc_port,
        rerun::ServerOptions {
            // A viewer that connects late gets the static scene, a few seconds of history newest
            // first, then live data (the history goes out before the live rows, so a larger one
            // delays "now": at 256 MB a viewer opened a minute in stayed at its join time while
            // the history crawled in; the .rrd keeps everything). The static scene (meshes,
            // ~12 MB) comes on top: rerun drops static data too to meet its limit. The small
            // buffer also keeps the server's memory flat (the soak benchmark).
            playback_behavior: rerun::PlaybackBehavior::NewestFirst,
            memory_limit: rerun::MemoryLimit::from_bytes(static_bytes() + LIVE_STATIC_SLACK_BYTES + LIVE_HISTORY_BYTES),
            ..Default::default()
        },
    )
    .context("starting the rerun gRPC server")?;
    let live_batching = rerun::log::ChunkBatcherConfig {
        flush_tick: std::time::Duration::from_millis(LIVE_FLUSH_MS),
        flush_num_bytes: 4 << 20,
        flush_num_rows: u64::MAX,
        ..rerun::log::ChunkBatcherConfig::DEFAULT
    };
    let live = rerun::RecordingStreamBuilder::new("exbody")
        .recording_id(session_id)
        .batcher_config(live_batching)
        .set_sinks((grpc,))
        .context("starting the rerun live stream")?;
    live.set_log_time_enabled(false);
    let grpc_url = format!("rerun+http://127.0.0.1:{}/proxy", v.grpc_port);
    let web = rerun::web_viewer::WebViewerConfig {
        bind_ip: "127.0.0.1".to_owned(),
        web_port: v.web_port.into(),
        connect_to: vec![grpc_url.clone()],
        open_browser: false,
        ..Default::default()
    }
    .host_web_viewer()
    .map_err(|e| anyhow::anyhow!("serving the rerun web viewer on port {}: {e}", v.web_port))?;
    let url = format!("http://127.0.0.1:{}/?url={}", v.web_port, urlencode(&grpc_url));
    Ok(Viewer { rec, live: Some(live), _web: Some(Box::new(web)), url: Some(url), rrd_path: rrd_path.to_path_buf() })
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

pub(crate) fn transform(t: &Isometry3<f64>) -> rerun::Transform3D {
    let p = t.translation.vector;
    let q = t.rotation.quaternion();
    rerun::Transform3D::from_translation_rotation(
        [p.x as f32, p.y as f32, p.z as f32],
        rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
    )
}

pub(crate) fn body_path(model: &G1Model, body: usize) -> String {
    format!("world/g1/{}", model.bodies[body].name)
}

/// Logs the static scene: ground, the G1's meshes (from the installed description), and the
/// layout; `follow`: the time panel follows the newest data (a live viewer), rather than
/// rerun's default of playing from the start.
pub fn log_static_scene(rec: &rerun::RecordingStream, model: &G1Model, mesh_dir: &Path, follow: bool) -> Result<()> {
    send_blueprint(rec, follow)?;
    rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
    rec.log_static(
        "world/ground",
        &rerun::Boxes3D::from_centers_and_half_sizes([(0.0, 0.0, -0.01)], [(1.2, 1.2, 0.01)])
            .with_colors([rerun::Color::from_rgb(70, 72, 80)]),
    )?;
    let mut loaded = 0usize;
    for (k, v) in model.visuals.iter().enumerate() {
        let path = mesh_dir.join(&v.filename);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!("mesh {} not drawn: {e}", path.display());
                continue;
            }
        };
        let entity = format!("{}/visual_{k}", body_path(model, v.body));
        rec.log_static(
            entity.as_str(),
            &transform(&v.body_from_mesh).with_scale([v.scale[0] as f32, v.scale[1] as f32, v.scale[2] as f32]),
        )?;
        rec.log_static(
            entity.as_str(),
            &rerun::Asset3D::from_file_contents(bytes, Some(rerun::MediaType::stl()))
                .with_albedo_factor(rerun::Rgba32::from_unmultiplied_rgba(
                    TWIN_RGBA[0],
                    TWIN_RGBA[1],
                    TWIN_RGBA[2],
                    TWIN_RGBA[3],
                )),
        )?;
        loaded += 1;
    }
    tracing::info!(meshes = loaded, "G1 meshes logged");
    Ok(())
}

/// `plots/<group>/<joint>`: legs, waist and arms get a plot tab each.
fn joint_plot_path(name: &str) -> String {
    let short = name.trim_end_matches("_joint");
    let group = if short.starts_with("waist") {
        "waist"
    } else if short.contains("shoulder") || short.contains("elbow") {
        "arms"
    } else {
        "legs"
    };
    format!("plots/{group}/{short}")
}

/// The default layout: the 3D twin large, joint plots in tabs, loop health and status.
pub fn send_blueprint(rec: &rerun::RecordingStream, follow: bool) -> Result<()> {
    use rerun::blueprint::{
        Blueprint, BlueprintActivation, BlueprintPanel, Horizontal, SelectionPanel, Spatial3DView, Tabs,
        TextDocumentView, TimePanel, TimeSeriesView, Vertical,
        components::{PanelState, PlayState},
    };
    let plots = |name: &str, origin: &str| TimeSeriesView::new(name).with_origin(origin).into();
    let bp = Blueprint::new(
        Horizontal::new([
            Spatial3DView::new("G1 twin (orange) and reference (green)").with_origin("/world").into(),
            Vertical::new([
                Tabs::new([
                    plots("legs: target vs actual (rad)", "/plots/legs"),
                    plots("waist: target vs actual (rad)", "/plots/waist"),
                    plots("arms: target vs actual (rad)", "/plots/arms"),
                ])
                .into(),
                Tabs::new([
                    plots("base height (m)", "/plots/base"),
                    plots("foot contacts", "/plots/contacts"),
                    plots("loop compute (µs)", "/plots/loop"),
                    plots("selection: recognised label's probability, switch blend", "/plots/selection"),
                    plots("sources: frames/s, capture to publish (ms)", "/plots/sources"),
                ])
                .into(),
                Tabs::new([
                    TextDocumentView::new("session").with_origin("/status").into(),
                    TextDocumentView::new("sources' health").with_origin("/sources").into(),
                ])
                .into(),
            ])
            .with_row_shares([0.45, 0.35, 0.2])
            .into(),
        ])
        .with_column_shares([0.62, 0.38]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed));
    let bp = if follow {
        bp.with_time_panel(TimePanel::new().with_timeline(TICK_TIMELINE).with_play_state(PlayState::Following))
    } else {
        bp
    };
    bp.send(rec, BlueprintActivation { make_active: true, make_default: true })?;
    Ok(())
}

/// Joint angles in ExBody2 order → angles per model joint.
pub(crate) fn model_q(model: &G1Model, q: &[f64]) -> Vec<f64> {
    model_q_with_wrists(model, q, None)
}

/// [`model_q`] plus the wrist angles, for a model whose wrists are joints (`wrists = "pd"`).
pub(crate) fn model_q_with_wrists(model: &G1Model, q: &[f64], wrists: Option<&[f64]>) -> Vec<f64> {
    let mut out = vec![0.0; model.joints.len()];
    for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
        if let (Some(j), Some(v)) = (model.joint_index(name), q.get(i)) {
            out[j] = *v;
        }
    }
    for (i, name) in exbody_schema::G1_WRIST_JOINTS.iter().enumerate() {
        if let (Some(j), Some(v)) = (model.joint_index(name), wrists.and_then(|w| w.get(i))) {
            out[j] = *v;
        }
    }
    out
}

pub(crate) fn iso(pos: [f64; 3], quat_wxyz: [f64; 4]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(pos[0], pos[1], pos[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(quat_wxyz[0], quat_wxyz[1], quat_wxyz[2], quat_wxyz[3])),
    )
}

/// The rates the rerun streams sample the loop at (Hz, rounded to a whole number of ticks):
/// the live viewer's, and the `.rrd` file's (every fourth tick at 50 Hz: the `.exrec` keeps
/// every tick, the `.rrd` is for looking, and its size target is 50 KB/s). The live rate is
/// what a browser viewer on a 2-core machine ingests with room to catch up (at 25 Hz one that
/// joined late stayed 8 s behind for good; at 12.5 Hz it caught up within 20 s of opening:
/// tests/test_e2e_rerun_live.py).
pub const LIVE_VIEW_HZ: f64 = 12.5;
pub const FILE_VIEW_HZ: f64 = 12.5;

/// Plot groups: (entity, ExBody2 joint indices).
fn plot_groups() -> Vec<(&'static str, Vec<usize>)> {
    let mut legs = Vec::new();
    let mut waist = Vec::new();
    let mut arms = Vec::new();
    for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
        match joint_plot_path(name).split('/').nth(1) {
            Some("waist") => waist.push(i),
            Some("arms") => arms.push(i),
            _ => legs.push(i),
        }
    }
    vec![("plots/legs", legs), ("plots/waist", waist), ("plots/arms", arms)]
}

/// The reference as lines through its key bodies ([`KEY_BODIES`] order): legs through the
/// hips, arms through the shoulders.
const REFERENCE_STRIPS: [[usize; 6]; 2] = [[2, 1, 0, 6, 7, 8], [5, 4, 3, 9, 10, 11]];

/// Logs loop ticks to rerun: static data once (series names, radii, colours), then each
/// sampled tick as one row per entity (a transform per body, one multi-series scalar entity
/// per plot group with targets and actuals, the lines through the reference's key bodies). The streams batch
/// rows into chunks (the file's in seconds-long chunks, see [`open`]).
pub struct TickLogger {
    model: Arc<G1Model>,
    /// The bodies drawn (those with a mesh): only they need a transform.
    drawn: Vec<bool>,
    every: u64,
    groups: Vec<(&'static str, Vec<usize>)>,
    statics_sent: bool,
}

fn f32x3(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

impl TickLogger {
    /// `control_hz`: the loop's rate, sampled down to about `view_hz`.
    pub fn new(model: Arc<G1Model>, control_hz: f64, view_hz: f64) -> Self {
        let every = (control_hz / view_hz).round().max(1.0) as u64;
        let mut drawn = vec![false; model.bodies.len()];
        for v in &model.visuals {
            if let Some(d) = drawn.get_mut(v.body) {
                *d = true;
            }
        }
        Self { model, drawn, every, groups: plot_groups(), statics_sent: false }
    }

    fn send_statics(&mut self, rec: &rerun::RecordingStream) -> Result<()> {
        for (entity, joints) in &self.groups {
            let names: Vec<&str> = joints.iter().map(|i| EXBODY2_JOINTS[*i].trim_end_matches("_joint")).collect();
            let series = names.iter().map(|n| format!("{n} target")).chain(names.iter().map(|n| format!("{n} actual")));
            rec.log_static(*entity, &rerun::SeriesLines::new().with_names(series))?;
        }
        rec.log_static("plots/base/height_m", &rerun::SeriesLines::new().with_names(["base height (m)"]))?;
        rec.log_static("plots/contacts", &rerun::SeriesLines::new().with_names(["left", "right"]))?;
        rec.log_static("plots/loop", &rerun::SeriesLines::new().with_names(["compute (µs)", "rejected messages"]))?;
        rec.log_static("plots/selection", &rerun::SeriesLines::new().with_names(["recognised label's probability", "switch blend (0-1)"]))?;
        rec.log_static("world/contacts", &rerun::Points3D::update_fields().with_radii([0.03]))?;
        rec.log_static("world/base_velocity", &rerun::Arrows3D::update_fields().with_colors([rerun::Color::from_rgb(80, 160, 255)]))?;
        let green = rerun::Color::from_unmultiplied_rgba(REFERENCE_RGBA[0], REFERENCE_RGBA[1], REFERENCE_RGBA[2], REFERENCE_RGBA[3]);
        rec.log_static("world/reference/skeleton", &rerun::LineStrips3D::update_fields().with_radii([0.01]).with_colors([green]))?;
        self.statics_sent = true;
        Ok(())
    }

    /// Logs one tick (every `control_hz / view_hz`-th; the others are skipped).
    /// `compute_us` and `reference_age_ms`: the tick's loop time and its reference's age, when
    /// known (a live tick; recorded states have neither).
    pub fn push(
        &mut self,
        rec: &rerun::RecordingStream,
        kin: &mut Kinematics<'_>,
        s: &TwinState,
        compute_us: Option<f64>,
        reference_age_ms: Option<f64>,
    ) -> Result<()> {
        if !self.statics_sent {
            self.send_statics(rec)?;
        }
        if s.tick % self.every != 0 {
            return Ok(());
        }
        let model = Arc::clone(&self.model);
        rec.set_time_sequence(TICK_TIMELINE, s.tick as i64);
        rec.set_duration_secs("sim_time", s.sim_time_secs);
        let base = iso(s.base_pos_m, s.base_quat_wxyz);
        kin.update(&base, &model_q_with_wrists(&model, &s.joint_pos_rad, s.wrist_pos_rad.as_deref()));
        for (b, pose) in kin.body_poses().iter().enumerate() {
            if self.drawn[b] {
                rec.log(body_path(&model, b).as_str(), &transform(pose))?;
            }
        }
        let feet: Vec<[f32; 3]> = ["left_ankle_roll_link", "right_ankle_roll_link"]
            .iter()
            .map(|f| kin.frame(f).map_or([0.0; 3], |t| [t.translation.x as f32, t.translation.y as f32, 0.0]))
            .collect();
        let colors = s
            .foot_contact
            .map(|c| if c { rerun::Color::from_rgb(255, 60, 60) } else { rerun::Color::from_rgb(120, 120, 120) });
        rec.log("world/contacts", &rerun::Points3D::update_fields().with_positions(feet).with_colors(colors))?;
        let v = s.base_lin_vel_mps;
        rec.log(
            "world/base_velocity",
            &rerun::Arrows3D::update_fields()
                .with_vectors([[v[0] as f32, v[1] as f32, v[2] as f32]])
                .with_origins([[s.base_pos_m[0] as f32, s.base_pos_m[1] as f32, s.base_pos_m[2] as f32]]),
        )?;
        // The reference joints on the twin's own base: joint tracking at a glance.
        kin.update(&base, &model_q(&model, &s.ref_joint_pos_rad));
        let keys: Vec<[f32; 3]> =
            KEY_BODIES.iter().map(|k| kin.frame(k).map_or([0.0; 3], |t| f32x3(&t.translation.vector))).collect();
        let mid = |a: usize, b: usize| -> [f32; 3] { std::array::from_fn(|i| 0.5 * (keys[a][i] + keys[b][i])) };
        let mut strips: Vec<Vec<[f32; 3]>> = REFERENCE_STRIPS.iter().map(|s| s.iter().map(|k| keys[*k]).collect()).collect();
        strips.push(vec![mid(0, 6), mid(3, 9)]);
        rec.log("world/reference/skeleton", &rerun::LineStrips3D::update_fields().with_strips(strips))?;
        for (entity, joints) in &self.groups {
            let values = joints.iter().map(|i| s.joint_target_rad[*i]).chain(joints.iter().map(|i| s.joint_pos_rad[*i]));
            rec.log(*entity, &rerun::Scalars::new(values))?;
        }
        rec.log("plots/base/height_m", &rerun::Scalars::single(s.base_pos_m[2]))?;
        rec.log("plots/contacts", &rerun::Scalars::new(s.foot_contact.map(|c| if c { 1.0 } else { 0.0 })))?;
        rec.log("plots/loop", &rerun::Scalars::new([compute_us.unwrap_or(f64::NAN), s.rejected_msgs as f64]))?;
        if let Some(age) = reference_age_ms {
            // Camera or headset frame to this tick: the live sources' end-to-end latency.
            rec.log("plots/latency/reference_age_ms", &rerun::Scalars::single(age))?;
        }
        if s.recognised_confidence.is_some() || s.switch_blend.is_some() {
            rec.log("plots/selection", &rerun::Scalars::new([s.recognised_confidence.unwrap_or(f64::NAN), s.switch_blend.unwrap_or(f64::NAN)]))?;
        }
        if s.tick % (self.every * 12) == 0 {
            rec.log(
                "status",
                &rerun::TextDocument::new(format!(
                    "tick: {} ({:.2} s)\nsource: {}\ncontroller: {}{}\nreference: {}\nlabel: {}\nrecognised: {}\npaused: {}\nrejected messages: {}",
                    s.tick,
                    s.sim_time_secs,
                    s.source,
                    s.controller,
                    s.switch_blend.map_or_else(String::new, |b| format!(" (switch blend {:.0}%)", 100.0 * b)),
                    s.reference_mode.as_deref().unwrap_or(""),
                    s.label.as_deref().unwrap_or(""),
                    match (&s.recognised_label, s.recognised_confidence) {
                        (Some(l), Some(p)) => format!("{l} (p {p:.2})"),
                        _ => "-".to_owned(),
                    },
                    s.paused,
                    s.rejected_msgs
                )),
            )?;
        }
        Ok(())
    }
}

/// Logs recorded states (export of a recording).
pub fn log_states<'a>(
    rec: &rerun::RecordingStream,
    model: &Arc<G1Model>,
    control_hz: f64,
    states: impl Iterator<Item = &'a TwinState>,
) -> Result<()> {
    let mut kin = Kinematics::new(model);
    let mut logger = TickLogger::new(Arc::clone(model), control_hz, FILE_VIEW_HZ);
    for s in states {
        logger.push(rec, &mut kin, s, None, None)?;
    }
    Ok(())
}

/// The rerun sink: logs every record to every stream until the queue closes, then flushes
/// them. `streams`: the file's first (sampled at [`FILE_VIEW_HZ`]), then the live viewer's
/// ([`LIVE_VIEW_HZ`]).
/// The sources' health reports as the session holds them now (a live session's bus).
pub type HealthFn = Box<dyn Fn() -> Vec<SourceHealthSeen> + Send>;
/// The rerun logger asks for the sources' health every this many ticks (1 s at 50 Hz).
const HEALTH_EVERY_TICKS: u64 = 50;

/// Logs the sources' health at `tick`: per source `plots/sources/<source>` (frames a second
/// and capture-to-publish latency, ms) and the `sources` text (state, rates, drops, how old
/// the last report is, the source's own line). `named`: the sources whose series names were
/// sent already.
pub fn log_source_health(
    rec: &rerun::RecordingStream,
    tick: u64,
    sim_time_secs: f64,
    seen: &[SourceHealthSeen],
    named: &mut std::collections::BTreeSet<String>,
) -> Result<()> {
    rec.set_time_sequence(TICK_TIMELINE, tick as i64);
    rec.set_duration_secs("sim_time", sim_time_secs);
    let mut text = String::new();
    for s in seen {
        let h = &s.health;
        let path = rerun::EntityPath::new(vec!["plots".into(), "sources".into(), rerun::EntityPathPart::new(h.source.as_str())]);
        if named.insert(h.source.clone()) {
            rec.log_static(path.clone(), &rerun::SeriesLines::new().with_names(["frames/s", "capture to publish (ms)"]))?;
        }
        rec.log(path, &rerun::Scalars::new([h.fps, h.latency_ms.unwrap_or(f64::NAN)]))?;
        text += &format!(
            "{}: {}, {:.1} fps, {}, {} dropped, report {:.1} s old{}\n",
            h.source,
            h.state,
            h.fps,
            h.latency_ms.map_or_else(|| "no latency".to_owned(), |l| format!("{l:.0} ms")),
            h.drops,
            s.age_secs,
            h.detail.as_deref().map_or_else(String::new, |d| format!(" ({d})")),
        );
    }
    if text.is_empty() {
        text = "no source reports its health".into();
    }
    rec.log("sources", &rerun::TextDocument::new(text))?;
    Ok(())
}

/// `health`: the bus's source health, logged every [`HEALTH_EVERY_TICKS`] ticks (`None`: a
/// replay, which has no bus).
pub fn spawn_logger(
    streams: Vec<rerun::RecordingStream>,
    model: Arc<G1Model>,
    control_hz: f64,
    rx: Receiver<Arc<TickRecord>>,
    health: Option<HealthFn>,
) -> Result<JoinHandle<()>> {
    Ok(std::thread::Builder::new().name("rerun-logger".into()).spawn(move || {
        let mut kin = Kinematics::new(&model);
        let mut loggers: Vec<TickLogger> = (0..streams.len())
            .map(|i| TickLogger::new(Arc::clone(&model), control_hz, if i == 0 { FILE_VIEW_HZ } else { LIVE_VIEW_HZ }))
            .collect();
        let mut named: Vec<std::collections::BTreeSet<String>> = vec![Default::default(); streams.len()];
        let mut failed = false;
        let mut fail = |e: anyhow::Error| {
            if !failed {
                tracing::error!("rerun logging failed (further errors not shown): {e}");
                failed = true;
            }
        };
        for r in rx.iter() {
            let state = r.twin_state();
            for (rec, logger) in streams.iter().zip(&mut loggers) {
                if let Err(e) = logger.push(rec, &mut kin, &state, Some(r.compute_us), r.reference_age_ms) {
                    fail(e);
                }
            }
            if let Some(h) = health.as_ref().filter(|_| r.tick % HEALTH_EVERY_TICKS == 0) {
                let seen = h();
                for (rec, named) in streams.iter().zip(&mut named) {
                    if let Err(e) = log_source_health(rec, r.tick, r.sim_time_secs, &seen, named) {
                        fail(e);
                    }
                }
            }
        }
        for rec in &streams {
            if let Err(e) = rec.flush_blocking() {
                tracing::error!("flushing the rerun recording: {e}");
            }
        }
    })?)
}
