use super::*;

fn reencode_body(payload: &[u8], edit: impl FnOnce(&mut ciborium::Value)) -> Vec<u8> {
    let (v, kind, mut body): (u64, String, ciborium::Value) =
        ciborium::from_reader(payload).expect("sample decodes");
    edit(&mut body);
    let mut out = Vec::new();
    ciborium::into_writer(&(v, kind, body), &mut out).expect("encode");
    out
}

fn set_field(body: &mut ciborium::Value, name: &str, value: ciborium::Value) {
    let map = body.as_map_mut().expect("body is a map");
    let slot = map
        .iter_mut()
        .find(|(k, _)| k.as_text() == Some(name))
        .unwrap_or_else(|| panic!("field {name}"));
    slot.1 = value;
}

#[test]
fn every_sample_round_trips() {
    let m = samples::motion_frame();
    assert_eq!(decode::<MotionFrame>(&encode(&m)), Ok(m));
    let v = samples::velocity_command();
    assert_eq!(decode::<VelocityCommand>(&encode(&v)), Ok(v));
    for c in samples::controls() {
        assert_eq!(decode::<Control>(&encode(&c)), Ok(c));
    }
    let t = samples::twin_state();
    assert_eq!(decode::<TwinState>(&encode(&t)), Ok(t));
    let s = samples::session_info();
    assert_eq!(decode::<SessionInfo>(&encode(&s)), Ok(s));
    for (kind, bytes) in samples::all_encoded() {
        assert_eq!(peek_kind(&bytes).as_deref(), Ok(kind));
    }
}

#[test]
fn nan_joint_is_rejected_with_its_index() {
    let mut m = samples::motion_frame();
    m.joint_pos_rad[5] = f64::NAN;
    match decode::<MotionFrame>(&encode(&m)) {
        Err(SchemaError::BadValue { field: "joint_pos_rad", index: 5, .. }) => {}
        other => panic!("expected BadValue, got {other:?}"),
    }
    let mut m = samples::motion_frame();
    m.root_pos_m[2] = f64::INFINITY;
    assert!(matches!(decode::<MotionFrame>(&encode(&m)), Err(SchemaError::BadValue { .. })));
}

#[test]
fn wrong_joint_count_is_rejected() {
    let mut m = samples::motion_frame();
    m.joint_pos_rad.truncate(22);
    assert_eq!(
        decode::<MotionFrame>(&encode(&m)),
        Err(SchemaError::WrongLength { field: "joint_pos_rad", expected: 23, got: 22 })
    );
    let mut m = samples::motion_frame();
    m.keypoints_m = Some(vec![0.0; 35]);
    assert!(matches!(decode::<MotionFrame>(&encode(&m)), Err(SchemaError::WrongLength { .. })));
    let mut t = samples::twin_state();
    t.joint_vel_radps.push(0.0);
    assert!(matches!(decode::<TwinState>(&encode(&t)), Err(SchemaError::WrongLength { .. })));
}

#[test]
fn bad_quaternion_is_rejected() {
    let mut m = samples::motion_frame();
    m.root_quat_wxyz = [0.0; 4];
    assert!(matches!(decode::<MotionFrame>(&encode(&m)), Err(SchemaError::Invalid { .. })));
}

/// A velocity command's base height: optional (older senders' commands decode with none),
/// refused outside its range or when not finite.
#[test]
fn a_velocity_commands_base_height_is_optional_and_bounded() {
    let good = samples::velocity_command();
    let older = reencode_body(&encode(&good), |b| {
        if let ciborium::Value::Map(m) = b {
            m.retain(|(k, _)| k.as_text() != Some("base_height_m"));
        }
    });
    assert_eq!(decode::<VelocityCommand>(&older).expect("an older command").base_height_m, None);
    for h in [0.1, 1.3, f64::NAN, f64::INFINITY] {
        let bad = VelocityCommand { base_height_m: Some(h), ..good.clone() };
        assert!(matches!(bad.validate(), Err(SchemaError::BadValue { field: "base_height_m", .. })), "{h}");
    }
    assert!(VelocityCommand { base_height_m: Some(0.3), ..good }.validate().is_ok());
}

#[test]
fn malformed_payloads_are_errors_not_panics() {
    let good = encode(&samples::motion_frame());
    // Truncation at every length.
    for n in 0..good.len() {
        assert!(decode::<MotionFrame>(&good[..n]).is_err(), "truncated at {n}");
    }
    // Garbage.
    assert!(matches!(decode::<MotionFrame>(b"hello"), Err(SchemaError::Malformed { .. })));
    // A field of the wrong type.
    let bad = reencode_body(&good, |b| set_field(b, "seq", ciborium::Value::Text("x".into())));
    assert!(matches!(decode::<MotionFrame>(&bad), Err(SchemaError::Malformed { .. })));
    // A string where the joint array belongs.
    let bad =
        reencode_body(&good, |b| set_field(b, "joint_pos_rad", ciborium::Value::Text("q".into())));
    assert!(matches!(decode::<MotionFrame>(&bad), Err(SchemaError::Malformed { .. })));
}

#[test]
fn version_and_kind_are_checked() {
    let m = samples::motion_frame();
    let mut out = Vec::new();
    ciborium::into_writer(&(2u16, MotionFrame::KIND, &m), &mut out).expect("encode");
    assert_eq!(decode::<MotionFrame>(&out), Err(SchemaError::Version { got: 2 }));
    let mut out = Vec::new();
    ciborium::into_writer(&(SCHEMA_VERSION, "teleport", &m), &mut out).expect("encode");
    assert_eq!(decode::<MotionFrame>(&out), Err(SchemaError::UnknownKind("teleport".into())));
    assert!(matches!(
        decode::<TwinState>(&encode(&m)),
        Err(SchemaError::WrongKind { expected: "twin_state", .. })
    ));
}

#[test]
fn control_wire_form_is_tagged_by_op() {
    let c = Control {
        sender: "v".into(),
        seq: 1,
        command: ControlCommand::SelectPolicy { name: "p".into() },
    };
    let (_, _, body): (u64, String, ciborium::Value) =
        ciborium::from_reader(encode(&c).as_slice()).expect("decode");
    let command = body
        .as_map()
        .and_then(|m| m.iter().find(|(k, _)| k.as_text() == Some("command")))
        .map(|(_, v)| v.clone())
        .expect("command field");
    let op = command
        .as_map()
        .and_then(|m| m.iter().find(|(k, _)| k.as_text() == Some("op")))
        .and_then(|(_, v)| v.as_text().map(str::to_owned));
    assert_eq!(op.as_deref(), Some("select_policy"));
}

#[test]
fn keys_parse_their_source() {
    let k = keys::Keys::new("exbody/");
    assert_eq!(k.motion("cam0"), "exbody/motion/cam0");
    assert_eq!(k.source_of("exbody/motion/cam0"), Some("cam0"));
    assert_eq!(k.source_of("exbody/motion/a/b"), None);
    assert_eq!(k.source_of("other/motion/cam0"), None);
}

fn control(command: ControlCommand) -> Vec<u8> {
    encode(&Control { sender: "v".into(), seq: 0, command })
}

#[test]
fn set_speed_is_checked() {
    for ok in [0.01, 1.0, 2.5, MAX_REPLAY_SPEED] {
        assert!(decode::<Control>(&control(ControlCommand::SetSpeed { factor: ok })).is_ok(), "{ok}");
    }
    for bad in [0.0, -1.0, MAX_REPLAY_SPEED + 0.001, f64::NAN, f64::INFINITY] {
        match decode::<Control>(&control(ControlCommand::SetSpeed { factor: bad })) {
            Err(SchemaError::Invalid { field: "command.factor", reason }) => {
                assert!(reason.contains(&bad.to_string()), "{reason}");
            }
            other => panic!("factor {bad}: {other:?}"),
        }
    }
    // A seek names its tick; a missing or negative tick is malformed.
    let seek = control(ControlCommand::Seek { tick: 7 });
    assert!(matches!(decode::<Control>(&seek).map(|c| c.command), Ok(ControlCommand::Seek { tick: 7 })));
    let no_tick = reencode_body(&seek, |b| {
        set_field(b, "command", ciborium::Value::Map(vec![("op".into(), "seek".into())]));
    });
    assert!(matches!(decode::<Control>(&no_tick), Err(SchemaError::Malformed { .. })));
    let negative = reencode_body(&seek, |b| {
        set_field(b, "command", ciborium::Value::Map(vec![("op".into(), "seek".into()), ("tick".into(), (-3).into())]));
    });
    assert!(matches!(decode::<Control>(&negative), Err(SchemaError::Malformed { .. })));
}

#[test]
fn session_info_without_the_recording_and_replay_fields_still_decodes() {
    // A message from a build before clips and replay scrubbing.
    let old = reencode_body(&encode(&samples::session_info()), |b| {
        let map = b.as_map_mut().expect("map");
        map.retain(|(k, _)| !matches!(k.as_text(), Some("clip_from_tick" | "clips" | "replay")));
    });
    let s = decode::<SessionInfo>(&old).expect("old session info");
    assert_eq!((s.clip_from_tick, s.clips.len(), s.replay), (None, 0, None));
    let mut bad = samples::session_info();
    bad.replay.as_mut().expect("replay").speed = f64::NAN;
    assert!(matches!(decode::<SessionInfo>(&encode(&bad)), Err(SchemaError::BadValue { field: "replay.speed", .. })));
}

/// The Python mirror (`motion_sources/exbody_msgs.py`) cannot drift from this schema unseen:
/// every sample's encoding is committed as `tests/golden/schema_rust.txt` (kind, hex), which
/// the Python tests decode field by field (every key of the Rust body must be a field of the
/// mirror and the other way round, and the values its own samples'); the Python samples'
/// encodings (`tests/golden/schema_python.txt`, written by the Python side) decode here to
/// these samples. Regenerate after a schema change: `EXBODY_WRITE_GOLDEN=1 cargo test -p
/// exbody-schema golden` and `EXBODY_WRITE_GOLDEN=1 pytest motion_sources/tests/test_msgs.py -k golden`.
#[test]
fn golden_samples_cross_check_the_python_mirror() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden");
    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let unhex = |s: &str| (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect::<Vec<u8>>();
    let ours: String = samples::all_encoded().iter().map(|(k, b)| format!("{k} {}\n", hex(b))).collect();
    let rust_file = dir.join("schema_rust.txt");
    if std::env::var("EXBODY_WRITE_GOLDEN").as_deref() == Ok("1") {
        std::fs::write(&rust_file, &ours).expect("write golden");
    }
    let committed = std::fs::read_to_string(&rust_file).expect("tests/golden/schema_rust.txt");
    assert_eq!(committed, ours, "the samples' encoding changed: regenerate the golden files (see this test's doc) and update the Python mirror");
    let python = std::fs::read_to_string(dir.join("schema_python.txt")).expect("tests/golden/schema_python.txt");
    let lines: Vec<(&str, Vec<u8>)> = python.lines().map(|l| l.split_once(' ').map(|(k, h)| (k, unhex(h))).expect("kind hex")).collect();
    let rust = samples::all_encoded();
    assert_eq!(lines.len(), rust.len(), "the Python side has {} samples, this side {}", lines.len(), rust.len());
    let controls = samples::controls();
    let mut c = 0;
    for ((kind, bytes), (rkind, _)) in lines.iter().zip(&rust) {
        assert_eq!(kind, rkind);
        match *kind {
            "motion_frame" => assert_eq!(decode::<MotionFrame>(bytes), Ok(samples::motion_frame())),
            "human_pose_frame" => assert_eq!(decode::<HumanPoseFrame>(bytes), Ok(samples::human_pose_frame())),
            "velocity_command" => assert_eq!(decode::<VelocityCommand>(bytes), Ok(samples::velocity_command())),
            "vr_pose_frame" => assert_eq!(decode::<crate::VrPoseFrame>(bytes), Ok(samples::vr_pose_frame())),
            "source_health" => assert_eq!(decode::<crate::SourceHealth>(bytes), Ok(samples::source_health())),
            "control" => {
                assert_eq!(decode::<Control>(bytes), Ok(controls[c].clone()));
                c += 1;
            }
            "twin_state" => assert_eq!(decode::<TwinState>(bytes), Ok(samples::twin_state())),
            "session_info" => assert_eq!(decode::<SessionInfo>(bytes), Ok(samples::session_info())),
            "link_poses" => assert_eq!(decode::<crate::LinkPoses>(bytes), Ok(samples::link_poses())),
            other => panic!("unknown kind {other}"),
        }
    }
}

#[test]
fn vr_frames_are_checked() {
    let ok = samples::vr_pose_frame();
    assert_eq!(decode::<crate::VrPoseFrame>(&encode(&ok)), Ok(ok.clone()));
    let mut bad = ok.clone();
    bad.head.pos_m[1] = f64::NAN;
    assert!(matches!(decode::<crate::VrPoseFrame>(&encode(&bad)), Err(SchemaError::BadValue { field: "head.pos_m", index: 1, .. })));
    let mut bad = ok.clone();
    bad.left_hand = Some(crate::XrPose { pos_m: [0.0, 1.0, -80.0], quat_wxyz: [1.0, 0.0, 0.0, 0.0] });
    assert!(matches!(decode::<crate::VrPoseFrame>(&encode(&bad)), Err(SchemaError::BadValue { field: "left_hand.pos_m", index: 2, .. })));
    let mut bad = ok.clone();
    bad.right_hand = Some(crate::XrPose { pos_m: [0.0, 1.0, 0.0], quat_wxyz: [0.0, 0.0, 0.0, 0.0] });
    assert!(decode::<crate::VrPoseFrame>(&encode(&bad)).is_err(), "a zero quaternion is refused");
    let mut bad = ok.clone();
    bad.left_stick = [0.0, -1.5];
    assert!(matches!(decode::<crate::VrPoseFrame>(&encode(&bad)), Err(SchemaError::BadValue { field: "left_stick", index: 1, .. })));
    let mut bad = ok;
    bad.source.clear();
    assert!(matches!(decode::<crate::VrPoseFrame>(&encode(&bad)), Err(SchemaError::Invalid { field: "source", .. })));
}

#[test]
fn health_reports_are_checked() {
    let ok = samples::source_health();
    assert_eq!(decode::<crate::SourceHealth>(&encode(&ok)), Ok(ok.clone()));
    for (what, change) in [
        ("empty state", Box::new(|h: &mut crate::SourceHealth| h.state.clear()) as Box<dyn Fn(&mut crate::SourceHealth)>),
        ("long detail", Box::new(|h| h.detail = Some("x".repeat(500)))),
        ("negative fps", Box::new(|h| h.fps = -1.0)),
        ("NaN latency", Box::new(|h| h.latency_ms = Some(f64::NAN))),
        ("infinite stamp", Box::new(|h| h.stamp_secs = f64::INFINITY)),
    ] {
        let mut bad = ok.clone();
        change(&mut bad);
        assert!(decode::<crate::SourceHealth>(&encode(&bad)).is_err(), "{what} is refused");
    }
    assert_eq!(crate::keys::Keys::default().health("cam0"), "exbody/health/cam0");
    assert_eq!(crate::keys::Keys::default().source_of("exbody/vr/quest"), Some("quest"));
}

#[test]
fn link_poses_round_trip_and_bad_ones_are_refused() {
    let ok = samples::link_poses();
    assert_eq!(decode::<crate::LinkPoses>(&encode(&ok)), Ok(ok.clone()));
    let mut bad = ok.clone();
    bad.twin.pop();
    assert!(matches!(decode::<crate::LinkPoses>(&encode(&bad)), Err(SchemaError::WrongLength { field: "twin", expected: 14, got: 13 })));
    let mut bad = ok.clone();
    bad.reference[2] = f64::NAN;
    assert!(matches!(decode::<crate::LinkPoses>(&encode(&bad)), Err(SchemaError::BadValue { field: "reference", index: 2, .. })));
    let mut bad = ok.clone();
    bad.twin[10] = 0.0; // the second link's quaternion (0.6, 0.8, 0, 0) becomes (0, 0.8, 0, 0)
    assert!(decode::<crate::LinkPoses>(&encode(&bad)).is_err(), "a non-unit quaternion is refused");
    let mut bad = ok.clone();
    bad.links[1].clear();
    assert!(matches!(decode::<crate::LinkPoses>(&encode(&bad)), Err(SchemaError::Invalid { field: "links", .. })));
    let mut bad = ok;
    bad.links = vec!["l".into(); crate::server_to_viewer::MAX_LINKS + 1];
    bad.twin = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0].repeat(bad.links.len());
    bad.reference = bad.twin.clone();
    assert!(matches!(decode::<crate::LinkPoses>(&encode(&bad)), Err(SchemaError::Invalid { field: "links", .. })));
}
