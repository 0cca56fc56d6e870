//! How the loop treats references, falls, controller switches and automatic selection
//! (recorded in a recording's header).

use exbody_motion::shaper::ShaperConfig;

/// How the loop treats references and falls (recorded in the header; a recording without
/// them replays with neither, as it was made).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, Default)]
pub struct LoopOptions {
    /// Blend, guard and stand ([`exbody_motion::shaper::ReferenceShaper`]); `None`: the source's frames as they are.
    #[serde(default)]
    pub shaper: Option<ShaperConfig>,
    /// A controller that takes over while a tracking policy is about to fall, then hands
    /// back (`None`: no takeover; a fallen twin is reset after a second).
    #[serde(default)]
    pub balance_controller: Option<String>,
    /// A `select_policy` cross-fades from the running controller to the new one over this
    /// long (s): both act, their PD targets and gains are mixed with a smoothstep weight, the
    /// new one warm from the first tick. 0: the switch is instant (recordings made before).
    #[serde(default)]
    pub switch_blend_secs: f64,
    /// Automatic policy selection by the reference's action label (`None`: only
    /// `select_policy` changes the controller). Carries the registry's text, so a replay
    /// makes the same decisions.
    #[serde(default)]
    pub selection: Option<SelectionOptions>,
    /// A switched-to controller starts warm (`Controller::warm_start`) from
    /// the PD targets the twin holds (false in recordings made before: they replay as made).
    #[serde(default)]
    pub warm_switch: bool,
    /// A trip of the fall rule counts as a fall (and resets the twin after a second) only when
    /// the tracked reference does not ask for it (`exbody_control::sensors::fall_check`: a deep
    /// squat goes below the fall height). False in recordings made before: every trip counted.
    #[serde(default)]
    pub falls_by_reference: bool,
}

/// The registry and the selector's timing ([`exbody_policy::selection`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SelectionOptions {
    pub registry_toml: String,
    pub selector: exbody_policy::SelectorConfig,
    /// The action recogniser for references without a label (`None`: the source's labels
    /// only; recordings made before have none).
    #[serde(default)]
    pub recogniser: Option<RecogniserOptions>,
    /// The guards of automatic switches (`None`: none; recordings made before have none).
    #[serde(default)]
    pub guards: Option<SwitchGuards>,
}

/// When an automatic switch waits, is refused, or is overruled by a fall risk.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SwitchGuards {
    /// A switch waits while the twin is in single support faster than this (m/s,
    /// horizontal base speed) ...
    pub unsafe_speed_mps: f64,
    /// ... for at most this long (s); then it goes ahead.
    pub max_wait_secs: f64,
    /// A switch is refused when the incoming policy's first PD targets are further than
    /// this from the outgoing one's in some joint (rad); the dwell then starts again.
    pub max_first_jump_rad: f64,
    /// Fall risk: the base tilted this much beyond the reference's (rad), or this much in
    /// all (a reference that leans far can take the twin down with it) ...
    pub fall_risk_tilt_rad: f64,
    pub fall_risk_abs_tilt_rad: f64,
    /// ... or the mean joint tracking error above this (rad) ...
    pub fall_risk_error_rad: f64,
    /// ... for this many ticks in a row, under a specialist: the generalist takes over at
    /// once and holds for `fall_risk_hold_secs` whatever the label says.
    pub fall_risk_ticks: u32,
    pub fall_risk_hold_secs: f64,
}

impl Default for SwitchGuards {
    fn default() -> Self {
        Self {
            unsafe_speed_mps: 0.5,
            max_wait_secs: 1.0,
            max_first_jump_rad: 1.0,
            fall_risk_tilt_rad: 0.35,
            fall_risk_abs_tilt_rad: 0.65,
            fall_risk_error_rad: 0.5,
            fall_risk_ticks: 3,
            fall_risk_hold_secs: 2.0,
        }
    }
}

/// Which recogniser the loop runs ([`exbody_policy::recogniser`]) and whose labels win.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RecogniserOptions {
    /// The manifest as given (a replay loads the model from it again).
    pub manifest_path: String,
    /// The model's content hash ([`exbody_policy::Recogniser::content_hash`]).
    pub onnx_hash: String,
    pub label_from: LabelFrom,
}

/// Where the selector's label comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelFrom {
    /// The source's label when its frames carry one, the recogniser's otherwise.
    #[default]
    Source,
    /// The recogniser's alone (the source's labels are ignored).
    Recogniser,
}

impl LabelFrom {
    pub const NAMES: [&str; 2] = ["source", "recogniser"];

    pub fn name(self) -> &'static str {
        match self {
            LabelFrom::Source => "source",
            LabelFrom::Recogniser => "recogniser",
        }
    }
}

impl std::fmt::Display for LabelFrom {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for LabelFrom {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "source" => Ok(LabelFrom::Source),
            "recogniser" => Ok(LabelFrom::Recogniser),
            other => Err(format!("{other:?} is not a label source (one of: {})", LabelFrom::NAMES.join(", "))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `serve --label-from` parses through `FromStr`: every name round-trips through
    /// `Display`, and anything else is refused naming the choices.
    #[test]
    fn label_from_names_round_trip_and_others_are_refused() {
        for name in LabelFrom::NAMES {
            let v: LabelFrom = name.parse().expect("a listed name parses");
            assert_eq!(v.to_string(), name);
        }
        assert_eq!("source".parse::<LabelFrom>(), Ok(LabelFrom::default()));
        let e = "Recogniser".parse::<LabelFrom>().expect_err("names are exact");
        assert!(e.contains("source, recogniser"), "{e}");
    }
}
