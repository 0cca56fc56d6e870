//! Policy selection by action label: the registry of policies and the selector that picks a
//! specialist while its label holds, the generalist otherwise.
//!
//! The registry (`policies/registry.toml`) names each policy, its manifest, its role and the
//! labels a specialist serves:
//!
//! ```toml
//! [[policy]]
//! name = "exbody2_generalist"
//! manifest = "policies/exbody2_generalist.toml"
//! role = "generalist"
//! provenance = "DAgger from TWIST2, policies/exbody2_generalist/"
//!
//! [[policy]]
//! name = "exbody2_walk"
//! manifest = "policies/exbody2_walk.toml"
//! role = "specialist"
//! labels = ["walk"]
//! ```
//!
//! [`Registry::parse`] refuses a bad registry with the reason (duplicate names, no or two
//! generalists, a specialist without labels, a label served twice, unknown keys); the caller
//! reads the file and loads the manifests.
//!
//! [`Selector`] decides once per tick from the reference's label (the source's, when it knows
//! one): a specialist takes over when its label has held for `dwell_secs`; it hands back to the
//! generalist when another label (or none) has held for `release_secs` (hysteresis: a label
//! flickering for less than that changes nothing). A manual choice (`select_policy <name>`)
//! always wins until it is cleared (`select_policy ""`, back to automatic). Every change comes
//! with its reason. The selector is plain state, cloned into the loop's checkpoints, so a
//! replay makes the same decisions.

use serde::Deserialize;

use crate::PolicyError;

/// What a registered policy is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Tracks anything; the selector's default.
    Generalist,
    /// Tracks the motions of its labels better than the generalist.
    Specialist,
    /// Takes over when the twin is about to fall.
    Balance,
    /// Stands still.
    Standing,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistryEntry {
    pub name: String,
    /// The policy manifest (TOML), relative to the repository root or absolute.
    pub manifest: String,
    pub role: Role,
    /// Labels a specialist serves (the motion library's taxonomy: walk, dance, ...).
    #[serde(default)]
    pub labels: Vec<String>,
    /// Where the policy comes from (training run, third party).
    #[serde(default)]
    pub provenance: String,
    /// Its evaluation in one line (for the HUD and session info).
    #[serde(default)]
    pub summary: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Registry {
    #[serde(rename = "policy", default)]
    pub entries: Vec<RegistryEntry>,
}

impl Registry {
    pub fn parse(text: &str) -> Result<Self, PolicyError> {
        let reg: Registry = toml::from_str(text).map_err(|e| PolicyError::ManifestSyntax(format!("registry: {e}")))?;
        reg.check()?;
        Ok(reg)
    }

    fn check(&self) -> Result<(), PolicyError> {
        let bad = |name: &str, reason: String| PolicyError::Manifest { name: format!("registry entry {name}"), reason };
        let mut names = std::collections::HashSet::new();
        let mut labels: std::collections::HashMap<&str, &str> = std::collections::HashMap::new();
        for e in &self.entries {
            if e.name.trim().is_empty() {
                return Err(bad("(unnamed)", "an entry has no name".into()));
            }
            if !names.insert(e.name.as_str()) {
                return Err(bad(&e.name, "the name appears twice".into()));
            }
            if e.manifest.trim().is_empty() {
                return Err(bad(&e.name, "no manifest".into()));
            }
            match e.role {
                Role::Specialist if e.labels.is_empty() => {
                    return Err(bad(&e.name, "a specialist needs the labels it serves".into()));
                }
                Role::Specialist => {
                    for l in &e.labels {
                        if let Some(other) = labels.insert(l.as_str(), e.name.as_str()) {
                            return Err(bad(&e.name, format!("label `{l}` is already served by `{other}`")));
                        }
                    }
                }
                _ if !e.labels.is_empty() => {
                    return Err(bad(&e.name, "only a specialist serves labels".into()));
                }
                _ => {}
            }
        }
        let generalists = self.entries.iter().filter(|e| e.role == Role::Generalist).count();
        if generalists != 1 {
            return Err(PolicyError::Manifest {
                name: "registry".into(),
                reason: format!("needs exactly one generalist, has {generalists}"),
            });
        }
        Ok(())
    }

    pub fn generalist(&self) -> &RegistryEntry {
        self.entries.iter().find(|e| e.role == Role::Generalist).expect("checked at parse")
    }

    /// The specialist serving `label`, if any.
    pub fn specialist_for(&self, label: &str) -> Option<&RegistryEntry> {
        self.entries.iter().find(|e| e.role == Role::Specialist && e.labels.iter().any(|l| l == label))
    }

    pub fn get(&self, name: &str) -> Option<&RegistryEntry> {
        self.entries.iter().find(|e| e.name == name)
    }
}

/// Timing of the selector.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, Deserialize)]
pub struct SelectorConfig {
    /// A specialist's label must hold this long before it takes over (s).
    pub dwell_secs: f64,
    /// No label must hold this long before a specialist hands back (s); so must another label
    /// when `other_label_release_secs` is `None`.
    pub release_secs: f64,
    /// A label the specialist does not serve must hold this long before it hands back (s):
    /// a motion named as something else is as much evidence as a specialist needs to take
    /// over (the dwell), while a missing label waits the longer release. `None` in
    /// recordings made before (they replay as made: `release_secs`). Measured: a walk
    /// specialist kept on a run for the 1 s release cost a fall 2 s later that neither the
    /// generalist alone nor a 0.5 s hand-back had (`tests/selection.rs`, the recognised clips).
    #[serde(default)]
    pub other_label_release_secs: Option<f64>,
}

impl Default for SelectorConfig {
    fn default() -> Self {
        Self { dwell_secs: 0.5, release_secs: 1.0, other_label_release_secs: Some(0.5) }
    }
}

/// One selection change, with its reason.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub policy: String,
    pub reason: String,
}

/// The per-tick selector (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Selector {
    registry: Registry,
    config: SelectorConfig,
    control_hz: f64,
    /// The policy the selector wants now.
    chosen: String,
    /// The label seen last and since which tick it holds.
    label: Option<String>,
    since: u64,
    manual: Option<String>,
    /// No automatic decision before this tick (a fall-risk handover holds the generalist).
    hold_until: u64,
}

impl Selector {
    pub fn new(registry: Registry, config: SelectorConfig, control_hz: f64) -> Self {
        let chosen = registry.generalist().name.clone();
        Self { registry, config, control_hz, chosen, label: None, since: 0, manual: None, hold_until: 0 }
    }

    /// A new registry (a reload): the chosen policy and a manual choice stay; the label's
    /// dwell starts again under the new rules.
    pub fn set_registry(&mut self, registry: Registry, tick: u64) {
        self.registry = registry;
        self.since = tick;
    }

    /// The switch to the chosen policy did not happen (refused, or it is waiting): the
    /// selector is back on `running`, and the label's dwell starts again from `tick`.
    pub fn revert(&mut self, running: &str, tick: u64) {
        if self.manual.is_none() {
            self.chosen = running.to_owned();
            self.since = tick;
        }
    }

    /// Hands over to `name` now and makes no automatic decision before `until_tick` (a
    /// fall-risk handover to the generalist; the loop makes none under a manual choice).
    pub fn force(&mut self, name: &str, until_tick: u64) {
        self.chosen = name.to_owned();
        self.hold_until = until_tick;
    }

    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    pub fn chosen(&self) -> &str {
        &self.chosen
    }

    pub fn manual(&self) -> Option<&str> {
        self.manual.as_deref()
    }

    /// A manual choice: `Some(name)` (any controller the caller has, in the registry or not)
    /// holds that policy until cleared; `None` goes back to automatic selection, from the
    /// generalist at once.
    pub fn set_manual(&mut self, name: Option<&str>) -> Decision {
        match name {
            Some(n) => {
                self.manual = Some(n.to_owned());
                self.chosen = n.to_owned();
                Decision { policy: n.to_owned(), reason: "manual selection (automatic selection paused)".into() }
            }
            None => {
                self.manual = None;
                self.chosen = self.registry.generalist().name.clone();
                Decision { policy: self.chosen.clone(), reason: "automatic selection resumed".into() }
            }
        }
    }

    /// How long a label without a specialist (`named`) or no label must hold before a
    /// specialist hands back.
    fn release_for(&self, named: bool) -> f64 {
        match (named, self.config.other_label_release_secs) {
            (true, Some(s)) => s,
            _ => self.config.release_secs,
        }
    }

    /// The decision of this tick: `Some` when the wanted policy changes.
    pub fn decide(&mut self, tick: u64, label: Option<&str>) -> Option<Decision> {
        if label != self.label.as_deref() {
            self.label = label.map(str::to_owned);
            self.since = tick;
        }
        if self.manual.is_some() || tick < self.hold_until {
            return None;
        }
        let held_secs = (tick - self.since) as f64 / self.control_hz;
        let serving = self.label.as_deref().and_then(|l| self.registry.specialist_for(l)).map(|e| e.name.clone());
        let generalist = self.registry.generalist().name.clone();
        let want = match &serving {
            Some(s) if *s == self.chosen => return None,
            Some(s) if held_secs + 1e-9 >= self.config.dwell_secs => s.clone(),
            // A specialist's label is new: wait out the dwell on the current policy.
            Some(_) => return None,
            None if self.chosen == generalist => return None,
            None if held_secs + 1e-9 >= self.release_for(self.label.is_some()) => generalist,
            None => return None,
        };
        let reason = match (&serving, self.label.as_deref()) {
            (Some(_), Some(l)) => format!("label `{l}` held {held_secs:.2} s (dwell {:.2} s)", self.config.dwell_secs),
            (None, Some(l)) => format!("label `{l}` has no specialist (held {held_secs:.2} s)"),
            (None, None) => format!("no label for {held_secs:.2} s"),
            (Some(_), None) => unreachable!("a specialist serves a label"),
        };
        self.chosen = want.clone();
        Some(Decision { policy: want, reason })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REG: &str = r#"
[[policy]]
name = "gen"
manifest = "g.toml"
role = "generalist"

[[policy]]
name = "walker"
manifest = "w.toml"
role = "specialist"
labels = ["walk", "run"]

[[policy]]
name = "dancer"
manifest = "d.toml"
role = "specialist"
labels = ["dance"]
"#;

    fn selector() -> Selector {
        Selector::new(
            Registry::parse(REG).expect("registry"),
            SelectorConfig { dwell_secs: 0.5, release_secs: 1.0, other_label_release_secs: None },
            50.0,
        )
    }

    /// Runs `labels` (one per tick from `start`) and returns the (tick, policy) changes.
    fn run(s: &mut Selector, start: u64, labels: &[Option<&str>]) -> Vec<(u64, String)> {
        labels
            .iter()
            .enumerate()
            .filter_map(|(i, l)| s.decide(start + i as u64, *l).map(|d| (start + i as u64, d.policy)))
            .collect()
    }

    #[test]
    fn a_specialist_takes_over_after_the_dwell_and_hands_back_after_the_release() {
        let mut s = selector();
        assert_eq!(s.chosen(), "gen");
        let mut labels = vec![Some("walk"); 100];
        labels.extend(vec![None; 100]);
        let changes = run(&mut s, 0, &labels);
        // dwell 0.5 s = 25 ticks after tick 0; release 1 s = 50 ticks after tick 100
        assert_eq!(changes, vec![(25, "walker".to_owned()), (150, "gen".to_owned())]);
    }

    #[test]
    fn a_flickering_label_changes_nothing() {
        let mut s = selector();
        let mut labels = Vec::new();
        for k in 0..40 {
            labels.extend(vec![Some(if k % 2 == 0 { "walk" } else { "dance" }); 20]); // 0.4 s each < dwell
        }
        assert_eq!(run(&mut s, 0, &labels), vec![]);
        assert_eq!(s.chosen(), "gen");
    }

    #[test]
    fn one_specialist_hands_to_another_after_its_dwell() {
        let mut s = selector();
        let mut labels = vec![Some("walk"); 60];
        labels.extend(vec![Some("dance"); 60]);
        assert_eq!(run(&mut s, 0, &labels), vec![(25, "walker".to_owned()), (85, "dancer".to_owned())]);
    }

    #[test]
    fn a_short_gap_in_the_label_keeps_the_specialist() {
        let mut s = selector();
        let mut labels = vec![Some("run"); 40];
        labels.extend(vec![Some("idle"); 30]); // 0.6 s < release
        labels.extend(vec![Some("run"); 40]);
        assert_eq!(run(&mut s, 0, &labels), vec![(25, "walker".to_owned())]);
    }

    #[test]
    fn a_manual_choice_wins_until_cleared() {
        let mut s = selector();
        assert_eq!(s.set_manual(Some("dancer")).policy, "dancer");
        assert_eq!(run(&mut s, 0, &vec![Some("walk"); 100]), vec![]);
        assert_eq!(s.chosen(), "dancer");
        assert_eq!(s.manual(), Some("dancer"));
        assert_eq!(s.set_manual(None).policy, "gen");
        // walk has held since tick 0: the walker takes over at once
        assert_eq!(run(&mut s, 100, &[Some("walk")]), vec![(100, "walker".to_owned())]);
    }

    #[test]
    fn a_reverted_switch_waits_out_the_dwell_again_and_a_forced_hand_over_holds() {
        let mut s = selector();
        assert_eq!(run(&mut s, 0, &vec![Some("walk"); 26]), vec![(25, "walker".to_owned())]);
        // The loop refused the walker at tick 25: back on gen, the dwell counts from there.
        s.revert("gen", 25);
        assert_eq!(s.chosen(), "gen");
        assert_eq!(run(&mut s, 26, &vec![Some("walk"); 30]), vec![(50, "walker".to_owned())]);
        // A fall risk at tick 60 hands to gen and holds it for 100 ticks whatever the label.
        s.force("gen", 160);
        assert_eq!(run(&mut s, 60, &vec![Some("walk"); 100]), vec![]);
        assert_eq!(run(&mut s, 160, &[Some("walk")]), vec![(160, "walker".to_owned())]);
    }

    #[test]
    fn a_new_registry_applies_its_rules_and_restarts_the_dwell() {
        let mut s = selector();
        let swapped = REG.replace("labels = [\"walk\", \"run\"]", "labels = [\"squat\"]");
        assert_eq!(run(&mut s, 0, &vec![Some("walk"); 10]), vec![]);
        s.set_registry(Registry::parse(&swapped).expect("registry"), 10);
        // walk has no specialist now; squat does, after its dwell from its first tick.
        assert_eq!(run(&mut s, 10, &vec![Some("walk"); 40]), vec![]);
        assert_eq!(run(&mut s, 50, &vec![Some("squat"); 30]), vec![(75, "walker".to_owned())]);
    }

    #[test]
    fn bad_registries_are_refused_with_the_reason() {
        let cases = [
            (REG.replace("name = \"dancer\"", "name = \"walker\""), "appears twice"),
            (REG.replace("role = \"specialist\"\nlabels = [\"dance\"]", "role = \"generalist\""), "exactly one generalist"),
            (REG.replace("labels = [\"dance\"]", "labels = [\"walk\"]"), "already served"),
            (REG.replace("labels = [\"dance\"]", ""), "needs the labels"),
            (REG.replace("role = \"generalist\"", "role = \"generalist\"\nlabels = [\"x\"]"), "only a specialist"),
            (REG.replace("role = \"generalist\"", "role = \"generalist\"\nweight = 2"), "unknown field"),
            (REG.replace("role = \"generalist\"", "role = \"boss\""), "unknown variant"),
        ];
        for (text, why) in cases {
            let e = Registry::parse(&text).expect_err(why).to_string();
            assert!(e.contains(why), "{why}: {e}");
        }
    }

    /// With `other_label_release_secs`, a label the specialist does not serve hands it back
    /// after that (here the dwell), while no label still waits the release.
    #[test]
    fn another_named_label_hands_back_after_the_dwell_no_label_after_the_release() {
        let cfg = SelectorConfig { dwell_secs: 0.5, release_secs: 1.0, other_label_release_secs: Some(0.5) };
        let mut s = Selector::new(Registry::parse(REG).expect("registry"), cfg, 50.0);
        let mut labels = vec![Some("walk"); 40];
        labels.extend(vec![Some("jump"); 60]);
        assert_eq!(run(&mut s, 0, &labels), vec![(25, "walker".to_owned()), (65, "gen".to_owned())]);
        let mut s = Selector::new(Registry::parse(REG).expect("registry"), cfg, 50.0);
        let mut labels = vec![Some("walk"); 40];
        labels.extend(vec![None; 60]);
        assert_eq!(run(&mut s, 0, &labels), vec![(25, "walker".to_owned()), (90, "gen".to_owned())]);
    }
}
