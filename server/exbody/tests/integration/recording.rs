//! Recordings and replays: clips, checkpoints, seeks, branches, a tampered recording.

use super::*;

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

/// The recording reader under the fuzz smoke's mutations (server/fuzz-targets): a small real
/// recording (the demo sample's header, 120 ticks, footer), mutated as bytes (most edits then
/// fail a block's checksum) and block by block with the length and checksum made right again,
/// so the CBOR decoding behind them is reached. Every input must read or be refused: no panic,
/// and a read that succeeds keeps its ticks in order of the file.
#[test]
fn the_recording_reader_survives_mutated_recordings() {
    use exbody_fuzz_targets::{SplitMix64, mutate};
    let mut rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    rec.ticks.truncate(120);
    let dir = std::env::temp_dir().join(format!("exbody-rec-smoke-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let seed_path = dir.join("seed.exrec");
    exbody::recording::write_recording(&seed_path, &rec).expect("write");
    let seed = std::fs::read(&seed_path).expect("read");
    // The seed's blocks: (start of the block header, body range).
    let mut blocks = Vec::new();
    let mut pos = exbody::recording::MAGIC.len();
    while pos + 9 <= seed.len() {
        let len = u32::from_le_bytes(seed[pos + 1..pos + 5].try_into().expect("4 bytes")) as usize;
        blocks.push((pos, pos + 9..pos + 9 + len));
        pos += 9 + len;
    }
    assert!(blocks.len() >= 4, "header, ticks in blocks, footer: {}", blocks.len());
    let read = |bytes: &[u8], what: &str| {
        let r = std::panic::catch_unwind(|| exbody::recording::parse_recording(&seed_path, bytes));
        match r {
            Err(_) => {
                let kept = dir.join(format!("panic-{what}.exrec"));
                std::fs::write(&kept, bytes).ok();
                panic!("the reader panicked on {what} (input kept at {})", kept.display());
            }
            Ok(Ok(rec)) => {
                assert!(rec.ticks.windows(2).all(|w| w[0].tick < w[1].tick) || rec.ticks.len() < 2, "{what}: ticks out of order");
                true
            }
            Ok(Err(_)) => false,
        }
    };
    assert!(read(&seed, "the seed"));
    // Byte-level: the smoke's own loop (a panic is reported with the input written out).
    fn parse_in_order(data: &[u8]) {
        if let Ok(rec) = exbody::recording::parse_recording(std::path::Path::new("mutated.exrec"), data) {
            assert!(rec.ticks.windows(2).all(|w| w[0].tick < w[1].tick), "ticks out of order");
        }
    }
    // (The bare magic as a second seed: its bytes are what the recording's mutations splice in.)
    let seeds = [("demo120".to_owned(), seed.clone()), ("magic".to_owned(), exbody::recording::MAGIC.to_vec())];
    let runs = exbody_fuzz_targets::smoke("recording", parse_in_order, &seeds, 1500, &dir);
    assert_eq!(runs, 3002);
    let mut rng = SplitMix64(0xEC5EC);
    let mut decoded_partly = 0;
    for i in 0..1500 {
        let (at, body) = blocks[rng.below(blocks.len())].clone();
        let new_body = mutate(&seed[body.clone()], &seed[blocks[0].1.clone()], &mut rng);
        let mut bytes = seed[..at + 1].to_vec();
        bytes.extend_from_slice(&(new_body.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&new_body).to_le_bytes());
        bytes.extend_from_slice(&new_body);
        bytes.extend_from_slice(&seed[body.end..]);
        let ok = read(&bytes, &format!("block mutation {i}"));
        if let Ok(Ok(r)) = std::panic::catch_unwind(|| exbody::recording::parse_recording(&seed_path, &bytes)) {
            decoded_partly += usize::from(r.truncated.is_some() && ok);
        }
    }
    println!("recording reader smoke: 1500 byte- and 1500 block-mutated files, {decoded_partly} block-mutated ones read up to a bad block");
    std::fs::remove_dir_all(&dir).ok();
}
