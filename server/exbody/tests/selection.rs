//! Automatic policy selection in the loop, with the shipped policies (`policies/registry.toml`:
//! the ExBody2 generalist and its walk and dance specialists, all committed, no `../shared`):
//! the built-in program cycles through labelled motions (idle, gesture, dance, squat, balance,
//! walk), the selector hands the twin to the specialist of each label after its dwell and back
//! to the generalist after its release, cross-faded; the same session with hard switches jumps
//! more; a recording of it replays with the same decisions, bit for bit.

mod common;
use common::{needed, repo_root};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use exbody::rt::{Inputs, LiveInputs, LoopOptions, RtLoop, SelectionOptions, SimClock, SinkQueue, SwitchGuards, TickRecord};
use exbody_motion::BuiltinProgram;
use exbody_policy::SelectorConfig;
use exbody_twin::{Twin, TwinConfig};


const REGISTRY: &str = "policies/registry.toml";
const DWELL: f64 = 0.5;
const RELEASE: f64 = 1.0;

fn registry_loop(blend_secs: f64, sinks: Vec<SinkQueue>) -> (RtLoop, LoopOptions) {
    registry_loop_with(blend_secs, true, sinks)
}

fn registry_loop_with(blend_secs: f64, warm_switch: bool, sinks: Vec<SinkQueue>) -> (RtLoop, LoopOptions) {
    let (lp, options, _) = guarded_loop(blend_secs, warm_switch, None, sinks);
    (lp, options)
}

/// The registry loop with these switch guards (None: unguarded, the selector's rule alone),
/// and its inputs (for controls).
fn guarded_loop(blend_secs: f64, warm_switch: bool, guards: Option<SwitchGuards>, sinks: Vec<SinkQueue>) -> (RtLoop, LoopOptions, Arc<Inputs>) {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let (mut options, manifests) = exbody::session::load_registry(&repo_root().join(REGISTRY), DWELL, RELEASE).expect("registry");
    if let Some(o) = options.as_mut() {
        o.guards = guards;
    }
    let manifests: Vec<PathBuf> = manifests.into_iter().map(|m| repo_root().join(m)).collect();
    let (ctrls, _) = exbody::session::controllers(&cfg, &model, &manifests).expect("controllers");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let builtin = BuiltinProgram::embedded_with(cfg.default_pose(), cfg.sim.spawn_height_m, true).expect("builtin");
    let inputs = Arc::new(Inputs::default());
    let mut lp = RtLoop::new(twin, ctrls, "builtin", Box::new(LiveInputs::new(Arc::clone(&inputs), builtin)), sinks).expect("loop");
    let options = LoopOptions {
        shaper: Some(Default::default()),
        switch_blend_secs: blend_secs,
        selection: options,
        warm_switch,
        ..Default::default()
    };
    lp.set_options(options.clone()).expect("options");
    lp.select_controller("exbody2_generalist").expect("generalist");
    (lp, options, inputs)
}

/// Runs the guarded registry loop; `controls` are pushed before the first tick.
fn run_guarded(guards: SwitchGuards, ticks: u64, controls: Vec<exbody_schema::ControlCommand>) -> (Vec<Arc<TickRecord>>, u64) {
    run_guarded_dwell(guards, DWELL, ticks, controls)
}

fn run_guarded_dwell(guards: SwitchGuards, dwell_secs: f64, ticks: u64, controls: Vec<exbody_schema::ControlCommand>) -> (Vec<Arc<TickRecord>>, u64) {
    let sink = SinkQueue::new("t", ticks as usize + 10);
    let rx = sink.receiver();
    let (mut lp, mut options, inputs) = guarded_loop(0.5, true, Some(guards), vec![sink]);
    if let Some(sel) = options.selection.as_mut() {
        sel.selector.dwell_secs = dwell_secs;
    }
    lp.set_options(options).expect("options");
    for (seq, command) in controls.into_iter().enumerate() {
        inputs.push_control(exbody_schema::Control { sender: "test".into(), seq: seq as u64, command });
    }
    let falls = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(ticks)).falls;
    (rx.try_iter().collect(), falls)
}

fn selections(recs: &[Arc<TickRecord>]) -> Vec<(usize, String)> {
    let mut out: Vec<(usize, String)> = Vec::new();
    for (i, r) in recs.iter().enumerate() {
        if let Some(s) = &r.selection
            && out.last().is_none_or(|(_, l)| **l != **s)
        {
            out.push((i, s.to_string()));
        }
    }
    out
}

#[test]
fn guarded_switches_wait_out_single_support_at_speed() {
    // The built-in walk (30-40 s) is slow, under the default 0.5 m/s: any speed in single
    // support counts here. A dwell is looked for that puts the unguarded walk switch in single
    // support (the first steps); guarded, that switch waits for the next double support.
    let guards = SwitchGuards { unsafe_speed_mps: 0.05, ..SwitchGuards::default() };
    let unguarded = SwitchGuards { unsafe_speed_mps: f64::INFINITY, ..guards };
    let unsafe_at = |recs: &[Arc<TickRecord>], k: usize| {
        let s = &recs[k - 1].sensors; // what the loop saw when it switched
        s.foot_contact[0] != s.foot_contact[1] && s.base_lin_vel_mps[0].hypot(s.base_lin_vel_mps[1]) > guards.unsafe_speed_mps
    };
    let walk_switch = |recs: &[Arc<TickRecord>]| switches_of(recs).into_iter().find(|&k| &*recs[k].controller == "exbody2_walk");
    let (dwell, plain_k) = (12..=24)
        .map(|d| f64::from(d) / 10.0)
        .find_map(|dwell| {
            let (plain, _) = run_guarded_dwell(unguarded, dwell, 1700, vec![]);
            let k = walk_switch(&plain)?;
            unsafe_at(&plain, k).then_some((dwell, k))
        })
        .expect("some dwell between 1.2 and 2.4 s puts the walk switch in single support");
    let (recs, falls) = run_guarded_dwell(guards, dwell, 1700, vec![]);
    assert_eq!(falls, 0);
    let k = walk_switch(&recs).expect("the walk specialist takes over");
    let decided = selections(&recs);
    eprintln!("dwell {dwell}: unguarded switch at {plain_k}, guarded at {k}\n{decided:#?}");
    assert!(k > plain_k, "the guarded switch did not wait ({k} vs {plain_k})");
    assert!(decided.iter().any(|(i, s)| *i == plain_k && s.contains("waiting (single support")), "{decided:?}");
    let forced = recs[k].selection.as_deref().is_some_and(|r| r.contains("waited the longest"));
    assert!(!unsafe_at(&recs, k) || forced, "the guarded switch at {k} is in single support at speed too");
    assert!(recs[k].selection.as_deref().is_some_and(|r| r.contains("switched after waiting")), "{:?}", recs[k].selection);
    // Every other switch of the guarded run is in a safe phase too (a fall-risk handover does
    // not wait, by design).
    for k in switches_of(&recs) {
        let forced = recs[k].selection.as_deref().is_some_and(|r| r.contains("waited the longest") || r.contains("fall risk"));
        assert!(!unsafe_at(&recs, k) || forced, "switch at tick {k} in single support at speed: {:?}", recs[k].selection);
    }
}

#[test]
fn a_far_first_action_is_refused_and_the_dwell_starts_again() {
    // Any jump is too far: every automatic switch is refused, the generalist stays.
    let guards = SwitchGuards { max_first_jump_rad: 1e-9, ..SwitchGuards::default() };
    let (recs, falls) = run_guarded(guards, 1200, vec![]);
    assert_eq!(falls, 0);
    assert!(switches_of(&recs).is_empty(), "switched: {:?}", switches_of(&recs));
    assert!(recs.iter().all(|r| &*r.controller == "exbody2_generalist"));
    let refusals: Vec<usize> = selections(&recs).into_iter().filter(|(_, s)| s.contains("switch refused")).map(|(i, _)| i).collect();
    eprintln!("refusals at {refusals:?}: {:?}", recs[refusals[0]].selection);
    // The dance at 10 s: refused after the dwell, again a dwell later, and so on.
    assert!(refusals.len() >= 3, "{refusals:?}");
    for w in refusals.windows(2) {
        assert!(w[1] - w[0] >= (DWELL * 50.0) as usize, "refusals {refusals:?} closer than the dwell");
    }
    let why = recs[refusals[0]].selection.as_deref().unwrap_or_default();
    assert!(why.contains("exbody2_dance's first targets are") && why.contains("rad from exbody2_generalist's"), "{why}");
}

#[test]
fn a_fall_risk_under_a_specialist_hands_to_the_generalist_at_once_and_holds() {
    // Any tracking error is a risk: the specialist is handed back after 10 ticks.
    let guards = SwitchGuards { fall_risk_error_rad: 0.0, fall_risk_ticks: 10, fall_risk_hold_secs: 2.0, ..SwitchGuards::default() };
    let (recs, falls) = run_guarded(guards, 800, vec![]);
    assert_eq!(falls, 0);
    let switches = switches_of(&recs);
    let names: Vec<(usize, &str)> = switches.iter().map(|&i| (i, &*recs[i].controller)).collect();
    eprintln!("{names:?}");
    let took = names.iter().find(|(_, n)| *n == "exbody2_dance").expect("the dance specialist takes over").0;
    let back = names.iter().find(|(i, n)| *i > took && *n == "exbody2_generalist").expect("handed back").0;
    // The risk counts from the specialist's first tick: back 10 ticks later, in one tick.
    assert_eq!(back - took, 10, "{names:?}");
    let why = recs[back].selection.as_deref().unwrap_or_default();
    assert!(why.contains("fall risk under exbody2_dance") && why.contains("at once"), "{why}");
    // Held on the generalist for 2 s although the dance label holds.
    assert!(names.iter().all(|(i, _)| *i <= back || *i >= back + 100), "{names:?}");
}

#[test]
fn a_registry_set_while_running_applies_and_a_bad_one_is_refused() {
    let text = std::fs::read_to_string(repo_root().join(REGISTRY)).expect("registry");
    // The walk specialist now serves the dance, and the dance specialist the walk.
    let swapped = text.replace("labels = [\"walk\"]", "labels = [\"@\"]").replace("labels = [\"dance\"]", "labels = [\"walk\"]").replace("labels = [\"@\"]", "labels = [\"dance\"]");
    assert_ne!(swapped, text);
    let unknown = text.replace("name = \"exbody2_dance\"", "name = \"exbody2_ballet\"");
    let set = |toml: &str| exbody_schema::ControlCommand::SetRegistry { toml: toml.to_owned() };
    let (recs, falls) = run_guarded(SwitchGuards::default(), 700, vec![set(&swapped), set(&unknown), set("not toml [[")]);
    assert_eq!(falls, 0);
    let names: Vec<(usize, &str)> = switches_of(&recs).iter().map(|&i| (i, &*recs[i].controller)).collect();
    let decided = selections(&recs);
    eprintln!("{names:?}\n{decided:#?}");
    // Tick 0 applied all three: the swap, then two refusals (the swap stays).
    assert!(decided[0].1.contains("registry refused") && decided[0].1.contains("parse"), "{:?}", decided[0]);
    assert!(recs[0].controls.len() == 3);
    // The dance (10 s) goes to the walk specialist.
    assert!(names.iter().any(|(i, n)| *n == "exbody2_walk" && (500..560).contains(i)), "{names:?}");
    assert!(!names.iter().any(|(_, n)| *n == "exbody2_dance"), "{names:?}");
}

fn run(blend_secs: f64, warm_switch: bool, ticks: u64) -> (Vec<Arc<TickRecord>>, u64) {
    let sink = SinkQueue::new("t", ticks as usize + 10);
    let rx = sink.receiver();
    let (mut lp, _) = registry_loop_with(blend_secs, warm_switch, vec![sink]);
    let falls = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(ticks)).falls;
    (rx.try_iter().collect(), falls)
}

fn label(r: &TickRecord) -> Option<&str> {
    r.reference.as_ref().and_then(|f| f.label.as_deref())
}

/// The policy the selector must want at each tick, from the labels alone (an independent
/// statement of the rule: a specialist once its label has held DWELL, the generalist once a
/// label without a specialist has held DWELL, or no label RELEASE).
fn expected(recs: &[Arc<TickRecord>]) -> Vec<String> {
    let specialist = |l: Option<&str>| match l {
        Some("walk") => Some("exbody2_walk"),
        Some("dance") => Some("exbody2_dance"),
        _ => None,
    };
    let mut want = "exbody2_generalist".to_owned();
    let mut since = 0usize;
    let mut out = Vec::new();
    for (i, r) in recs.iter().enumerate() {
        if i > 0 && label(r) != label(&recs[i - 1]) {
            since = i;
        }
        let held = (i - since) as f64 / 50.0;
        match specialist(label(r)) {
            Some(s) if held + 1e-9 >= DWELL => want = s.to_owned(),
            None if held + 1e-9 >= if label(r).is_some() { DWELL } else { RELEASE } => want = "exbody2_generalist".to_owned(),
            _ => {}
        }
        out.push(want.clone());
    }
    out
}

fn tick_jump(recs: &[Arc<TickRecord>], i: usize) -> f64 {
    recs[i].targets_rad.iter().zip(&recs[i + 1].targets_rad).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// The largest one-tick PD target change within 30 ticks after a switch, and everywhere else
/// (the motion's own).
fn jumps(recs: &[Arc<TickRecord>], switches: &[usize]) -> (f64, f64) {
    let near = |i: usize| switches.iter().any(|&k| i + 2 >= k && i < k + 30);
    let (mut at, mut away) = (0.0f64, 0.0f64);
    for i in 0..recs.len() - 1 {
        let j = tick_jump(recs, i);
        if near(i) { at = at.max(j) } else { away = away.max(j) }
    }
    (at, away)
}

/// The largest one-tick change of any joint's applied torque (N m) within 30 ticks after a
/// switch, and everywhere else.
fn torque_jumps(recs: &[Arc<TickRecord>], switches: &[usize]) -> (f64, f64) {
    let near = |i: usize| switches.iter().any(|&k| i + 2 >= k && i < k + 30);
    let (mut at, mut away) = (0.0f64, 0.0f64);
    for i in 0..recs.len() - 1 {
        let a = &recs[i].sensors.joint_torque_nm;
        let j = a.iter().zip(&recs[i + 1].sensors.joint_torque_nm).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        if near(i) { at = at.max(j) } else { away = away.max(j) }
    }
    (at, away)
}

/// The paper's tracking errors (`exbody eval`'s step errors) against the source's reference,
/// averaged over every tick that has one.
fn paper_metrics(recs: &[Arc<TickRecord>]) -> exbody::eval::StepErrors {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let fk = exbody_twin::KeypointFk::new(model).expect("fk");
    let mut sums = exbody::eval::ErrorSums::default();
    for r in recs {
        if let Some(f) = &r.reference {
            sums.add(&exbody::eval::step_errors(&r.sensors, f, &fk, &cfg));
        }
    }
    sums.mean()
}

fn switches_of(recs: &[Arc<TickRecord>]) -> Vec<usize> {
    (1..recs.len()).filter(|&i| recs[i].controller != recs[i - 1].controller).collect()
}

#[test]
fn the_selector_follows_the_labels_blended_without_a_fall() {
    // Two passes of the 40 s program and the idle after (dance at 10 s, squat at 16 s, walk at
    // 30 s, idle at 40 s): 8 switches, the last 1 s into the third pass.
    let ticks = 4100;
    let (recs, falls) = run(0.5, true, ticks);
    assert_eq!(recs.len() as u64, ticks);
    let want = expected(&recs);
    let switches: Vec<usize> = (1..recs.len()).filter(|&i| recs[i].controller != recs[i - 1].controller).collect();
    let names: Vec<(usize, &str)> = switches.iter().map(|&i| (i, &*recs[i].controller)).collect();
    eprintln!("switches (tick, to): {names:?}");
    // The loop acts on the decision in the tick it is made: active == wanted, every tick.
    for (i, (r, w)) in recs.iter().zip(&want).enumerate() {
        assert_eq!(&*r.controller, w.as_str(), "tick {i} (label {:?}): active {} wanted {w}", label(r), r.controller);
    }
    assert_eq!(switches.len(), 8, "{names:?}");
    for s in ["exbody2_walk", "exbody2_dance", "exbody2_generalist"] {
        assert!(names.iter().any(|(_, n)| *n == s), "{s} never took over: {names:?}");
    }
    assert_eq!(falls, 0, "the twin fell under automatic selection");
    let last = recs.iter().rev().find_map(|r| r.selection.clone()).expect("a decision is reported");
    assert!(last.contains(':') && (last.contains("held") || last.contains("label")), "decision without a reason: {last}");
    // What a switch costs: the largest one-tick PD target change in the 30 ticks after the
    // switches against the largest anywhere else (the motion's own), three ways.
    let (blend_at, blend_away) = jumps(&recs, &switches);
    let (hard, hard_falls) = run(0.0, true, ticks);
    let (cold, cold_falls) = run(0.0, false, ticks);
    let (hard_at, hard_away) = jumps(&hard, &switches_of(&hard));
    let (cold_at, cold_away) = jumps(&cold, &switches_of(&cold));
    let (tb_at, tb_away) = torque_jumps(&recs, &switches);
    let (th_at, th_away) = torque_jumps(&hard, &switches_of(&hard));
    let (tc_at, tc_away) = torque_jumps(&cold, &switches_of(&cold));
    eprintln!(
        "| switching (8 switches, 82 s) | max one-tick PD target change after a switch / elsewhere (rad) | max one-tick torque change after a switch / elsewhere (N m) | falls |\n\
         |---|---:|---:|---:|\n\
         | warm start, 0.5 s cross-fade (serve's default) | {blend_at:.3} / {blend_away:.3} | {tb_at:.1} / {tb_away:.1} | {falls} |\n\
         | warm start, hard | {hard_at:.3} / {hard_away:.3} | {th_at:.1} / {th_away:.1} | {hard_falls} |\n\
         | cold (history and last action from zero), hard | {cold_at:.3} / {cold_away:.3} | {tc_at:.1} / {tc_away:.1} | {cold_falls} |"
    );
    assert_eq!(switches_of(&hard), switches, "the decisions do not depend on the blend");
    // No spike of its own: a switch moves the targets no more than the motion does elsewhere.
    assert!(blend_at <= 1.25 * blend_away, "a switch spikes: {blend_at:.3} rad vs {blend_away:.3} elsewhere");
    // And the warm start and the blend are what keep it so: a cold hard switch jumps.
    assert!(cold_at > 1.5 * blend_at, "a cold hard switch jumps no more ({cold_at:.3}) than the blended one ({blend_at:.3})");
}

/// A recording header for a registry loop with `options` (the controllers of the registry).
fn replay_header(options: LoopOptions) -> exbody::recording::RecordingHeader {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let manifests = exbody::session::load_registry(&repo_root().join(REGISTRY), DWELL, RELEASE).expect("registry").1;
    let controllers = std::iter::once(exbody::recording::ControllerInfo {
        name: "reference_pd".into(),
        hash: exbody_twin::Controller::content_hash(&exbody_twin::ReferencePd::from_config(&cfg)),
        manifest: None,
    })
    .chain(manifests.iter().map(|m| {
        let p = exbody::assets::load_policy(&repo_root().join(m)).expect("policy");
        exbody::recording::ControllerInfo {
            name: exbody_twin::Controller::name(&p).to_owned(),
            hash: exbody_twin::Controller::content_hash(&p),
            manifest: Some(repo_root().join(m).display().to_string()),
        }
    }))
    .collect();
    exbody::recording::RecordingHeader {
        format_version: exbody::recording::FORMAT_VERSION,
        schema_version: exbody_schema::SCHEMA_VERSION,
        exbody_version: env!("CARGO_PKG_VERSION").to_owned(),
        session_id: "selection-test".into(),
        started_unix_secs: 0.0,
        twin_config_toml: exbody_twin::DEFAULT_CONFIG_TOML.to_owned(),
        urdf_hash: String::new(),
        controllers,
        initial_source: "builtin".into(),
        initial_controller: Some("exbody2_generalist".into()),
        control_hz: 50.0,
        physics_hz: 500.0,
        host: "test".into(),
        trimmed_from: None,
        clip_from_tick: None,
        loop_options: options,
    }
}

#[test]
fn a_recorded_session_with_automatic_selection_replays_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("exbody-selection-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("sel.exrec");
    let q = SinkQueue::new("recorder", 3000);
    let (mut lp, options) = registry_loop(0.5, vec![q.clone()]);
    let header = replay_header(options);
    let recorder = exbody::recording::spawn_recorder(&path, &header, q.receiver(), || 0, None).expect("recorder");
    // 32 s: through gesture, dance (a specialist in and out) and squat.
    lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(1600));
    drop(lp);
    drop(q);
    recorder.join().expect("recorder thread").expect("recorder");
    let rec = exbody::recording::read_recording(&path).expect("recording");
    let switched = rec.ticks.windows(2).filter(|w| w[0].state.controller != w[1].state.controller).count();
    assert!(switched >= 2, "the recorded session has {switched} switches");
    let (outcome, _) = exbody::replay::replay_headless(&rec, None, None, None).expect("replay");
    assert_eq!(outcome.first_divergence, None, "the replay diverged");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---- stitched held-out clips, labelled by the recogniser ---------------------------------

/// The recogniser's class of a clip label (its taxonomy pools the rare ones).
fn class_of(label: &str) -> &'static str {
    match label {
        "walk" => "walk",
        "run" => "run",
        "dance" => "dance",
        "jump" => "jump",
        "squat" => "squat",
        _ => "other",
    }
}

/// The held-out clips of the recogniser (and of the generalist): name and label.
fn held_out() -> Vec<(String, String)> {
    let text = std::fs::read_to_string(repo_root().join("policies/recogniser/clips.txt")).expect("clips.txt");
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            (f.first() == Some(&"held")).then(|| (f[1].to_owned(), f[2].to_owned()))
        })
        .collect()
}

/// A clip's mocap file in `../shared` (CMU AMC or DeepMimic), or a visible skip.
fn mocap_file(name: &str) -> Option<PathBuf> {
    let rel = if name.starts_with("humanoid3d_") {
        format!("../shared/data/mocap/deepmimic/{name}.txt")
    } else {
        format!("../shared/data/mocap/cmu/amc/{}/{name}.amc", name.split('_').next().unwrap_or_default())
    };
    needed(&rel, "a held-out mocap clip")
}

/// One stretch of the stitched reference: a clip source selected at `start` for `ticks`.
#[derive(Clone)]
struct Segment {
    source: String,
    class: &'static str,
    start: u64,
    ticks: u64,
}

type Players = Vec<(String, exbody_motion::player::ClipPlayer)>;

/// The held-out clips as file sources (retargeted through the motion cache, played looping),
/// and a schedule: a walk or dance clip for `special_secs`, then another class for
/// `other_secs`, `pairs` times, cycling through the clips of each kind.
fn stitched(pairs: usize, special_secs: f64, other_secs: f64) -> Option<(Players, Vec<Segment>)> {
    let model = exbody::motion_cli::robot_model(None).expect("retarget model");
    let cache = exbody::motion_cli::default_cache_dir();
    let mut players = Vec::new();
    let (mut special, mut other) = (Vec::new(), Vec::new());
    for (name, label) in held_out() {
        let file = mocap_file(&name)?;
        let track = exbody::motion_cli::load_track(&file, &model, &cache).expect("clip loads");
        let options = exbody_motion::player::PlayOptions { looping: true, ..Default::default() };
        let source = format!("clip:{name}");
        players.push((source.clone(), exbody_motion::player::ClipPlayer::new(track, options).expect("player")));
        let class = class_of(&label);
        if matches!(class, "walk" | "dance") { special.push((source, class)) } else { other.push((source, class)) }
    }
    let mut segments = Vec::new();
    let mut start = 0;
    for i in 0..pairs {
        for ((source, class), secs) in [(&special[i % special.len()], special_secs), (&other[i % other.len()], other_secs)] {
            let ticks = (secs * 50.0) as u64;
            segments.push(Segment { source: source.clone(), class, start, ticks });
            start += ticks;
        }
    }
    Some((players, segments))
}

/// The held-out clips as file sources and a schedule of these (clip, seconds).
fn stitched_named(plan: &[(&str, f64)]) -> Option<(Players, Vec<Segment>)> {
    let (players, _) = stitched(0, 0.0, 0.0)?;
    let labels: std::collections::HashMap<String, String> = held_out().into_iter().collect();
    let mut start = 0;
    let segments = plan
        .iter()
        .map(|(name, secs)| {
            let ticks = (secs * 50.0) as u64;
            let s = Segment { source: format!("clip:{name}"), class: class_of(&labels[*name]), start, ticks };
            start += ticks;
            s
        })
        .collect();
    Some((players, segments))
}

/// The registry loop on the stitched clips: labels from `label_from` (None: no selection, the
/// generalist alone), default guards; not stepped yet ([`drive`]).
fn stitched_loop(
    players: &[(String, exbody_motion::player::ClipPlayer)],
    segments: &[Segment],
    label_from: Option<exbody::rt::LabelFrom>,
    sinks: Vec<SinkQueue>,
) -> (RtLoop, LoopOptions, Arc<Inputs>) {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let (options, manifests) = exbody::session::load_registry(&repo_root().join(REGISTRY), DWELL, RELEASE).expect("registry");
    let mut options = options.expect("selection");
    let manifests: Vec<PathBuf> = manifests.into_iter().map(|m| repo_root().join(m)).collect();
    let (ctrls, _) = exbody::session::controllers(&cfg, &model, &manifests).expect("controllers");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let inputs = Arc::new(Inputs::default());
    let mut live = LiveInputs::new(Arc::clone(&inputs), builtin);
    for (name, p) in players {
        live.add_clip(name, p.clone());
    }
    let mut lp = RtLoop::new(twin, ctrls, &segments[0].source, Box::new(live), sinks).expect("loop");
    let manifest_path = repo_root().join(exbody::session::DEFAULT_RECOGNISER);
    let recogniser = exbody::assets::load_recogniser(&manifest_path).expect("recogniser");
    options.recogniser = Some(exbody::rt::RecogniserOptions {
        manifest_path: manifest_path.display().to_string(),
        onnx_hash: recogniser.content_hash().to_owned(),
        label_from: label_from.unwrap_or_default(),
    });
    lp.set_recogniser(recogniser);
    let options = LoopOptions {
        shaper: Some(Default::default()),
        switch_blend_secs: 0.5,
        selection: label_from.map(|_| options),
        warm_switch: true,
        ..Default::default()
    };
    lp.set_options(options.clone()).expect("options");
    lp.select_controller("exbody2_generalist").expect("generalist");
    (lp, options, inputs)
}

/// Steps the schedule: each segment's source selected at its start.
fn drive(lp: &mut RtLoop, inputs: &Inputs, segments: &[Segment]) {
    let end = segments.last().map_or(0, |s| s.start + s.ticks);
    for tick in 0..end {
        if let Some(s) = segments.iter().find(|s| s.start == tick && tick > 0) {
            inputs.push_control(exbody_schema::Control {
                sender: "test".into(),
                seq: tick,
                command: exbody_schema::ControlCommand::SelectSource { name: s.source.clone() },
            });
        }
        lp.step_once();
    }
}

fn specialist_of(class: &str) -> Option<&'static str> {
    match class {
        "walk" => Some("exbody2_walk"),
        "dance" => Some("exbody2_dance"),
        _ => None,
    }
}

/// Per segment: the tick its specialist (if any) took over, counted from the segment's start.
fn takeovers(recs: &[Arc<TickRecord>], segments: &[Segment]) -> Vec<(usize, Option<u64>)> {
    segments
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let want = specialist_of(s.class)?;
            let at = (s.start..s.start + s.ticks).find(|&t| &*recs[t as usize].controller == want).map(|t| t - s.start);
            Some((i, at))
        })
        .collect()
}

fn falls_of(recs: &[Arc<TickRecord>]) -> usize {
    // A fall as the loop counts one: the fall rule's trip, unless the reference asks for it.
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let fell = |r: &TickRecord| exbody_twin::sensors::fall_check(&r.sensors, r.tracked.as_deref(), &cfg).fell;
    recs.windows(2).filter(|w| !fell(&w[0]) && fell(&w[1])).count()
}

#[test]
fn unlabelled_clips_select_their_specialists_through_the_recogniser_and_replay() {
    // The sources' labels are ignored: a walk, a run, a dance, a squat.
    let Some((players, all)) = stitched_named(&[("105_13", 6.0), ("16_39", 4.0), ("49_14", 6.0), ("14_20", 5.0)]) else { return };
    let dir = std::env::temp_dir().join(format!("exbody-recognised-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("recognised.exrec");
    let q = SinkQueue::new("recorder", 5000);
    let sink = SinkQueue::new("t", 5000);
    let rx = sink.receiver();
    let (mut lp, options, inputs) = stitched_loop(&players, &all, Some(exbody::rt::LabelFrom::Recogniser), vec![q.clone(), sink]);
    let mut header = replay_header(options);
    header.initial_source = all[0].source.clone();
    let recorder = exbody::recording::spawn_recorder(&path, &header, q.receiver(), || 0, None).expect("recorder");
    drive(&mut lp, &inputs, &all);
    drop(lp);
    drop(q);
    recorder.join().expect("recorder thread").expect("recorder");
    let recs: Vec<Arc<TickRecord>> = rx.try_iter().collect();
    let names: Vec<(usize, &str)> = switches_of(&recs).iter().map(|&i| (i, &*recs[i].controller)).collect();
    let took = takeovers(&recs, &all);
    eprintln!("segments {:?}\nswitches {names:?}\ntakeovers {took:?}", all.iter().map(|s| (&s.source, s.class, s.start)).collect::<Vec<_>>());
    eprintln!("decisions {:?}", selections(&recs));
    // No more falls than the generalist alone on the same references (selection off).
    let alone = {
        let sink = SinkQueue::new("t", 5000);
        let rx = sink.receiver();
        let (mut lp, _, inputs) = stitched_loop(&players, &all, None, vec![sink]);
        drive(&mut lp, &inputs, &all);
        falls_of(&rx.try_iter().collect::<Vec<_>>())
    };
    let falls = falls_of(&recs);
    eprintln!("falls: automatic selection {falls}, the generalist alone {alone}");
    assert!(falls <= alone, "automatic selection fell {falls} times, the generalist alone {alone}");
    // Every walk segment got the walk specialist, within 3 s, by a recognised label.
    for (i, at) in &took {
        if all[*i].class == "walk" {
            let at = at.unwrap_or_else(|| panic!("walk segment {} never got its specialist", all[*i].source));
            assert!(at <= 150, "walk specialist {at} ticks into {}", all[*i].source);
            let why = recs[(all[*i].start + at) as usize].selection.as_deref().unwrap_or_default();
            assert!(why.contains("recognised, p"), "{why}");
        }
    }
    assert!(recs.iter().any(|r| r.recognised.as_ref().is_some_and(|(l, _)| &**l == "dance")), "dance never recognised");
    assert!(took.iter().all(|(_, at)| at.is_some()), "a walk or dance segment without its specialist: {took:?}");
    // The other classes hand back to the generalist.
    for s in all.iter().filter(|s| specialist_of(s.class).is_none()) {
        assert_eq!(&*recs[(s.start + s.ticks - 1) as usize].controller, "exbody2_generalist", "at the end of {}", s.source);
    }
    // The recording replays: the recogniser (loaded again from the header's manifest) makes
    // the same decisions, bit for bit.
    let rec = exbody::recording::read_recording(&path).expect("recording");
    let (outcome, _) = exbody::replay::replay_headless(&rec, None, None, None).expect("replay");
    assert_eq!(outcome.first_divergence, None, "the replay diverged");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The long switching run on mocap: 60 pairs of held-out clips (a walk or dance for
/// 6 s, then a jump, run, squat or other for 4 s; 10 min), the sources' labels ignored, against
/// the sources' own labels and the generalist alone. About 5 minutes: `cargo test --release
/// -p exbody --test selection -- --ignored --nocapture stitched`.
#[test]
#[ignore = "long: 3 x 30 000 ticks; run with --ignored --nocapture"]
fn a_hundred_switches_on_stitched_held_out_clips() {
    let Some((players, segments)) = stitched(60, 6.0, 4.0) else { return };
    let mut rows = Vec::new();
    for (what, from) in [
        ("recogniser's labels", Some(exbody::rt::LabelFrom::Recogniser)),
        ("the clips' own labels", Some(exbody::rt::LabelFrom::Source)),
        ("generalist only", None),
    ] {
        let n = segments.last().map_or(0, |s| s.start + s.ticks) as usize;
        let sink = SinkQueue::new("t", n + 10);
        let rx = sink.receiver();
        let (mut lp, _, inputs) = stitched_loop(&players, &segments, from, vec![sink]);
        drive(&mut lp, &inputs, &segments);
        let recs: Vec<Arc<TickRecord>> = rx.try_iter().collect();
        let switches = switches_of(&recs);
        let took = takeovers(&recs, &segments);
        let got: Vec<u64> = took.iter().filter_map(|(_, a)| *a).collect();
        let mut lat: Vec<f64> = got.iter().map(|t| *t as f64 / 50.0).collect();
        lat.sort_by(f64::total_cmp);
        let med = lat.get(lat.len() / 2).copied().unwrap_or(f64::NAN);
        let (at, away) = jumps(&recs, &switches);
        let (tat, taway) = torque_jumps(&recs, &switches);
        let m = paper_metrics(&recs);
        rows.push(format!(
            "| {what} | {} | {} | {}/{} | {med:.2} | {at:.3} / {away:.3} | {tat:.1} / {taway:.1} | {:.4} | {:.4} | {:.4} |",
            switches.len(),
            falls_of(&recs),
            got.len(),
            took.len(),
            m.mpkpe_m(),
            m.mpjpe_rad(),
            m.vel_mps
        ));
        if from == Some(exbody::rt::LabelFrom::Recogniser) {
            assert!(switches.len() >= 100, "{} switches", switches.len());
        }
    }
    eprintln!(
        "| labels ({} segments, {:.0} s) | switches | falls | specialist segments that got their specialist | median time to it (s) | max one-tick target change after a switch / elsewhere (rad) | torque, same (N m) | MPKPE (m) | MPJPE (rad) | E_vel (m/s) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n{}",
        segments.len(),
        segments.last().map_or(0, |s| s.start + s.ticks) as f64 / 50.0,
        rows.join("\n")
    );
}

#[test]
fn a_bad_registry_is_refused_with_the_reason() {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let (model, _, _) = exbody::session::load_model(&cfg, None).expect("model");
    let twin = Twin::new(Arc::clone(&model), cfg.clone()).expect("twin");
    let (ctrls, _) = exbody::session::controllers(&cfg, &model, &[repo_root().join("policies/exbody2_generalist.toml")]).expect("controllers");
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    let mut lp = RtLoop::new(twin, ctrls, "builtin", Box::new(LiveInputs::new(Arc::new(Inputs::default()), builtin)), vec![]).expect("loop");
    // The registry names specialists this loop has not loaded.
    let text = std::fs::read_to_string(repo_root().join(REGISTRY)).expect("registry");
    let options = LoopOptions {
        selection: Some(SelectionOptions { registry_toml: text, selector: SelectorConfig::default(), recogniser: None, guards: None }),
        ..Default::default()
    };
    let e = lp.set_options(options).expect_err("unloaded specialists").to_string();
    assert!(e.contains("exbody2_walk") && e.contains("not a loaded controller"), "{e}");
    let broken = "[[policy]]\nname = \"a\"\nmanifest = \"a.toml\"\nrole = \"specialist\"\n";
    let e = lp
        .set_options(LoopOptions {
            selection: Some(SelectionOptions { registry_toml: broken.into(), selector: SelectorConfig::default(), recogniser: None, guards: None }),
            ..Default::default()
        })
        .expect_err("broken")
        .to_string();
    assert!(e.contains("needs the labels"), "{e}");
}

/// The switching run, too long for every test run (about 4 minutes): 26 passes of the
/// built-in program (104 automatic switches) against the generalist alone on the same
/// references; falls, the largest one-tick PD target change after a switch, and the mean
/// joint error to the tracked reference over the whole sequence. Run with
/// `cargo test --release -p exbody --test selection -- --ignored --nocapture`; the printed
/// table is in the README.
#[test]
#[ignore = "long: 2 x 52 000 ticks; run with --ignored --nocapture"]
fn a_hundred_automatic_switches() {
    let ticks = 26 * 2000 + 100;
    let mean_joint_error = |recs: &[Arc<TickRecord>]| -> f64 {
        let errs: Vec<f64> = recs
            .iter()
            .filter_map(|r| {
                let f = r.tracked.as_ref()?;
                let q = &r.sensors.joint_pos_rad;
                Some(q.iter().zip(&f.joint_pos_rad).map(|(a, b)| (a - b).abs()).sum::<f64>() / q.len() as f64)
            })
            .collect();
        errs.iter().sum::<f64>() / errs.len() as f64
    };
    // As serve runs it: cross-faded, warm, with the switch guards.
    let (auto, auto_falls) = run_guarded(SwitchGuards::default(), ticks, vec![]);
    let switches = switches_of(&auto);
    let (at, away) = jumps(&auto, &switches);
    // The generalist alone: the same loop, automatic selection off.
    let sink = SinkQueue::new("t", ticks as usize + 10);
    let rx = sink.receiver();
    let (mut lp, mut options) = registry_loop(0.5, vec![sink]);
    options.selection = None;
    lp.set_options(options).expect("options");
    let gen_falls = lp.run(&mut SimClock::default(), &AtomicBool::new(false), Some(ticks)).falls;
    let generalist: Vec<Arc<TickRecord>> = rx.try_iter().collect();
    let (tat, taway) = torque_jumps(&auto, &switches);
    let (pa, pg) = (paper_metrics(&auto), paper_metrics(&generalist));
    eprintln!(
        "| run ({ticks} ticks) | switches | falls | max one-tick target change after a switch / elsewhere (rad) | torque, same (N m) | mean joint error to the tracked reference (rad) | MPKPE (m) | MPJPE (rad) | E_vel (m/s) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n\
         | automatic selection | {} | {auto_falls} | {at:.3} / {away:.3} | {tat:.1} / {taway:.1} | {:.4} | {:.4} | {:.4} | {:.4} |\n\
         | generalist only | 0 | {gen_falls} | - | - | {:.4} | {:.4} | {:.4} | {:.4} |",
        switches.len(),
        mean_joint_error(&auto),
        pa.mpkpe_m(),
        pa.mpjpe_rad(),
        pa.vel_mps,
        mean_joint_error(&generalist),
        pg.mpkpe_m(),
        pg.mpjpe_rad(),
        pg.vel_mps,
    );
    assert!(switches.len() >= 100, "{} switches", switches.len());
    assert_eq!(auto_falls, 0, "falls under automatic selection");
}

