//! The rapier physics twin of the G1: reduced-coordinate multibody, explicit PD at the physics
//! rate with torque caps, implicit joint damping, floor contact, sensors.

use std::path::Path;
use std::sync::Arc;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfMultibodyOptions, UrdfRobot};

use exbody_schema::{ACTION_DIM, EXBODY2_JOINTS, G1_WRIST_JOINTS, NUM_WRISTS};

use exbody_control::TwinError;
use exbody_control::config::{Gains, TwinConfig, WristMode};
use exbody_control::control::WristCommand;
use exbody_control::model::G1Model;
use exbody_control::{RawState, Sensors, WristState};


#[derive(Debug, Clone, Copy)]
struct Actuator {
    link_id: usize,
    dof: usize,
    parent: RigidBodyHandle,
    child: RigidBodyHandle,
    /// Joint axis in the child body frame.
    axis_in_child: Vector,
}

/// The G1 twin. Stepping cannot fail: bad inputs are the caller's to sanitise, and a NaN
/// target is replaced by the current position (hold).
pub struct Twin {
    config: TwinConfig,
    model: Arc<G1Model>,
    world: PhysicsWorld,
    bodies: Vec<RigidBodyHandle>,
    multibody: MultibodyIndex,
    actuators: [Actuator; ACTION_DIM],
    ground: ColliderHandle,
    feet: [Vec<ColliderHandle>; 2],
    gains: Gains,
    /// The simulated wrists (empty when welded) and their current PD command.
    wrists: Vec<Actuator>,
    wrist_cmd: WristCommand,
    /// The config's wrist hold (default pose, holding gains): the command when none is given.
    wrist_hold: WristCommand,
    wrist_effort_nm: [f64; NUM_WRISTS],
    effort_nm: [f64; ACTION_DIM],
    default_pose: [f64; ACTION_DIM],
    sim_time_secs: f64,
    physics_steps: u64,
    torque_sum: [f64; ACTION_DIM],
    torque_samples: u32,
    last_torque: [f64; ACTION_DIM],
}

/// A copy of the twin's whole physical state (bodies, colliders, joints, contacts with their
/// warm-start impulses, islands, broad phase) with fresh solver workspaces: stepped with the
/// same commands, the copy follows the original bit for bit. Replays seek from such copies.
impl Clone for Twin {
    fn clone(&self) -> Self {
        let w = &self.world;
        let world = PhysicsWorld {
            gravity: w.gravity,
            integration_parameters: w.integration_parameters,
            physics_pipeline: PhysicsPipeline::new(),
            collision_pipeline: CollisionPipeline::new(),
            islands: w.islands.clone(),
            broad_phase: w.broad_phase.clone(),
            narrow_phase: w.narrow_phase.clone(),
            bodies: w.bodies.clone(),
            colliders: w.colliders.clone(),
            impulse_joints: w.impulse_joints.clone(),
            multibody_joints: w.multibody_joints.clone(),
            soft_bodies: w.soft_bodies.clone(),
            ccd_solver: CCDSolver::new(),
        };
        Self {
            config: self.config.clone(),
            model: Arc::clone(&self.model),
            world,
            bodies: self.bodies.clone(),
            multibody: self.multibody,
            actuators: self.actuators,
            ground: self.ground,
            feet: self.feet.clone(),
            gains: self.gains.clone(),
            wrists: self.wrists.clone(),
            wrist_cmd: self.wrist_cmd.clone(),
            wrist_hold: self.wrist_hold.clone(),
            wrist_effort_nm: self.wrist_effort_nm,
            effort_nm: self.effort_nm,
            default_pose: self.default_pose,
            sim_time_secs: self.sim_time_secs,
            physics_steps: self.physics_steps,
            torque_sum: self.torque_sum,
            torque_samples: self.torque_samples,
            last_torque: self.last_torque,
        }
    }
}

fn v3(v: Vector) -> [f64; 3] {
    [f64::from(v.x), f64::from(v.y), f64::from(v.z)]
}

impl Twin {
    /// Builds the twin in its default pose at the spawn height.
    ///
    /// `mesh_dir` only resolves mesh paths; the twin never loads meshes (contact uses the
    /// URDF's primitive shapes).
    pub fn new(model: Arc<G1Model>, config: TwinConfig) -> Result<Self, TwinError> {
        let gains = config.gains();
        let default_pose = config.default_pose();
        let effort_nm = config.effort_limits();
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, config.sim.gravity_mps2 as Real);
        world.integration_parameters.dt = config.sim.dt_secs as Real;
        world.integration_parameters.num_solver_iterations = config.sim.solver_iterations;
        {
            let ip = &mut world.integration_parameters;
            if let Some(hz) = config.contact.softness_hz {
                ip.static_contact_softness.natural_frequency = hz as Real;
                ip.contact_softness.natural_frequency = hz as Real;
            }
            if let Some(z) = config.contact.softness_damping_ratio {
                ip.static_contact_softness.damping_ratio = z as Real;
                ip.contact_softness.damping_ratio = z as Real;
            }
            if let Some(on) = config.contact.recycling {
                ip.contact_recycling = on;
            }
        }

        let ground = world.colliders.insert(
            ColliderBuilder::new(SharedShape::halfspace(Vector::Z))
                .friction(config.contact.friction as Real)
                .restitution(config.contact.restitution as Real)
                .build(),
        );

        let options = UrdfLoaderOptions {
            create_colliders_from_collision_shapes: true,
            create_colliders_from_visual_shapes: false,
            apply_imported_mass_props: true,
            enable_joint_collisions: false,
            make_roots_fixed: false,
            shift: Pose::from_translation(Vector::new(0.0, 0.0, config.sim.spawn_height_m as Real)),
            collider_blueprint: ColliderBuilder::default()
                .density(0.0)
                .friction(config.contact.friction as Real)
                .restitution(config.contact.restitution as Real),
            rigid_body_blueprint: RigidBodyBuilder::dynamic().can_sleep(false),
            squeeze_empty_fixed_links: false,
            ..Default::default()
        };
        let mut urdf = UrdfRobot::from_robot(&model.robot, options, Path::new("."));
        if !config.sim.joint_limits {
            for j in &mut urdf.joints {
                j.joint.limit_axes = JointAxesMask::empty();
            }
        }
        let mb_options = if config.contact.self_collision {
            UrdfMultibodyOptions::empty()
        } else {
            UrdfMultibodyOptions::DISABLE_SELF_CONTACTS
        };
        let urdf_joint_names: Vec<String> =
            urdf.joints.iter().map(|j| model.robot.joints[j.urdf_joint_index].name.clone()).collect();
        let handles = urdf.insert_using_multibody_joints(
            &mut world.bodies,
            &mut world.colliders,
            &mut world.multibody_joints,
            mb_options,
        );
        let bodies: Vec<RigidBodyHandle> = handles.links.iter().map(|l| l.body).collect();
        if bodies.len() != model.bodies.len() {
            return Err(TwinError::Model(format!(
                "physics has {} bodies, model {}",
                bodies.len(),
                model.bodies.len()
            )));
        }
        let multibody = world
            .multibody_joints
            .rigid_body_link(bodies[0])
            .map(|l| l.multibody)
            .ok_or_else(|| TwinError::Model("the robot did not become one multibody".into()))?;

        let find_actuator = |world: &PhysicsWorld, name: &str| -> Result<Actuator, TwinError> {
            let k = urdf_joint_names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| TwinError::Model(format!("actuated joint `{name}` is not in the model")))?;
            let jh = &handles.joints[k];
            let link = *world
                .multibody_joints
                .rigid_body_link(jh.link2)
                .ok_or_else(|| TwinError::Model(format!("joint `{name}` is not in the multibody")))?;
            let mb = world
                .multibody_joints
                .get_multibody(multibody)
                .ok_or_else(|| TwinError::Model("multibody vanished".into()))?;
            let l = mb.link(link.id).ok_or_else(|| TwinError::Model(format!("link of `{name}` missing")))?;
            if l.joint().ndofs() != 1 {
                return Err(TwinError::Model(format!("joint `{name}` has {} DoF, expected 1", l.joint().ndofs())));
            }
            Ok(Actuator {
                link_id: link.id,
                dof: l.assembly_id(),
                parent: jh.link1,
                child: jh.link2,
                axis_in_child: l.joint().data.local_frame2.rotation * Vector::X,
            })
        };
        let actuators = EXBODY2_JOINTS.iter().map(|n| find_actuator(&world, n)).collect::<Result<Vec<_>, _>>()?;
        let wrists = match config.model.wrists {
            WristMode::Welded => Vec::new(),
            WristMode::Pd => G1_WRIST_JOINTS.iter().map(|n| find_actuator(&world, n)).collect::<Result<Vec<_>, _>>()?,
        };
        let actuators: [Actuator; ACTION_DIM] = actuators
            .try_into()
            .map_err(|_| TwinError::Model("wrong number of actuators".into()))?;

        let mut feet = [Vec::new(), Vec::new()];
        for (side, foot) in config.contact.foot_links.iter().take(2).enumerate() {
            let (body, _) = model
                .frames
                .get(foot)
                .ok_or_else(|| TwinError::Model(format!("foot link `{foot}` missing")))?;
            feet[side] = handles.links[*body].colliders.iter().map(|c| c.handle).collect();
        }

        let wrist_hold = config.wrist_hold();
        let wrist_effort_nm = std::array::from_fn(|i| config.wrist_joints.get(G1_WRIST_JOINTS[i]).map_or(0.0, |j| j.effort_nm));
        let mut twin = Self {
            config,
            model,
            world,
            bodies,
            multibody,
            actuators,
            ground,
            feet,
            gains,
            wrists,
            wrist_cmd: wrist_hold.clone(),
            wrist_hold,
            wrist_effort_nm,
            effort_nm,
            default_pose,
            sim_time_secs: 0.0,
            physics_steps: 0,
            torque_sum: [0.0; ACTION_DIM],
            torque_samples: 0,
            last_torque: [0.0; ACTION_DIM],
        };
        twin.apply_joint_parameters();
        let pose = twin.default_pose;
        twin.set_joint_positions(&pose);
        Ok(twin)
    }

    /// True when the wrists are simulated (PD) rather than welded.
    pub fn has_wrists(&self) -> bool {
        !self.wrists.is_empty()
    }

    /// The wrists' PD command from now on (`None`: hold the config's default pose with its
    /// gains). Ignored when the wrists are welded.
    pub fn set_wrist_command(&mut self, cmd: Option<&WristCommand>) {
        if self.wrists.is_empty() {
            return;
        }
        let cmd = cmd.unwrap_or(&self.wrist_hold).clone();
        let kd_changed = cmd.kd != self.wrist_cmd.kd;
        self.wrist_cmd = cmd;
        if kd_changed {
            self.apply_joint_parameters();
        }
    }

    pub fn config(&self) -> &TwinConfig {
        &self.config
    }

    pub fn model(&self) -> &Arc<G1Model> {
        &self.model
    }

    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// Changes the PD gains (e.g. on a controller switch); takes effect at the next step.
    pub fn set_gains(&mut self, gains: Gains) {
        self.gains = gains;
        self.apply_joint_parameters();
    }

    fn apply_joint_parameters(&mut self) {
        let armature = self.config.armatures();
        let Some(mb) = self.world.multibody_joints.get_multibody_mut(self.multibody) else { return };
        // Rapier gives every angular DoF (the floating base's too) a small default damping;
        // the twin's damping is exactly the PD's kd plus the configured joint damping.
        mb.damping_mut().fill(0.0);
        for (i, a) in self.actuators.iter().enumerate() {
            mb.damping_mut()[a.dof] = (self.gains.kd[i] + self.config.sim.joint_damping) as Real;
            mb.armature_mut()[a.dof] = armature[i] as Real;
        }
        for (i, a) in self.wrists.iter().enumerate() {
            mb.damping_mut()[a.dof] = (self.wrist_cmd.kd[i] + self.config.sim.joint_damping) as Real;
            let arm = self.config.wrist_joints.get(G1_WRIST_JOINTS[i]).and_then(|j| j.armature);
            mb.armature_mut()[a.dof] = arm.unwrap_or(self.config.sim.armature) as Real;
        }
    }

    /// Teleports the joints (velocities zeroed), keeping the base where it is.
    fn set_joint_positions(&mut self, q: &[f64; ACTION_DIM]) {
        let Some(mb) = self.world.multibody_joints.get_multibody_mut(self.multibody) else { return };
        let mut disp = vec![0.0 as Real; mb.ndofs()];
        for (i, a) in self.actuators.iter().enumerate() {
            if let Some(link) = mb.link(a.link_id) {
                disp[a.dof] = q[i] as Real - link.joint().coords()[3];
            }
        }
        for (i, a) in self.wrists.iter().enumerate() {
            if let Some(link) = mb.link(a.link_id) {
                disp[a.dof] = self.wrist_cmd.targets_rad[i] as Real - link.joint().coords()[3];
            }
        }
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, false);
    }

    /// Back to the default pose at the spawn height, at rest. Rebuilds the physics world so a
    /// reset leaves no solver state behind (warm starts, contacts): replays stay exact.
    pub fn reset(&mut self) -> Result<(), TwinError> {
        let fresh = Self::new(Arc::clone(&self.model), self.config.clone())?;
        self.reset_to(&fresh);
        Ok(())
    }

    /// [`Self::reset`] from a twin built before (fresh from [`Self::new`] with the same model
    /// and config, never stepped): a copy instead of a rebuild, the same state bit for bit,
    /// so a loop can prepare its resets outside its ticks. The gains stay.
    pub fn reset_to(&mut self, fresh: &Twin) {
        let gains = self.gains.clone();
        *self = fresh.clone();
        self.set_gains(gains);
    }

    /// Runs one control period (`decimation` physics steps) of PD towards `targets_rad`.
    pub fn step(&mut self, targets_rad: &[f64; ACTION_DIM]) {
        self.torque_sum = [0.0; ACTION_DIM];
        self.torque_samples = 0;
        for _ in 0..self.config.sim.decimation {
            self.physics_step(targets_rad);
        }
        let n = f64::from(self.torque_samples.max(1));
        self.last_torque = self.torque_sum.map(|t| t / n);
    }

    fn physics_step(&mut self, targets_rad: &[f64; ACTION_DIM]) {
        let (q, qd) = self.joint_state();
        for &h in &self.bodies {
            if let Some(rb) = self.world.bodies.get_mut(h) {
                rb.reset_torques(false);
            }
        }
        for (i, a) in self.actuators.iter().enumerate() {
            let target = if targets_rad[i].is_finite() { targets_rad[i] } else { q[i] };
            let (kp, kd, cap) = (self.gains.kp[i], self.gains.kd[i], self.effort_nm[i]);
            self.torque_sum[i] += apply_pd(&mut self.world.bodies, a, target, q[i], qd[i], kp, kd, cap);
        }
        if !self.wrists.is_empty() {
            let (wq, wqd) = self.wrist_joint_state();
            for (i, a) in self.wrists.iter().enumerate() {
                let c = &self.wrist_cmd;
                let target = if c.targets_rad[i].is_finite() { c.targets_rad[i] } else { wq[i] };
                apply_pd(&mut self.world.bodies, a, target, wq[i], wqd[i], c.kp[i], c.kd[i], self.wrist_effort_nm[i]);
            }
        }
        self.torque_samples += 1;
        self.world.step();
        self.physics_steps += 1;
        self.sim_time_secs += self.config.sim.dt_secs;
    }

    /// Joint positions and velocities, ExBody2 order.
    pub fn joint_state(&self) -> ([f64; ACTION_DIM], [f64; ACTION_DIM]) {
        self.actuator_state(&self.actuators)
    }

    /// Wrist positions and velocities ([`G1_WRIST_JOINTS`] order; zeros when welded).
    pub fn wrist_joint_state(&self) -> ([f64; NUM_WRISTS], [f64; NUM_WRISTS]) {
        self.actuator_state(&self.wrists)
    }

    fn actuator_state<const N: usize>(&self, actuators: &[Actuator]) -> ([f64; N], [f64; N]) {
        let mut q = [0.0; N];
        let mut qd = [0.0; N];
        if let Some(mb) = self.world.multibody_joints.get_multibody(self.multibody) {
            for (i, a) in actuators.iter().enumerate().take(N) {
                if let Some(link) = mb.link(a.link_id) {
                    q[i] = f64::from(link.joint().coords()[3]);
                    qd[i] = f64::from(mb.generalized_velocity()[a.dof]);
                }
            }
        }
        (q, qd)
    }

    fn foot_in_contact(&self, side: usize) -> bool {
        self.feet[side].iter().any(|&c| {
            self.world
                .narrow_phase
                .contact_pair(c, self.ground)
                .is_some_and(|p| p.has_any_active_contact())
        })
    }

    /// The base pose as an f64 isometry.
    pub fn world_from_base(&self) -> Isometry3<f64> {
        self.body_pose(0)
    }

    fn body_pose(&self, body: usize) -> Isometry3<f64> {
        let Some(rb) = self.bodies.get(body).and_then(|h| self.world.bodies.get(*h)) else {
            return Isometry3::identity();
        };
        let p = rb.position();
        let t = p.translation;
        let r = p.rotation;
        Isometry3::from_parts(
            Translation3::new(f64::from(t.x), f64::from(t.y), f64::from(t.z)),
            UnitQuaternion::new_normalize(Quaternion::new(
                f64::from(r.w),
                f64::from(r.x),
                f64::from(r.y),
                f64::from(r.z),
            )),
        )
    }

    /// World poses of every simulated body, in model order (for drawing).
    pub fn body_poses(&self) -> Vec<Isometry3<f64>> {
        (0..self.bodies.len()).map(|i| self.body_pose(i)).collect()
    }

    pub fn sim_time_secs(&self) -> f64 {
        self.sim_time_secs
    }

    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }

    pub fn default_pose(&self) -> &[f64; ACTION_DIM] {
        &self.default_pose
    }

    /// Reads every sensor.
    pub fn sensors(&self) -> Sensors {
        let base = self.world_from_base();
        let (lin, ang) = self
            .bodies
            .first()
            .and_then(|h| self.world.bodies.get(*h))
            .map_or(([0.0; 3], [0.0; 3]), |rb| (v3(rb.linvel()), v3(rb.angvel())));
        let ang_body = base.rotation.inverse() * Vector3::from(ang);
        let (jq, jqd) = self.joint_state();
        let q = base.rotation.quaternion();
        Sensors::from_state(
            &RawState {
                sim_time_secs: self.sim_time_secs,
                base_pos_m: [base.translation.x, base.translation.y, base.translation.z],
                base_quat_wxyz: [q.w, q.i, q.j, q.k],
                base_lin_vel_world_mps: lin,
                base_ang_vel_body_radps: [ang_body.x, ang_body.y, ang_body.z],
                joint_pos_rad: jq,
                joint_vel_radps: jqd,
                joint_torque_nm: self.last_torque,
                foot_contact: [self.foot_in_contact(0), self.foot_in_contact(1)],
                wrists: self.has_wrists().then(|| {
                    let (pos_rad, vel_radps) = self.wrist_joint_state();
                    WristState { pos_rad, vel_radps }
                }),
            },
            &self.config,
        )
    }
}


/// Explicit PD with a torque cap on one joint; returns the PD torque. The damping part is
/// integrated implicitly by the multibody (its damping vector holds kd), so the explicit
/// torque adds kd·qd back: the net torque is the capped PD torque, and stiff damping stays
/// stable.
#[allow(clippy::too_many_arguments)]
fn apply_pd(bodies: &mut RigidBodySet, a: &Actuator, target: f64, q: f64, qd: f64, kp: f64, kd: f64, cap: f64) -> f64 {
    let tau = (kp * (target - q) - kd * qd).clamp(-cap, cap);
    let explicit = (tau + kd * qd) as Real;
    let Some(axis) = bodies.get(a.child).map(|rb| *rb.rotation() * a.axis_in_child) else { return tau };
    if let Some(rb) = bodies.get_mut(a.child) {
        rb.add_torque(axis * explicit, false);
    }
    if let Some(rb) = bodies.get_mut(a.parent) {
        rb.add_torque(-axis * explicit, false);
    }
    tau
}
