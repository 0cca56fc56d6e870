//! The loop's inputs and the bus: bad payloads, clocks that lie, full sinks, the zenoh round trip of every message type with Python, the schema mirror, the shipped zenoh config.

use super::*;

#[test]
fn a_velocity_command_expires_and_a_repeating_source_is_stale() {
    let inputs = Arc::new(Inputs::default());
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let mut live = LiveInputs::new(Arc::clone(&inputs), builtin);
    use exbody::rt::InputSource as _;
    let cmd = VelocityCommand { source: "joy".into(), seq: 1, vx_mps: 0.5, vy_mps: 0.0, wz_radps: 0.0, base_height_m: None };
    inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&cmd));
    assert_eq!(live.velocity_cmd(0), [0.5, 0.0, 0.0]);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(live.velocity_cmd(1), [0.0; 3], "the command outlived its timeout");
    // A height command lives as long as its velocity command; one out of range is refused.
    let with_height = VelocityCommand { base_height_m: Some(0.6), ..cmd.clone() };
    inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&with_height));
    assert_eq!((live.velocity_cmd(2), live.base_height_cmd(2)), ([0.5, 0.0, 0.0], Some(0.6)));
    let rejected = inputs.rejected();
    inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&VelocityCommand { base_height_m: Some(2.0), ..cmd.clone() }));
    assert_eq!(inputs.rejected(), rejected + 1, "a 2 m base height is refused");
    assert_eq!(live.base_height_cmd(2), Some(0.6), "the refused one changes nothing");
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(live.base_height_cmd(3), None, "the height command expired with the velocity");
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
            "vr_pose_frame" => assert_eq!(decode::<exbody_schema::VrPoseFrame>(bytes).expect("vr"), samples::vr_pose_frame()),
            "source_health" => assert_eq!(decode::<exbody_schema::SourceHealth>(bytes).expect("sh"), samples::source_health()),
            "twin_state" => assert_eq!(decode::<TwinState>(bytes).expect("ts"), samples::twin_state()),
            "link_poses" => assert_eq!(decode::<exbody_schema::LinkPoses>(bytes).expect("lp"), samples::link_poses()),
            "session_info" => assert_eq!(decode::<SessionInfo>(bytes).expect("si"), samples::session_info()),
            "control" => {}
            other => panic!("unexpected kind {other}"),
        }
    }
    let errs = errors.lock().expect("lock").clone();
    assert!(errs.iter().any(|e| e.contains("joint_pos_rad") && e.contains('7')), "python names the NaN: {errs:?}");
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
    let vr = samples::vr_pose_frame();
    rust.insert("VrPoseFrame", keys(serde_json::to_value(&vr).expect("json")));
    rust.insert("XrPose", keys(serde_json::to_value(vr.head).expect("json")));
    rust.insert("SourceHealth", keys(serde_json::to_value(samples::source_health()).expect("json")));
    rust.insert("Control", keys(serde_json::to_value(&samples::controls()[0]).expect("json")));
    rust.insert("TwinState", keys(serde_json::to_value(samples::twin_state()).expect("json")));
    rust.insert("LinkPoses", keys(serde_json::to_value(samples::link_poses()).expect("json")));
    let info = samples::session_info();
    rust.insert("ReplayStatus", keys(serde_json::to_value(info.replay.clone().expect("sample replay")).expect("json")));
    rust.insert("SessionInfo", keys(serde_json::to_value(&info).expect("json")));
    rust.insert("SourceHealthSeen", keys(serde_json::to_value(&info.source_health[0]).expect("json")));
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

/// Source names are bounded, and a long session with churning sources still takes new ones: a
/// source silent long enough is forgotten to make room; one that still speaks never is.
#[test]
fn the_source_bound_forgets_the_longest_silent_source_for_a_new_one() {
    use exbody::rt::MAX_SOURCES;
    let inputs = Inputs::default().with_forget_after(std::time::Duration::from_millis(300));
    let offer = |name: &str, stamp: f64| {
        let f = MotionFrame { source: name.into(), stamp_secs: stamp, ..samples::motion_frame() };
        inputs.offer_motion(&format!("exbody/motion/{name}"), &encode(&f));
    };
    for i in 0..MAX_SOURCES {
        offer(&format!("s{i}"), 1.0);
    }
    assert_eq!(inputs.source_names().len(), MAX_SOURCES);
    let rejected = inputs.rejected();
    offer("new0", 1.0);
    assert_eq!(inputs.rejected(), rejected + 1, "a new name beyond the bound is refused while every source is recent");
    std::thread::sleep(std::time::Duration::from_millis(400));
    // s0 speaks again: s1 is now the longest silent.
    offer("s0", 2.0);
    offer("new1", 1.0);
    let names = inputs.source_names();
    assert_eq!(names.len(), MAX_SOURCES);
    assert!(names.contains(&"new1".to_owned()) && names.contains(&"s0".to_owned()), "{names:?}");
    assert!(!names.contains(&"s1".to_owned()), "the longest-silent source was forgotten: {names:?}");
    assert_eq!(inputs.rejected(), rejected + 1, "the new name was taken");
    // The forgotten source may come back later, in its turn.
    offer("s1", 3.0);
    assert!(inputs.source_names().contains(&"s1".to_owned()));
}

/// The base height command goes from the bus into each tick's record, and a replay of the
/// records gives the policy the same command at the same ticks.
#[test]
fn a_base_height_command_is_recorded_and_replayed() {
    use exbody::rt::InputSource as _;
    let inputs = Arc::new(Inputs::default());
    let sink = SinkQueue::new("t", 100);
    let rx = sink.receiver();
    let mut lp = make_loop(Arc::clone(&inputs), vec![sink]);
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(3));
    let cmd = VelocityCommand { source: "joy".into(), seq: 1, vx_mps: 0.0, vy_mps: 0.0, wz_radps: 0.0, base_height_m: Some(0.65) };
    inputs.offer_velocity("exbody/cmd_vel/joy", &encode(&cmd));
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(3));
    let recs: Vec<_> = rx.try_iter().collect();
    let heights: Vec<_> = recs.iter().map(|r| r.base_height_cmd).collect();
    assert_eq!(heights, [None, None, None, Some(0.65), Some(0.65), Some(0.65)]);
    let entries: Vec<_> = recs.iter().map(|r| r.entry()).collect();
    // Through the recording's encoding too.
    let mut bytes = Vec::new();
    ciborium::into_writer(&entries, &mut bytes).expect("encode");
    let entries: Vec<exbody::recording::TickEntry> = ciborium::from_reader(bytes.as_slice()).expect("decode");
    let mut replay = exbody::recording::ReplayInputs::from_ticks(entries);
    let replayed: Vec<_> = (0..6).map(|t| replay.base_height_cmd(t)).collect();
    assert_eq!(replayed, heights);
}
