//! Zenoh wiring: subscribers feed [`Inputs`]; a sink thread publishes twin state and session
//! metadata (and answers metadata queries).

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::Receiver;
use exbody_schema::keys::Keys;
use exbody_schema::{EXBODY2_JOINTS, LinkPoses, ReplayStatus, SCHEMA_VERSION, SessionInfo, encode};
use exbody_twin::{G1Model, Kinematics};
use zenoh::Wait;

use crate::rt::{BUILTIN_SOURCE, Inputs, TickRecord};

pub fn open_session(config: zenoh::Config) -> Result<zenoh::Session> {
    zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))
}

/// Session metadata that changes outside the tick records: the clips written (live) and the
/// replay's position. The publisher sends `SessionInfo` at its next record when `changed`.
#[derive(Debug, Default)]
pub struct DynamicInfo {
    pub clips: Vec<String>,
    pub replay: Option<ReplayStatus>,
    /// Each source's latest health report and when it arrived.
    pub health: std::collections::BTreeMap<String, (exbody_schema::SourceHealth, Instant)>,
    pub changed: bool,
}

pub type SharedInfo = Arc<Mutex<DynamicInfo>>;

/// Locks the dynamic info (a poisoned lock still holds plain data).
pub fn lock_info(info: &SharedInfo) -> std::sync::MutexGuard<'_, DynamicInfo> {
    info.lock().unwrap_or_else(|p| p.into_inner())
}

/// The session's fixed metadata.
#[derive(Debug, Clone)]
pub struct SessionMeta {
    pub session_id: String,
    pub started_unix_secs: f64,
    pub controllers: Vec<String>,
    pub control_hz: f64,
    pub physics_hz: f64,
    pub recording_path: Option<String>,
    pub viewer_url: Option<String>,
    pub dynamic: SharedInfo,
}

/// The sources' health reports the session holds, with how old each is (for the session
/// info and the rerun viewer).
pub fn source_health(info: &SharedInfo) -> Vec<exbody_schema::SourceHealthSeen> {
    let d = lock_info(info);
    let now = Instant::now();
    d.health
        .values()
        .map(|(h, at)| exbody_schema::SourceHealthSeen { health: h.clone(), age_secs: now.duration_since(*at).as_secs_f64() })
        .collect()
}

impl SessionMeta {
    pub fn info(&self, inputs: &Inputs, rec: Option<&TickRecord>) -> SessionInfo {
        let mut sources = vec![BUILTIN_SOURCE.to_owned()];
        sources.extend(inputs.source_names().into_iter().filter(|s| s != BUILTIN_SOURCE));
        let source_health = source_health(&self.dynamic);
        let (clips, replay) = {
            let d = lock_info(&self.dynamic);
            (d.clips.clone(), d.replay.clone())
        };
        SessionInfo {
            session_id: self.session_id.clone(),
            started_unix_secs: self.started_unix_secs,
            schema_version: SCHEMA_VERSION,
            joint_names: EXBODY2_JOINTS.iter().map(|s| (*s).to_owned()).collect(),
            sources,
            controllers: self.controllers.clone(),
            active_source: rec.map_or_else(|| BUILTIN_SOURCE.to_owned(), |r| r.source.to_string()),
            active_controller: rec.map_or_else(
                || self.controllers.first().cloned().unwrap_or_default(),
                |r| r.controller.to_string(),
            ),
            paused: rec.is_some_and(|r| r.paused),
            control_hz: self.control_hz,
            physics_hz: self.physics_hz,
            recording_path: self.recording_path.clone(),
            viewer_url: self.viewer_url.clone(),
            clip_from_tick: rec.and_then(|r| r.clip_from_tick),
            clips,
            replay,
            selection: rec.and_then(|r| r.selection.as_deref().map(str::to_owned)),
            source_health,
        }
    }
}

/// Live subscriptions; dropping this undeclares them.
pub struct Subscriptions {
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

/// Human pose and VR frames waiting for the retargeting thread (a full queue drops new frames:
/// the retargeter is behind, and a stale pose is worth less than the next).
pub const HUMAN_QUEUE: usize = 32;

/// Rate at which a VR source's bodies reach the retargeter: a headset's 72-90 Hz becomes the
/// loop's 50 Hz (every frame still moves the body's stick locomotion).
pub const VR_RETARGET_HZ: f64 = 50.0;

/// A live frame for the retargeting thread.
#[derive(Debug, Clone)]
pub enum LiveFrame {
    Human(exbody_schema::HumanPoseFrame),
    Vr(exbody_schema::VrPoseFrame),
}

/// The queue into the retargeting thread: `(key, frame)`.
pub type LiveQueue = crossbeam_channel::Sender<(String, LiveFrame)>;

/// One VR source on the retargeting thread: its body model, and the stamp of the last body
/// handed to the retargeter.
struct VrSource {
    body: exbody_motion::vr::VrBody,
    last_retargeted: Option<f64>,
}

/// Retargets human pose frames ([`exbody_schema::HumanPoseFrame`]) and VR frames
/// ([`exbody_schema::VrPoseFrame`], made into human poses by [`exbody_motion::vr::VrBody`]) on a
/// thread of its own, one causal live retargeter per source, and leaves the robot frames in
/// `inputs` like any motion source's. `fps`: the nominal rate of the human streams.
pub fn spawn_human_retargeter(
    inputs: Arc<Inputs>,
    model: exbody_motion::RobotModel,
    fps: f64,
) -> Result<(LiveQueue, JoinHandle<()>)> {
    let (tx, rx) = crossbeam_channel::bounded::<(String, LiveFrame)>(HUMAN_QUEUE);
    let handle = std::thread::Builder::new().name("human-retarget".into()).spawn(move || {
        let mut live: std::collections::BTreeMap<String, exbody_motion::live_pose::LivePose> = Default::default();
        let mut vr: std::collections::BTreeMap<String, VrSource> = Default::default();
        for (key, frame) in rx {
            let (h, rate) = match frame {
                LiveFrame::Human(h) => (h, fps),
                LiveFrame::Vr(f) => {
                    let src = vr.entry(f.source.clone()).or_insert_with(|| VrSource {
                        body: exbody_motion::vr::VrBody::new(exbody_motion::vr::VrConfig::default()),
                        last_retargeted: None,
                    });
                    let h = src.body.push(&f);
                    let due = src.last_retargeted.is_none_or(|t| {
                        let dt = f.capture_stamp_secs - t;
                        !(0.0..0.9 / VR_RETARGET_HZ).contains(&dt)
                    });
                    if !due {
                        continue;
                    }
                    src.last_retargeted = Some(f.capture_stamp_secs);
                    (h, VR_RETARGET_HZ)
                }
            };
            let pose = match live.get_mut(&h.source) {
                Some(p) => p,
                None => match exbody_motion::live_pose::LivePose::new(&model, rate) {
                    Ok(p) => live.entry(h.source.clone()).or_insert(p),
                    Err(e) => {
                        tracing::error!(source = h.source, "cannot retarget this source: {e}");
                        continue;
                    }
                },
            };
            match pose.push(&h) {
                Ok(frame) => {
                    inputs.put_frame(frame);
                }
                Err(e) => inputs.reject(&key, &exbody_schema::SchemaError::Invalid { field: "joints_m", reason: format!("retargeting failed: {e}") }),
            }
        }
    })?;
    Ok((tx, handle))
}

/// Decodes a human pose payload and queues it for the retargeter (refusals counted).
pub fn offer_human(inputs: &Inputs, queue: &LiveQueue, key: &str, payload: &[u8]) {
    let decoded = exbody_schema::decode::<exbody_schema::HumanPoseFrame>(payload)
        .and_then(|h| inputs.check_source(key, &h.source).map(|()| h));
    match decoded {
        Ok(h) => {
            if queue.try_send((key.to_owned(), LiveFrame::Human(h))).is_err() {
                tracing::debug!(key, "human pose queue full: frame dropped");
            }
        }
        Err(e) => inputs.reject(key, &e),
    }
}

/// Decodes a VR frame and queues it for the retargeter (refusals counted).
pub fn offer_vr(inputs: &Inputs, queue: &LiveQueue, key: &str, payload: &[u8]) {
    let decoded = exbody_schema::decode::<exbody_schema::VrPoseFrame>(payload)
        .and_then(|f| inputs.check_source(key, &f.source).map(|()| f));
    match decoded {
        Ok(f) => {
            if queue.try_send((key.to_owned(), LiveFrame::Vr(f))).is_err() {
                tracing::debug!(key, "live frame queue full: VR frame dropped");
            }
        }
        Err(e) => inputs.reject(key, &e),
    }
}

/// The subscriptions to human pose and VR frames, feeding the retargeting thread.
pub fn subscribe_human(session: &zenoh::Session, keys: &Keys, inputs: &Arc<Inputs>, queue: LiveQueue) -> Result<Subscriptions> {
    type Offer = fn(&Inputs, &LiveQueue, &str, &[u8]);
    let routes: [(String, Offer); 2] = [(keys.human_all(), offer_human), (keys.vr_all(), offer_vr)];
    let mut subs = Vec::new();
    for (key, offer) in routes {
        let inputs = Arc::clone(inputs);
        let queue = queue.clone();
        let sub = session
            .declare_subscriber(key.as_str())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                offer(&inputs, &queue, sample.key_expr().as_str(), &payload);
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        subs.push(sub);
    }
    Ok(Subscriptions { _subs: subs })
}

/// Most sources whose health is kept (a flood of made-up names cannot grow the table).
pub const MAX_HEALTH_SOURCES: usize = 32;
/// A source whose last report is older than this is dropped from `SessionInfo`, seconds.
pub const HEALTH_FORGET_SECS: f64 = 60.0;

/// Keeps each source's latest health report ([`exbody_schema::SourceHealth`]) for
/// `SessionInfo.source_health`.
pub fn subscribe_health(session: &zenoh::Session, keys: &Keys, inputs: &Arc<Inputs>, info: &SharedInfo) -> Result<zenoh::pubsub::Subscriber<()>> {
    let inputs = Arc::clone(inputs);
    let info = Arc::clone(info);
    let key = keys.health_all();
    session
        .declare_subscriber(key.as_str())
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let payload = sample.payload().to_bytes();
            match exbody_schema::decode::<exbody_schema::SourceHealth>(&payload).and_then(|h| inputs.check_source(key, &h.source).map(|()| h)) {
                Ok(h) => {
                    let mut d = lock_info(&info);
                    let now = Instant::now();
                    d.health.retain(|_, (_, at)| now.duration_since(*at).as_secs_f64() < HEALTH_FORGET_SECS);
                    if d.health.contains_key(&h.source) || d.health.len() < MAX_HEALTH_SOURCES {
                        let changed = d.health.get(&h.source).is_none_or(|(old, _)| old.state != h.state);
                        d.health.insert(h.source.clone(), (h, now));
                        d.changed |= changed;
                    }
                }
                Err(e) => inputs.reject(key, &e),
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))
}

pub fn subscribe(session: &zenoh::Session, keys: &Keys, inputs: &Arc<Inputs>) -> Result<Subscriptions> {
    type Offer = fn(&Inputs, &str, &[u8]);
    let routes: [(String, Offer); 3] = [
        (keys.motion_all(), Inputs::offer_motion),
        (keys.cmd_vel_all(), Inputs::offer_velocity),
        (keys.control(), Inputs::offer_control),
    ];
    let mut subs = Vec::new();
    for (key, offer) in routes {
        let inputs = Arc::clone(inputs);
        let sub = session
            .declare_subscriber(key.as_str())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                offer(&inputs, sample.key_expr().as_str(), &payload);
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        subs.push(sub);
    }
    Ok(Subscriptions { _subs: subs })
}

/// The links a viewer draws (the URDF links with a visual mesh, in the model's visual order)
/// and, for each, its body and `body_from_link`.
struct DrawnLinks {
    names: Vec<String>,
    frames: Vec<(usize, nalgebra::Isometry3<f64>)>,
}

impl DrawnLinks {
    fn new(model: &G1Model) -> Self {
        let mut names: Vec<String> = Vec::new();
        for v in &model.visuals {
            if !names.contains(&v.link) {
                names.push(v.link.clone());
            }
        }
        let (names, frames) = names.into_iter().filter_map(|n| model.frames.get(&n).map(|f| (n, *f))).unzip();
        Self { names, frames }
    }

    /// The twin's and the reference's link poses for one record, by the model's forward
    /// kinematics (the reference at the twin's base, wrists at 0).
    fn poses(&self, model: &G1Model, kin: &mut Kinematics<'_>, state: &exbody_schema::TwinState) -> LinkPoses {
        let base = crate::viewer::iso(state.base_pos_m, state.base_quat_wxyz);
        let mut out = LinkPoses { tick: state.tick, links: self.names.clone(), twin: Vec::new(), reference: Vec::new() };
        for (q, wrists, poses) in [
            (&state.joint_pos_rad, state.wrist_pos_rad.as_deref(), &mut out.twin),
            (&state.ref_joint_pos_rad, None, &mut out.reference),
        ] {
            kin.update(&base, &crate::viewer::model_q_with_wrists(model, q, wrists));
            poses.reserve(7 * self.frames.len());
            for (body, body_from_link) in &self.frames {
                let t = kin.body_poses()[*body] * body_from_link;
                let r = t.rotation.quaternion();
                poses.extend([t.translation.x, t.translation.y, t.translation.z, r.w, r.i, r.j, r.k]);
            }
        }
        out
    }
}

/// Publishes every record's twin state, its link poses (the server's forward kinematics, so
/// viewers need none) and the session metadata; runs until the queue closes.
pub fn spawn_publisher(
    session: zenoh::Session,
    keys: Keys,
    meta: SessionMeta,
    inputs: Arc<Inputs>,
    model: Arc<G1Model>,
    rx: Receiver<Arc<TickRecord>>,
) -> Result<JoinHandle<()>> {
    let latest_info: Arc<Mutex<Vec<u8>>> = Arc::new(Mutex::new(encode(&meta.info(&inputs, None))));
    let info_for_query = Arc::clone(&latest_info);
    let info_key = keys.session_info();
    let queryable = session
        .declare_queryable(info_key.as_str())
        .callback(move |query| {
            let payload = info_for_query.lock().unwrap_or_else(|p| p.into_inner()).clone();
            if let Err(e) = query.reply(query.key_expr().clone(), payload).wait() {
                tracing::debug!("session info query reply failed: {e}");
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {info_key}: {e}"))?;
    let state_pub = session
        .declare_publisher(keys.twin_state())
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys.twin_state()))?;
    let links_pub = session
        .declare_publisher(keys.twin_links())
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys.twin_links()))?;
    let handle = std::thread::Builder::new().name("zenoh-publisher".into()).spawn(move || {
        let _queryable = queryable;
        let drawn = DrawnLinks::new(&model);
        let mut kin = Kinematics::new(&model);
        let mut last_info = Instant::now() - Duration::from_secs(10);
        let mut known_sources = 0usize;
        for rec in rx.iter() {
            let state = rec.twin_state();
            if let Err(e) = state_pub.put(encode(&state)).wait() {
                tracing::debug!("twin state publish failed: {e}");
            }
            if let Err(e) = links_pub.put(encode(&drawn.poses(&model, &mut kin, &state))).wait() {
                tracing::debug!("link poses publish failed: {e}");
            }
            let n_sources = inputs.source_names().len();
            let dynamic_changed = std::mem::take(&mut lock_info(&meta.dynamic).changed);
            if rec.info_changed || dynamic_changed || n_sources != known_sources || last_info.elapsed() >= Duration::from_secs(1) {
                known_sources = n_sources;
                let bytes = encode(&meta.info(&inputs, Some(&rec)));
                *latest_info.lock().unwrap_or_else(|p| p.into_inner()) = bytes.clone();
                if let Err(e) = session.put(info_key.as_str(), bytes).wait() {
                    tracing::debug!("session info publish failed: {e}");
                }
                last_info = Instant::now();
            }
        }
    })?;
    Ok(handle)
}
