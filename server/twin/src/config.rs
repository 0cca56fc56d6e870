//! The twin's configuration: one TOML file (`server/config/g1_twin.toml`) holds every physical
//! choice. Parsing only; the caller reads the file.

use std::collections::BTreeMap;

use serde::Deserialize;

use exbody_schema::EXBODY2_JOINTS;

use crate::TwinError;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwinConfig {
    pub model: ModelConfig,
    pub sim: SimConfig,
    pub contact: ContactConfig,
    pub reference_controller: ReferenceControllerConfig,
    pub joints: BTreeMap<String, JointConfig>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub package: String,
    pub urdf: String,
    pub locked_joints: Vec<String>,
    pub merge_fixed_links: bool,
}

#[derive(Debug, Clone, Deserialize)]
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

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FootCollider {
    Box,
    Urdf,
}

#[derive(Debug, Clone, Deserialize)]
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

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceControllerConfig {
    pub leg_kp_scale: f64,
    pub leg_kd_scale: f64,
    pub waist_kp_scale: f64,
    pub arm_kp_scale: f64,
}

#[derive(Debug, Clone, Deserialize)]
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
        let s = &self.sim;
        if !(s.dt_secs > 0.0 && s.dt_secs <= 0.01) {
            return Err(TwinError::Config(format!("sim.dt_secs = {} must be in (0, 0.01]", s.dt_secs)));
        }
        if s.decimation == 0 || s.solver_iterations == 0 {
            return Err(TwinError::Config("sim.decimation and sim.solver_iterations must be ≥ 1".into()));
        }
        for (name, j) in &self.joints {
            if !(j.kp >= 0.0 && j.kd >= 0.0 && j.effort_nm > 0.0 && j.default_rad.is_finite()) {
                return Err(TwinError::Config(format!("[joints.{name}]: kp, kd ≥ 0 and effort_nm > 0 required")));
            }
            if let Some(a) = j.armature.filter(|a| !(a.is_finite() && *a >= 0.0)) {
                return Err(TwinError::Config(format!("[joints.{name}]: armature = {a} must be ≥ 0")));
            }
        }
        Ok(())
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
