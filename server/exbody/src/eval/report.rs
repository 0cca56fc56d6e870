//! Everything one `exbody eval` measured, its category tables and the markdown written into
//! `policies/TRACKING.md`.

use super::*;

/// Everything one `exbody eval` measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    pub policy: String,
    pub command: String,
    pub host: String,
    pub results: Vec<ClipResult>,
    /// Files that could not be loaded, with why.
    #[serde(default)]
    pub skipped: Vec<(String, String)>,
    /// Wall time of the runs (loading excluded), seconds.
    #[serde(default)]
    pub wall_secs: Option<f64>,
}

/// Categories held to the no-fall target (walk- and gesture-like motion).
pub const TARGET_CATEGORIES: [&str; 6] = ["cmu/walk", "cmu/squat", "cmu/balance", "deepmimic/walk", "deepmimic/run", "deepmimic/dance"];
/// Loops without a fall required in those categories (twin).
pub const TARGET_SURVIVAL: f64 = 0.95;
/// Twin/MuJoCo error ratios accepted, both ways: a twin much easier than MuJoCo is as wrong
/// as one much harder.
pub const TARGET_RATIO: (f64, f64) = (0.8, 1.25);

impl EvalReport {
    /// The verdicts against the targets, generated from the results.
    fn targets(&self, sims: &[String]) -> String {
        let mut md = format!(
            "### Targets\n\nTwin: no fall in ≥ {:.0}% of loops in {}; twin/MuJoCo ratio of MPKPE and E_vel in [{}, {}] in every category.\n\n| check | category | value | verdict |\n|---|---|---:|---|\n",
            100.0 * TARGET_SURVIVAL,
            TARGET_CATEGORIES.join(", "),
            TARGET_RATIO.0,
            TARGET_RATIO.1
        );
        let (mut pass, mut total) = (0, 0);
        let mut line = |md: &mut String, check: &str, cat: &str, value: String, ok: bool| {
            total += 1;
            pass += usize::from(ok);
            md.push_str(&format!("| {check} | {cat} | {value} | {} |\n", if ok { "pass" } else { "**fail**" }));
        };
        for c in TARGET_CATEGORIES {
            let g = Group::of(self.results.iter().filter(|r| r.sim == "twin" && r.category == c));
            if g.clips == 0 {
                continue;
            }
            line(&mut md, "loops without a fall (twin)", c, format!("{:.1}%", 100.0 * g.survival()), g.survival() >= TARGET_SURVIVAL);
        }
        if sims.len() == 2 {
            for c in self.categories() {
                let t = Group::of(self.results.iter().filter(|r| r.sim == sims[0] && r.category == c)).errors.mean();
                let m = Group::of(self.results.iter().filter(|r| r.sim == sims[1] && r.category == c)).errors.mean();
                for (what, a, b) in [("MPKPE twin/MuJoCo", t.mpkpe_m(), m.mpkpe_m()), ("E_vel twin/MuJoCo", t.vel_mps, m.vel_mps)] {
                    let r = if b > 0.0 { a / b } else { f64::NAN };
                    line(&mut md, what, &c, format!("{r:.2}"), (TARGET_RATIO.0..=TARGET_RATIO.1).contains(&r));
                }
            }
        }
        md.push_str(&format!("\n**{pass} of {total} checks pass.**\n\n"));
        md
    }
}

impl EvalReport {
    /// Whether the two simulators fall on the same clips at the same moments.
    fn fall_agreement(&self, sims: &[String]) -> String {
        let first = |r: &ClipResult| r.falls_at_secs.iter().copied().fold(f64::INFINITY, f64::min);
        let (mut both, mut only_a, mut only_b, mut loops_a, mut loops_b) = (0, 0, 0, 0, 0);
        let mut dt = Vec::new();
        for a in self.results.iter().filter(|r| r.sim == sims[0]) {
            let Some(b) = self.results.iter().find(|r| r.sim == sims[1] && r.file == a.file) else { continue };
            loops_a += a.falls_at_secs.len();
            loops_b += b.falls_at_secs.len();
            match (a.falls_at_secs.is_empty(), b.falls_at_secs.is_empty()) {
                (false, false) => {
                    both += 1;
                    dt.push((first(a) - first(b)).abs());
                }
                (false, true) => only_a += 1,
                (true, false) => only_b += 1,
                (true, true) => {}
            }
        }
        dt.sort_by(f64::total_cmp);
        let q = |p: f64| dt.get(((dt.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN);
        let asked = |sim: &String| -> (usize, usize) {
            let rs: Vec<&ClipResult> = self.results.iter().filter(|r| &r.sim == sim && r.reference_low_loops.unwrap_or(0) > 0).collect();
            (rs.iter().filter_map(|r| r.reference_low_loops).sum(), rs.len())
        };
        let ((asked_a, clips_a), (asked_b, clips_b)) = (asked(&sims[0]), asked(&sims[1]));
        format!(
            "Falls, {a} vs {b}: {both} clips fall in both, {only_a} only in {a}, {only_b} only in {b}; falling loops {loops_a} vs {loops_b}; where both fall, the first falls are {:.2} s apart at the median, {:.2} s at the 90th percentile.\n\n\
             Not counted as falls: loops where the twin's fall rule (pelvis below the fall height or tilted beyond the fall tilt) tripped while the reference's own pelvis was as low (within {:.2} m) or as tilted (within {:.1} rad), a squat or a bow tracked: {asked_a} loops of {clips_a} clips in {a}, {asked_b} loops of {clips_b} clips in {b}.\n\n",
            q(0.5),
            q(0.9),
            super::FALL_HEIGHT_MARGIN_M,
            super::FALL_TILT_MARGIN_RAD,
            a = sims[0],
            b = sims[1],
        )
    }
}

/// The paper's ExBody2 row on D_CMU (Isaac Gym, Table 1).
pub const PAPER_EXBODY2_CMU: StepErrors = StepErrors {
    vel_mps: 0.2930,
    mpkpe_upper_m: 0.0960,
    mpkpe_lower_m: 0.1040,
    mpjpe_upper_rad: 0.0953,
    mpjpe_lower_rad: 0.1253,
};

/// Summary of one group of results (a category, one simulator).
#[derive(Debug, Clone, Copy, Default)]
pub struct Group {
    pub clips: usize,
    pub loops: usize,
    pub falls: usize,
    pub errors: ErrorSums,
    pub mean_fall_secs: Option<f64>,
}

impl Group {
    pub fn of<'a>(rs: impl Iterator<Item = &'a ClipResult>) -> Self {
        let mut g = Group::default();
        let mut fall_t = Vec::new();
        for r in rs {
            g.clips += 1;
            g.loops += r.loops;
            g.falls += r.falls_at_secs.len();
            fall_t.extend(r.falls_at_secs.iter().copied());
            g.errors.merge(&r.errors);
        }
        g.mean_fall_secs = (!fall_t.is_empty()).then(|| fall_t.iter().sum::<f64>() / fall_t.len() as f64);
        g
    }

    pub fn survival(&self) -> f64 {
        if self.loops == 0 { 0.0 } else { 1.0 - self.falls as f64 / self.loops as f64 }
    }
}

fn row(name: &str, g: &Group) -> String {
    let e = g.errors.mean();
    format!(
        "| {name} | {} | {:.1}% | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |",
        g.clips,
        100.0 * g.survival(),
        g.mean_fall_secs.map_or("-".into(), |t| format!("{t:.1}")),
        e.vel_mps,
        e.mpkpe_m(),
        e.mpkpe_upper_m,
        e.mpkpe_lower_m,
        e.mpjpe_rad(),
        e.mpjpe_upper_rad,
        e.mpjpe_lower_rad
    )
}

fn ratio(a: f64, b: f64) -> String {
    if b > 0.0 { format!("{:.2}", a / b) } else { "-".into() }
}

impl EvalReport {
    pub fn sims(&self) -> Vec<String> {
        let mut s: Vec<String> = self.results.iter().map(|r| r.sim.clone()).collect();
        s.sort();
        s.dedup();
        s.sort_by_key(|x| if x == "twin" { 0 } else { 1 });
        s
    }

    pub fn categories(&self) -> Vec<String> {
        let mut c: Vec<String> = self.results.iter().map(|r| r.category.clone()).collect();
        c.sort();
        c.dedup();
        c
    }

    /// The markdown section: per simulator a per-category table with the paper's row, then
    /// the twin/MuJoCo ratios per category, then the falls. Generated from `results` alone.
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let header = "| category | clips | loops without a fall | mean time to fall (s) | E_vel (m/s) | MPKPE (m) | upper | lower | MPJPE (rad) | upper | lower |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
        md.push_str(&format!("<!-- fidelity:{} -->\n## {}\n\n", self.policy, self.policy));
        md.push_str(&format!("Made by `{}` on {}.\n\n", self.command, self.host));
        if let Some(w) = self.wall_secs.filter(|w| *w > 0.0) {
            let steps: u64 = self.results.iter().map(|r| r.errors.steps).sum();
            md.push_str(&format!(
                "Ran in {:.1} min: {} clip runs (every loop of one clip in one simulator), {:.1} per minute; {steps} control steps simulated, {:.0} per wall second.\n\n",
                w / 60.0,
                self.results.len(),
                self.results.len() as f64 / (w / 60.0),
                steps as f64 / w
            ));
        }
        for sim in self.sims() {
            md.push_str(&format!("### {}\n\n{header}", if sim == "twin" { "rapier twin" } else { "MuJoCo (reference simulator)" }));
            for c in self.categories() {
                let g = Group::of(self.results.iter().filter(|r| r.sim == sim && r.category == c));
                md.push_str(&row(&c, &g));
                md.push('\n');
            }
            let all = Group::of(self.results.iter().filter(|r| r.sim == sim));
            md.push_str(&row("**all**", &all));
            md.push('\n');
            let p = PAPER_EXBODY2_CMU;
            md.push_str(&format!(
                "| *ExBody2 paper, Isaac Gym, D_CMU (published)* | | | | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |\n\n",
                p.vel_mps,
                p.mpkpe_m(),
                p.mpkpe_upper_m,
                p.mpkpe_lower_m,
                0.1079,
                p.mpjpe_upper_rad,
                p.mpjpe_lower_rad
            ));
        }
        let sims = self.sims();
        if sims.len() == 2 {
            md.push_str("### Twin / MuJoCo ratios\n\n| category | E_vel | MPKPE | MPJPE | survival twin | survival MuJoCo |\n|---|---:|---:|---:|---:|---:|\n");
            for c in self.categories() {
                let t = Group::of(self.results.iter().filter(|r| r.sim == sims[0] && r.category == c));
                let m = Group::of(self.results.iter().filter(|r| r.sim == sims[1] && r.category == c));
                let (te, me) = (t.errors.mean(), m.errors.mean());
                md.push_str(&format!(
                    "| {c} | {} | {} | {} | {:.1}% | {:.1}% |\n",
                    ratio(te.vel_mps, me.vel_mps),
                    ratio(te.mpkpe_m(), me.mpkpe_m()),
                    ratio(te.mpjpe_rad(), me.mpjpe_rad()),
                    100.0 * t.survival(),
                    100.0 * m.survival()
                ));
            }
            md.push('\n');
            md.push_str(&self.fall_agreement(&sims));
        }
        if sims.first().is_some_and(|s| s == "twin") {
            md.push_str(&self.targets(&sims));
        }
        let fell: Vec<&ClipResult> = self.results.iter().filter(|r| !r.falls_at_secs.is_empty()).collect();
        if !fell.is_empty() {
            md.push_str(
                "### Clips with falls\n\nThe last column judges the reference alone over the second before the first fall (`exbody::feasibility`: \
                 the zero-moment point of the reference's motion on the G1's masses against its feet on the ground; no policy, no simulator).\n\n\
                 | clip | category | simulator | clip (s) | loops fell | first fall at (s) | the reference before it |\n|---|---|---|---:|---:|---:|---|\n",
            );
            let mut verdicts: std::collections::BTreeMap<String, usize> = Default::default();
            for r in &fell {
                let why = r.reference_at_fall.clone().unwrap_or_else(|| "not checked".into());
                if r.sim == "twin" {
                    let kind = why.split([':', '(']).next().unwrap_or("").trim().to_owned();
                    *verdicts.entry(kind).or_default() += 1;
                }
                md.push_str(&format!(
                    "| {} | {} | {} | {:.1} | {} / {} | {:.2} | {} |\n",
                    r.clip,
                    r.category,
                    r.sim,
                    r.clip_secs,
                    r.falls_at_secs.len(),
                    r.loops,
                    r.falls_at_secs.iter().copied().fold(f64::INFINITY, f64::min),
                    why
                ));
            }
            md.push('\n');
            if !verdicts.is_empty() {
                let parts: Vec<String> = verdicts.iter().map(|(k, n)| format!("{n} {k}")).collect();
                md.push_str(&format!("Twin clips with falls, by what their reference asked for: {}.\n\n", parts.join(", ")));
            }
        }
        if !self.skipped.is_empty() {
            md.push_str(&format!("### Not evaluated ({} files)\n\n| file | why |\n|---|---|\n", self.skipped.len()));
            for (f, why) in &self.skipped {
                md.push_str(&format!("| {f} | {} |\n", why.replace('|', "/")));
            }
            md.push('\n');
        }
        md.push_str(&format!("<!-- /fidelity:{} -->\n", self.policy));
        md
    }
}
