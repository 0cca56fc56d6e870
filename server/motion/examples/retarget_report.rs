//! Retargets every shared CMU and DeepMimic clip onto the G1 and writes the markdown report
//! (`motion_sources/RETARGETING.md`): per-category key-body error, joint-limit violations, foot
//! penetration, foot height error and skating during contact, and single-thread frames/s.
//!
//! ```text
//! cargo run --release -p exbody-motion --example retarget_report -- \
//!     --shared ../shared --out motion_sources/RETARGETING.md
//! ```
//! Options: `--urdf PATH` (default: `EXBODY_G1_URDF`, else the project venv's holosoma package).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};

use exbody_motion::retarget::metrics::{self, ClipMetrics, aggregate};
use exbody_motion::retarget::{Reference, Scaling};
use exbody_motion::{
    CMU_FPS, ClipInfo, HumanPositions, RetargetConfig, Retargeter, RobotModel, label_from_metadata, parse_amc,
    parse_asf, parse_cmu_clips_csv, parse_deepmimic_character, parse_deepmimic_motion,
};

/// Subject 35's skeleton is not in the shared set; every CMU ASF has the same bones.
const FALLBACK_SUBJECT: &str = "16";

struct Args {
    shared: PathBuf,
    out: PathBuf,
    urdf: Option<PathBuf>,
}

fn args() -> Result<Args> {
    let mut shared = None;
    let mut out = None;
    let mut urdf = None;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--shared" => shared = Some(PathBuf::from(value()?)),
            "--out" => out = Some(PathBuf::from(value()?)),
            "--urdf" => urdf = Some(PathBuf::from(value()?)),
            "-h" | "--help" => {
                println!("retarget_report --shared DIR --out FILE [--urdf FILE]");
                std::process::exit(0);
            }
            other => bail!("unknown argument `{other}`"),
        }
    }
    Ok(Args { shared: shared.context("--shared DIR is required")?, out: out.context("--out FILE is required")?, urdf })
}

fn find_urdf(explicit: Option<PathBuf>) -> Result<PathBuf> {
    if let Some(p) = explicit.or_else(|| std::env::var("EXBODY_G1_URDF").ok().map(PathBuf::from)) {
        return Ok(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/lib");
    for d in std::fs::read_dir(&venv).with_context(|| format!("{}: run ./dev setup", venv.display()))?.flatten() {
        let p = d.path().join("site-packages/holosoma/data/robots/g1/g1_29dof.urdf");
        if p.exists() {
            return Ok(p);
        }
    }
    bail!("G1 URDF not found under {} (run ./dev setup or pass --urdf)", venv.display())
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))
}

fn command_output(cmd: &str, args: &[&str]) -> String {
    std::process::Command::new(cmd)
        .args(args)
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_else(|| "?".into())
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

struct Clip {
    group: String,
    info: ClipInfo,
    positions: HumanPositions,
}

struct Result1 {
    group: String,
    name: String,
    source_frames: usize,
    m: ClipMetrics,
    r: Reference,
}

fn load_cmu(shared: &Path) -> Result<Vec<Clip>> {
    let dir = shared.join("data/mocap/cmu");
    let csv = read(&dir.join("clips.csv"))?;
    let metas = parse_cmu_clips_csv(&csv, "clips.csv")?;
    let mut skeletons = BTreeMap::new();
    let mut clips = Vec::with_capacity(metas.len());
    for c in &metas {
        let amc_path = dir.join(&c.file);
        let mut subject = c.subject.clone();
        if !amc_path.with_file_name(format!("{subject}.asf")).exists() {
            subject = FALLBACK_SUBJECT.into();
        }
        if !skeletons.contains_key(&subject) {
            let p = dir.join(format!("amc/{subject}/{subject}.asf"));
            skeletons.insert(subject.clone(), parse_asf(&read(&p)?, &format!("{subject}.asf"))?);
        }
        let asf = &skeletons[&subject];
        let m = parse_amc(&read(&amc_path)?, asf, &c.file, CMU_FPS)?;
        clips.push(Clip {
            group: c.category.clone(),
            info: ClipInfo { name: c.clip.clone(), label: c.label(), source_file: format!("cmu/{}", c.file) },
            positions: m.to_positions(),
        });
    }
    Ok(clips)
}

fn load_deepmimic(shared: &Path) -> Result<Vec<Clip>> {
    let dir = shared.join("data/mocap/deepmimic");
    let character =
        parse_deepmimic_character(&read(&dir.join("character_humanoid3d.txt"))?, "character_humanoid3d.txt")?;
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("humanoid3d_")))
        .collect();
    files.sort();
    let mut clips = Vec::new();
    for p in files {
        let file = p.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_owned();
        let m = parse_deepmimic_motion(&read(&p)?, &character, &file)?;
        let label = label_from_metadata(None, None, &file);
        clips.push(Clip {
            group: m.name.clone(),
            info: ClipInfo { name: m.name.clone(), label, source_file: format!("deepmimic/{file}") },
            positions: m.to_positions(),
        });
    }
    Ok(clips)
}

fn run(model: &RobotModel, clips: &[Clip], config: &RetargetConfig) -> Result<Vec<Result1>> {
    clips
        .iter()
        .map(|c| {
            let map = c.positions.canonical();
            let (_, r, m) = metrics::retarget_and_evaluate(model, &c.positions, &map, &c.info, config)
                .with_context(|| format!("retarget {}", c.info.source_file))?;
            Ok(Result1 {
                group: c.group.clone(),
                name: c.info.name.clone(),
                source_frames: c.positions.num_frames(),
                m,
                r,
            })
        })
        .collect()
}

fn cm(v: f64) -> String {
    format!("{:.2}", v * 100.0)
}

fn mm(v: f64) -> String {
    format!("{:.1}", v * 1000.0)
}

const TABLE_HEAD: &str = "| group | clips | frames (50 Hz) | IK residual (cm) | lower / upper (cm) | max joint speed (rad/s) | / URDF limit | contact foot-frames | penetration mean / max (mm) | foot height error (mm) | skating (cm/s) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";

fn row(out: &mut String, group: &str, clips: usize, m: &ClipMetrics) {
    let _ = writeln!(
        out,
        "| {group} | {clips} | {} | {} | {} / {} | {:.1} | {:.2} | {} | {} / {} | {} | {:.2} |",
        m.frames,
        cm(m.key_body_error_m),
        cm(m.lower_key_body_error_m),
        cm(m.upper_key_body_error_m),
        m.max_joint_speed_radps,
        m.max_joint_speed_ratio,
        m.contact_foot_frames,
        mm(m.foot_penetration_m),
        mm(m.foot_penetration_max_m),
        mm(m.foot_height_error_m),
        m.foot_skating_mps * 100.0
    );
}

fn table(results: &[Result1], total_label: &str) -> (String, ClipMetrics) {
    let mut groups: BTreeMap<&str, Vec<ClipMetrics>> = BTreeMap::new();
    for r in results {
        groups.entry(r.group.as_str()).or_default().push(r.m);
    }
    let mut out = String::from(TABLE_HEAD);
    for (g, ms) in &groups {
        row(&mut out, g, ms.len(), &aggregate(ms));
    }
    let all: Vec<ClipMetrics> = results.iter().map(|r| r.m).collect();
    let total = aggregate(&all);
    row(&mut out, &format!("**{total_label}**"), all.len(), &total);
    (out, total)
}

fn walk_results(results: &[Result1]) -> Vec<ClipMetrics> {
    results.iter().filter(|r| r.group == "walk").map(|r| r.m).collect()
}

/// Live retargeting of the CMU walks (resampled to 50 Hz, frame by frame): throughput and the
/// difference to the batch result.
fn live_vs_batch(model: &RobotModel, clips: &[Clip], config: &RetargetConfig) -> Result<(usize, f64, f64, f64, f64)> {
    let (mut frames, mut secs, mut dq, mut dk, mut n) = (0usize, 0.0, 0.0, 0.0, 0usize);
    let mut err = 0.0;
    for c in clips.iter().filter(|c| c.group == "walk") {
        let map = c.positions.canonical();
        let (batch, reference) =
            exbody_motion::retarget::retarget_clip_with_reference(model, &c.positions, &map, &c.info, config)?;
        let resampled = exbody_motion::retarget::resample_positions(&c.positions, config.out_fps)?;
        let mut live = Retargeter::new(model, map, config.out_fps, config.clone())?;
        let start = Instant::now();
        let mut out = Vec::with_capacity(resampled.num_frames());
        let mut targets = Vec::with_capacity(resampled.num_frames());
        for f in &resampled.positions_m {
            out.push(live.push(f)?);
            targets.push(live.reference_keypoints());
        }
        secs += start.elapsed().as_secs_f64();
        let reference = Reference { keypoints_m: targets, ..reference };
        frames += out.len();
        let live_clip = exbody_motion::RetargetedClip { frames: out, ..batch.clone() };
        err += metrics::evaluate(model, &live_clip, &reference).key_body_error_m * live_clip.frames.len() as f64;
        for (a, b) in batch.frames.iter().zip(&live_clip.frames) {
            dq += a.joint_pos_rad.iter().zip(&b.joint_pos_rad).map(|(x, y)| (x - y).abs()).sum::<f64>() / 23.0;
            dk += a
                .keypoints_local_m
                .iter()
                .zip(&b.keypoints_local_m)
                .map(|(x, y)| ((x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2)).sqrt())
                .sum::<f64>()
                / 12.0;
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    Ok((frames, frames as f64 / secs.max(1e-9), dq / n, dk / n, err / frames.max(1) as f64))
}

fn main() -> Result<()> {
    let args = args()?;
    let urdf_path = find_urdf(args.urdf)?;
    let model = RobotModel::from_urdf(&read(&urdf_path)?)?;
    let config = RetargetConfig::default();

    let load_start = Instant::now();
    let cmu = load_cmu(&args.shared)?;
    let dm = load_deepmimic(&args.shared)?;
    let load_secs = load_start.elapsed().as_secs_f64();
    eprintln!("loaded {} CMU and {} DeepMimic clips in {load_secs:.1} s", cmu.len(), dm.len());

    let start = Instant::now();
    let cmu_res = run(&model, &cmu, &config)?;
    let dm_res = run(&model, &dm, &config)?;
    // The same clips with the output's joint-speed limit off: what the limit hides.
    let unlimited_cfg = RetargetConfig {
        ik: exbody_motion::retarget::IkConfig { joint_speed_limit_scale: 0.0, ..config.ik.clone() },
        ..config.clone()
    };
    let unlimited: Vec<Result1> = run(&model, &cmu, &unlimited_cfg)?.into_iter().chain(run(&model, &dm, &unlimited_cfg)?).collect();
    let over_unlimited = unlimited.iter().filter(|r| r.m.frames_over_speed_limit > 0).count();
    let worst_unlimited = unlimited.iter().map(|r| r.m.max_joint_speed_ratio).fold(0.0, f64::max);
    let wall = start.elapsed().as_secs_f64();
    let global_cfg = RetargetConfig { scaling: Scaling::Global, ..config.clone() };
    let walks: Vec<Clip> = cmu.into_iter().filter(|c| c.group == "walk").collect();
    let global_walk = run(&model, &walks, &global_cfg)?;
    let no_lock_cfg = RetargetConfig { lock_contacts: false, ..config.clone() };
    let no_lock_walk = run(&model, &walks, &no_lock_cfg)?;
    let live = live_vs_batch(&model, &walks, &config)?;
    // Throughput with less exposure to other load: best of three passes over the walks.
    let walk_frames: usize = walk_results(&cmu_res).iter().map(|m| m.frames).sum();
    let mut best_walk_secs = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        for c in &walks {
            exbody_motion::retarget_clip(&model, &c.positions, &c.positions.canonical(), &c.info, &config)?;
        }
        best_walk_secs = best_walk_secs.min(t.elapsed().as_secs_f64());
    }
    let best_walk_fps = walk_frames as f64 / best_walk_secs;

    let (cmu_table, cmu_total) = table(&cmu_res, "all CMU");
    let (dm_table, dm_total) = table(&dm_res, "all DeepMimic");
    let walk = aggregate(&walk_results(&cmu_res));
    let dm_walk: Vec<ClipMetrics> = dm_res.iter().filter(|r| r.name.ends_with("walk")).map(|r| r.m).collect();
    let dm_walk = aggregate(&dm_walk);
    let all: Vec<ClipMetrics> = cmu_res.iter().chain(&dm_res).map(|r| r.m).collect();
    let all = aggregate(&all);
    let source_frames: usize = cmu_res.iter().chain(&dm_res).map(|r| r.source_frames).sum();

    let mut scaling = String::from(TABLE_HEAD);
    row(&mut scaling, "per-segment (default)", walks.len(), &walk);
    row(
        &mut scaling,
        "global (leg ratio)",
        walks.len(),
        &aggregate(&global_walk.iter().map(|r| r.m).collect::<Vec<_>>()),
    );
    row(
        &mut scaling,
        "per-segment, no contact hold",
        walks.len(),
        &aggregate(&no_lock_walk.iter().map(|r| r.m).collect::<Vec<_>>()),
    );

    let scales: Vec<f64> = cmu_res.iter().map(|r| r.r.leg_scale).collect();
    let (smin, smax) = scales.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(*s), b.max(*s)));
    let dm_scale = dm_res.first().map_or(0.0, |r| r.r.leg_scale);
    let walk_human = cmu_res.iter().find(|r| r.name == "02_01").map(|r| r.r.human);

    let pass = |ok: bool| if ok { "**met**" } else { "**not met**" };
    let date = command_output("date", &[]);
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    let machine = format!(
        "{} ({} logical CPUs), {}",
        cpu_model(),
        command_output("nproc", &["--all"]),
        command_output("uname", &["-srm"])
    );
    let p = model.proportions.clone();

    let mut md = String::new();
    let _ = writeln!(md, "# Retargeting human motion onto the G1: report\n");
    let _ = writeln!(
        md,
        "Generated by `server/motion/examples/retarget_report.rs` (do not edit by hand):\n\n```\ncargo run --release -p exbody-motion --example retarget_report -- --shared ../shared --out motion_sources/RETARGETING.md\n```\n\n- date: {date}\n- machine: {machine}; one thread (load average at the end of the run: {load}; the machine is shared, so frames/s vary with load)\n- retarget version {}, default `RetargetConfig`; G1 from `{}`\n",
        exbody_motion::RETARGET_VERSION,
        urdf_path.file_name().and_then(|n| n.to_str()).unwrap_or("?"),
    );
    let _ = writeln!(md, "## Targets (issue 3)\n");
    let _ = writeln!(
        md,
        "What these do not show: fidelity to the human. The IK residual is the distance from the retargeter's \
         output to its own targets (built from the G1's segment lengths): a convergence diagnostic. The joint-limit \
         and joint-speed rows hold by construction (the IK clamps to the limits; the output is slew-limited to the \
         URDF velocities): they check that the clamps work; the row below them says what the speed limit hides. \
         Human-relative key-body and limb-direction errors, and a peer retargeter in the same run, are not measured yet.\n"
    );
    let _ = writeln!(md, "| target | result | status |\n|---|---|---|");
    let _ = writeln!(
        md,
        "| IK residual ≤ 5 cm after scaling, walking clips (convergence) | CMU walk {} cm ({} clips), DeepMimic walk {} cm | {} |",
        cm(walk.key_body_error_m),
        walk_results(&cmu_res).len(),
        cm(dm_walk.key_body_error_m),
        pass(walk.key_body_error_m <= 0.05 && dm_walk.key_body_error_m <= 0.05)
    );
    let _ = writeln!(
        md,
        "| 0 joint-limit violations (by construction) | {} over all {} clips ({} frames × 23 joints) | {} |",
        all.joint_limit_violations,
        cmu_res.len() + dm_res.len(),
        all.frames,
        pass(all.joint_limit_violations == 0)
    );
    let _ = writeln!(
        md,
        "| joints within their URDF velocity limits (by construction since retarget version 3) | max {:.2}× the limit, {} frames over; without the limit, {} of {} clips exceed it, up to {:.2}× | {} |",
        all.max_joint_speed_ratio,
        all.frames_over_speed_limit,
        over_unlimited,
        unlimited.len(),
        worst_unlimited,
        pass(all.frames_over_speed_limit == 0)
    );
    let _ = writeln!(
        md,
        "| foot height error during contact ≤ 1 cm | CMU walk {} mm, all clips {} mm | {} |",
        mm(walk.foot_height_error_m),
        mm(all.foot_height_error_m),
        pass(walk.foot_height_error_m <= 0.01)
    );
    let _ = writeln!(
        md,
        "| ≥ 1000 frames/s on one core | batch: {:.0} output (50 Hz) frames/s over all clips ({:.0} source frames/s), {best_walk_fps:.0} frames/s on the CMU walks (best of 3 passes); live `Retargeter`: {:.0} frames/s | {} |",
        all.frames_per_sec,
        source_frames as f64 / wall,
        live.1,
        pass(all.frames_per_sec >= 1000.0 && live.1 >= 1000.0)
    );
    let _ = writeln!(
        md,
        "\nGMR (the reference open retargeter) publishes 35-70 frames/s on desktop CPUs; it was not run here.\n"
    );

    let _ = writeln!(md, "## CMU (151 clips, categories from `clips.csv`)\n\n{cmu_table}");
    let _ = writeln!(
        md,
        "## DeepMimic (15 clips)\n\nThe DeepMimic humanoid has no toe, spine or head joints: feet get no toe direction (yaw comes from the knees, soles are held flat in contact), the pelvis up axis comes from root → chest.\n\n{dm_table}"
    );
    let _ = writeln!(md, "## Scaling and the contact hold (CMU walks)\n\n{scaling}");
    let ratios = walk_human.map_or(String::new(), |h| {
        let leg_h = h.leg_m();
        let leg_g = p.thigh_m + p.shank_m;
        let hip_w = (p.hip_in_pelvis_m[0] - p.hip_in_pelvis_m[1]).norm();
        let sh_w = (p.shoulder_in_torso_m[0] - p.shoulder_in_torso_m[1]).norm();
        let rel = |human: f64, g1: f64| (human / leg_h) / (g1 / leg_g);
        format!(
            " CMU 02_01 (m): thigh {:.3}, shank {:.3}, upper arm {:.3}, forearm (elbow → wrist) {:.3}, hip width {:.3}, shoulder width {:.3}; G1: {:.3}, {:.3}, {:.3}, {:.3} (elbow → palm), {:.3}, {:.3}. Relative to leg length the human's upper arm is {:.2}×, forearm {:.2}×, hip width {:.2}×, shoulder width {:.2}× the G1's.",
            h.thigh_m, h.shank_m, h.upper_arm_m, h.forearm_m, h.hip_width_m, h.shoulder_width_m,
            p.thigh_m, p.shank_m, p.upper_arm_m, p.forearm_m, hip_w, sh_w,
            rel(h.upper_arm_m, p.upper_arm_m), rel(h.forearm_m, p.forearm_m), rel(h.hip_width_m, hip_w), rel(h.shoulder_width_m, sh_w),
        )
    });
    let _ = writeln!(
        md,
        "Leg ratio *s* (G1 hip→ankle {:.3} m over the human's thigh + shank, median over the clip): CMU {smin:.3} to {smax:.3}, DeepMimic {dm_scale:.3}.{ratios}\n\nGlobal scaling keeps the human's proportions, which the G1 cannot reproduce, so its targets are partly out of reach; per-segment scaling gives every segment the G1's length and keeps only directions, which the G1 follows closely. Without the contact hold the stance feet follow the scaled human ankles and slide (skating column).\n",
        p.thigh_m + p.shank_m,
    );
    let _ = writeln!(
        md,
        "## Live (frame by frame) vs batch (CMU walks)\n\n`Retargeter::push` on the walks resampled to 50 Hz ({} frames): {:.0} frames/s; mean |Δq| to the batch result {:.4} rad, mean key-body difference (heading frame) {} cm; key-body error against its own (causal) scaled targets {} cm. The live path is causal: one-euro filter instead of the zero-phase Gaussian, running floor/height/foot-slope estimates, feet held where contact began.\n",
        live.0,
        live.1,
        live.2,
        cm(live.3),
        cm(live.4)
    );
    let _ = write!(md, "## Totals\n\n{TABLE_HEAD}");
    row(&mut md, "CMU", cmu_res.len(), &cmu_total);
    row(&mut md, "DeepMimic", dm_res.len(), &dm_total);
    row(&mut md, "all", cmu_res.len() + dm_res.len(), &all);
    let _ = writeln!(
        md,
        "\nWall time for all {} clips: {wall:.2} s (import {load_secs:.1} s not included).\n",
        cmu_res.len() + dm_res.len()
    );
    md.push_str(METHOD);
    let _ = writeln!(
        md,
        "\n### Configuration (`RetargetConfig::default()`, part of every cache key)\n\n```json\n{}\n```",
        config.fingerprint()
    );

    // The human-relative section (against the human and the peer retargeter) is written by
    // tests/bench/retarget_bench.py; keep it.
    if let Ok(old) = std::fs::read_to_string(&args.out)
        && let (Some(a), Some(b)) = (old.find(HUMAN_RELATIVE_BEGIN), old.find(HUMAN_RELATIVE_END))
        && a < b
    {
        md.push('\n');
        md.push_str(&old[a..b + HUMAN_RELATIVE_END.len()]);
        md.push('\n');
    }
    std::fs::write(&args.out, &md).with_context(|| format!("write {}", args.out.display()))?;
    eprintln!(
        "wrote {} ({} clips, walk error {} cm, {:.0} frames/s)",
        args.out.display(),
        cmu_res.len() + dm_res.len(),
        cm(walk.key_body_error_m),
        all.frames_per_sec
    );
    Ok(())
}

const METHOD: &str = include_str!("retarget_method.md");
const HUMAN_RELATIVE_BEGIN: &str = "<!-- human-relative -->";
const HUMAN_RELATIVE_END: &str = "<!-- /human-relative -->";
