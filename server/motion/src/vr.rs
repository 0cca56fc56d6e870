//! VR frames ([`VrPoseFrame`]: a headset and two controllers in a WebXR `local-floor` space)
//! turned into human pose frames ([`HumanPoseFrame`], SMPL-24, Z up), which the live
//! retargeter ([`crate::live_pose::LivePose`]) then takes like a camera's: one path from a
//! human pose to the robot for every live source.
//!
//! Three tracked points do not fix a body; the rest is filled in by a small model of a person
//! standing, written here (no library fills an SMPL skeleton from three poses):
//! - **Scale**: the wearer's eye height over the neutral SMPL body's ([`REST_EYE_HEIGHT_M`]),
//!   the median of the first [`VrConfig::calibration_frames`] frames (stand up straight when
//!   the session starts), clamped to [0.75, 1.25].
//! - **Torso**: faces where the head faces (yaw low-passed with [`VrConfig::yaw_time_constant_secs`],
//!   so glancing sideways turns the body slowly). A head lower than the standing eye height
//!   bends the torso forward about the hips (a person bowing to reach), up to
//!   [`VrConfig::max_lean_rad`]; the pelvis sits under the head by the bent torso's length.
//! - **Arms**: each wrist is at its controller's grip (a little behind the palm); the elbow
//!   comes from two-bone IK with the scaled SMPL upper-arm and forearm lengths, bent down,
//!   out and back like a relaxed arm. A hand beyond reach is pulled in along the shoulder-hand
//!   line. An untracked controller holds its last pose relative to the body for
//!   [`VrConfig::hand_hold_secs`], then the arm hangs.
//! - **Root velocity** is the paper's decoupled velocity target, from the sticks: the left
//!   stick moves the whole body in its heading frame (forward, back, sideways), the right
//!   stick's x turns it about the head. The motion integrates into an offset (a planar
//!   isometry) applied to every joint, so the reference's root moves at the stick's speed
//!   while the wearer stands still.
//! - **Legs**: the headset does not see them. Standing, they are the SMPL rest legs under the
//!   pelvis. While the sticks ask for motion they step: a procedural gait
//!   ([`VrConfig::gait_hz`] cycles a second, [`VrConfig::gait_duty`] of each in stance, feet
//!   swept along the commanded direction by exactly the distance the root moves during
//!   stance, so a stance foot does not slide; knees by two-bone IK, bent forward). A general
//!   tracker does not walk from a standing reference whose root slides (TWIST2 does not: it
//!   leans and stays, measured when this was written), so the reference has to step. The
//!   amplitude ramps over [`VrConfig::gait_ramp_secs`] at starts and stops.

use exbody_schema::{HUMAN_POSE_JOINTS, HumanPoseFrame, VrPoseFrame, XrPose};
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::import::smpl::SMPL_NEUTRAL_REST_M;
use crate::rot::{world_from_webxr, world_from_y_up};

/// Ankle joint above the sole, metres (the neutral SMPL body).
const REST_ANKLE_HEIGHT_M: f64 = 0.08;
/// The SMPL head joint from the eyes, in the head's frame (x forward, z up), metres.
const HEAD_JOINT_FROM_EYES_M: [f64; 3] = [-0.09, 0.0, -0.07];
/// The wrist joint behind a controller's grip origin (the palm), metres.
const WRIST_BEHIND_GRIP_M: f64 = 0.06;
/// Eye height of the neutral SMPL body standing: head joint plus [`HEAD_JOINT_FROM_EYES_M`].
pub const REST_EYE_HEIGHT_M: f64 =
    SMPL_NEUTRAL_REST_M[15][1] - SMPL_NEUTRAL_REST_M[7][1] + REST_ANKLE_HEIGHT_M - HEAD_JOINT_FROM_EYES_M[2];

/// SMPL-24 indices.
mod j {
    pub const PELVIS: usize = 0;
    pub const HIPS: [usize; 2] = [1, 2];
    pub const TORSO: [usize; 9] = [3, 6, 9, 12, 13, 14, 15, 16, 17];
    pub const HEAD: usize = 15;
    /// Hip, knee, ankle, foot of the left (0) and right (1) leg.
    pub const LEG_CHAINS: [[usize; 4]; 2] = [[1, 4, 7, 10], [2, 5, 8, 11]];
    /// Shoulder, elbow, wrist, hand of the left (0) and right (1) arm.
    pub const ARMS: [[usize; 4]; 2] = [[16, 18, 20, 22], [17, 19, 21, 23]];
}

/// How VR frames become a body.
#[derive(Debug, Clone, PartialEq)]
pub struct VrConfig {
    /// Left stick full forward, m/s.
    pub max_forward_mps: f64,
    pub max_backward_mps: f64,
    pub max_lateral_mps: f64,
    /// Right stick full sideways, rad/s.
    pub max_turn_radps: f64,
    /// Stick deflections below this are zero (the rest is rescaled to 0..1).
    pub stick_deadzone: f64,
    pub yaw_time_constant_secs: f64,
    pub max_lean_rad: f64,
    pub hand_hold_secs: f64,
    pub calibration_frames: usize,
    /// Longest step between two frames' stamps that the sticks integrate over (a pause in the
    /// stream is not a jump of the body), seconds.
    pub max_dt_secs: f64,
    /// Gait cycles (two steps) a second while walking.
    pub gait_hz: f64,
    /// Part of a cycle each foot is on the ground.
    pub gait_duty: f64,
    /// Swing foot clearance for the neutral body, metres (scaled with the wearer).
    pub step_height_m: f64,
    pub gait_ramp_secs: f64,
}

impl Default for VrConfig {
    fn default() -> Self {
        Self {
            max_forward_mps: 0.6,
            max_backward_mps: 0.3,
            max_lateral_mps: 0.3,
            max_turn_radps: 0.8,
            stick_deadzone: 0.15,
            yaw_time_constant_secs: 0.3,
            max_lean_rad: 0.7,
            hand_hold_secs: 1.0,
            calibration_frames: 15,
            max_dt_secs: 0.1,
            gait_hz: 0.9,
            gait_duty: 0.6,
            step_height_m: 0.08,
            gait_ramp_secs: 0.3,
        }
    }
}

/// The last tracked wrist and hand of one side, in the body's frame (pelvis origin, heading).
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeldHand {
    wrist: Vector3<f64>,
    hand: Vector3<f64>,
    stamp_secs: f64,
}

/// One VR source's body state.
#[derive(Debug, Clone)]
pub struct VrBody {
    config: VrConfig,
    calibration: Vec<f64>,
    scale: Option<f64>,
    body_yaw: Option<f64>,
    /// Stick locomotion: every point `p` becomes `Rz(offset_yaw) p + offset_xy`.
    offset_yaw: f64,
    offset_xy: Vector2<f64>,
    last_stamp: Option<f64>,
    held: [Option<HeldHand>; 2],
    /// The velocity the sticks asked for at the last frame: heading-frame (vx, vy) and wz.
    last_command: [f64; 3],
    /// Gait phase (cycles, 0..1) and amplitude (0: standing, 1: full steps).
    gait_phase: f64,
    gait_amp: f64,
}

fn rest_body(joint: usize) -> Vector3<f64> {
    world_from_y_up() * (Vector3::from(SMPL_NEUTRAL_REST_M[joint]) - Vector3::from(SMPL_NEUTRAL_REST_M[j::PELVIS]))
}

fn rest_length(a: usize, b: usize) -> f64 {
    (Vector3::from(SMPL_NEUTRAL_REST_M[a]) - Vector3::from(SMPL_NEUTRAL_REST_M[b])).norm()
}

fn yaw_of(v: &Vector3<f64>) -> f64 {
    v.y.atan2(v.x)
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn rz(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// A WebXR pose in the world frame: position, and the device's forward (its −Z) and up axes.
fn world_pose(p: &XrPose) -> (Vector3<f64>, UnitQuaternion<f64>) {
    let frame = world_from_webxr();
    let [w, x, y, z] = p.quat_wxyz;
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    // The devices' axes are WebXR's own (forward −Z, up +Y), so the same change of frame
    // turns them into the world's convention (forward +X, up +Z).
    (frame * Vector3::from(p.pos_m), frame * q * frame.inverse())
}

/// Applies a stick deadzone and rescales the remainder to 0..1.
fn dead(v: f64, zone: f64) -> f64 {
    if v.abs() <= zone { 0.0 } else { v.signum() * (v.abs() - zone) / (1.0 - zone) }
}

/// Elbow of a two-bone chain from `shoulder` to `wrist` (upper arm `l1`, forearm `l2`), bent
/// towards `pole`; the wrist, pulled in when beyond reach.
fn two_bone(
    shoulder: Vector3<f64>,
    wrist: Vector3<f64>,
    l1: f64,
    l2: f64,
    pole: Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let mut d = wrist - shoulder;
    let reach = 0.999 * (l1 + l2);
    let min_reach = (l1 - l2).abs() + 1e-3;
    let mut len = d.norm();
    if len < 1e-6 {
        d = pole.normalize() * min_reach;
        len = min_reach;
    }
    let dir = d / len;
    let len = len.clamp(min_reach, reach);
    let wrist = shoulder + dir * len;
    let a = (l1 * l1 - l2 * l2 + len * len) / (2.0 * len);
    let r = (l1 * l1 - a * a).max(0.0).sqrt();
    let mut bend = pole - dir * pole.dot(&dir);
    if bend.norm() < 1e-6 {
        bend = dir.cross(&Vector3::z());
        if bend.norm() < 1e-6 {
            bend = Vector3::x();
        }
    }
    (shoulder + dir * a + bend.normalize() * r, wrist)
}

impl VrBody {
    pub fn new(config: VrConfig) -> Self {
        Self {
            config,
            calibration: Vec::new(),
            scale: None,
            body_yaw: None,
            offset_yaw: 0.0,
            offset_xy: Vector2::zeros(),
            last_stamp: None,
            held: [None; 2],
            last_command: [0.0; 3],
            gait_phase: 0.0,
            gait_amp: 0.0,
        }
    }

    /// Gait amplitude now (0: standing, 1: full steps).
    pub fn gait_amplitude(&self) -> f64 {
        self.gait_amp
    }

    /// The wearer's size over the neutral SMPL body's (1 until calibrated).
    pub fn scale(&self) -> f64 {
        self.scale.unwrap_or(1.0)
    }

    /// What the sticks asked for at the last frame: (vx, vy) in the heading frame, m/s, and
    /// the turn rate, rad/s.
    pub fn stick_command(&self) -> [f64; 3] {
        self.last_command
    }

    /// Stick locomotion so far: offset yaw (rad) and translation (m).
    pub fn offset(&self) -> (f64, [f64; 2]) {
        (self.offset_yaw, [self.offset_xy.x, self.offset_xy.y])
    }

    fn update_scale(&mut self, eye_height_m: f64) -> f64 {
        if self.scale.is_none() {
            self.calibration.push(eye_height_m);
            let mut v = self.calibration.clone();
            let s = (crate::retarget::human::median_in_place(&mut v) / REST_EYE_HEIGHT_M).clamp(0.75, 1.25);
            if self.calibration.len() >= self.config.calibration_frames.max(1) {
                self.scale = Some(s);
            }
            return s;
        }
        self.scale()
    }

    /// The human pose for one VR frame (validated by the schema beforehand).
    pub fn push(&mut self, f: &VrPoseFrame) -> HumanPoseFrame {
        let cfg = self.config.clone();
        let dt = match self.last_stamp {
            Some(t) => (f.capture_stamp_secs - t).clamp(0.0, cfg.max_dt_secs),
            None => 0.0,
        };
        self.last_stamp = Some(f.capture_stamp_secs);

        let (eyes, head_rot) = world_pose(&f.head);
        let s = self.update_scale(eyes.z);
        let head_joint = eyes + head_rot * Vector3::from(HEAD_JOINT_FROM_EYES_M);

        // Torso heading: the head's, low-passed.
        let forward = head_rot * Vector3::x();
        let facing = if forward.xy().norm() > 0.3 { forward } else { head_rot * Vector3::z() * -forward.z.signum() };
        let head_yaw = yaw_of(&facing);
        let yaw = match self.body_yaw {
            None => head_yaw,
            Some(y) => {
                let k = 1.0 - (-dt / cfg.yaw_time_constant_secs.max(1e-3)).exp();
                wrap(y + wrap(head_yaw - y) * k)
            }
        };
        self.body_yaw = Some(yaw);

        // Bow: a head lower than standing bends the torso about the hips.
        let standing_eyes = s * REST_EYE_HEIGHT_M;
        let pelvis_height = s * (SMPL_NEUTRAL_REST_M[j::PELVIS][1] - SMPL_NEUTRAL_REST_M[7][1] + REST_ANKLE_HEIGHT_M);
        let torso_len = standing_eyes - pelvis_height;
        let drop = (standing_eyes - eyes.z).max(0.0);
        let lean = ((torso_len - drop) / torso_len).clamp(cfg.max_lean_rad.cos(), 1.0).acos();
        let heading = rz(yaw);
        let torso = heading * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), lean);

        let mut p = [Vector3::zeros(); HUMAN_POSE_JOINTS];
        let pelvis = head_joint - torso * (s * rest_body(j::HEAD));
        p[j::PELVIS] = pelvis;
        for joint in j::TORSO {
            p[joint] = pelvis + torso * (s * rest_body(joint));
        }
        for joint in j::HIPS {
            p[joint] = pelvis + heading * (s * rest_body(joint));
        }

        let hands = [&f.left_hand, &f.right_hand];
        let lateral = heading * Vector3::y();
        let back = heading * -Vector3::x();
        for side in 0..2 {
            let [sh, el, wr, ha] = j::ARMS[side];
            let l1 = s * rest_length(sh, el);
            let l2 = s * rest_length(el, wr);
            let hand_len = s * rest_length(wr, ha);
            let shoulder = p[sh];
            let outward = if side == 0 { lateral } else { -lateral };
            let tracked = hands[side].as_ref().map(|h| {
                let (grip, rot) = world_pose(h);
                let fwd = rot * Vector3::x();
                let wrist = grip - fwd * WRIST_BEHIND_GRIP_M;
                (wrist, wrist + fwd * hand_len)
            });
            let (wrist, hand) = match tracked {
                Some((w, h)) => {
                    let to_body = heading.inverse();
                    self.held[side] = Some(HeldHand {
                        wrist: to_body * (w - pelvis),
                        hand: to_body * (h - pelvis),
                        stamp_secs: f.capture_stamp_secs,
                    });
                    (w, h)
                }
                None => match self.held[side] {
                    Some(held) if f.capture_stamp_secs - held.stamp_secs <= cfg.hand_hold_secs => {
                        (pelvis + heading * held.wrist, pelvis + heading * held.hand)
                    }
                    _ => {
                        let wrist = shoulder - Vector3::z() * 0.97 * (l1 + l2) + outward * 0.05 - back * 0.03;
                        (wrist, wrist - Vector3::z() * hand_len)
                    }
                },
            };
            let pole = -Vector3::z() + outward * 0.4 + back * 0.3;
            let (elbow, wrist_reached) = two_bone(shoulder, wrist, l1, l2, pole);
            p[el] = elbow;
            p[wr] = wrist_reached;
            p[ha] = hand + (wrist_reached - wrist);
        }

        // Stick locomotion.
        let fwd = -dead(f.left_stick[1], cfg.stick_deadzone);
        let vx = fwd * if fwd >= 0.0 { cfg.max_forward_mps } else { cfg.max_backward_mps };
        let vy = -dead(f.left_stick[0], cfg.stick_deadzone) * cfg.max_lateral_mps;
        let wz = -dead(f.right_stick[0], cfg.stick_deadzone) * cfg.max_turn_radps;
        self.last_command = [vx, vy, wz];
        self.step_legs(&mut p, heading, s, [vx, vy, wz], dt);
        // Turning about the head (where it is now, after the offset so far).
        let turn = wz * dt;
        if turn != 0.0 {
            let c = self.offset_xy + rotate2(self.offset_yaw, head_joint.xy());
            self.offset_xy = c + rotate2(turn, self.offset_xy - c);
            self.offset_yaw = wrap(self.offset_yaw + turn);
        }
        self.offset_xy += rotate2(self.offset_yaw + yaw, Vector2::new(vx, vy)) * dt;
        let offset = rz(self.offset_yaw);
        let shift = Vector3::new(self.offset_xy.x, self.offset_xy.y, 0.0);
        for q in &mut p {
            *q = offset * *q + shift;
        }

        let root = p[j::PELVIS];
        let joints_m = p.iter().flat_map(|q| (q - root).as_slice().to_vec()).collect();
        let confidence = vec![1.0; HUMAN_POSE_JOINTS];
        HumanPoseFrame {
            source: f.source.clone(),
            seq: f.seq,
            capture_stamp_secs: f.capture_stamp_secs,
            label: f.label.clone(),
            root_pos_m: root.into(),
            joints_m,
            joint_rot_wxyz: None,
            confidence: Some(confidence),
            camera_frame: false,
        }
    }
}

impl VrBody {
    /// Places knees, ankles and feet: the rest stance under the hips, stepping while the
    /// sticks ask for motion (`command`: heading-frame vx, vy and wz).
    fn step_legs(&mut self, p: &mut [Vector3<f64>; HUMAN_POSE_JOINTS], heading: UnitQuaternion<f64>, s: f64, command: [f64; 3], dt: f64) {
        let cfg = &self.config;
        let v = Vector2::new(command[0], command[1]);
        let speed = v.norm();
        let target = (speed / 0.15).max(command[2].abs() / 0.4).min(1.0);
        let rate = dt / cfg.gait_ramp_secs.max(1e-3);
        self.gait_amp += (target - self.gait_amp).clamp(-rate, rate);
        if self.gait_amp > 1e-3 {
            self.gait_phase = (self.gait_phase + cfg.gait_hz * dt).rem_euclid(1.0);
        }
        let amp = self.gait_amp;
        let dir = if speed > 1e-6 { v / speed } else { Vector2::x() };
        // The stance foot moves back under the body at the body's speed: its sweep in one
        // stance is the distance the root covers meanwhile.
        let sweep = speed * cfg.gait_duty / cfg.gait_hz;
        let ground_ankle = s * REST_ANKLE_HEIGHT_M;
        // A foot ahead of or behind the hip needs a lower hip: the body sinks while it walks
        // (and bends the knees a little more), so both stance ends are within reach.
        let legs_m = s * (SMPL_NEUTRAL_REST_M[1][1] - SMPL_NEUTRAL_REST_M[7][1]);
        let half = 0.5 * amp * sweep;
        let drop = amp * 0.03 * s + (legs_m - (legs_m * legs_m - half * half).max(0.0).sqrt());
        if drop > 0.0 {
            for (i, q) in p.iter_mut().enumerate() {
                if !j::LEG_CHAINS.iter().any(|c| c[1..].contains(&i)) {
                    q.z -= drop;
                }
            }
        }
        for (side, [hip, knee, ankle, foot]) in j::LEG_CHAINS.into_iter().enumerate() {
            let phase = (self.gait_phase + 0.5 * side as f64).rem_euclid(1.0);
            let (along, lift) = if phase < cfg.gait_duty {
                (0.5 - phase / cfg.gait_duty, 0.0)
            } else {
                let w = (phase - cfg.gait_duty) / (1.0 - cfg.gait_duty);
                (-0.5 + 0.5 * (1.0 - (std::f64::consts::PI * w).cos()), (std::f64::consts::PI * w).sin())
            };
            let rest = s * rest_body(ankle);
            let step = dir * (amp * sweep * along);
            let local = Vector3::new(rest.x + step.x, rest.y + step.y, 0.0);
            let mut a = p[j::PELVIS] + heading * local;
            a.z = ground_ankle + amp * lift * s * cfg.step_height_m;
            let thigh = s * rest_length(hip, knee);
            let shank = s * rest_length(knee, ankle);
            let (k, a) = two_bone(p[hip], a, thigh, shank, heading * Vector3::x());
            p[knee] = k;
            p[ankle] = a;
            p[foot] = a + heading * (s * (rest_body(foot) - rest_body(ankle)));
        }
    }
}

fn rotate2(yaw: f64, v: Vector2<f64>) -> Vector2<f64> {
    let (s, c) = yaw.sin_cos();
    Vector2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A WebXR pose from a world position and yaw (the device level, facing `yaw`).
    fn xr(pos_world: [f64; 3], yaw: f64) -> XrPose {
        let frame = world_from_webxr();
        let p = frame.inverse() * Vector3::from(pos_world);
        let q = frame.inverse() * rz(yaw) * frame;
        XrPose { pos_m: p.into(), quat_wxyz: [q.w, q.i, q.j, q.k] }
    }

    fn frame(t: f64, head: [f64; 3], right: Option<[f64; 3]>, stick: [f64; 2]) -> VrPoseFrame {
        VrPoseFrame {
            source: "quest".into(),
            seq: (t * 72.0) as u64,
            capture_stamp_secs: 100.0 + t,
            label: None,
            head: xr(head, 0.0),
            left_hand: Some(xr([0.25, 0.2, 1.0], 0.0)),
            right_hand: right.map(|r| xr(r, 0.0)),
            left_stick: stick,
            right_stick: [0.0, 0.0],
        }
    }

    fn joint(h: &HumanPoseFrame, i: usize) -> Vector3<f64> {
        Vector3::from(h.root_pos_m) + Vector3::new(h.joints_m[3 * i], h.joints_m[3 * i + 1], h.joints_m[3 * i + 2])
    }

    #[test]
    fn webxr_axes_map_to_the_world() {
        // WebXR forward (−Z) is world +X, its right (+X) world −Y, its up (+Y) world +Z.
        let f = world_from_webxr();
        assert!((f * Vector3::new(0.0, 0.0, -1.0) - Vector3::x()).norm() < 1e-12);
        assert!((f * Vector3::x() + Vector3::y()).norm() < 1e-12);
        assert!((f * Vector3::y() - Vector3::z()).norm() < 1e-12);
        let (pos, rot) = world_pose(&xr([1.0, 2.0, 1.5], 0.5));
        assert!((pos - Vector3::new(1.0, 2.0, 1.5)).norm() < 1e-12);
        assert!((yaw_of(&(rot * Vector3::x())) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_standing_wearer_is_an_upright_body_of_their_size() {
        let mut body = VrBody::new(VrConfig::default());
        let eye = 1.75;
        let mut h = None;
        for i in 0..20 {
            h = Some(body.push(&frame(i as f64 / 72.0, [0.0, 0.0, eye], Some([0.3, -0.2, 1.25]), [0.0, 0.0])));
        }
        let h = h.unwrap();
        h.clone().validate_ok();
        assert!((body.scale() - eye / REST_EYE_HEIGHT_M).abs() < 1e-9, "scale {}", body.scale());
        // Upright: the neck above the pelvis, the head joint behind and below the eyes.
        let (pelvis, neck) = (joint(&h, 0), joint(&h, 12));
        assert!((neck - pelvis).xy().norm() < 0.08, "neck over pelvis: {:?}", neck - pelvis);
        let head = joint(&h, 15);
        assert!(head.z < eye && head.x < 0.0, "head joint {head:?}");
        // The right wrist is at the controller, less the palm offset, and the elbow is bent
        // below the shoulder-wrist line with the SMPL arm lengths (scaled).
        let wrist = joint(&h, 21);
        assert!((wrist - Vector3::new(0.3 - WRIST_BEHIND_GRIP_M, -0.2, 1.25)).norm() < 1e-9, "{wrist:?}");
        let (sh, el) = (joint(&h, 17), joint(&h, 19));
        let s = body.scale();
        assert!(((el - sh).norm() - s * rest_length(17, 19)).abs() < 1e-9);
        assert!(((wrist - el).norm() - s * rest_length(19, 21)).abs() < 1e-9);
        let mid = sh + (wrist - sh) * ((el - sh).dot(&(wrist - sh)) / (wrist - sh).norm_squared());
        assert!(el.z < mid.z, "elbow below the shoulder-wrist line");
        // Standing legs: the ankles under the hips at the ankle height, nearly straight.
        for [hip, _, ankle, _] in j::LEG_CHAINS {
            let (hp, an) = (joint(&h, hip), joint(&h, ankle));
            assert!((hp - an).xy().norm() < 0.06 && (an.z - s * REST_ANKLE_HEIGHT_M).abs() < 0.03, "hip {hp:?} ankle {an:?}");
        }
        assert_eq!(body.gait_amplitude(), 0.0);
    }

    trait ValidateOk {
        fn validate_ok(self);
    }
    impl ValidateOk for HumanPoseFrame {
        fn validate_ok(self) {
            use exbody_schema::Message;
            self.validate().expect("a valid human pose frame");
        }
    }

    #[test]
    fn a_hand_out_of_reach_is_pulled_in_and_a_lost_one_is_held_then_hangs() {
        let mut body = VrBody::new(VrConfig { calibration_frames: 1, ..VrConfig::default() });
        let far = [2.0, -0.2, 1.4];
        let h = body.push(&frame(0.0, [0.0, 0.0, 1.6], Some(far), [0.0, 0.0]));
        let (sh, wr) = (joint(&h, 17), joint(&h, 21));
        let reach = body.scale() * (rest_length(17, 19) + rest_length(19, 21));
        assert!((wr - sh).norm() <= reach + 1e-9 && (wr - sh).norm() > 0.99 * reach);
        let held = body.push(&frame(0.5, [0.0, 0.0, 1.6], None, [0.0, 0.0]));
        assert!((joint(&held, 21) - wr).norm() < 1e-9, "held for hand_hold_secs");
        let hung = body.push(&frame(2.0, [0.0, 0.0, 1.6], None, [0.0, 0.0]));
        assert!(joint(&hung, 21).z < joint(&hung, 17).z - 0.4, "the arm hangs");
    }

    #[test]
    fn the_legs_step_while_the_stick_pushes_and_a_stance_foot_does_not_slide() {
        let cfg = VrConfig::default();
        let mut body = VrBody::new(cfg.clone());
        let head = [0.0, 0.0, 1.6];
        let rate = 100.0;
        let mut frames = Vec::new();
        for i in 0..400 {
            let stick = if (50..300).contains(&i) { [0.0, -1.0] } else { [0.0, 0.0] };
            frames.push(body.push(&frame(i as f64 / rate, head, None, stick)));
            if i == 250 {
                assert!((body.gait_amplitude() - 1.0).abs() < 1e-9);
            }
        }
        assert!(body.gait_amplitude() < 1e-9, "standing again after the stick is released");
        // Feet leave the ground while walking (both of them), and are on it when standing.
        for side in 0..2 {
            let ankle = j::LEG_CHAINS[side][2];
            let zs: Vec<f64> = frames[100..300].iter().map(|h| joint(h, ankle).z).collect();
            let ground = body.scale() * REST_ANKLE_HEIGHT_M;
            let top = zs.iter().cloned().fold(f64::MIN, f64::max);
            assert!(top - ground > 0.05, "side {side} lifts: {top}");
            assert!((joint(&frames[399], ankle).z - ground).abs() < 1e-6);
            // Stance: the ankle on the ground stays put while the root moves at 0.6 m/s
            // (6 mm a frame at 100 Hz).
            let mut stance = 0;
            for w in frames[150..300].windows(2) {
                let (a, b) = (joint(&w[0], ankle), joint(&w[1], ankle));
                if (a.z - ground).abs() < 1e-9 && (b.z - ground).abs() < 1e-9 {
                    stance += 1;
                    assert!((b - a).xy().norm() < 1e-6, "a stance foot slid {:.4} m", (b - a).xy().norm());
                }
            }
            assert!(stance > 60, "side {side}: {stance} stance frames of 150");
        }
        // The body moved forward at the stick's speed.
        let moved = joint(&frames[299], 0).x - joint(&frames[50], 0).x;
        assert!((moved - 2.49 * cfg.max_forward_mps).abs() < 0.02, "moved {moved}");
    }

    #[test]
    fn a_lower_head_bends_the_torso_forward() {
        let mut body = VrBody::new(VrConfig { calibration_frames: 1, ..VrConfig::default() });
        let up = body.push(&frame(0.0, [0.0, 0.0, 1.6], None, [0.0, 0.0]));
        let bow = body.push(&frame(0.02, [0.3, 0.0, 1.3], None, [0.0, 0.0]));
        let lean = |h: &HumanPoseFrame| {
            let d = joint(h, 12) - joint(h, 0);
            d.x.atan2(d.z)
        };
        // Upright, the SMPL neck is a little behind the pelvis (its rest pose); bowing adds
        // the bend.
        assert!(lean(&up).abs() < 0.15 && lean(&bow) - lean(&up) > 0.6, "lean {} then {}", lean(&up), lean(&bow));
    }

    #[test]
    fn the_left_stick_moves_the_body_at_its_speed_and_the_right_stick_turns_it() {
        let cfg = VrConfig::default();
        let mut body = VrBody::new(cfg.clone());
        let head = [0.0, 0.0, 1.6];
        let first = body.push(&frame(0.0, head, None, [0.0, -1.0]));
        let mut last = first.clone();
        for i in 1..=100 {
            last = body.push(&frame(i as f64 / 50.0, head, None, [0.0, -1.0]));
        }
        let moved = joint(&last, 0) - joint(&first, 0);
        assert!((moved.x - 2.0 * cfg.max_forward_mps).abs() < 1e-6 && moved.y.abs() < 1e-9, "{moved:?}");
        assert_eq!(body.stick_command(), [cfg.max_forward_mps, 0.0, 0.0]);
        // A deflection inside the deadzone does nothing.
        let before = body.offset();
        body.push(&frame(2.02, head, None, [0.1, -0.1]));
        assert_eq!(body.offset(), before);
        // Turning: the body's facing turns, about the head (the pelvis stays near).
        let mut f = frame(2.04, head, None, [0.0, 0.0]);
        let start = joint(&body.push(&f), 0);
        for i in 0..50 {
            f = frame(2.06 + i as f64 / 50.0, head, None, [0.0, 0.0]);
            f.right_stick = [-1.0, 0.0];
            body.push(&f);
        }
        let (yaw, _) = body.offset();
        assert!((yaw - cfg.max_turn_radps).abs() < 0.03, "turned {yaw} rad in 1 s");
        let end = body.push(&frame(3.1, head, None, [0.0, 0.0]));
        assert!((joint(&end, 0) - start).norm() < 0.1, "turned about the head, not the origin");
        // A stream that pauses does not jump: the step is capped.
        let before = body.offset().1;
        body.push(&frame(10.0, head, None, [0.0, -1.0]));
        let after = body.offset().1;
        let step = ((after[0] - before[0]).powi(2) + (after[1] - before[1]).powi(2)).sqrt();
        assert!(step <= cfg.max_dt_secs * cfg.max_forward_mps + 1e-9, "step {step}");
    }
}
