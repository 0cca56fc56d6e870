//! The paper's per-step tracking errors (E_vel, MPKPE and MPJPE, upper and lower) and their
//! per-step averages.

use super::*;

/// Joints of the upper body (waist and arms, ExBody2 order) and the legs.
pub const UPPER_JOINTS: std::ops::Range<usize> = 12..ACTION_DIM;
pub const LOWER_JOINTS: std::ops::Range<usize> = 0..12;

/// One step's errors.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StepErrors {
    pub vel_mps: f64,
    pub mpkpe_upper_m: f64,
    pub mpkpe_lower_m: f64,
    pub mpjpe_upper_rad: f64,
    pub mpjpe_lower_rad: f64,
}

impl StepErrors {
    pub fn mpkpe_m(&self) -> f64 {
        0.5 * (self.mpkpe_upper_m + self.mpkpe_lower_m)
    }
    pub fn mpjpe_rad(&self) -> f64 {
        (self.mpjpe_upper_rad * UPPER_JOINTS.len() as f64 + self.mpjpe_lower_rad * LOWER_JOINTS.len() as f64)
            / ACTION_DIM as f64
    }
}

/// A reference frame as the sensors of a robot standing in exactly that pose.
pub fn reference_sensors(f: &MotionFrame, config: &TwinConfig) -> Sensors {
    let mut q = [0.0; ACTION_DIM];
    q.copy_from_slice(&f.joint_pos_rad[..ACTION_DIM]);
    Sensors::from_state(
        &RawState {
            sim_time_secs: f.stamp_secs,
            base_pos_m: f.root_pos_m,
            base_quat_wxyz: f.root_quat_wxyz,
            base_lin_vel_world_mps: [0.0; 3],
            base_ang_vel_body_radps: [0.0; 3],
            joint_pos_rad: q,
            joint_vel_radps: [0.0; ACTION_DIM],
            joint_torque_nm: [0.0; ACTION_DIM],
            foot_contact: [false; 2],
            wrists: None,
        },
        config,
    )
}

/// The reference's key bodies (heading frame), from the same forward kinematics as the robot's.
pub(super) fn reference_keypoints(f: &MotionFrame, fk: &KeypointFk, config: &TwinConfig) -> [f64; 3 * NUM_KEY_BODIES] {
    let mut out = [0.0; 3 * NUM_KEY_BODIES];
    fk.compute(&reference_sensors(f, config), &mut out);
    out
}

/// The errors of the robot state `s` against the reference `f` whose key bodies are
/// `reference` (both sides from the same forward kinematics `fk`).
pub(super) fn errors_against(s: &Sensors, f: &MotionFrame, reference: &[f64; 3 * NUM_KEY_BODIES], fk: &KeypointFk) -> StepErrors {
    let mut robot = [0.0; 3 * NUM_KEY_BODIES];
    fk.compute(s, &mut robot);
    let dist = |k: usize| {
        let d: f64 = (0..3).map(|i| (robot[3 * k + i] - reference[3 * k + i]).powi(2)).sum();
        d.sqrt()
    };
    let mean = |ix: &[usize]| ix.iter().map(|k| dist(*k)).sum::<f64>() / ix.len() as f64;
    let jerr = |r: std::ops::Range<usize>| {
        let n = r.len() as f64;
        r.map(|i| (s.joint_pos_rad[i] - f.joint_pos_rad[i]).abs()).sum::<f64>() / n
    };
    // The reference velocity is in its own heading frame already.
    let v_ref = f.root_lin_vel_mps.unwrap_or([0.0; 3]);
    let v = crate::fidelity::heading_velocity(s);
    StepErrors {
        vel_mps: ((v[0] - v_ref[0]).powi(2) + (v[1] - v_ref[1]).powi(2)).sqrt(),
        mpkpe_upper_m: mean(&UPPER_KEY_BODIES),
        mpkpe_lower_m: mean(&LOWER_KEY_BODIES),
        mpjpe_upper_rad: jerr(UPPER_JOINTS),
        mpjpe_lower_rad: jerr(LOWER_JOINTS),
    }
}

/// The paper's errors of the robot state `s` against the reference frame `f` (its key bodies
/// from the same forward kinematics): what `exbody eval` averages, for one step.
pub fn step_errors(s: &Sensors, f: &MotionFrame, fk: &KeypointFk, config: &TwinConfig) -> StepErrors {
    errors_against(s, f, &reference_keypoints(f, fk, config), fk)
}

/// Sums of the paper's whole-body errors per step (MPKPE over every key body, MPJPE over every
/// joint), written beside the upper and lower sums so that tools outside (`compare.py`) add
/// them up without knowing how upper and lower combine. Derived from those sums (both
/// combinations are linear), never stored: a report read back writes them again.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct CombinedSums {
    pub mpkpe_m: f64,
    pub mpjpe_rad: f64,
}

/// Sums of step errors. Written with their [`CombinedSums`] (`combined`); reading ignores it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
pub struct ErrorSums {
    pub steps: u64,
    pub sum: StepErrors,
}

impl Serialize for ErrorSums {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct as _;
        let mut st = s.serialize_struct("ErrorSums", 3)?;
        st.serialize_field("steps", &self.steps)?;
        st.serialize_field("sum", &self.sum)?;
        st.serialize_field("combined", &self.combined())?;
        st.end()
    }
}

impl ErrorSums {
    /// The whole-body sums, from the upper and lower ones.
    pub fn combined(&self) -> CombinedSums {
        CombinedSums { mpkpe_m: self.sum.mpkpe_m(), mpjpe_rad: self.sum.mpjpe_rad() }
    }

    pub fn add(&mut self, e: &StepErrors) {
        self.steps += 1;
        self.sum.vel_mps += e.vel_mps;
        self.sum.mpkpe_upper_m += e.mpkpe_upper_m;
        self.sum.mpkpe_lower_m += e.mpkpe_lower_m;
        self.sum.mpjpe_upper_rad += e.mpjpe_upper_rad;
        self.sum.mpjpe_lower_rad += e.mpjpe_lower_rad;
    }
    pub fn merge(&mut self, o: &ErrorSums) {
        self.steps += o.steps;
        self.sum.vel_mps += o.sum.vel_mps;
        self.sum.mpkpe_upper_m += o.sum.mpkpe_upper_m;
        self.sum.mpkpe_lower_m += o.sum.mpkpe_lower_m;
        self.sum.mpjpe_upper_rad += o.sum.mpjpe_upper_rad;
        self.sum.mpjpe_lower_rad += o.sum.mpjpe_lower_rad;
    }
    pub fn mean(&self) -> StepErrors {
        let n = self.steps.max(1) as f64;
        StepErrors {
            vel_mps: self.sum.vel_mps / n,
            mpkpe_upper_m: self.sum.mpkpe_upper_m / n,
            mpkpe_lower_m: self.sum.mpkpe_lower_m / n,
            mpjpe_upper_rad: self.sum.mpjpe_upper_rad / n,
            mpjpe_lower_rad: self.sum.mpjpe_lower_rad / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The whole-body sums written beside the upper and lower ones equal the per-step
    /// whole-body errors added up, after merging too, and a report read back writes them again.
    #[test]
    fn combined_sums_match_the_upper_and_lower_sums() {
        let steps: Vec<StepErrors> = (0..50)
            .map(|i| {
                let x = i as f64;
                StepErrors {
                    vel_mps: 0.01 * x,
                    mpkpe_upper_m: 0.1 + 0.003 * x,
                    mpkpe_lower_m: 0.05 + 0.001 * (x * 1.7).sin().abs(),
                    mpjpe_upper_rad: 0.2 + 0.01 * (x * 0.3).cos().abs(),
                    mpjpe_lower_rad: 0.15 + 0.002 * x,
                }
            })
            .collect();
        let (mut a, mut b) = (ErrorSums::default(), ErrorSums::default());
        for (i, e) in steps.iter().enumerate() {
            if i < 20 { a.add(e) } else { b.add(e) }
        }
        let mut all = a;
        all.merge(&b);
        let by_step: f64 = steps.iter().map(StepErrors::mpkpe_m).sum();
        let by_step_j: f64 = steps.iter().map(StepErrors::mpjpe_rad).sum();
        let c = all.combined();
        assert!((c.mpkpe_m - by_step).abs() < 1e-12 && (c.mpjpe_rad - by_step_j).abs() < 1e-12, "{c:?}");
        // Written with them; a report without them (written before) reads, and writes them.
        let json = serde_json::to_value(all).expect("json");
        assert!((json["combined"]["mpkpe_m"].as_f64().expect("written") - by_step).abs() < 1e-12, "{json}");
        let mut old = json.clone();
        old.as_object_mut().expect("an object").remove("combined");
        let back: ErrorSums = serde_json::from_value(old).expect("an old report reads");
        let again = serde_json::to_value(back).expect("json");
        assert!((again["combined"]["mpjpe_rad"].as_f64().expect("written again") - by_step_j).abs() < 1e-12, "{again}");
    }
}
