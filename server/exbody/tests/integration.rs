//! Integration tests of the server crate (one test binary): the loop under bad input, and the
//! zenoh round trip of every message type across two processes (Rust ↔ Python).

mod common;
use common::{needed, repo_root};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exbody::rt::{Inputs, LiveInputs, RtLoop, SimClock, SinkQueue};
use exbody_motion::BuiltinProgram;
use exbody_schema::{
    Control, ControlCommand, HumanPoseFrame, MotionFrame, SessionInfo, TwinState, VelocityCommand, decode, encode, samples,
};
use exbody_twin::{Controller, ReferencePd, Twin, TwinConfig};
use zenoh::Wait;


fn python() -> PathBuf {
    std::env::var("EXBODY_PYTHON").map(PathBuf::from).unwrap_or_else(|_| repo_root().join(".venv/bin/python"))
}

fn make_loop(inputs: Arc<Inputs>, sinks: Vec<SinkQueue>) -> RtLoop {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let urdf = exbody::assets::find_g1_urdf(None).expect("G1 URDF (run ./dev setup)");
    let text = std::fs::read_to_string(urdf).expect("read urdf");
    let model = Arc::new(exbody_twin::prepare_model(&text, &cfg).expect("model"));
    let twin = Twin::new(model, cfg.clone()).expect("twin");
    let controllers: Vec<Box<dyn Controller>> =
        vec![Box::new(ReferencePd::from_config(&cfg))];
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(inputs, builtin)), sinks).expect("loop")
}

#[test]
fn loop_counts_bad_payloads_and_keeps_running() {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("test", 1000);
    let rx = sink.receiver();
    let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);

    let good = samples::motion_frame();
    let mut nan = good.clone();
    nan.joint_pos_rad[3] = f64::NAN;
    let mut short = good.clone();
    short.joint_pos_rad.pop();
    let key = "exbody/motion/test";
    inputs.offer_motion(key, b"\xff\x00garbage");
    inputs.offer_motion(key, &encode(&nan));
    inputs.offer_motion(key, &encode(&short));
    inputs.offer_motion(key, &encode(&good)[..20]);
    inputs.offer_control("exbody/control", b"not cbor");
    inputs.offer_velocity("exbody/cmd_vel/x", &encode(&VelocityCommand { vx_mps: f64::NAN, ..samples::velocity_command() }));
    assert_eq!(inputs.rejected(), 6);

    let stop = AtomicBool::new(false);
    lp.run(&mut SimClock::default(), &stop, Some(25));
    // A good frame from a bus source, then switch to it.
    inputs.offer_motion("exbody/motion/builtin", &encode(&good));
    inputs.push_control(Control { sender: "t".into(), seq: 0, command: ControlCommand::SelectSource { name: "builtin".into() } });
    let mut other = good.clone();
    other.source = "cam".into();
    inputs.offer_motion("exbody/motion/cam", &encode(&other));
    inputs.push_control(Control { sender: "t".into(), seq: 1, command: ControlCommand::SelectSource { name: "cam".into() } });
    inputs.push_control(Control { sender: "t".into(), seq: 2, command: ControlCommand::SelectPolicy { name: "no_such".into() } });
    let summary = lp.run(&mut SimClock::default(), &stop, Some(25));
    assert_eq!(summary.ticks, 50);
    assert_eq!(summary.rejected_msgs, 6);

    let records: Vec<_> = rx.try_iter().collect();
    assert_eq!(records.len(), 50, "one record per tick");
    let last = records.last().expect("records");
    assert_eq!(&*last.source, "cam");
    assert_eq!(last.reference.as_deref(), Some(&other));
    assert_eq!(&*last.controller, "reference_pd", "unknown policy request ignored");
    assert!(records[25].controls.len() == 3 && records[25].info_changed);
    assert!(records.iter().all(|r| r.sensors.joint_pos_rad.iter().all(|q| q.is_finite())));
    assert_eq!(records[10].rejected_msgs, 6);
}

#[test]
fn full_sink_drops_oldest_and_counts() {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("slow", 4);
    let rx = sink.receiver();
    let mut lp = make_loop(inputs, vec![sink.clone()]);
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(10));
    let ticks: Vec<u64> = rx.try_iter().map(|r| r.tick).collect();
    assert_eq!(ticks, vec![6, 7, 8, 9], "the newest records survive");
    assert_eq!(sink.dropped(), 6);
}

#[test]
fn paused_twin_holds_still() {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 100);
    let rx = sink.receiver();
    let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(5));
    inputs.push_control(Control { sender: "t".into(), seq: 0, command: ControlCommand::Pause });
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(5));
    let recs: Vec<_> = rx.try_iter().collect();
    assert!(recs[5].paused);
    assert_eq!(recs[5].sensors.joint_pos_rad, recs[9].sensors.joint_pos_rad);
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("free port")
}

/// Every message type: Rust encodes → Python (another process) decodes strictly and re-encodes
/// → Rust decodes and compares. A NaN payload comes back as a Python-side error.
#[test]
fn zenoh_round_trip_of_every_message_type_with_python() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").expect("mode");
    config.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
    config.insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]")).expect("listen");
    let session = zenoh::open(config).wait().expect("zenoh session");
    let prefix = format!("rt{}", std::process::id());

    let received: Arc<Mutex<Vec<(String, Vec<u8>)>>> = Arc::default();
    let ready = Arc::new(AtomicBool::new(false));
    let r2 = Arc::clone(&received);
    let _back = session
        .declare_subscriber(format!("{prefix}/rt/back/*"))
        .callback(move |s| r2.lock().expect("lock").push((s.key_expr().to_string(), s.payload().to_bytes().to_vec())))
        .wait()
        .expect("sub back");
    let errors: Arc<Mutex<Vec<String>>> = Arc::default();
    let e2 = Arc::clone(&errors);
    let _err = session
        .declare_subscriber(format!("{prefix}/rt/err"))
        .callback(move |s| e2.lock().expect("lock").push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()))
        .wait()
        .expect("sub err");
    let rd = Arc::clone(&ready);
    let _ready = session
        .declare_subscriber(format!("{prefix}/rt/ready"))
        .callback(move |_| rd.store(true, std::sync::atomic::Ordering::SeqCst))
        .wait()
        .expect("sub ready");

    let all = samples::all_encoded();
    let mut child = Command::new(python())
        .arg(repo_root().join("tests/python/echo_peer.py"))
        .args(["--connect", &endpoint, "--prefix", &prefix, "--count", &(all.len() + 1).to_string(), "--timeout-secs", "60"])
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn the Python echo peer (run ./dev setup)");

    let deadline = Instant::now() + Duration::from_secs(60);
    while !ready.load(std::sync::atomic::Ordering::SeqCst) {
        assert!(Instant::now() < deadline, "python peer never became ready");
        std::thread::sleep(Duration::from_millis(50));
    }
    for (kind, bytes) in &all {
        session.put(format!("{prefix}/rt/out/{kind}"), bytes.clone()).wait().expect("put");
    }
    let mut nan = samples::motion_frame();
    nan.joint_pos_rad[7] = f64::NAN;
    session.put(format!("{prefix}/rt/out/motion_frame"), encode(&nan)).wait().expect("put nan");

    while received.lock().expect("lock").len() < all.len() || errors.lock().expect("lock").is_empty() {
        assert!(Instant::now() < deadline, "timed out: {} of {} echoes", received.lock().expect("lock").len(), all.len());
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = child.wait().expect("python peer exit");
    assert!(status.success(), "python peer failed: {status}");

    let got = received.lock().expect("lock").clone();
    assert_eq!(got.len(), all.len());
    let controls: Vec<Control> = got.iter().filter(|(k, _)| k.ends_with("/control")).map(|(_, b)| decode(b).expect("control")).collect();
    assert_eq!(controls, samples::controls());
    for (key, bytes) in &got {
        match key.rsplit('/').next().unwrap_or_default() {
            "motion_frame" => assert_eq!(decode::<MotionFrame>(bytes).expect("mf"), samples::motion_frame()),
            "human_pose_frame" => assert_eq!(decode::<HumanPoseFrame>(bytes).expect("hp"), samples::human_pose_frame()),
            "velocity_command" => assert_eq!(decode::<VelocityCommand>(bytes).expect("vc"), samples::velocity_command()),
            "twin_state" => assert_eq!(decode::<TwinState>(bytes).expect("ts"), samples::twin_state()),
            "session_info" => assert_eq!(decode::<SessionInfo>(bytes).expect("si"), samples::session_info()),
            "control" => {}
            other => panic!("unexpected kind {other}"),
        }
    }
    let errs = errors.lock().expect("lock").clone();
    assert!(errs.iter().any(|e| e.contains("joint_pos_rad") && e.contains('7')), "python names the NaN: {errs:?}");
}

/// The in-process built-in program and the Python publisher's program are the same motion.
#[test]
fn builtin_program_matches_its_python_twin() {
    for walk in [false, true] {
        compare_builtin_with_python(walk);
    }
}

fn compare_builtin_with_python(walk: bool) {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let program = BuiltinProgram::embedded_with(cfg.default_pose(), cfg.sim.spawn_height_m, walk).expect("builtin");
    // A loop and a half: the walk's x carries over into the next loop.
    let n = (1.5 * program.duration_secs() / 0.02) as usize + 10;
    let mut cmd = Command::new(python());
    cmd.arg(repo_root().join("motion_sources/builtin_source.py")).args(["--dump", &n.to_string(), "--dt", "0.02"]);
    if walk {
        cmd.arg("--walk");
    }
    let out = cmd.output().expect("run builtin_source.py --dump");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let mut compared = 0;
    let mut max_err: f64 = 0.0;
    let mut walked: f64 = 0.0;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("json line");
        let t = v["t"].as_f64().expect("t");
        let s = program.sample(t);
        assert_eq!(v["clip"].as_str(), Some(s.clip.as_str()), "clip at t = {t}");
        assert_eq!(v["label"].as_str(), Some(s.label.as_str()));
        let joints: Vec<f64> = v["joints"].as_array().expect("joints").iter().map(|x| x.as_f64().expect("f64")).collect();
        assert_eq!(joints.len(), 23);
        for (a, b) in joints.iter().zip(s.joint_pos_rad) {
            max_err = max_err.max((a - b).abs());
        }
        max_err = max_err.max((v["root_z"].as_f64().expect("root_z") - s.root_z_m).abs());
        max_err = max_err.max((v["root_x"].as_f64().expect("root_x") - s.root_x_m).abs());
        max_err = max_err.max((v["root_vx"].as_f64().expect("root_vx") - s.root_vx_mps).abs());
        walked = walked.max(s.root_x_m);
        compared += 1;
    }
    assert_eq!(compared, n);
    assert!(max_err < 1e-9, "Rust and Python programs differ by {max_err} (walk {walk})");
    assert_eq!(walked > 4.0, walk, "walked {walked} m (walk {walk})");
}

/// The Python mirror (`motion_sources/exbody_msgs.py`) has exactly the Rust schema's fields,
/// message by message and for the nested structs, as serde itself sees the Rust types (the
/// samples serialised to JSON): a field added on one side only fails here, by name.
#[test]
fn python_schema_mirror_has_the_rust_fields() {
    fn keys(v: serde_json::Value) -> Vec<String> {
        let mut k: Vec<String> = v.as_object().expect("a struct").keys().cloned().collect();
        k.sort();
        k
    }
    let mut rust = std::collections::BTreeMap::new();
    let mf = samples::motion_frame();
    rust.insert("LookaheadFrame", keys(serde_json::to_value(&mf.lookahead[0]).expect("json")));
    rust.insert("MotionFrame", keys(serde_json::to_value(&mf).expect("json")));
    rust.insert("HumanPoseFrame", keys(serde_json::to_value(samples::human_pose_frame()).expect("json")));
    rust.insert("VelocityCommand", keys(serde_json::to_value(samples::velocity_command()).expect("json")));
    rust.insert("Control", keys(serde_json::to_value(&samples::controls()[0]).expect("json")));
    rust.insert("TwinState", keys(serde_json::to_value(samples::twin_state()).expect("json")));
    let info = samples::session_info();
    rust.insert("ReplayStatus", keys(serde_json::to_value(info.replay.clone().expect("sample replay")).expect("json")));
    rust.insert("SessionInfo", keys(serde_json::to_value(&info).expect("json")));
    let script = format!(
        "import json, sys\nsys.path.insert(0, {dir:?})\nimport exbody_msgs as M\nrust = json.loads(sys.argv[1])\n\
         bad = []\nfor name, fields in rust.items():\n    py = sorted(f[0] for f in getattr(M, name).FIELDS)\n\
             if py != fields:\n        bad.append(f'{{name}}: only in Rust {{sorted(set(fields) - set(py))}}, only in Python {{sorted(set(py) - set(fields))}}')\n\
         print('\\n'.join(bad))\nsys.exit(1 if bad else 0)\n",
        dir = repo_root().join("motion_sources").display().to_string()
    );
    let out = Command::new(python())
        .args(["-c", &script, &serde_json::to_string(&rust).expect("json")])
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "the Python mirror differs from the Rust schema:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The shipped, commented zenoh config parses (docs and parser cannot drift).
#[test]
fn shipped_zenoh_config_parses() {
    let path = repo_root().join("server/config/zenoh.json5");
    let config = zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let text = format!("{config:?}");
    assert!(text.contains("127.0.0.1:7447"), "loopback listen endpoint present");
}


/// A policy that returns NaN is clamped, counted, and replaced by the standing controller
/// without a fall.
#[test]
fn failing_policy_falls_back_to_the_standing_controller() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let (controllers, manifests) =
        exbody::session::controllers(&cfg, &model, &[repo_root().join("policies/test_models/nan_policy.toml")]).expect("controllers");
    assert_eq!(manifests.len(), 2);
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 500);
    let rx = sink.receiver();
    let mut lp = RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(inputs, builtin)), vec![sink]).expect("loop");
    lp.select_controller("broken_nan").expect("select");
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(250));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(&*recs[0].controller, "broken_nan");
    let switch = recs.iter().position(|r| &*r.controller == "reference_pd").expect("fell back");
    assert!(switch <= 4, "fallback after {switch} ticks");
    assert!(recs[switch].info_changed, "the switch is announced");
    assert!(recs.iter().all(|r| r.targets_rad.iter().all(|t| t.is_finite())), "no NaN ever reaches the twin");
    assert!(recs.iter().all(|r| !r.sensors.fallen), "no fall");
    assert!(recs[switch..].iter().all(|r| &*r.controller == "reference_pd"));
}

/// The reference PD under another name, whose `act` stalls for `stall` in `stalls` ticks from
/// tick `slow_from` on (a policy that overruns its tick).
struct Stalling {
    inner: exbody_twin::ReferencePd,
    ticks: u64,
    slow_from: u64,
    stall: Duration,
    /// How many slow ticks.
    stalls: u64,
}

impl exbody_twin::Controller for Stalling {
    fn name(&self) -> &str {
        "stalling"
    }
    fn gains(&self) -> exbody_twin::Gains {
        self.inner.gains()
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.ticks += 1;
        if self.ticks > self.slow_from && self.ticks <= self.slow_from.saturating_add(self.stalls) {
            std::thread::sleep(self.stall);
        }
        self.inner.act(input)
    }
}

/// The inference watchdog: a controller that takes 40 ms a tick (budget 15 ms) is replaced by
/// the standing controller after its third overrun in a row, through a recorded
/// `select_policy` from "watchdog"; a lone 40 ms tick is forgiven, a 400 ms one is not;
/// without the watchdog (a replay) nothing is replaced.
#[test]
fn a_policy_that_overruns_its_tick_is_replaced_by_the_standing_controller() {
    let run = |budget: Option<Duration>, stall: Duration, stalls: u64| {
        let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
        let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
        let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
        let stalling = Stalling { inner: exbody_twin::ReferencePd::from_config(&cfg), ticks: 0, slow_from: 50, stall, stalls };
        let controllers: Vec<Box<dyn exbody_twin::Controller>> = vec![Box::new(exbody_twin::ReferencePd::from_config(&cfg)), Box::new(stalling)];
        let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
        let sink = SinkQueue::new("t", 500);
        let rx = sink.receiver();
        let mut lp = RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(Arc::new(Inputs::default()), builtin)), vec![sink]).expect("loop");
        lp.select_controller("stalling").expect("select");
        lp.set_policy_budget(budget);
        lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(60));
        rx.try_iter().collect::<Vec<_>>()
    };
    let budget = Some(Duration::from_millis(15));
    let recs = run(budget, Duration::from_millis(40), u64::MAX);
    // Ticks 50, 51, 52 are slow; from tick 53 the standing controller acts.
    assert!(recs[..53].iter().all(|r| &*r.controller == "stalling"), "replaced before three overruns");
    assert!(recs[53..].iter().all(|r| &*r.controller == "reference_pd"), "not replaced after the overruns");
    let c = &recs[53].controls;
    assert!(
        c.len() == 1 && c[0].sender == "watchdog" && c[0].command == ControlCommand::SelectPolicy { name: "reference_pd".into() },
        "{c:?}"
    );
    assert!(recs[50].compute_us > 30_000.0, "the slow tick took {} µs", recs[50].compute_us);
    // One slow tick (a preempted thread looks the same): forgiven.
    let recs = run(budget, Duration::from_millis(40), 1);
    assert!(recs.iter().all(|r| &*r.controller == "stalling" && r.controls.is_empty()));
    // One stall of 400 ms: replaced at once.
    let recs = run(budget, Duration::from_millis(400), 1);
    assert!(recs[51..].iter().all(|r| &*r.controller == "reference_pd") && &*recs[50].controller == "stalling");
    // No watchdog: the slow controller stays.
    let recs = run(None, Duration::from_millis(40), u64::MAX);
    assert!(recs.iter().all(|r| &*r.controller == "stalling" && r.controls.is_empty()));
}

#[test]
fn a_policy_that_does_not_match_its_manifest_is_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("exbody-bad-manifest-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("policies")).expect("dir");
    std::fs::write(dir.join("Cargo.toml"), "").expect("a repository root marker");
    let text = std::fs::read_to_string(repo_root().join("policies/test_models/nan_policy.toml"))
        .expect("fixture")
        .replace("input_size = 6", "input_size = 9")
        .replace("[[obs]]\nterm = \"projected_gravity\"", "[[obs]]\nterm = \"projected_gravity\"\n\n[[obs]]\nterm = \"base_ang_vel\"")
        .replace("path = \"policies/test_models/", &format!("path = \"{}/policies/test_models/", repo_root().display()));
    let path = dir.join("policies/bad.toml");
    std::fs::write(&path, text).expect("write");
    let err = exbody::assets::load_policy(&path).err().expect("refused").to_string();
    assert!(err.contains("9") && err.contains("6"), "{err}");
}

// ---- fidelity harness ------------------------------------------------------------------------

use exbody::fidelity::{self, MujocoSim, RapierSim, RunMetrics, Sim};

#[test]
fn fidelity_command_clip_section_and_verdict() {
    let text = std::fs::read_to_string(repo_root().join("policies/unitree_rl_lab_g1_29dof_velocity.toml")).expect("manifest");
    let m = exbody_policy::Manifest::from_toml(&text).expect("parses");
    // deploy.yaml's joystick ranges: vx [-0.5, 1], vy ±0.3, wz ±0.2.
    assert_eq!(fidelity::effective_command(&m, [0.0, 0.0, 0.5]), [0.0, 0.0, 0.2]);
    assert_eq!(fidelity::effective_command(&m, [2.0, -1.0, -0.1]), [1.0, -0.3, -0.1]);

    let run = |fell: bool, lin: f64, r: Option<f64>| RunMetrics {
        survived_secs: if fell { 3.0 } else { 20.0 },
        fell,
        lin_vel_err: lin,
        ref_joint_err: r,
        ..Default::default()
    };
    assert!(fidelity::verdict(&run(false, 0.12, None), &run(false, 0.10, None)).0);
    assert!(!fidelity::verdict(&run(false, 0.16, None), &run(false, 0.10, None)).0, "1.6x is beyond 1.5x");
    assert!(!fidelity::verdict(&run(false, 0.06, None), &run(false, 0.10, None)).0, "0.6x is below 1/1.5: two-sided");
    assert!(fidelity::verdict(&run(false, 0.07, None), &run(false, 0.10, None)).0, "0.7x is within");
    assert!(!fidelity::verdict(&run(true, 0.05, None), &run(false, 0.10, None)).0, "falls where MuJoCo survives");
    assert!(!fidelity::verdict(&run(false, 0.05, None), &run(true, 0.10, None)).0, "survives where MuJoCo falls");
    assert!(!fidelity::verdict(&run(true, 0.50, None), &run(true, 0.40, None)).0, "both fall: shows nothing");
    assert!(fidelity::verdict(&run(false, 0.001, None), &run(false, 0.0001, None)).0, "both near zero: absolute");
    assert!(fidelity::verdict(&run(false, 0.000, None), &run(false, 0.011, None)).0, "0.000 vs 0.011: within 0.02");
    assert!(!fidelity::verdict(&run(false, 0.019, None), &run(false, 0.0, None)).1.contains("= "), "no ratio of near-zero errors");
    // Tracking policies are judged on the reference joint error, not the velocity.
    assert!(fidelity::verdict(&run(false, 0.9, Some(0.08)), &run(false, 0.1, Some(0.07))).0);
    assert!(!fidelity::verdict(&run(false, 0.1, Some(0.2)), &run(false, 0.1, Some(0.1))).0);

    let dir = std::env::temp_dir().join(format!("exbody-fid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let md = dir.join("F.md");
    std::fs::write(&md, "# Title\n\nhand-written notes\n").expect("write");
    let section = |body: &str| format!("<!-- fidelity:p -->\n{body}\n<!-- /fidelity:p -->\n");
    fidelity::write_section(&md, "p", &section("first")).expect("append");
    fidelity::write_section(&md, "q", "<!-- fidelity:q -->\nother\n<!-- /fidelity:q -->\n").expect("append q");
    fidelity::write_section(&md, "p", &section("second")).expect("replace");
    let text = std::fs::read_to_string(&md).expect("read");
    assert!(text.starts_with("# Title\n\nhand-written notes\n"), "{text}");
    assert!(text.contains("second") && !text.contains("first"), "{text}");
    assert!(text.find("fidelity:p").unwrap() < text.find("fidelity:q").unwrap(), "replaced in place: {text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The same stand scenario in the twin and in MuJoCo: both stand with the stiff reference PD,
/// the harness measures what it should (no motion: tiny velocity error; samples after the
/// settle time only).
#[test]
fn fidelity_scenario_runs_in_both_simulators() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let mut pd = ReferencePd::from_config(&cfg);
    let initial = cfg.default_pose();
    let mut rapier = RapierSim::new(Arc::clone(&model), cfg.clone());
    let r = fidelity::run_scenario(&mut rapier, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("rapier");
    assert!(!r.fell, "{r:?}");
    assert_eq!(r.samples, 100, "3 s at 50 Hz minus the 1 s settle time");
    assert!(r.lin_vel_err < 0.05 && r.yaw_rate_err < 0.05, "standing still: {r:?}");
    assert!(r.tau_mean > 1.0 && r.tau_peak >= r.tau_mean, "PD holds the robot up: {r:?}");

    let mut mj = MujocoSim::spawn(&python(), Some("implicitfast"), cfg.clone()).expect("the MuJoCo peer starts");
    let m = fidelity::run_scenario(&mut mj, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("mujoco");
    assert!(!m.fell, "{m:?}");
    assert!(m.lin_vel_err < 0.05, "{m:?}");
    // Same robot, same PD: the mean torques agree within a factor 2.
    assert!((0.5..2.0).contains(&(r.tau_mean / m.tau_mean)), "rapier {} vs MuJoCo {}", r.tau_mean, m.tau_mean);
    // A second scenario on the same peer starts from a fresh reset.
    let m2 = fidelity::run_scenario(&mut mj, &mut pd, &initial, [0.0; 3], [0.0; 3], 3.0, 1.0, cfg.control_hz()).expect("mujoco again");
    assert_eq!(m2.samples, m.samples);
    assert!((m2.tau_mean - m.tau_mean).abs() < 1e-9, "MuJoCo is deterministic from a reset");
    assert_eq!(mj.label(), "MuJoCo");
}

/// The ExBody2 teacher observes `keybody_diff`: the server wires the twin's key-body FK into
/// it, so no observation is built without robot keypoints (the student has no such term).
#[test]
fn teacher_policy_gets_robot_keypoints_from_the_twin() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let s = twin.sensors();
    let input = exbody_twin::ControlInput { sensors: &s, reference: None, velocity_cmd: [0.0; 3] };

    let teacher = repo_root().join("policies/exbody2_teacher.toml");
    let mut bare = exbody::assets::load_policy(&teacher).expect("teacher");
    bare.act(&input);
    assert_eq!(bare.observation_stats().missing_robot_keypoints, 1, "unwired: keypoints missing");

    let mut wired = exbody::assets::load_policy(&teacher).expect("teacher");
    assert!(exbody::session::wire_keypoints(&mut wired, &model, &cfg).expect("wires"));
    for _ in 0..3 {
        wired.act(&input);
    }
    assert_eq!(wired.observation_stats().missing_robot_keypoints, 0);
    // The keybody_diff block differs from the unwired one (robot keypoints are not zeros).
    assert_ne!(wired.last_observation(), bare.last_observation());

    // The student reads the reference's key bodies: a frame without them (the built-in
    // program's) gets the forward kinematics of its own pose, not zeros.
    let student_manifest = repo_root().join("policies/exbody2_student.toml");
    let mut unwired = exbody::assets::load_policy(&student_manifest).expect("student");
    let mut student = exbody::assets::load_policy(&student_manifest).expect("student");
    assert!(exbody::session::wire_keypoints(&mut student, &model, &cfg).expect("wires"), "the student reads reference key bodies");
    let mut frame = samples::motion_frame();
    frame.keypoints_m = None;
    let input = exbody_twin::ControlInput { sensors: &s, reference: Some(&frame), velocity_cmd: [0.0; 3] };
    student.act(&input);
    unwired.act(&input);
    let mut want = [0.0; 36];
    exbody_twin::KeypointFk::new(Arc::clone(&model)).expect("fk").compute(&exbody::eval::reference_sensors(&frame, &cfg), &mut want);
    // ref_keypoints_local: after 10 x 75 proprio and 23 reference joints
    let block = |p: &exbody_policy::OnnxPolicy| p.last_observation()[773..809].to_vec();
    let got = block(&student);
    assert!(want.iter().any(|v| v.abs() > 0.05), "a real pose has key bodies away from the pelvis");
    for (g, w) in got.iter().zip(want) {
        assert!((f64::from(*g) - w).abs() < 1e-5, "student ref key bodies {got:?} vs FK {want:?}");
    }
    assert!(block(&unwired).iter().all(|v| *v == 0.0), "unwired, a frame without key bodies reads zeros");
}

/// Observation layouts built by the engine on a state recorded by the demo
/// (`recordings/samples/demo.exrec`), against vectors computed here by hand from the same
/// recorded numbers: the Isaac Lab velocity layout (480, term-major, 5-step history) and the
/// ExBody2 student's proprioception (10 × 75, step-major) plus its reference joint block.
#[test]
fn observations_on_a_recorded_state_match_hand_computed_vectors() {
    use exbody_policy::{Manifest, ObservationBuilder, ObservationInput, ReferenceInput};
    use exbody_schema::{EXBODY2_JOINTS, G1_JOINTS_29};
    let rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    let cfg = TwinConfig::from_toml(&rec.header.twin_config_toml).expect("recorded config");
    let entry = &rec.ticks[200];
    let st = &entry.state;
    let arr = |v: &[f64]| -> [f64; 23] { std::array::from_fn(|i| v[i]) };
    let raw = exbody_twin::RawState {
        sim_time_secs: st.sim_time_secs,
        base_pos_m: st.base_pos_m,
        base_quat_wxyz: st.base_quat_wxyz,
        base_lin_vel_world_mps: st.base_lin_vel_mps,
        base_ang_vel_body_radps: st.base_ang_vel_radps,
        joint_pos_rad: arr(&st.joint_pos_rad),
        joint_vel_radps: arr(&st.joint_vel_radps),
        joint_torque_nm: arr(&st.joint_torque_nm),
        foot_contact: st.foot_contact,
        wrists: None,
    };
    let s = exbody_twin::Sensors::from_state(&raw, &cfg);
    // Gravity in the base frame by hand: -(third row of R)ᵀ for q = (w, x, y, z).
    let [w, x, y, z] = st.base_quat_wxyz;
    let g = [-2.0 * (x * z - w * y), -2.0 * (y * z + w * x), -(1.0 - 2.0 * (x * x + y * y))];
    let close = |a: &[f32], b: &[f64], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}: length");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((f64::from(*x) - y).abs() < 1e-5, "{what}[{i}]: engine {x} vs hand {y}");
        }
    };

    // Isaac Lab: policy joint i is URDF joint joint_ids_map[i] (deploy.yaml).
    let text = std::fs::read_to_string(repo_root().join("policies/unitree_rl_lab_g1_29dof_velocity.toml")).expect("manifest");
    let m = Manifest::from_toml(&text).expect("parses");
    const MAP: [usize; 29] = [0, 6, 12, 1, 7, 13, 2, 8, 14, 3, 9, 15, 22, 4, 10, 16, 23, 5, 11, 17, 24, 18, 25, 19, 26, 20, 27, 21, 28];
    let twin = |name: &str| EXBODY2_JOINTS.iter().position(|n| *n == name);
    let cmd = [entry.velocity_cmd[0].clamp(-0.5, 1.0), entry.velocity_cmd[1].clamp(-0.3, 0.3), entry.velocity_cmd[2].clamp(-0.2, 0.2)];
    let mut want = Vec::new();
    let mut push5 = |v: Vec<f64>| (0..5).for_each(|_| want.extend_from_slice(&v));
    push5(st.base_ang_vel_radps.iter().map(|v| 0.2 * v).collect());
    push5(g.to_vec());
    push5(cmd.to_vec());
    push5(MAP.iter().zip(&m.joints).map(|(u, j)| twin(G1_JOINTS_29[*u]).map_or(0.0, |t| st.joint_pos_rad[t] - j.default_rad)).collect());
    push5(MAP.iter().map(|u| twin(G1_JOINTS_29[*u]).map_or(0.0, |t| 0.05 * st.joint_vel_radps[t])).collect());
    push5(vec![0.0; 29]);
    let mut b = ObservationBuilder::new(&m);
    let a = vec![0.0f32; 29];
    let input = ObservationInput { sensors: &s, reference: ReferenceInput::None, velocity_cmd: entry.velocity_cmd, last_action: &a, robot_keypoints_local_m: None };
    close(b.build(&input), &want, "isaaclab on the recorded state");

    // ExBody2 student: 10 identical proprio steps (first build), then the reference joints.
    let text = std::fs::read_to_string(repo_root().join("policies/exbody2_student.toml")).expect("manifest");
    let m = Manifest::from_toml(&text).expect("parses");
    let reference = rec.ticks[..=200].iter().rev().find_map(|t| t.reference.clone()).expect("a reference by tick 200");
    let (roll, pitch, yaw) = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)).euler_angles();
    let mut step: Vec<f64> = (0..23).map(|i| st.joint_pos_rad[i] - m.joints[i].default_rad).collect();
    step.extend((0..23).map(|i| 0.05 * st.joint_vel_radps[i]));
    step.extend([0.0; 23]);
    step.extend(st.base_ang_vel_radps.iter().map(|v| 0.25 * v));
    step.extend([roll, pitch, yaw]);
    let want: Vec<f64> = (0..10).flat_map(|_| step.clone()).chain(reference.joint_pos_rad.iter().copied()).collect();
    let mut b = ObservationBuilder::new(&m);
    let a = vec![0.0f32; 23];
    let input = ObservationInput { sensors: &s, reference: ReferenceInput::Motion(&reference), velocity_cmd: [0.0; 3], last_action: &a, robot_keypoints_local_m: None };
    let obs = b.build(&input);
    assert_eq!(obs.len(), 819);
    close(&obs[..750 + 23], &want, "exbody2 student on the recorded state");
}

fn control(seq: u64, command: ControlCommand) -> Control {
    Control { sender: "t".into(), seq, command }
}

/// start/stop_recording mark a clip in the loop's records; a second start, a stray stop, and
/// the replay-only seek/set_speed change nothing in a live session.
#[test]
fn recording_controls_mark_a_clip_and_replay_controls_are_ignored_live() {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 100);
    let rx = sink.receiver();
    let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);
    let stop = AtomicBool::new(false);
    inputs.push_control(control(0, ControlCommand::StopRecording));
    inputs.push_control(control(1, ControlCommand::Seek { tick: 3 }));
    inputs.push_control(control(2, ControlCommand::SetSpeed { factor: 2.0 }));
    lp.run(&mut SimClock::default(), &stop, Some(5));
    inputs.push_control(control(3, ControlCommand::StartRecording));
    lp.run(&mut SimClock::default(), &stop, Some(5));
    inputs.push_control(control(4, ControlCommand::StartRecording));
    lp.run(&mut SimClock::default(), &stop, Some(5));
    inputs.push_control(control(5, ControlCommand::StopRecording));
    lp.run(&mut SimClock::default(), &stop, Some(5));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(recs.len(), 20);
    let clip: Vec<Option<u64>> = recs.iter().map(|r| r.clip_from_tick).collect();
    assert!(clip[..5].iter().all(Option::is_none), "{clip:?}");
    assert!(clip[5..15].iter().all(|c| *c == Some(5)), "the second start keeps the first: {clip:?}");
    assert!(clip[15..].iter().all(Option::is_none), "{clip:?}");
    assert_eq!(recs[0].controls.len(), 3, "ignored requests are still recorded");
    // Tick 0 always announces the session; the ignored requests change nothing else.
    assert!(recs[5].info_changed && !recs[10].info_changed && recs[15].info_changed);
    assert_eq!(lp.clip_from_tick(), None);
}

/// A live loop with the recorder: the clip marked between ticks 20 and 60 is written with
/// ticks 0..60 and its start in the header, and replays bit for bit.
#[test]
fn stop_recording_writes_a_clip_that_replays_exactly() {
    let dir = std::env::temp_dir().join(format!("exbody-clip-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("sess.exrec");
    let cfg_text = exbody_twin::DEFAULT_CONFIG_TOML.to_owned();
    let urdf = exbody::assets::find_g1_urdf(None).expect("G1 URDF (run ./dev setup)");
    let urdf_hash = exbody::recording::fnv1a64(std::fs::read_to_string(&urdf).expect("urdf").as_bytes());
    let header = exbody::recording::RecordingHeader {
        format_version: exbody::recording::FORMAT_VERSION,
        schema_version: exbody_schema::SCHEMA_VERSION,
        exbody_version: "test".into(),
        session_id: "sess".into(),
        started_unix_secs: 0.0,
        twin_config_toml: cfg_text,
        urdf_hash,
        controllers: vec![exbody::recording::ControllerInfo {
            name: "reference_pd".into(),
            hash: {
                let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
                ReferencePd::from_config(&cfg).content_hash()
            },
            manifest: None,
        }],
        initial_source: "builtin".into(),
        initial_controller: None,
        control_hz: 50.0,
        physics_hz: 500.0,
        host: "test".into(),
        trimmed_from: None,
        clip_from_tick: None,
        loop_options: Default::default(),
    };
    let written: Arc<Mutex<Vec<PathBuf>>> = Arc::default();
    let w2 = Arc::clone(&written);
    let q = SinkQueue::new("recorder", 1000);
    let recorder = exbody::recording::spawn_recorder(&path, &header, q.receiver(), || 0, Some(Arc::new(move |p| w2.lock().expect("lock").push(p))))
        .expect("recorder");
    let inputs = Arc::new(Inputs::default());
    let mut lp = make_loop(Arc::clone(&inputs), vec![q]);
    let stop = AtomicBool::new(false);
    lp.run(&mut SimClock::default(), &stop, Some(20));
    inputs.push_control(control(0, ControlCommand::StartRecording));
    lp.run(&mut SimClock::default(), &stop, Some(40));
    inputs.push_control(control(1, ControlCommand::StopRecording));
    lp.run(&mut SimClock::default(), &stop, Some(40));
    drop(lp);
    assert_eq!(recorder.join().expect("recorder thread").expect("recorder"), 100);
    let clip_path = exbody::recording::clip_path(&path, "sess", 1);
    assert_eq!(*written.lock().expect("lock"), vec![clip_path.clone()]);
    let clip = exbody::recording::read_recording(&clip_path).expect("clip");
    assert_eq!(clip.header.clip_from_tick, Some(20));
    assert_eq!(clip.ticks.len(), 60);
    let full = exbody::recording::read_recording(&path).expect("full");
    assert_eq!(full.ticks.len(), 100);
    assert_eq!(clip.ticks[..], full.ticks[..60], "the clip is the session's first 60 ticks");
    let (outcome, replayed) = exbody::replay::replay_headless(&clip, None, None, None).expect("replay");
    assert_eq!(outcome.first_divergence, None);
    assert_eq!(replayed.len(), 60);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A replay loop over the committed sample with the reference PD and the two ExBody2 fixture
/// policies; the student takes over at tick 40 and the teacher (key-body FK) at tick 260.
fn sample_loop_with_policies(rec: &exbody::recording::Recording, wrap: fn(Box<dyn Controller>) -> Box<dyn Controller>) -> RtLoop {
    let config = TwinConfig::from_toml(&rec.header.twin_config_toml).expect("recorded config");
    let (model, _, _) = exbody::session::load_model(&config, None).expect("model");
    let manifests = [repo_root().join("policies/exbody2_student.toml"), repo_root().join("policies/exbody2_teacher.toml")];
    let (ctrls, _) = exbody::session::controllers(&config, &model, &manifests).expect("controllers");
    let twin = Twin::new(Arc::clone(&model), config).expect("twin");
    let inputs = exbody::recording::ReplayInputs::new(rec);
    let ctrls = ctrls.into_iter().map(wrap).collect();
    RtLoop::new(twin, ctrls, &rec.header.initial_source, Box::new(inputs), vec![]).expect("loop")
}

fn sample_with_policy_switches() -> exbody::recording::Recording {
    let mut rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    rec.ticks[40].controls.push(control(900, ControlCommand::SelectPolicy { name: "exbody2_student".into() }));
    rec.ticks[260].controls.push(control(901, ControlCommand::SelectPolicy { name: "exbody2_teacher".into() }));
    rec
}

/// A controller that cannot be copied (a third-party one without `boxed_clone`).
struct Opaque(Box<dyn Controller>);

impl Controller for Opaque {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn gains(&self) -> exbody_twin::Gains {
        self.0.gains()
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.0.act(input)
    }
    fn reset(&mut self) {
        self.0.reset()
    }
}

/// A loop checkpoint (twin physics with its contacts, ONNX policies' histories and last
/// actions, the replay inputs' position, the loop's bookkeeping) restored into the same loop
/// and into a fresh one steps on bit for bit; live inputs cannot be checkpointed.
#[test]
fn a_restored_loop_checkpoint_steps_on_bit_for_bit() {
    let rec = sample_with_policy_switches();
    let mut a = sample_loop_with_policies(&rec, |c| c);
    let mut first = Vec::new();
    let mut cp = None;
    while a.tick() < 400 {
        if a.tick() == 200 {
            cp = a.checkpoint();
        }
        first.push(exbody_schema::encode(&a.step_once().twin_state()));
    }
    let cp = cp.expect("a replay loop with ONNX policies can be checkpointed");
    assert_eq!(cp.tick(), 200);
    let controller_at = |t: usize| exbody_schema::decode::<TwinState>(&first[t]).expect("decode").controller;
    assert_eq!((controller_at(39), controller_at(40), controller_at(300)), ("reference_pd".into(), "exbody2_student".into(), "exbody2_teacher".into()));
    let mut b = sample_loop_with_policies(&rec, |c| c);
    for lp in [&mut a, &mut b] {
        assert!(lp.restore(&cp));
        assert_eq!(lp.tick(), 200);
        for t in 200..400 {
            let st = exbody_schema::encode(&lp.step_once().twin_state());
            assert!(st == first[t], "tick {t} differs after the restore");
        }
    }
    assert!(make_loop(Arc::new(Inputs::default()), vec![]).checkpoint().is_none(), "live inputs cannot be rewound");
    assert!(sample_loop_with_policies(&rec, |c| Box::new(Opaque(c))).checkpoint().is_none());
}

/// Seeking with checkpoints and without (a controller that cannot be copied: back replays from
/// the start): the same states, bit for bit, with policies switching on the way.
#[test]
fn seeks_restore_checkpoints_or_replay_from_the_start() {
    use exbody::replay::{CHECKPOINT_EVERY, Scrubber};
    let rec = sample_with_policy_switches();
    let mut plain = sample_loop_with_policies(&rec, |c| c);
    let truth: Vec<TwinState> = (0..rec.ticks.len()).map(|_| plain.step_once().twin_state()).collect();
    let mut with_cp = Scrubber::new(&rec, Box::new(|| Ok(sample_loop_with_policies(&rec, |c| c)))).expect("scrubber");
    let mut opaque = Scrubber::new(&rec, Box::new(|| Ok(sample_loop_with_policies(&rec, |c| Box::new(Opaque(c)))))).expect("scrubber");
    let last = rec.ticks.len() as u64 - 1;
    for target in [330, 30, 280, last, 251, 0, 499] {
        for sc in [&mut with_cp, &mut opaque] {
            assert_eq!(sc.seek(target).expect("seek"), target);
            let shown = sc.last().expect("shown").twin_state();
            assert_eq!(exbody_schema::encode(&shown), exbody_schema::encode(&truth[target as usize]), "seek {target}");
        }
    }
    let every = CHECKPOINT_EVERY;
    assert_eq!(with_cp.checkpoint_ticks(), (0..=last).step_by(every as usize).collect::<Vec<_>>());
    // Restored: 30 (cp 0), 280 (cp 250), 251 (cp 250), 0 (cp 0), 499 (cp 250); 330 and the
    // last tick step on from where the loop is.
    assert_eq!((with_cp.restores(), with_cp.rebuilds()), (5, 0));
    assert!(opaque.checkpoint_ticks().is_empty());
    assert_eq!((opaque.restores(), opaque.rebuilds()), (0, 3), "back to 30, 251 and 0 replay from the start");
}

/// A long seek (here: back without checkpoints, 598 ticks replayed from the start) shows where
/// it got to every beat: the states reached so far go to the sinks in order, the progress
/// callback hears their ticks, and the target's state comes last.
#[test]
fn a_long_seek_shows_its_progress() {
    let rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    let setup = exbody::replay::ReplaySetup::new(&rec, None, None).expect("setup");
    let sink = SinkQueue::new("shown", 1000);
    let rx = sink.receiver();
    let mut sc = setup.scrubber(&rec, None, vec![sink]).expect("scrubber");
    sc.disable_checkpoints();
    sc.set_seek_beat(Duration::from_millis(10));
    sc.seek(599).expect("seek to the end");
    let _ = rx.try_iter().count();
    let mut heard = Vec::new();
    assert_eq!(sc.seek_with(598, &mut |t| heard.push(t)).expect("seek back"), 598);
    let shown: Vec<u64> = rx.try_iter().map(|r| r.tick).collect();
    assert!(heard.len() >= 3, "a 598-tick seek at a 10 ms beat: {heard:?}");
    assert!(heard.windows(2).all(|w| w[0] < w[1]) && heard.iter().all(|&t| t < 598), "{heard:?}");
    assert_eq!(shown[..shown.len() - 1], heard[..], "each preview went to the sinks");
    assert_eq!(shown.last(), Some(&598));
    assert_eq!(sc.rebuilds(), 1);
}

/// A counterfactual branch: the sample as recorded up to tick 300, then the ExBody2 student
/// from the same state. Every state before the branch is the recorded one, bit for bit; from
/// tick 300 the student is in control and the states differ; the branch statistics cover
/// ticks 300 on.
#[test]
fn a_branch_replays_as_recorded_then_switches_controller() {
    let mut rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    let student = repo_root().join("policies/exbody2_student.toml");
    rec.header.controllers.push(exbody::recording::ControllerInfo {
        name: "exbody2_student".into(),
        hash: "offered".into(),
        manifest: Some(student.display().to_string()),
    });
    let (outcome, states) = exbody::replay::replay_branch_headless(&rec, "exbody2_student", 300).expect("branch");
    assert_eq!(states.len(), rec.ticks.len());
    for t in 0..300 {
        assert_eq!(exbody_schema::encode(&states[t]), exbody_schema::encode(&rec.ticks[t].state), "tick {t} before the branch");
    }
    assert!(states[300..].iter().all(|s| s.controller == "exbody2_student"));
    assert_eq!(outcome.first_divergence.as_ref().map(|d| d.0), Some(300), "{:?}", outcome.first_divergence);
    let (n, rec_after, _) = outcome.after_branch.clone().expect("branch stats");
    assert_eq!(n, 300);
    assert!(rec_after.mpjpe_rad[0] > 0.0 && rec_after.mpjpe_rad[0] != outcome.recorded.mpjpe_rad[0]);
    let err = exbody::replay::replay_branch_headless(&rec, "nope", 300).err().expect("unknown controller").to_string();
    assert!(err.contains("unknown controller `nope`") && err.contains("exbody2_student"), "{err}");
}

/// Seeks on the committed sample: forward steps unseen, backward restores a checkpoint, and
/// the state shown is the recorded one at the requested tick, bit for bit.
#[test]
fn seeking_a_replay_shows_the_recorded_state_at_the_tick() {
    let sample = repo_root().join("recordings/samples/demo.exrec");
    let mut rec = exbody::recording::read_recording(&sample).expect("sample");
    let setup = exbody::replay::ReplaySetup::new(&rec, None, None).expect("setup");
    let sink = SinkQueue::new("shown", 100);
    let rx = sink.receiver();
    let mut sc = setup.scrubber(&rec, None, vec![sink]).expect("scrubber");
    let total = rec.ticks.len() as u64;
    // Checkpoints at 0, 250, 500 (first pass); 121 steps on from 120; the end restores 250.
    for (target, expect_shown, restores) in [(300, 300, 0), (120, 120, 1), (121, 121, 1), (u64::MAX, total - 1, 2), (0, 0, 3)] {
        assert_eq!(sc.seek(target).expect("seek"), expect_shown);
        assert_eq!((sc.restores(), sc.rebuilds()), (restores, 0), "seek {target}");
        let shown: Vec<_> = rx.try_iter().collect();
        assert_eq!(shown.len(), 1, "only the target reaches the sinks (seek {target})");
        assert_eq!(shown[0].tick, expect_shown);
        assert_eq!(shown[0].twin_state(), rec.ticks[expect_shown as usize].state, "state at {expect_shown}");
        assert_eq!(sc.first_divergence(), None);
    }
    // Seeking to the tick shown re-sends it without stepping.
    assert_eq!(sc.seek(0).expect("seek"), 0);
    assert_eq!(rx.try_iter().map(|r| r.tick).collect::<Vec<_>>(), vec![0]);
    let (replayed, divergence) = sc.finish();
    assert_eq!(divergence, None);
    assert_eq!(replayed.len() as u64, total, "every tick stepped once in order");

    // A clip cannot be sought before its start.
    rec.header.clip_from_tick = Some(200);
    let mut sc = setup.scrubber(&rec, None, vec![]).expect("scrubber");
    assert_eq!(sc.first_tick(), 200);
    assert_eq!(sc.seek(50).expect("seek"), 200);
    assert_eq!(sc.last().map(|r| r.twin_state()), Some(rec.ticks[200].state.clone()));
}

/// `--rt-priority` / `--loop-cpu`: what the loop thread reports is what the OS applied; a CPU
/// that does not exist is refused with a note, never a crash.
#[cfg(target_os = "linux")]
#[test]
fn loop_thread_tuning_reports_what_the_os_applied() {
    let notes = std::thread::spawn(|| {
        let notes = exbody::session::tune_loop_thread(Some(10), Some(100_000));
        // SAFETY: pid 0 = this thread; the call only reads its scheduling policy.
        let policy = unsafe { libc::sched_getscheduler(0) };
        (notes, policy)
    })
    .join()
    .expect("thread");
    let (notes, policy) = notes;
    assert_eq!(notes.len(), 2, "{notes:?}");
    assert!(notes[0].starts_with("could not pin the control loop to CPU 100000"), "{notes:?}");
    if policy == libc::SCHED_FIFO {
        assert_eq!(notes[1], "control loop at real-time priority SCHED_FIFO 10");
    } else {
        assert!(notes[1].starts_with("real-time priority refused"), "{notes:?}");
    }
    let pinned = std::thread::spawn(|| exbody::session::tune_loop_thread(None, Some(0))).join().expect("thread");
    assert_eq!(pinned, vec!["control loop pinned to CPU 0".to_owned()]);
}

// ---------------------------------------------------------------- mimicry: the tracker in the loop


const TWIST2: &str = "policies/twist2_g1_29dof_tracker.toml";
const TWIST2_ONNX: &str = "policies/third_party/twist2/twist2_1017_20k.onnx";
const WALK_AMC: &str = "../shared/data/mocap/cmu/amc/02/02_01.amc";

/// A loop with wrists simulated, reference_pd and TWIST2 (active), shaping on, and `source`.
fn tracker_loop(sinks: Vec<SinkQueue>, inputs: Arc<Inputs>, clips: &[(&str, exbody_motion::player::ClipPlayer)], source: &str) -> RtLoop {
    tracker_loop_with(sinks, inputs, clips, source, false)
}

/// [`tracker_loop`]; `builtin_walk`: the built-in program with its walk (the demo's).
fn tracker_loop_with(
    sinks: Vec<SinkQueue>,
    inputs: Arc<Inputs>,
    clips: &[(&str, exbody_motion::player::ClipPlayer)],
    source: &str,
    builtin_walk: bool,
) -> RtLoop {
    let cfg = exbody::session::with_wrists(
        TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config"),
        Some(exbody_twin::config::WristMode::Pd),
    )
    .expect("wrists");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let (ctrls, _) = exbody::session::controllers(&cfg, &model, &[repo_root().join(TWIST2)]).expect("controllers");
    let builtin = BuiltinProgram::embedded_with(cfg.default_pose(), cfg.sim.spawn_height_m, builtin_walk).expect("builtin");
    let mut live = LiveInputs::new(inputs, builtin);
    for (name, p) in clips {
        live.add_clip(name, p.clone());
    }
    let mut lp = RtLoop::new(twin, ctrls, source, Box::new(live), sinks).expect("loop");
    lp.set_options(exbody::rt::LoopOptions { shaper: Some(Default::default()), ..Default::default() }).expect("options");
    lp.select_controller("twist2_g1_29dof_tracker").expect("tracker");
    lp
}

fn walk_player(looping: bool) -> Option<exbody_motion::player::ClipPlayer> {
    let amc = needed(WALK_AMC, "the CMU walk clip")?;
    let model = exbody::motion_cli::robot_model(None).expect("retarget model");
    let cache = std::env::temp_dir().join("exbody-test-library");
    let track = exbody::motion_cli::load_track(&amc, &model, &cache).expect("track");
    let opts = exbody_motion::player::PlayOptions { looping, ..Default::default() };
    Some(exbody_motion::player::ClipPlayer::new(track, opts).expect("player"))
}

#[test]
fn the_tracker_follows_a_shared_walk_for_20_s_without_falling() {
    let (Some(_), Some(player)) = (needed(TWIST2_ONNX, "the TWIST2 tracker: ./dev setup links or downloads it"), walk_player(true))
    else {
        return;
    };
    let sink = SinkQueue::new("t", 1100);
    let rx = sink.receiver();
    let mut lp = tracker_loop(vec![sink], Arc::new(Inputs::default()), &[("clip:walk", player)], "clip:walk");
    let summary = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(1000));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(summary.falls, 0, "the tracker fell on the walk");
    assert!(recs.iter().all(|r| &*r.controller == "twist2_g1_29dof_tracker"), "the tracker lost control");
    // It walks: the base travels (CMU 02_01 covers ~3 m per pass), and the joints follow.
    let travelled = {
        let (a, b) = (recs[0].sensors.base_pos_m, recs[recs.len() - 1].sensors.base_pos_m);
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    };
    assert!(travelled > 2.0, "the twin travelled only {travelled:.2} m in 20 s");
    let err: f64 = recs[100..]
        .iter()
        .map(|r| {
            let t = r.tracked.as_ref().expect("tracked");
            (0..12).map(|i| (t.joint_pos_rad[i] - r.sensors.joint_pos_rad[i]).abs()).sum::<f64>() / 12.0
        })
        .sum::<f64>()
        / (recs.len() - 100) as f64;
    assert!(err < 0.25, "leg joints track poorly: mean error {err:.3} rad");
    // Tracking after the first blend; the loop's wraps are speed-limited, not blended.
    let tracking = recs.iter().filter(|r| r.reference_mode == Some("tracking")).count();
    assert!(tracking as f64 > 0.95 * recs.len() as f64, "tracking in only {tracking} of {} ticks", recs.len());
}

/// The demo: TWIST2 on the built-in program with its walk, one whole program: no fall, the
/// tracker in control, and in the walk the twin takes steps and travels (the program asks for
/// 4.5 m; the twin must cover most of it, measured from its base, not from the reference).
#[test]
fn the_demo_tracker_walks_the_builtin_program_without_falling() {
    let Some(_) = needed(TWIST2_ONNX, "the TWIST2 tracker: ./dev setup links or downloads it") else { return };
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let program = BuiltinProgram::embedded_with(cfg.default_pose(), cfg.sim.spawn_height_m, true).expect("program");
    let ticks = (program.duration_secs() * cfg.control_hz()).round() as u64;
    let walk_start = program.duration_secs() - 10.0;
    let sink = SinkQueue::new("t", ticks as usize + 10);
    let rx = sink.receiver();
    let mut lp = tracker_loop_with(vec![sink], Arc::new(Inputs::default()), &[], "builtin", true);
    let summary = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(ticks));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(summary.falls, 0, "the tracker fell in the built-in program");
    assert!(recs.iter().all(|r| &*r.controller == "twist2_g1_29dof_tracker"), "the tracker lost control");
    let walk: Vec<_> = recs.iter().filter(|r| r.sensors.sim_time_secs >= walk_start).collect();
    assert!(walk.len() > 400, "{} walk ticks", walk.len());
    let (a, b) = (walk[0].sensors.base_pos_m, walk[walk.len() - 1].sensors.base_pos_m);
    let travelled = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    // Steps: each foot leaves the ground, many times.
    let lifts = |side: usize| walk.windows(2).filter(|w| w[0].sensors.foot_contact[side] && !w[1].sensors.foot_contact[side]).count();
    eprintln!("builtin walk: travelled {travelled:.2} m, lift-offs left {} right {}", lifts(0), lifts(1));
    assert!(travelled > 3.0, "the twin travelled only {travelled:.2} m in the 10 s walk");
    assert!(lifts(0) >= 5 && lifts(1) >= 5, "too few steps: left {} right {}", lifts(0), lifts(1));
}

/// A `select_policy` from reference_pd to the TWIST2 tracker on the built-in program, hard
/// (instant) and cross-faded over 0.5 s: the largest one-tick change of a PD target and the
/// largest |torque| in the second after the switch, both measured on the twin. The blend must
/// cut the target jump; neither run falls.
#[test]
fn a_cross_faded_policy_switch_jumps_less_than_a_hard_one() {
    let Some(_) = needed(TWIST2_ONNX, "the TWIST2 tracker: ./dev setup links or downloads it") else { return };
    let run = |blend_secs: f64| -> (f64, f64, u64) {
        let inputs = Arc::new(Inputs::default());
        let sink = SinkQueue::new("t", 400);
        let rx = sink.receiver();
        let mut lp = tracker_loop_with(vec![sink], Arc::clone(&inputs), &[], "builtin", false);
        lp.set_options(exbody::rt::LoopOptions { shaper: Some(Default::default()), switch_blend_secs: blend_secs, ..Default::default() })
            .expect("options");
        lp.select_controller("reference_pd").expect("pd");
        let mut clock = SimClock::default();
        let stop = AtomicBool::new(false);
        let mut falls = lp.run(&mut clock, &stop, Some(100)).falls;
        inputs.push_control(control(1, ControlCommand::SelectPolicy { name: "twist2_g1_29dof_tracker".into() }));
        falls += lp.run(&mut clock, &stop, Some(100)).falls;
        let recs: Vec<_> = rx.try_iter().collect();
        let switch = recs.iter().position(|r| &*r.controller == "twist2_g1_29dof_tracker").expect("switched");
        let window = &recs[switch.saturating_sub(2)..(switch + 50).min(recs.len())];
        let jump = window
            .windows(2)
            .map(|w| w[0].targets_rad.iter().zip(&w[1].targets_rad).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max))
            .fold(0.0, f64::max);
        let torque = window.iter().flat_map(|r| r.sensors.joint_torque_nm).map(f64::abs).fold(0.0, f64::max);
        (jump, torque, falls)
    };
    let (hard_jump, hard_tau, hard_falls) = run(0.0);
    let (blend_jump, blend_tau, blend_falls) = run(0.5);
    eprintln!(
        "policy switch reference_pd -> twist2: max one-tick target change {hard_jump:.3} rad hard, {blend_jump:.3} rad blended; \
         peak |torque| {hard_tau:.1} N m hard, {blend_tau:.1} N m blended"
    );
    assert_eq!((hard_falls, blend_falls), (0, 0));
    assert!(blend_jump < 0.5 * hard_jump, "the blend did not cut the jump: {blend_jump:.3} vs {hard_jump:.3} rad");
}

#[test]
fn a_source_switch_mid_walk_blends_and_does_not_fall() {
    let (Some(_), Some(player)) = (needed(TWIST2_ONNX, "the TWIST2 tracker"), walk_player(true)) else { return };
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 800);
    let rx = sink.receiver();
    let mut lp = tracker_loop(vec![sink], Arc::clone(&inputs), &[("clip:walk", player)], "clip:walk");
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(250));
    inputs.push_control(Control { sender: "t".into(), seq: 1, command: ControlCommand::SelectSource { name: "builtin".into() } });
    let summary = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(500));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(summary.falls, 0, "the switch made the twin fall");
    let after: Vec<_> = recs.iter().filter(|r| r.tick >= 250).collect();
    assert_eq!(&*after[0].source, "builtin");
    assert_eq!(after[0].reference_mode, Some("blending"), "no blend at the switch");
    assert!(after.iter().any(|r| r.reference_mode == Some("tracking")));
}

/// A bus source that teleports, sends a NaN frame (refused by the schema), then a lying-down
/// pose, then goes silent: the loop neither crashes nor falls, and ends standing.
fn hostile_reference_session(tracker: bool) {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 700);
    let rx = sink.receiver();
    let mut lp = if tracker {
        tracker_loop(vec![sink], Arc::clone(&inputs), &[], "bad")
    } else {
        let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);
        lp.set_options(exbody::rt::LoopOptions { shaper: Some(Default::default()), ..Default::default() }).expect("options");
        inputs.push_control(Control { sender: "t".into(), seq: 0, command: ControlCommand::SelectSource { name: "bad".into() } });
        lp
    };
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let stand = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin").frame("bad", 0, 0.0);
    let mut seq = 0;
    let mut send = |inputs: &Inputs, f: &MotionFrame| {
        seq += 1;
        let mut f = f.clone();
        f.seq = seq;
        f.stamp_secs = seq as f64 * 0.02;
        inputs.offer_motion("exbody/motion/bad", &encode(&f));
    };
    let clock = &mut SimClock::default();
    let stop = AtomicBool::new(false);
    for k in 0..400u32 {
        let mut f = stand.clone();
        match k {
            100..=150 => f.root_pos_m[0] += 5.0, // a teleport, held
            200 => f.joint_pos_rad[3] = f64::NAN,   // refused by the schema
            250..=300 => {
                // lying on its back
                f.root_pos_m[2] = 0.15;
                f.root_quat_wxyz = [0.7071, 0.0, -0.7071, 0.0];
            }
            _ => {}
        }
        if k < 350 {
            send(&inputs, &f);
        }
        lp.run(clock, &stop, Some(1));
        if k >= 350 {
            // Silent in wall time too.
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    // Let the silence outlast the timeout.
    std::thread::sleep(Duration::from_millis(300));
    let summary = lp.run(clock, &stop, Some(60));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(summary.falls, 0, "the twin fell (tracker: {tracker})");
    assert!(inputs.rejected() >= 1, "the NaN frame was not refused");
    let stats = lp.shaper_stats().expect("shaping");
    assert!(stats.jumps >= 2, "the teleport there and back were not both caught: {stats:?}");
    assert!(stats.refused >= 40, "the lying-down frames were not refused: {stats:?}");
    let last = recs.last().expect("records");
    assert_eq!(last.reference_mode, Some("standing (source silent)"));
    assert!(!last.sensors.fallen && last.sensors.base_pos_m[2] > 0.6, "not standing at the end: {:?}", last.sensors.base_pos_m);
}

#[test]
fn teleport_nan_and_lying_down_references_end_standing_with_reference_pd() {
    hostile_reference_session(false);
}

#[test]
fn teleport_nan_and_lying_down_references_end_standing_with_the_tracker() {
    if needed(TWIST2_ONNX, "the TWIST2 tracker").is_none() {
        return;
    }
    hostile_reference_session(true);
}

#[test]
fn a_velocity_command_expires_and_a_repeating_source_is_stale() {
    let inputs = Arc::new(Inputs::default());
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let mut live = LiveInputs::new(Arc::clone(&inputs), builtin);
    use exbody::rt::InputSource as _;
    let cmd = VelocityCommand { source: "joy".into(), seq: 1, vx_mps: 0.5, vy_mps: 0.0, wz_radps: 0.0 };
    inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&cmd));
    assert_eq!(live.velocity_cmd(0), [0.5, 0.0, 0.0]);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(live.velocity_cmd(1), [0.0; 3], "the command outlived its timeout");
    // A source that keeps sending the same frame (stalled capture) goes stale.
    let mut f = samples::motion_frame();
    f.source = "cam".into();
    inputs.offer_motion("exbody/motion/cam", &encode(&f));
    assert!(!live.reference(2, 0.04, "cam").1);
    for _ in 0..15 {
        std::thread::sleep(Duration::from_millis(20));
        inputs.offer_motion("exbody/motion/cam", &encode(&f));
    }
    assert!(live.reference(3, 0.06, "cam").1, "a source repeating one frame for 0.3 s is not stale");
    // A newer frame revives it.
    f.stamp_secs += 1.0;
    inputs.offer_motion("exbody/motion/cam", &encode(&f));
    assert!(!live.reference(4, 0.08, "cam").1);
}

/// Clock faults of a source: a frame from the future is refused and counted (and does not
/// freeze the source: the next ordinary frame is taken); duplicates and reordered frames are
/// dropped silently; a publisher restarted with its clock from zero is taken after a quiet
/// spell, but not while the old clock's frames still arrive.
#[test]
fn a_frame_from_the_future_is_refused_and_a_restarted_clock_is_taken() {
    let inputs = Inputs::default();
    let frame = |t: f64| {
        let mut f = samples::motion_frame();
        f.source = "cam".into();
        f.stamp_secs = t;
        f
    };
    let latest = |inputs: &Inputs| inputs.latest_stamp("cam");
    assert!(inputs.put_frame(frame(100.0)));
    assert!(!inputs.put_frame(frame(1.0e6)), "a stamp 11 days ahead");
    assert_eq!(inputs.rejected(), 1);
    assert!(inputs.put_frame(frame(100.02)), "the next ordinary frame");
    assert!(!inputs.put_frame(frame(100.02)) && !inputs.put_frame(frame(100.01)), "a duplicate and a reordered frame");
    assert!(!inputs.put_frame(frame(0.0)), "the clock goes back while the source is live");
    assert_eq!(latest(&inputs), Some(100.02));
    std::thread::sleep(Duration::from_millis(300));
    assert!(inputs.put_frame(frame(0.0)), "a restart after 0.3 s of quiet");
    assert!(inputs.put_frame(frame(0.02)));
    assert_eq!(latest(&inputs), Some(0.02));
    // A pause of the source's own clock is fine: 2 s of quiet, 2 s ahead.
    std::thread::sleep(Duration::from_millis(2000));
    assert!(inputs.put_frame(frame(2.05)));
    assert_eq!(inputs.rejected(), 1, "only the future frame was refused");
}

/// A connection that stalled and resumed (TCP delivered what it buffered, then the live
/// frames, seconds newer): the jump ahead is refused at first, and taken once the new clock has
/// agreed with itself for STALE_AFTER_SECS while the kept one is silent. Beside a live clock
/// the same steady future run is never taken.
#[test]
fn a_clock_that_jumped_ahead_after_a_stall_is_taken_once_it_holds() {
    let frame = |t: f64| {
        let mut f = samples::motion_frame();
        f.source = "cam".into();
        f.stamp_secs = t;
        f
    };
    let run = |live_beside: bool| {
        let inputs = Inputs::default();
        assert!(inputs.put_frame(frame(10.0)));
        let (mut taken_at, mut live) = (None, 10.0);
        let start = std::time::Instant::now();
        // 0.5 s of frames 4 s ahead at 50 Hz (and, beside, the old clock's own frames).
        for k in 0..25 {
            if inputs.put_frame(frame(14.0 + 0.02 * f64::from(k))) && taken_at.is_none() {
                taken_at = Some((k, start.elapsed().as_secs_f64()));
            }
            if live_beside {
                live += 0.02;
                inputs.put_frame(frame(live));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        (taken_at, inputs.latest_stamp("cam"), inputs.rejected())
    };
    let (taken, latest, rejected) = run(false);
    let (k, after) = taken.expect("the new clock is taken");
    // After 0.25 s of it, not before.
    assert!(after >= 0.25, "taken at frame {k}, {after:.3} s into the run");
    assert!(latest.is_some_and(|t| t > 14.4), "{latest:?}");
    assert_eq!(rejected, k as u64, "the frames before it were refused and counted");
    let (taken, latest, _) = run(true);
    assert_eq!(taken, None, "a future run beside a live clock was taken");
    assert!(latest.is_some_and(|t| t < 11.0), "{latest:?}");
}

/// A policy trained at another control rate is refused by name, with both rates, instead of
/// running silently at the twin's 50 Hz.
#[test]
fn a_policy_trained_at_another_rate_is_refused() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let text = std::fs::read_to_string(repo_root().join("policies/exbody2_student.toml")).expect("manifest");
    let mut m = exbody_policy::Manifest::from_toml(&text).expect("parses");
    exbody::session::check_rate(&m, &cfg).expect("50 Hz is the twin's rate");
    m.control_rate_hz = 100.0;
    let e = exbody::session::check_rate(&m, &cfg).expect_err("100 Hz refused").to_string();
    assert!(e.contains("100 Hz") && e.contains("50 Hz") && e.contains(&m.name), "{e}");
}

#[test]
fn a_balance_controller_takes_over_before_a_fall_and_hands_back() {
    // The random-weight ExBody2 student cannot stand: it tips the twin over within seconds.
    let run = |balance: Option<&str>| {
        let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
        let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
        let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
        let (ctrls, _) =
            exbody::session::controllers(&cfg, &model, &[repo_root().join("policies/exbody2_student.toml")]).expect("controllers");
        let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
        let sink = SinkQueue::new("t", 1600);
        let rx = sink.receiver();
        let live = LiveInputs::new(Arc::new(Inputs::default()), builtin);
        let mut lp = RtLoop::new(twin, ctrls, "builtin", Box::new(live), vec![sink]).expect("loop");
        lp.set_options(exbody::rt::LoopOptions { shaper: Some(Default::default()), balance_controller: balance.map(str::to_owned), ..Default::default() })
            .expect("options");
        lp.select_controller("exbody2_student").expect("student");
        let summary = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(1500));
        (summary, rx.try_iter().collect::<Vec<_>>())
    };
    let (alone, recs_alone) = run(None);
    assert!(alone.falls > 0, "the random student stood for 30 s: the test needs a policy that falls");
    assert!(recs_alone.iter().all(|r| &*r.controller == "exbody2_student"));

    let (_, recs) = run(Some("reference_pd"));
    let first_fall = recs.iter().position(|r| r.sensors.fallen);
    let takeover = recs.iter().position(|r| &*r.controller == "reference_pd").expect("no balance takeover");
    assert!(first_fall.is_none_or(|f| takeover < f), "the takeover (tick {takeover}) came after the fall ({first_fall:?})");
    assert!(recs[takeover].info_changed, "the handover is not announced to viewers");
    let back = recs[takeover..].iter().position(|r| &*r.controller == "exbody2_student").expect("never handed back");
    assert!(back >= 50, "handed back after {back} ticks: sooner than a second upright");
}

#[test]
fn an_estop_stands_the_twin_whatever_the_inputs_until_a_release() {
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 800);
    let rx = sink.receiver();
    let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);
    lp.set_options(exbody::rt::LoopOptions { shaper: Some(Default::default()), ..Default::default() }).expect("options");
    let (clock, stop) = (&mut SimClock::default(), AtomicBool::new(false));
    let control = |command| Control { sender: "operator".into(), seq: 0, command };
    lp.run(clock, &stop, Some(300)); // into the wave
    inputs.push_control(control(ControlCommand::Estop));
    let cmd = VelocityCommand { source: "joy".into(), seq: 1, vx_mps: 0.5, vy_mps: 0.0, wz_radps: 0.0 };
    for _ in 0..100 {
        inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&cmd));
        lp.run(clock, &stop, Some(1));
    }
    inputs.push_control(control(ControlCommand::Release));
    lp.run(clock, &stop, Some(100));
    let recs: Vec<_> = rx.try_iter().collect();
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let during: Vec<_> = recs.iter().filter(|r| (300..400).contains(&r.tick)).collect();
    assert!(during.iter().all(|r| r.reference_mode == Some("e-stop (standing)")));
    assert!(during.iter().all(|r| r.velocity_cmd == [0.0; 3]), "the e-stop let a velocity command through");
    // Standing by the end of the blend.
    let last = during.last().expect("e-stop ticks");
    let standing = last.tracked.as_ref().expect("tracked");
    let off = standing.joint_pos_rad.iter().zip(cfg.default_pose()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(off < 1e-9, "not the standing pose after 2 s of e-stop: {off}");
    let after: Vec<_> = recs.iter().filter(|r| r.tick >= 400).collect();
    assert_eq!(after[0].reference_mode, Some("blending"), "no blend back after the release");
    assert_eq!(after.last().expect("after").reference_mode, Some("tracking"));
    assert_eq!(recs.iter().filter(|r| r.sensors.fallen).count(), 0);
}

#[test]
fn a_replay_reports_a_tampered_reference_joint_label_or_time_at_its_tick() {
    let base = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    let (clean, _) = exbody::replay::replay_headless(&base, None, None, None).expect("replay");
    assert_eq!(clean.first_divergence, None);
    let cases: [(&str, fn(&mut TwinState)); 3] = [
        ("ref_joint_pos_rad", |s| s.ref_joint_pos_rad[7] += 1e-12),
        ("reference", |s| s.label = Some("tampered".into())),
        ("sim_time_secs", |s| s.sim_time_secs += 1e-9),
    ];
    for (field, tamper) in cases {
        let mut rec = base.clone();
        tamper(&mut rec.ticks[123].state);
        let (outcome, _) = exbody::replay::replay_headless(&rec, None, None, None).expect("replay");
        let (tick, what) = outcome.first_divergence.unwrap_or_else(|| panic!("{field}: the tampered state was not reported"));
        assert_eq!(tick, rec.ticks[123].tick, "{field}: reported at the wrong tick");
        assert!(what.starts_with(field), "{field}: reported as `{what}`");
    }
}
