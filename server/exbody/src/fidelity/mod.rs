//! `exbody fidelity <policy>`: the same policy, the same commands and the same initial state in
//! the rapier twin and in MuJoCo, side by side.
//!
//! The policy runs here, in the server's own runtime (manifest, observation engine, action
//! sanitising) for both simulators; the MuJoCo side (`policies/tools/mujoco_peer.py`) only
//! simulates: it receives PD targets over stdio and answers raw states, from which the same
//! [`Sensors::from_state`] derives what the policy sees. So the simulators are the only
//! difference between the two columns.

use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use exbody_policy::TermKind;
use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS};
use exbody_twin::config::WristMode;
use exbody_twin::{ControlInput, Controller, G1Model, Gains, RawState, Sensors, Twin, TwinConfig, WristCommand, WristState};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_json::{Value, json};

use crate::assets;
use crate::session::load_model;

mod metrics;
mod sim;

pub use metrics::*;
pub use sim::*;

#[derive(Debug, Clone, Args)]
pub struct FidelityArgs {
    /// The policy manifest (TOML).
    pub policy: PathBuf,
    /// Simulated seconds per scenario.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Scenarios to run (default: stand, walk_forward, walk_sideways, turn for locomotion
    /// policies; track_clip for whole-body tracking policies).
    #[arg(long = "scenario")]
    pub scenarios: Vec<String>,
    #[command(flatten)]
    pub twin: crate::cli::TwinArgs,
    #[command(flatten)]
    pub mujoco: crate::cli::MujocoArgs,
    /// MuJoCo integrator: `implicitfast` (default) integrates the PD's damping implicitly, as
    /// the twin and Isaac Lab's PhysX drives do; `euler` is the scene as shipped (explicit
    /// actuator damping; see policies/FIDELITY.md for what it changes).
    #[arg(long, default_value = "implicitfast")]
    pub mujoco_integrator: String,
    /// The twin's wrists: `welded` (as the config says by default) or `pd` (simulated; a
    /// policy with wrists = "actuated" then drives them).
    #[arg(long)]
    pub wrists: Option<WristMode>,
    /// Only the rapier twin (no MuJoCo column).
    #[arg(long)]
    pub no_mujoco: bool,
    /// Also write the table into this markdown file, replacing this policy's section
    /// (between `<!-- fidelity:NAME -->` markers) or appending it.
    #[arg(long)]
    pub write: Option<PathBuf>,
    /// Seconds at the start of each scenario left out of the tracking errors (the start-up
    /// transient: dropping onto the floor, accelerating to the command).
    #[arg(long, default_value_t = 2.0)]
    pub settle_secs: f64,
    /// Give the policy the scenario's command as is, without the manifest's own
    /// `velocity_command` clip (the deployment's joystick range).
    #[arg(long)]
    pub raw_commands: bool,
    /// Tuning sweep: run the rapier side once per twin variant (armature, friction, feet,
    /// solver iterations, dt) against one MuJoCo run, and print a summary table.
    #[arg(long)]
    pub sweep: bool,
}

/// The twin settings the sweep tries, each a change to the config in use.
pub fn sweep_variants() -> Vec<(&'static str, fn(&mut TwinConfig))> {
    fn mjcf_armature(c: &mut TwinConfig) {
        // The MJCF's reflected rotor inertias (holosoma g1_29dof.xml classes).
        for (name, j) in c.joints.iter_mut() {
            let a = if name.contains("hip_roll") || name.contains("knee") {
                0.025_101_925
            } else if name.contains("hip") || name == "waist_yaw_joint" {
                0.010_177_520_04
            } else if name.contains("ankle") || name.starts_with("waist") {
                0.007_219_45
            } else {
                0.003_609_725
            };
            j.armature = Some(a);
        }
    }
    vec![
        ("as configured", |_| {}),
        ("armature as in the MJCF (per joint)", mjcf_armature),
        ("armature 5e-5 on every joint", |c| {
            c.joints.values_mut().for_each(|j| j.armature = None);
            c.sim.armature = 5e-5;
        }),
        ("friction 0.8 (the MJCF's foot/floor pairs)", |c| c.contact.friction = 0.8),
        ("URDF feet (7 cylinders each)", |c| c.contact.foot_collider = exbody_twin::config::FootCollider::Urdf),
        ("solver iterations 4", |c| c.sim.solver_iterations = 4),
        ("dt 1 ms (decimation 20)", |c| {
            c.sim.dt_secs = 0.001;
            c.sim.decimation = 20;
        }),
        ("joint damping 0.1 N m s/rad (stand-in for frictionloss)", |c| c.sim.joint_damping = 0.1),
        ("solver iterations 2", |c| c.sim.solver_iterations = 2),
        ("friction 0.5", |c| c.contact.friction = 0.5),
        ("contact softness 16 Hz, damping ratio 1 (MuJoCo solref 0.01 1)", |c| {
            c.contact.softness_hz = Some(16.0);
            c.contact.softness_damping_ratio = Some(1.0);
        }),
        ("contact recycling off", |c| c.contact.recycling = Some(false)),
    ]
}

/// One scenario: a constant velocity command (heading frame) for a fixed time.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: &'static str,
    pub what: &'static str,
    pub command: [f64; 3],
}

pub const SCENARIOS: &[Scenario] = &[
    Scenario { name: "stand", what: "stand still", command: [0.0, 0.0, 0.0] },
    Scenario { name: "walk_forward", what: "walk 0.5 m/s forward", command: [0.5, 0.0, 0.0] },
    Scenario { name: "walk_sideways", what: "walk 0.3 m/s sideways (left)", command: [0.0, 0.3, 0.0] },
    Scenario { name: "turn", what: "turn 0.5 rad/s (left)", command: [0.0, 0.0, 0.5] },
    Scenario { name: "track_clip", what: "track the motion clip inside the model", command: [0.0, 0.0, 0.0] },
    Scenario { name: "skill", what: "run the skill from standing to the end of its phase", command: [0.0, 0.0, 0.0] },
];

/// How long a scenario runs: `--seconds`, but a skill to the end of its phase (the run ends
/// when it says it is finished; the extra second only keeps rounding from cutting it short).
pub fn scenario_secs(scenario: &Scenario, manifest: &exbody_policy::Manifest, seconds: f64) -> f64 {
    match (&manifest.skill, scenario.name) {
        (Some(k), "skill") => k.duration_secs + 1.0,
        _ => seconds,
    }
}

/// Runs one scenario: the controller at the control rate, the simulator in between.
pub fn run_scenario(
    sim: &mut dyn Sim,
    controller: &mut dyn Controller,
    initial: &[f64; ACTION_DIM],
    command: [f64; 3],
    effective: [f64; 3],
    seconds: f64,
    settle_secs: f64,
    control_hz: f64,
) -> Result<RunMetrics> {
    controller.reset();
    let mut s = sim.reset(initial, &controller.gains(), controller.wrist_command().as_ref())?;
    let ticks = (seconds * control_hz).round() as u64;
    let settle = (settle_secs * control_hz).round() as u64;
    let mut m = RunMetrics { seconds, survived_secs: seconds, command: effective, ..Default::default() };
    let (mut lin, mut yaw, mut jerr, mut tau, mut rerr) = (0.0, 0.0, 0.0, 0.0, None::<f64>);
    let mut mean_vel = [0.0; 3];
    for tick in 0..ticks {
        let targets = controller.act(&ControlInput { sensors: &s, reference: None, velocity_cmd: command, base_height_cmd: None });
        if let Some(why) = controller.failure() {
            m.failure = Some(format!("policy failed: {why} at tick {tick}"));
            m.survived_secs = tick as f64 / control_hz;
            break;
        }
        let wrists = controller.wrist_command();
        // The reference the policy was tracking at this tick, compared with where the joints
        // end up after the step.
        let tracked = controller.tracked_joint_pos();
        s = sim.step(&targets, wrists.as_ref())?;
        m.trajectory.push(TrajPoint {
            base_xy_m: [s.base_pos_m[0], s.base_pos_m[1]],
            yaw_rad: s.roll_pitch_yaw_rad[2],
            joint_pos_rad: s.joint_pos_rad,
        });
        if s.fallen {
            m.fell = true;
            m.survived_secs = (tick + 1) as f64 / control_hz;
            break;
        }
        if controller.finished() {
            // A skill at the end of its phase: the loop would hand over here.
            let t = (tick + 1) as f64 / control_hz;
            (m.finished_secs, m.survived_secs, m.seconds) = (Some(t), t, t);
            if tick < settle {
                break;
            }
        }
        m.tau_peak = s.joint_torque_nm.iter().fold(m.tau_peak, |a, t| a.max(t.abs()));
        if tick < settle {
            continue;
        }
        let j: f64 = (0..ACTION_DIM).map(|i| (targets[i] - s.joint_pos_rad[i]).abs()).sum::<f64>() / ACTION_DIM as f64;
        let t_abs: f64 = s.joint_torque_nm.iter().map(|t| t.abs()).sum::<f64>() / ACTION_DIM as f64;
        let v = heading_velocity(&s);
        lin += ((v[0] - effective[0]).powi(2) + (v[1] - effective[1]).powi(2)).sqrt();
        yaw += (v[2] - effective[2]).abs();
        jerr += j;
        tau += t_abs;
        if let Some(r) = tracked {
            let e: f64 = (0..ACTION_DIM).map(|i| (r[i] - s.joint_pos_rad[i]).abs()).sum::<f64>() / ACTION_DIM as f64;
            *rerr.get_or_insert(0.0) += e;
        }
        for k in 0..3 {
            mean_vel[k] += v[k];
        }
        m.samples += 1;
        if m.finished_secs.is_some() {
            break;
        }
    }
    let n = m.samples.max(1) as f64;
    m.lin_vel_err = lin / n;
    m.yaw_rate_err = yaw / n;
    m.joint_err = jerr / n;
    m.ref_joint_err = rerr.map(|e| e / n);
    m.tau_mean = tau / n;
    m.mean_vel = mean_vel.map(|v| v / n);
    Ok(m)
}

/// The scenarios a policy is checked on, by what its manifest declares (not its informational
/// `kind`): a phase-based skill runs to the end of its phase; a policy that carries its own
/// clip tracks it; one that reads a velocity command
/// stands, walks and turns; any other (a reference tracker fed no reference here) stands.
pub fn default_scenarios(manifest: &exbody_policy::Manifest) -> Vec<&'static Scenario> {
    let names: &[&str] = if manifest.skill.is_some() {
        &["skill"]
    } else if matches!(manifest.reference, exbody_policy::ReferenceSource::Model { .. }) {
        &["track_clip"]
    } else if manifest.obs.iter().any(|t| t.kind == TermKind::VelocityCommand) {
        &["stand", "walk_forward", "walk_sideways", "turn"]
    } else {
        &["stand"]
    };
    SCENARIOS.iter().filter(|s| names.contains(&s.name)).collect()
}

struct Row {
    scenario: &'static Scenario,
    rapier: RunMetrics,
    mujoco: Option<RunMetrics>,
}

fn fmt_run(scenario: &str, sim: &str, m: &RunMetrics) -> String {
    if let Some(f) = &m.failure {
        return format!("| {scenario} | {sim} | {f} | – | – | – | – | – | – | – | {:.1} |", m.tau_peak);
    }
    if m.samples == 0 {
        // Down (or stopped) before the settle time: there is nothing to average.
        return format!(
            "| {scenario} | {sim} | {:.2}{} before the settle time: no errors | – | – | – | – | – | – | – | {:.1} |",
            m.survived_secs,
            if m.fell { " (fell)" } else { "" },
            m.tau_peak
        );
    }
    format!(
        "| {scenario} | {sim} | {:.1}{} | {:.3} | {:.3} | {:.3} | ({:+.2}, {:+.2}, {:+.2}) | {:.3} | {} | {:.1} | {:.1} |",
        m.survived_secs,
        if m.fell {
            " (fell)"
        } else if m.finished_secs.is_some() {
            " (skill done)"
        } else {
            ""
        },
        m.lin_vel_err,
        m.yaw_rate_err,
        m.vel_err(),
        m.mean_vel[0],
        m.mean_vel[1],
        m.mean_vel[2],
        m.joint_err,
        m.ref_joint_err.map_or_else(|| "–".to_owned(), |e| format!("{e:.3}")),
        m.tau_mean,
        m.tau_peak
    )
}


/// The command line that makes this table again: every flag that was given (defaults too,
/// where the table depends on them).
pub fn command_line(args: &FidelityArgs) -> String {
    let mut c = format!("exbody fidelity {} --seconds {} --settle-secs {}", args.policy.display(), args.seconds, args.settle_secs);
    for s in &args.scenarios {
        c += &format!(" --scenario {s}");
    }
    for (flag, v) in [("--twin-config", &args.twin.twin_config), ("--g1-urdf", &args.twin.g1_urdf), ("--python", &args.mujoco.python)] {
        if let Some(p) = v {
            c += &format!(" {flag} {}", p.display());
        }
    }
    c += &format!(" --mujoco-integrator {}", args.mujoco_integrator);
    if let Some(w) = args.wrists {
        c += if w == WristMode::Pd { " --wrists pd" } else { " --wrists welded" };
    }
    for (flag, on) in [("--no-mujoco", args.no_mujoco), ("--raw-commands", args.raw_commands), ("--sweep", args.sweep)] {
        if on {
            c += " ";
            c += flag;
        }
    }
    if let Some(w) = &args.write {
        c += &format!(" --write {}", w.display());
    }
    c
}

/// Refuses settings that make a table of nothing.
pub fn check_args(args: &FidelityArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds {} must be a positive number of simulated seconds", args.seconds);
    }
    if !(args.settle_secs.is_finite() && (0.0..args.seconds).contains(&args.settle_secs)) {
        bail!("--settle-secs {} must be at least 0 and below --seconds {}", args.settle_secs, args.seconds);
    }
    Ok(())
}

fn table(name: &str, args: &FidelityArgs, rows: &[Row], mujoco: Option<&str>, cfg_label: &str, control_hz: f64) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "<!-- fidelity:{name} -->");
    let _ = writeln!(out, "### `{name}`\n");
    let _ = writeln!(
        out,
        "`{}` ({} s per scenario, errors from {} s on; twin config: {cfg_label}{})\n",
        command_line(args),
        args.seconds,
        args.settle_secs,
        mujoco.map(|m| format!("; reference: {m}")).unwrap_or_default()
    );
    let _ = writeln!(
        out,
        "| scenario (command given) | sim | survived s | lin vel err m/s | yaw rate err rad/s | vel err | mean (vx, vy, wz) | joint err rad | ref joint err rad | mean abs τ N m | peak abs τ N m |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|");
    let mut all_ok = true;
    let mut verdicts = Vec::new();
    for r in rows {
        let c = r.rapier.command;
        let label = format!("{} ({:+.2}, {:+.2}, {:+.2})", r.scenario.name, c[0], c[1], c[2]);
        let _ = writeln!(out, "{}", fmt_run(&label, "rapier", &r.rapier));
        if let Some(mj) = &r.mujoco {
            let _ = writeln!(out, "{}", fmt_run("", "MuJoCo", mj));
            let (ok, why) = verdict(&r.rapier, mj);
            all_ok &= ok;
            let apart = agreement(&r.rapier, mj, control_hz).map_or_else(String::new, |a| {
                format!(
                    "; the two runs side by side over {:.1} s: bases {:.3} m apart at the end (at most {:.3}), headings {:.1}° apart, joints {:.3} rad RMS apart",
                    a.secs,
                    a.base_apart_end_m,
                    a.base_apart_max_m,
                    a.heading_apart_end_rad.to_degrees(),
                    a.joint_rms_rad
                )
            });
            verdicts.push(format!("{}: {why}{apart}", r.scenario.name));
        }
    }
    if !verdicts.is_empty() {
        let _ = writeln!(out, "\nTwin vs MuJoCo ({BAR}): {}", if all_ok { "**pass**" } else { "**fail**" });
        for v in verdicts {
            let _ = writeln!(out, "- {v}");
        }
    }
    let _ = writeln!(out, "<!-- /fidelity:{name} -->");
    out
}

/// Replaces this policy's section in a markdown file (or appends it).
pub fn write_section(path: &Path, name: &str, section: &str) -> Result<()> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let (open, close) = (format!("<!-- fidelity:{name} -->"), format!("<!-- /fidelity:{name} -->"));
    let new = match (text.find(&open), text.find(&close)) {
        (Some(a), Some(b)) if b > a => {
            let end = b + close.len();
            let end = if text[end..].starts_with('\n') { end + 1 } else { end };
            format!("{}{}{}", &text[..a], section, &text[end..])
        }
        _ => {
            let sep = if text.is_empty() || text.ends_with("\n\n") { "" } else if text.ends_with('\n') { "\n" } else { "\n\n" };
            format!("{text}{sep}{section}")
        }
    };
    std::fs::write(path, new).with_context(|| format!("writing {}", path.display()))
}

pub fn fidelity(args: &FidelityArgs) -> Result<()> {
    check_args(args)?;
    let cfg = crate::session::with_wrists(args.twin.config()?, args.wrists)?;
    let mut policy = if args.raw_commands {
        assets::load_policy_with(&args.policy, |m| {
            for t in m.obs.iter_mut().filter(|t| t.kind == TermKind::VelocityCommand) {
                t.clip = None;
            }
        })?
    } else {
        assets::load_policy(&args.policy)?
    };
    let manifest = policy.manifest().clone();
    crate::session::check_rate(&manifest, &cfg)?;
    let name = manifest.name.clone();
    let initial = policy.fallback_targets();
    let scenarios: Vec<&Scenario> = if args.scenarios.is_empty() {
        default_scenarios(&manifest)
    } else {
        args.scenarios
            .iter()
            .map(|n| {
                SCENARIOS.iter().find(|s| s.name == n).with_context(|| {
                    format!("unknown scenario `{n}` (known: {})", SCENARIOS.iter().map(|s| s.name).collect::<Vec<_>>().join(", "))
                })
            })
            .collect::<Result<_>>()?
    };
    if args.sweep {
        return sweep(args, &cfg, &mut policy, &scenarios, &initial);
    }
    let (model, _, _) = load_model(&cfg, args.twin.urdf())?;
    crate::session::wire_keypoints(&mut policy, &model, &cfg)?;
    let mut rapier = RapierSim::new(model, cfg.clone());
    let mut mujoco = if args.no_mujoco { None } else { Some(spawn_mujoco(args, &cfg)?) };
    let mujoco_label = mujoco.as_ref().map(MujocoSim::describe);
    let hz = cfg.control_hz();
    let mut rows = Vec::new();
    for sc in scenarios {
        let eff = effective_command(&manifest, sc.command);
        let secs = scenario_secs(sc, &manifest, args.seconds);
        eprintln!("[fidelity] {name}: {} ({secs} s) in the rapier twin", sc.what);
        let r = run_scenario(&mut rapier, &mut policy, &initial, sc.command, eff, secs, args.settle_secs, hz)?;
        let mj = match mujoco.as_mut() {
            Some(sim) => {
                eprintln!("[fidelity] {name}: {} ({secs} s) in MuJoCo", sc.what);
                Some(run_scenario(sim, &mut policy, &initial, sc.command, eff, secs, args.settle_secs, hz)?)
            }
            None => None,
        };
        rows.push(Row { scenario: sc, rapier: r, mujoco: mj });
    }
    let cfg_label = args.twin.twin_config.as_ref().map_or_else(|| "shipped".to_owned(), |p| p.display().to_string());
    // One section per policy and setting, so the variants sit side by side in one file.
    let mut key = name.clone();
    if args.raw_commands {
        key.push_str(" (raw commands)");
    }
    if args.mujoco_integrator != "implicitfast" {
        key.push_str(&format!(" (MuJoCo {})", args.mujoco_integrator));
    }
    if cfg.model.wrists == WristMode::Pd {
        key.push_str(" (wrists pd)");
    }
    let md = table(&key, args, &rows, mujoco_label.as_deref(), &cfg_label, hz);
    print!("{md}");
    if let Some(path) = &args.write {
        write_section(path, &key, &md)?;
        eprintln!("[fidelity] wrote the `{key}` section of {}", path.display());
    }
    Ok(())
}

fn spawn_mujoco(args: &FidelityArgs, cfg: &TwinConfig) -> Result<MujocoSim> {
    let python = args.mujoco.python();
    MujocoSim::spawn(&python, Some(args.mujoco_integrator.as_str()), cfg.clone())
}

/// The tuning sweep: MuJoCo once, then the twin in every variant; one summary line each.
fn sweep(
    args: &FidelityArgs,
    cfg: &TwinConfig,
    policy: &mut exbody_policy::OnnxPolicy,
    scenarios: &[&Scenario],
    initial: &[f64; ACTION_DIM],
) -> Result<()> {
    let manifest = policy.manifest().clone();
    let hz = cfg.control_hz();
    let commands: Vec<[f64; 3]> = scenarios
        .iter()
        .map(|sc| if args.raw_commands { sc.command } else { effective_command(&manifest, sc.command) })
        .collect();
    let mut mj = spawn_mujoco(args, cfg)?;
    let mut reference = Vec::new();
    for (sc, eff) in scenarios.iter().zip(&commands) {
        eprintln!("[fidelity] sweep: {} in MuJoCo", sc.name);
        reference.push(run_scenario(&mut mj, policy, initial, sc.command, *eff, args.seconds, args.settle_secs, hz)?);
    }
    let key = format!("{} sweep{}", manifest.name, if args.raw_commands { " (raw commands)" } else { "" });
    let mut out = String::new();
    let _ = writeln!(out, "<!-- fidelity:{key} -->");
    let _ = writeln!(
        out,
        "`{}` ({} s per scenario, errors from {} s on; MuJoCo {})\n",
        command_line(args),
        args.seconds,
        args.settle_secs,
        args.mujoco_integrator
    );
    let head: Vec<String> = scenarios.iter().map(|s| format!("{} vel err (× MuJoCo) / mean (vx, vy, wz) / survived", s.name)).collect();
    let _ = writeln!(out, "| twin variant | {} | mean joint err rad |", head.join(" | "));
    let _ = writeln!(out, "|---|{}---|", "---|".repeat(scenarios.len()));
    let cell = |m: &RunMetrics, ratio: Option<f64>| {
        format!(
            "{:.3}{} / ({:+.2}, {:+.2}, {:+.2}) / {:.1} s{}",
            m.vel_err(),
            ratio.map(|r| format!(" ({r:.2}×)")).unwrap_or_default(),
            m.mean_vel[0],
            m.mean_vel[1],
            m.mean_vel[2],
            m.survived_secs,
            if m.fell { " fell" } else { "" }
        )
    };
    let jmean = |ms: &[RunMetrics]| ms.iter().map(|m| m.joint_err).sum::<f64>() / ms.len().max(1) as f64;
    let _ = writeln!(
        out,
        "| MuJoCo (reference) | {} | {:.3} |",
        reference.iter().map(|m| cell(m, None)).collect::<Vec<_>>().join(" | "),
        jmean(&reference)
    );
    for (label, change) in sweep_variants() {
        let mut c = cfg.clone();
        change(&mut c);
        let (model, _, _) = load_model(&c, args.twin.urdf())?;
        let mut sim = RapierSim::new(model, c.clone());
        let mut runs = Vec::new();
        for (sc, eff) in scenarios.iter().zip(&commands) {
            eprintln!("[fidelity] sweep: {} with {label}", sc.name);
            runs.push(run_scenario(&mut sim, policy, initial, sc.command, *eff, args.seconds, args.settle_secs, c.control_hz())?);
        }
        let cells: Vec<String> =
            runs.iter().zip(&reference).map(|(m, r)| cell(m, Some(m.vel_err() / r.vel_err().max(1e-9)))).collect();
        let _ = writeln!(out, "| {label} | {} | {:.3} |", cells.join(" | "), jmean(&runs));
    }
    let _ = writeln!(out, "<!-- /fidelity:{key} -->");
    print!("{out}");
    if let Some(path) = &args.write {
        write_section(path, &key, &out)?;
        eprintln!("[fidelity] wrote the `{key}` section of {}", path.display());
    }
    Ok(())
}
