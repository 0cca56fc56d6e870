//! Controllers in the loop: pausing, a failing, overrunning, mismatched or wrong-rate policy, the balance takeover, the e-stop, cross-faded switches, the loop thread's tuning.

use super::*;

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

/// A skill that is over after `length` ticks since its reset (a phase clock at 1); the
/// fidelity tests use it too.
pub(crate) struct Skill {
    pub(crate) inner: exbody_twin::ReferencePd,
    pub(crate) ticks: u64,
    pub(crate) length: u64,
}

impl exbody_twin::Controller for Skill {
    fn name(&self) -> &str {
        "skill"
    }
    fn gains(&self) -> exbody_twin::Gains {
        self.inner.gains()
    }
    fn reset(&mut self) {
        self.ticks = 0;
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.ticks += 1;
        self.inner.act(input)
    }
    fn finished(&self) -> bool {
        self.ticks >= self.length
    }
}

/// A skill at the end of its phase hands over to the standing controller (no registry),
/// cross-faded, and is not run past it.
#[test]
fn a_skill_at_the_end_of_its_phase_hands_over() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let skill = Skill { inner: exbody_twin::ReferencePd::from_config(&cfg), ticks: 0, length: 40 };
    let controllers: Vec<Box<dyn exbody_twin::Controller>> = vec![Box::new(exbody_twin::ReferencePd::from_config(&cfg)), Box::new(skill)];
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let sink = SinkQueue::new("t", 500);
    let rx = sink.receiver();
    let mut lp = RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(Arc::new(Inputs::default()), builtin)), vec![sink]).expect("loop");
    lp.set_options(exbody::rt::LoopOptions { switch_blend_secs: 0.2, ..Default::default() }).expect("options");
    lp.select_controller("skill").expect("select");
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(100));
    let recs: Vec<_> = rx.try_iter().collect();
    let handed = recs.iter().position(|r| &*r.controller == "reference_pd").expect("handed over");
    assert_eq!(handed, 40, "the tick after the skill's 40th");
    assert!(recs[..handed].iter().all(|r| &*r.controller == "skill"));
    assert!(recs[handed].info_changed && recs[handed].switch_blend.is_some(), "announced and cross-faded");
    assert!(recs[handed..].iter().all(|r| &*r.controller == "reference_pd"), "the skill does not restart");
    assert!(recs.iter().all(|r| !r.sensors.fallen));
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

/// The random-weight ExBody2 student (it cannot stand) in a loop for 30 s on the inputs
/// `inputs` makes from the builtin program, with `options`: its summary and records.
fn student_run(
    inputs: impl FnOnce(BuiltinProgram) -> Box<dyn exbody::rt::InputSource>,
    options: exbody::rt::LoopOptions,
) -> (exbody::rt::LoopSummary, Vec<Arc<exbody::rt::TickRecord>>) {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let (ctrls, _) =
        exbody::session::controllers(&cfg, &model, &[repo_root().join("policies/exbody2_student.toml")]).expect("controllers");
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let sink = SinkQueue::new("t", 1600);
    let rx = sink.receiver();
    let mut lp = RtLoop::new(twin, ctrls, "builtin", inputs(builtin), vec![sink]).expect("loop");
    lp.set_options(options).expect("options");
    lp.select_controller("exbody2_student").expect("student");
    let summary = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(1500));
    (summary, rx.try_iter().collect())
}

#[test]
fn a_balance_controller_takes_over_before_a_fall_and_hands_back() {
    // The random-weight ExBody2 student cannot stand: it tips the twin over within seconds.
    let run = |balance: Option<&str>| {
        let options =
            exbody::rt::LoopOptions { shaper: Some(Default::default()), balance_controller: balance.map(str::to_owned), ..Default::default() };
        student_run(|builtin| Box::new(LiveInputs::new(Arc::new(Inputs::default()), builtin)), options)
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
    let cmd = VelocityCommand { source: "joy".into(), seq: 1, vx_mps: 0.5, vy_mps: 0.0, wz_radps: 0.0, base_height_m: None };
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
    // One stall of 400 ms: abandoned by the hang guard after 10 budgets (150 ms), the
    // standing controller acting in that tick.
    let recs = run(budget, Duration::from_millis(400), 1);
    assert!(recs[50..].iter().all(|r| &*r.controller == "reference_pd") && &*recs[49].controller == "stalling");
    assert!(recs[50].inference_abandoned && recs.iter().filter(|r| r.inference_abandoned).count() == 1);
    assert!(recs[50].compute_us < 300_000.0, "the tick waited {} µs, not the whole stall", recs[50].compute_us);
    // No watchdog: the slow controller stays.
    let recs = run(None, Duration::from_millis(40), u64::MAX);
    assert!(recs.iter().all(|r| &*r.controller == "stalling" && r.controls.is_empty()));
}

/// The reference PD under another name whose `act` at its `at`-th call never comes back in
/// time (sleeps `hang`) or panics.
struct Hanging {
    inner: exbody_twin::ReferencePd,
    calls: u64,
    at: u64,
    hang: Option<Duration>,
}

impl exbody_twin::Controller for Hanging {
    fn name(&self) -> &str {
        "hanging"
    }
    fn gains(&self) -> exbody_twin::Gains {
        self.inner.gains()
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.calls += 1;
        if self.calls == self.at {
            match self.hang {
                Some(d) => std::thread::sleep(d),
                None => panic!("a policy bug (this panic is the test's)"),
            }
        }
        self.inner.act(input)
    }
}

/// An inference that does not return (or panics) cannot stop the loop: the hang guard
/// abandons it after ten budgets and the standing controller acts in that tick; the loop
/// runs on without a fall, the tick is marked in its record, selecting the policy again
/// falls back again, and a replay of the records (no guard) abandons it at the same tick
/// (its `act` is not called there) and reproduces every state bit for bit.
#[test]
fn an_inference_that_never_returns_is_abandoned_and_the_replay_matches() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let make = |hang: Option<Duration>, inputs: Box<dyn exbody::rt::InputSource>, sink: SinkQueue| {
        let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
        let hanging = Hanging { inner: exbody_twin::ReferencePd::from_config(&cfg), calls: 0, at: 40, hang };
        let controllers: Vec<Box<dyn exbody_twin::Controller>> = vec![Box::new(exbody_twin::ReferencePd::from_config(&cfg)), Box::new(hanging)];
        let mut lp = RtLoop::new(twin, controllers, "builtin", inputs, vec![sink]).expect("loop");
        lp.select_controller("hanging").expect("select");
        lp
    };
    for hang in [Some(Duration::from_secs(3)), None] {
        let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
        let inputs = Arc::new(Inputs::default());
        let sink = SinkQueue::new("t", 500);
        let rx = sink.receiver();
        let mut lp = make(hang, Box::new(LiveInputs::new(Arc::clone(&inputs), builtin)), sink);
        lp.set_policy_budget(Some(Duration::from_millis(15)));
        let t0 = Instant::now();
        lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(80));
        // Asked back to the abandoned policy: it falls back again in that tick.
        inputs.push_control(control(1, ControlCommand::SelectPolicy { name: "hanging".into() }));
        lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(40));
        let waited = t0.elapsed();
        let recs: Vec<_> = rx.try_iter().collect();
        assert_eq!(recs.len(), 120);
        let what = if hang.is_some() { "a hang" } else { "a panic" };
        assert!(recs[..39].iter().all(|r| &*r.controller == "hanging" && !r.inference_abandoned), "{what}");
        assert!(recs[39].inference_abandoned, "{what}: not abandoned at its tick");
        assert_eq!(&*recs[39].controller, "reference_pd", "{what}: the standing controller acts in the tick");
        assert!(recs[40..].iter().all(|r| &*r.controller == "reference_pd" && !r.inference_abandoned), "{what}");
        assert!(recs.iter().all(|r| !r.sensors.fallen && r.targets_rad.iter().all(|t| t.is_finite())), "{what}");
        if hang.is_some() {
            assert!(waited < Duration::from_secs(2), "{what}: the loop waited {waited:?} for it");
        }
        // The replay: the recorded inputs, the same controllers, no guard.
        let entries: Vec<_> = recs.iter().map(|r| r.entry()).collect();
        let sink = SinkQueue::new("r", 500);
        let rx = sink.receiver();
        let mut replay = make(hang, Box::new(exbody::recording::ReplayInputs::from_ticks(entries)), sink);
        let t0 = Instant::now();
        replay.run(&mut SimClock::default(), &AtomicBool::new(false), Some(120));
        assert!(t0.elapsed() < Duration::from_secs(2), "{what}: the replay called the hanging act");
        let again: Vec<_> = rx.try_iter().collect();
        assert_eq!(again.len(), 120);
        for (a, b) in recs.iter().zip(&again) {
            assert_eq!(a.twin_state(), b.twin_state(), "{what}: the replay differs at tick {}", a.tick);
            assert_eq!(a.inference_abandoned, b.inference_abandoned);
        }
    }
}

/// A 12-leg policy whose upper body another controller drives (`[other_joints] mode =
/// "controller"`): in every tick its upper-body targets are exactly what an independent
/// reference PD gives on the same recorded input, its legs exactly what a standalone copy of
/// the policy gives, and the upper body follows the reference (not held at the manifest's
/// zero pose); a manifest that
/// names a controller the session has not loaded is refused with the names there are.
#[test]
fn a_leg_policy_hands_its_upper_body_to_another_controller() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let rel = "policies/test_models/const_legs12.onnx";
    let bytes = std::fs::read(repo_root().join(rel)).expect("model file");
    let joint = |name: &str, kp: f64| format!("  {{ name = \"{name}\", kp = {kp}, kd = 2.0, default_rad = 0.0 }},\n");
    let legs: String = exbody_schema::EXBODY2_JOINTS[..12].iter().map(|j| joint(j, 100.0)).collect();
    let upper: String = exbody_schema::EXBODY2_JOINTS[12..].iter().map(|j| joint(j, 60.0)).collect();
    let text = format!(
        "name = \"legs_and_pd\"\nkind = \"custom\"\nsource = \"test\"\nlicense = \"Apache-2.0\"\n\
         control_rate_hz = 50.0\nhistory_order = \"term_major\"\njoints = [\n{legs}]\n\
         [other_joints]\nmode = \"controller\"\ncontroller = \"reference_pd\"\njoints = [\n{upper}]\n\n\
         [model]\npath = \"{rel}\"\ninput = \"obs\"\ninput_size = 6\noutput = \"actions\"\noutput_size = 12\n\n\
         [action]\nscale = 0.5\nclip = 10.0\n\n\
         [[obs]]\nterm = \"base_ang_vel\"\n\n[[obs]]\nterm = \"projected_gravity\"\n"
    );
    let policy = || exbody_policy::OnnxPolicy::from_manifest_text(&bytes, &text).expect("the manifest loads");
    let make = |policy: exbody_policy::OnnxPolicy| {
        let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
        let controllers: Vec<Box<dyn Controller>> = vec![Box::new(ReferencePd::from_config(&cfg)), Box::new(policy)];
        let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
        let sink = SinkQueue::new("t", 500);
        let rx = sink.receiver();
        RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(Arc::new(Inputs::default()), builtin)), vec![sink]).map(|lp| (lp, rx))
    };
    let (mut lp, rx) = make(policy()).expect("loop");
    lp.select_controller("legs_and_pd").expect("select");
    // 30 ticks: the constant leg actions of the test model do not stand for long (a fall,
    // and the reset after it, would change the twin between two records).
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(30));
    let recs: Vec<_> = rx.try_iter().collect();
    assert_eq!(recs.len(), 30);
    let odd: Vec<_> = recs.iter().filter(|r| &*r.controller != "legs_and_pd" || r.sensors.fallen).map(|r| (r.tick, r.controller.to_string(), r.sensors.fallen)).collect();
    assert!(odd.is_empty(), "{odd:?}");
    let mut pd = ReferencePd::from_config(&cfg);
    let mut alone = policy();
    let mut before = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin").sensors();
    let mut upper_moved = 0.0_f64;
    for r in &recs {
        let input = exbody_twin::ControlInput { sensors: &before, reference: r.tracked.as_deref(), velocity_cmd: r.velocity_cmd, base_height_cmd: None };
        let (want_upper, want_legs) = (pd.act(&input), alone.act(&input));
        assert_eq!(r.targets_rad[12..], want_upper[12..], "tick {}: the upper body is not the reference PD's", r.tick);
        assert_eq!(r.targets_rad[..12], want_legs[..12], "tick {}: the legs are not the policy's", r.tick);
        upper_moved = upper_moved.max(r.targets_rad[12..].iter().map(|t| t.abs()).fold(0.0, f64::max));
        before = r.sensors.clone();
    }
    assert!(upper_moved > 0.1, "the upper body stayed at its default pose ({upper_moved} rad)");
    // A controller the session has not loaded.
    let text = text.replace("controller = \"reference_pd\"", "controller = \"nobody\"");
    let lonely = exbody_policy::OnnxPolicy::from_manifest_text(&bytes, &text).expect("parses");
    let err = make(lonely).err().expect("refused").to_string();
    assert!(err.contains("`nobody`") && err.contains("not loaded") && err.contains("reference_pd"), "{err}");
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

/// A reference on the floor: the builtin program's pose with the pelvis at the floor, turned
/// upside down (so that whatever way the falling twin lies, it is no more tilted than this).
struct LyingReference(BuiltinProgram);

impl exbody::rt::InputSource for LyingReference {
    fn controls(&mut self, _tick: u64) -> Vec<Control> {
        Vec::new()
    }
    fn reference(&mut self, tick: u64, sim_time_secs: f64, source: &str) -> (Option<Arc<exbody_schema::MotionFrame>>, bool) {
        let mut f = self.0.frame(source, tick, sim_time_secs);
        f.root_pos_m[2] = 0.1;
        f.root_quat_wxyz = [0.0, 0.0, 1.0, 0.0];
        (Some(Arc::new(f)), false)
    }
    fn velocity_cmd(&mut self, _tick: u64) -> [f64; 3] {
        [0.0; 3]
    }
    fn rejected(&self) -> u64 {
        0
    }
}

/// A fall the reference asks for is not a fall: with a lying reference, the twin on the floor
/// is not counted as fallen nor reset (`falls_by_reference`); recordings made before (the
/// option off) count and reset it as they did. The random student takes the twin down.
#[test]
fn a_twin_on_the_floor_as_the_reference_asks_is_not_reset() {
    let run = |by_reference: bool| {
        let options = exbody::rt::LoopOptions { falls_by_reference: by_reference, ..Default::default() };
        let (summary, recs) = student_run(|builtin| Box::new(LyingReference(builtin)), options);
        (summary.falls, recs)
    };
    let (falls_before, recs_before) = run(false);
    assert!(falls_before > 0, "the random student stood for 30 s: the test needs a twin on the floor");
    let tripped = recs_before.iter().filter(|r| r.sensors.fallen).count();
    let (falls, recs) = run(true);
    let on_floor = recs.iter().filter(|r| r.sensors.fallen).count();
    eprintln!("option off: {falls_before} falls, {tripped} ticks tripped; on: {falls} falls, {on_floor} ticks on the floor");
    assert_eq!(falls, 0, "a twin lying as the reference lies was counted as fallen");
    assert!(on_floor > 100, "the twin should lie on the floor, unreset, for seconds: {on_floor} ticks");
}
