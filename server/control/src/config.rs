//! The twin's configuration: one TOML file (`server/config/g1_twin.toml`) holds every physical
//! choice. Parsing only; the caller reads the file.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use exbody_schema::{EXBODY2_JOINTS, G1_WRIST_JOINTS, NUM_WRISTS};

use crate::TwinError;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwinConfig {
    pub model: ModelConfig,
    pub sim: SimConfig,
    pub contact: ContactConfig,
    pub reference_controller: ReferenceControllerConfig,
    pub joints: BTreeMap<String, JointConfig>,
    /// The six wrist joints when `[model] wrists = "pd"`: default pose, the gains that hold
    /// them while the controller gives no wrist command, torque limit.
    #[serde(default)]
    pub wrist_joints: BTreeMap<String, JointConfig>,
}

/// What the twin does with the G1's wrists.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WristMode {
    /// Welded in place (the ExBody2 23-DoF G1); they must be in `locked_joints`.
    #[default]
    Welded,
    /// Simulated joints under PD beside the 23 actions (29-DoF policies drive or hold them).
    Pd,
}

impl std::str::FromStr for WristMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "welded" => Ok(Self::Welded),
            "pd" => Ok(Self::Pd),
            other => Err(format!("`{other}`: the wrists are `welded` or `pd`")),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub package: String,
    pub urdf: String,
    pub locked_joints: Vec<String>,
    pub merge_fixed_links: bool,
    #[serde(default)]
    pub wrists: WristMode,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    pub dt_secs: f64,
    pub decimation: u32,
    pub solver_iterations: usize,
    pub spawn_height_m: f64,
    pub gravity_mps2: f64,
    pub joint_limits: bool,
    pub armature: f64,
    pub joint_damping: f64,
    pub fallen_height_m: f64,
    pub fallen_tilt_rad: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FootCollider {
    Box,
    Urdf,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactConfig {
    pub friction: f64,
    pub restitution: f64,
    pub foot_collider: FootCollider,
    pub foot_links: Vec<String>,
    pub self_collision: bool,
    /// Softness of the feet-floor contact: natural frequency (Hz) and damping ratio of the
    /// position correction. Absent: rapier's defaults for contacts with a fixed body (60 Hz, 10).
    #[serde(default)]
    pub softness_hz: Option<f64>,
    #[serde(default)]
    pub softness_damping_ratio: Option<f64>,
    /// Rapier's contact recycling (keep last step's contact points while a pair barely
    /// moved). Absent: rapier's default (on).
    #[serde(default)]
    pub recycling: Option<bool>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceControllerConfig {
    pub leg_kp_scale: f64,
    pub leg_kd_scale: f64,
    pub waist_kp_scale: f64,
    pub arm_kp_scale: f64,
    /// The ankle strategy (absent: off, as in configs written before it existed, so their
    /// recordings replay unchanged).
    #[serde(default)]
    pub ankle_balance: Option<AnkleBalanceConfig>,
}

/// The reference controller's ankle strategy: both ankle pitch targets move by
/// `clamp(pitch_gain · (pitch − reference pitch) + pitch_rate_gain · pitch rate, ±max_offset_rad)`,
/// so a body leaning forward of its reference pushes itself back with its feet (a puppet on
/// straight legs otherwise tips over its toes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnkleBalanceConfig {
    /// rad of ankle target per rad of base pitch error.
    pub pitch_gain: f64,
    /// rad of ankle target per rad/s of base pitch rate.
    pub pitch_rate_gain: f64,
    pub max_offset_rad: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    pub default_rad: f64,
    pub kp: f64,
    pub kd: f64,
    pub effort_nm: f64,
    /// Reflected rotor inertia of this joint (kg m^2); `[sim] armature` when absent.
    #[serde(default)]
    pub armature: Option<f64>,
}

/// Per-actuated-joint PD gains, in the ExBody2 order.
#[derive(Debug, Clone, PartialEq)]
pub struct Gains {
    pub kp: [f64; 23],
    pub kd: [f64; 23],
}

impl TwinConfig {
    pub fn from_toml(text: &str) -> Result<Self, TwinError> {
        let cfg: Self = toml::from_str(text).map_err(|e| TwinError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), TwinError> {
        for name in EXBODY2_JOINTS {
            if !self.joints.contains_key(name) {
                return Err(TwinError::Config(format!("[joints.{name}] is missing")));
            }
        }
        if let Some(extra) = self.joints.keys().find(|k| !EXBODY2_JOINTS.contains(&k.as_str())) {
            return Err(TwinError::Config(format!("[joints.{extra}] is not an actuated joint")));
        }
        let wrists_locked: Vec<&str> =
            G1_WRIST_JOINTS.iter().copied().filter(|w| self.model.locked_joints.iter().any(|l| l == w)).collect();
        match self.model.wrists {
            WristMode::Welded if wrists_locked.len() != G1_WRIST_JOINTS.len() => {
                return Err(TwinError::Config(format!(
                    "[model] wrists = \"welded\" but locked_joints lacks {:?}",
                    G1_WRIST_JOINTS.iter().filter(|w| !wrists_locked.contains(w)).collect::<Vec<_>>()
                )));
            }
            WristMode::Pd => {
                if let Some(w) = wrists_locked.first() {
                    return Err(TwinError::Config(format!("[model] wrists = \"pd\" but locked_joints welds `{w}`")));
                }
                if let Some(w) = G1_WRIST_JOINTS.iter().find(|w| !self.wrist_joints.contains_key(**w)) {
                    return Err(TwinError::Config(format!("[model] wrists = \"pd\" needs [wrist_joints.{w}]")));
                }
            }
            WristMode::Welded => {}
        }
        if let Some(extra) = self.wrist_joints.keys().find(|k| !G1_WRIST_JOINTS.contains(&k.as_str())) {
            return Err(TwinError::Config(format!("[wrist_joints.{extra}] is not a wrist joint")));
        }
        let s = &self.sim;
        if !(s.dt_secs > 0.0 && s.dt_secs <= 0.01) {
            return Err(TwinError::Config(format!("sim.dt_secs = {} must be in (0, 0.01]", s.dt_secs)));
        }
        if s.decimation == 0 || s.solver_iterations == 0 {
            return Err(TwinError::Config("sim.decimation and sim.solver_iterations must be ≥ 1".into()));
        }
        for (name, j) in self.joints.iter().chain(&self.wrist_joints) {
            if !(j.kp >= 0.0 && j.kd >= 0.0 && j.effort_nm > 0.0 && j.default_rad.is_finite()) {
                return Err(TwinError::Config(format!("[joints.{name}]: kp, kd ≥ 0 and effort_nm > 0 required")));
            }
            if let Some(a) = j.armature.filter(|a| !(a.is_finite() && *a >= 0.0)) {
                return Err(TwinError::Config(format!("[joints.{name}]: armature = {a} must be ≥ 0")));
            }
        }
        Ok(())
    }

    /// The same config with the wrists simulated under PD instead of welded.
    pub fn with_wrists_pd(&self) -> Result<Self, TwinError> {
        let mut c = self.clone();
        c.model.locked_joints.retain(|j| !G1_WRIST_JOINTS.contains(&j.as_str()));
        c.model.wrists = WristMode::Pd;
        c.validate()?;
        Ok(c)
    }

    /// The config as TOML (what a recording stores when the config was changed in memory).
    pub fn to_toml(&self) -> Result<String, TwinError> {
        toml::to_string(self).map_err(|e| TwinError::Config(e.to_string()))
    }

    /// Wrist defaults and holding gains, [`G1_WRIST_JOINTS`] order (zeros when absent).
    pub fn wrist_hold(&self) -> crate::control::WristCommand {
        let get = |f: &dyn Fn(&JointConfig) -> f64| -> [f64; NUM_WRISTS] {
            std::array::from_fn(|i| self.wrist_joints.get(G1_WRIST_JOINTS[i]).map_or(0.0, f))
        };
        crate::control::WristCommand {
            targets_rad: get(&|j| j.default_rad),
            kp: get(&|j| j.kp),
            kd: get(&|j| j.kd),
        }
    }

    /// Control rate (Hz).
    pub fn control_hz(&self) -> f64 {
        1.0 / (self.sim.dt_secs * f64::from(self.sim.decimation))
    }

    fn per_joint(&self, f: impl Fn(&JointConfig) -> f64) -> [f64; 23] {
        std::array::from_fn(|i| self.joints.get(EXBODY2_JOINTS[i]).map_or(0.0, &f))
    }

    pub fn default_pose(&self) -> [f64; 23] {
        self.per_joint(|j| j.default_rad)
    }

    /// Per-joint armature: the joint's own value, else `[sim] armature`.
    pub fn armatures(&self) -> [f64; 23] {
        self.per_joint(|j| j.armature.unwrap_or(self.sim.armature))
    }

    pub fn effort_limits(&self) -> [f64; 23] {
        self.per_joint(|j| j.effort_nm)
    }

    /// The twin's nominal PD gains (the policy gains).
    pub fn gains(&self) -> Gains {
        Gains { kp: self.per_joint(|j| j.kp), kd: self.per_joint(|j| j.kd) }
    }

    /// The reference controller's gains: nominal gains scaled per body group.
    pub fn reference_gains(&self) -> Gains {
        let r = &self.reference_controller;
        let mut g = self.gains();
        for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
            let (kp_s, kd_s) = if name.contains("hip") || name.contains("knee") || name.contains("ankle") {
                (r.leg_kp_scale, r.leg_kd_scale)
            } else if name.starts_with("waist") {
                (r.waist_kp_scale, 1.0)
            } else {
                (r.arm_kp_scale, 1.0)
            };
            g.kp[i] *= kp_s;
            g.kd[i] *= kd_s;
        }
        g
    }
}
