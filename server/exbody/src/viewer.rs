//! Rerun: the server hosts the web viewer itself (offline: the wasm ships in the crate) and
//! writes every session to an `.rrd` under `recordings/`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use crossbeam_channel::Receiver;
use exbody_schema::{EXBODY2_JOINTS, KEY_BODIES, TwinState};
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
    pub rec: rerun::RecordingStream,
    /// Present while the browser viewer is served.
    _web: Option<Box<dyn std::any::Any + Send>>,
    pub url: Option<String>,
    pub rrd_path: PathBuf,
}

/// Opens the recording stream: an `.rrd` file always, and the web viewer unless `viewer` is None.
pub fn open(session_id: &str, rrd_path: &Path, viewer: Option<&ViewerOptions>) -> Result<Viewer> {
    if let Some(dir) = rrd_path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file_sink = rerun::sink::FileSink::new(rrd_path)
        .with_context(|| format!("opening {}", rrd_path.display()))?;
    let builder = rerun::RecordingStreamBuilder::new("exbody").recording_id(session_id);
    let Some(v) = viewer else {
        let rec = builder.set_sinks((file_sink,)).context("starting the rerun recording")?;
        return Ok(Viewer { rec, _web: None, url: None, rrd_path: rrd_path.to_path_buf() });
    };
    let grpc = rerun::grpc_server::GrpcServerSink::new(
        "127.0.0.1",
        v.grpc_port,
        rerun::ServerOptions {
            memory_limit: rerun::MemoryLimit::from_bytes(1 << 30),
            ..Default::default()
        },
    )
    .context("starting the rerun gRPC server")?;
    let rec = builder.set_sinks((grpc, file_sink)).context("starting the rerun recording")?;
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
    Ok(Viewer { rec, _web: Some(Box::new(web)), url: Some(url), rrd_path: rrd_path.to_path_buf() })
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

/// Logs the static scene: ground, the G1's meshes (from the installed description).
pub fn log_static_scene(rec: &rerun::RecordingStream, model: &G1Model, mesh_dir: &Path) -> Result<()> {
    send_blueprint(rec)?;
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
pub fn send_blueprint(rec: &rerun::RecordingStream) -> Result<()> {
    use rerun::blueprint::{
        Blueprint, BlueprintActivation, BlueprintPanel, Horizontal, SelectionPanel, Spatial3DView, Tabs,
        TextDocumentView, TimeSeriesView, Vertical, components::PanelState,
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
                ])
                .into(),
                TextDocumentView::new("session").with_origin("/status").into(),
            ])
            .with_row_shares([0.45, 0.35, 0.2])
            .into(),
        ])
        .with_column_shares([0.62, 0.38]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed));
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

fn log_tick(rec: &rerun::RecordingStream, model: &G1Model, kin: &mut Kinematics<'_>, s: &TwinState, compute_us: Option<f64>) -> Result<()> {
    rec.set_time_sequence("tick", s.tick as i64);
    rec.set_duration_secs("sim_time", s.sim_time_secs);
    let base = iso(s.base_pos_m, s.base_quat_wxyz);
    kin.update(&base, &model_q_with_wrists(model, &s.joint_pos_rad, s.wrist_pos_rad.as_deref()));
    for (b, pose) in kin.body_poses().iter().enumerate() {
        rec.log(body_path(model, b).as_str(), &transform(pose))?;
    }
    // Feet contacts.
    let feet: Vec<[f32; 3]> = ["left_ankle_roll_link", "right_ankle_roll_link"]
        .iter()
        .filter_map(|f| kin.frame(f))
        .map(|t| [t.translation.x as f32, t.translation.y as f32, 0.0])
        .collect();
    let colors: Vec<rerun::Color> = s
        .foot_contact
        .iter()
        .map(|c| if *c { rerun::Color::from_rgb(255, 60, 60) } else { rerun::Color::from_rgb(120, 120, 120) })
        .collect();
    rec.log("world/contacts", &rerun::Points3D::new(feet).with_radii([0.03]).with_colors(colors))?;
    // Base velocity arrow.
    let v = s.base_lin_vel_mps;
    rec.log(
        "world/base_velocity",
        &rerun::Arrows3D::from_vectors([[v[0] as f32, v[1] as f32, v[2] as f32]])
            .with_origins([[s.base_pos_m[0] as f32, s.base_pos_m[1] as f32, s.base_pos_m[2] as f32]])
            .with_colors([rerun::Color::from_rgb(80, 160, 255)]),
    )?;

    // The reference joints as a skeleton on the twin's own base: joint tracking at a glance.
    kin.update(&base, &model_q(model, &s.ref_joint_pos_rad));
    let poses = kin.body_poses();
    let strips: Vec<Vec<[f32; 3]>> = model
        .joints
        .iter()
        .map(|j| {
            let a: Vector3<f64> = poses[j.parent_body].translation.vector;
            let b: Vector3<f64> = poses[j.child_body].translation.vector;
            vec![[a.x as f32, a.y as f32, a.z as f32], [b.x as f32, b.y as f32, b.z as f32]]
        })
        .collect();
    rec.log(
        "world/reference/skeleton",
        &rerun::LineStrips3D::new(strips).with_radii([0.008]).with_colors([rerun::Color::from_unmultiplied_rgba(
            REFERENCE_RGBA[0],
            REFERENCE_RGBA[1],
            REFERENCE_RGBA[2],
            REFERENCE_RGBA[3],
        )]),
    )?;
    let keys: Vec<[f32; 3]> = KEY_BODIES
        .iter()
        .filter_map(|k| kin.frame(k))
        .map(|t| [t.translation.x as f32, t.translation.y as f32, t.translation.z as f32])
        .collect();
    rec.log(
        "world/reference/key_bodies",
        &rerun::Points3D::new(keys).with_radii([0.02]).with_colors([rerun::Color::from_rgb(40, 200, 90)]),
    )?;

    for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
        let path = joint_plot_path(name);
        rec.log(format!("{path}/target").as_str(), &rerun::Scalars::single(s.joint_target_rad[i]))?;
        rec.log(format!("{path}/actual").as_str(), &rerun::Scalars::single(s.joint_pos_rad[i]))?;
    }
    rec.log("plots/base/height_m", &rerun::Scalars::single(s.base_pos_m[2]))?;
    if let Some(us) = compute_us {
        rec.log("plots/loop/compute_us", &rerun::Scalars::single(us))?;
    }
    rec.log("plots/loop/rejected_msgs", &rerun::Scalars::single(s.rejected_msgs as f64))?;
    rec.log("plots/contacts/left", &rerun::Scalars::single(if s.foot_contact[0] { 1.0 } else { 0.0 }))?;
    rec.log("plots/contacts/right", &rerun::Scalars::single(if s.foot_contact[1] { 1.0 } else { 0.0 }))?;
    if s.tick % 25 == 0 {
        rec.log(
            "status",
            &rerun::TextDocument::new(format!(
                "source: {}\ncontroller: {}\nlabel: {}\npaused: {}\nrejected messages: {}",
                s.source,
                s.controller,
                s.label.as_deref().unwrap_or(""),
                s.paused,
                s.rejected_msgs
            )),
        )?;
    }
    Ok(())
}

/// Logs recorded states (export of a recording).
pub fn log_states<'a>(rec: &rerun::RecordingStream, model: &G1Model, states: impl Iterator<Item = &'a TwinState>) -> Result<()> {
    let mut kin = Kinematics::new(model);
    for s in states {
        log_tick(rec, model, &mut kin, s, None)?;
    }
    Ok(())
}

/// The rerun sink: logs every record until the queue closes, then flushes the file.
pub fn spawn_logger(
    rec: rerun::RecordingStream,
    model: Arc<G1Model>,
    rx: Receiver<Arc<TickRecord>>,
) -> Result<JoinHandle<()>> {
    Ok(std::thread::Builder::new().name("rerun-logger".into()).spawn(move || {
        let mut kin = Kinematics::new(&model);
        let mut failed = false;
        for r in rx.iter() {
            if let Err(e) = log_tick(&rec, &model, &mut kin, &r.twin_state(), Some(r.compute_us)) {
                if !failed {
                    tracing::error!("rerun logging failed (further errors not shown): {e}");
                    failed = true;
                }
            }
        }
        if let Err(e) = rec.flush_blocking() {
            tracing::error!("flushing the rerun recording: {e}");
        }
    })?)
}
