//! The trackers in the loop: TWIST2 and the ExBody2 policies following the motion sources.

use super::*;

pub(crate) const TWIST2: &str = "policies/twist2_g1_29dof_tracker.toml";
pub(crate) const TWIST2_ONNX: &str = "policies/third_party/twist2/twist2_1017_20k.onnx";
pub(crate) const WALK_AMC: &str = "../shared/data/mocap/cmu/amc/02/02_01.amc";

/// A loop with wrists simulated, reference_pd and TWIST2 (active), shaping on, and `source`.
pub(crate) fn tracker_loop(sinks: Vec<SinkQueue>, inputs: Arc<Inputs>, clips: &[(&str, exbody_motion::player::ClipPlayer)], source: &str) -> RtLoop {
    tracker_loop_with(sinks, inputs, clips, source, false)
}

/// [`tracker_loop`]; `builtin_walk`: the built-in program with its walk (the demo's).
pub(crate) fn tracker_loop_with(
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

pub(crate) fn walk_player(looping: bool) -> Option<exbody_motion::player::ClipPlayer> {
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
pub(crate) fn hostile_reference_session(tracker: bool) {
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
