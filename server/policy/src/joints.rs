//! Joint names of the G1 and the mapping between a policy's joint order and the twin's.

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS};

pub use exbody_schema::G1_JOINTS_29;

pub use exbody_schema::G1_WRIST_JOINTS;

/// Index of a joint in the twin's 23 (ExBody2 order), `None` for a joint the twin does not
/// actuate (the wrists).
pub fn twin_index(name: &str) -> Option<usize> {
    EXBODY2_JOINTS.iter().position(|j| *j == name)
}

/// Policy joint order ↔ twin joint order, by name.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMap {
    /// For each policy joint: its index in the twin's 23, or `None` (locked wrist).
    policy_to_twin: Vec<Option<usize>>,
    /// For each twin joint: its index in the policy's order.
    twin_to_policy: [Option<usize>; ACTION_DIM],
}

impl JointMap {
    /// Maps `names` (a policy's joint order). Names must already be validated as G1 joints.
    pub fn new<S: AsRef<str>>(names: &[S]) -> Self {
        let policy_to_twin: Vec<Option<usize>> = names.iter().map(|n| twin_index(n.as_ref())).collect();
        let mut twin_to_policy = [None; ACTION_DIM];
        for (p, t) in policy_to_twin.iter().enumerate() {
            if let Some(t) = t {
                twin_to_policy[*t] = Some(p);
            }
        }
        Self { policy_to_twin, twin_to_policy }
    }

    /// Number of policy joints.
    pub fn len(&self) -> usize {
        self.policy_to_twin.len()
    }

    pub fn is_empty(&self) -> bool {
        self.policy_to_twin.is_empty()
    }

    /// Twin index of policy joint `p` (`None`: not actuated by the twin).
    pub fn twin_of(&self, p: usize) -> Option<usize> {
        self.policy_to_twin.get(p).copied().flatten()
    }

    /// Policy index of twin joint `t`.
    pub fn policy_of(&self, t: usize) -> Option<usize> {
        self.twin_to_policy.get(t).copied().flatten()
    }
}
