//! Could the G1 do what a reference asks? A check of the reference alone, with no policy and
//! no simulator: the zero-moment point of the reference's own motion (the cart-table model on
//! the G1's link masses: ZMP = CoM_xy − z_CoM / g · CoM_xy″) against the support polygon of the
//! feet the reference has on the ground. A tracker cannot keep a reference whose ZMP leaves the
//! feet for long; one that falls on a reference whose ZMP stays inside has itself to blame.
//!
//! `exbody eval` puts the verdict beside every first fall (TRACKING.md, *Clips with falls*).
//! What it does not see: friction, torque and joint-speed limits, self-collision; and the
//! cart-table model ignores angular momentum (fast arm swings, spins), so a verdict on an
//! acrobatic clip is a hint.

use exbody_motion::player::ClipTrack;
use exbody_twin::{G1Model, Kinematics};
use nalgebra::{Isometry3, Point3, Vector2, Vector3};

use crate::viewer::model_q_with_wrists;

fn transform_of(pose: &Isometry3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    (pose * Point3::from(*v)).coords
}

const G: f64 = 9.81;
/// A ZMP this far outside the support (m) counts as outside.
pub const OUTSIDE_MARGIN_M: f64 = 0.03;
/// Outside for at least this long (s) in the window makes the reference unbalanced.
pub const OUTSIDE_SECS: f64 = 0.2;
/// The window before a fall that is judged (s).
pub const WINDOW_SECS: f64 = 1.0;
/// A foot is on the ground (when the track has no contact flags) below this sole height (m).
const CONTACT_HEIGHT_M: f64 = 0.03;

/// One frame of the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCheck {
    pub com_m: [f64; 3],
    pub zmp_m: [f64; 2],
    /// Signed distance of the ZMP to the support polygon's edge (m; positive inside); `None`
    /// when no foot is on the ground.
    pub margin_m: Option<f64>,
    pub root_height_m: f64,
    /// Angle between the root's up axis and the vertical (rad).
    pub root_tilt_rad: f64,
}

/// What the reference asked for in the second before a fall.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// The root goes below 0.45 m or tilts past 0.8 rad: lying, crawling, getting up.
    LeavesStanding,
    /// No foot on the ground for more than a third of the window (jumps, flight phases).
    Flight,
    /// The ZMP is more than [`OUTSIDE_MARGIN_M`] outside the feet for `secs` (≥ [`OUTSIDE_SECS`]).
    Unbalanced { worst_m: f64, secs: f64 },
    /// Inside the feet (or briefly out): the policy's fall.
    Balanced { worst_m: f64 },
}

impl Verdict {
    /// A table cell.
    pub fn describe(&self) -> String {
        match self {
            Verdict::LeavesStanding => "reference leaves standing (lies, crawls or gets up)".into(),
            Verdict::Flight => "reference in flight (feet off the ground)".into(),
            Verdict::Unbalanced { worst_m, secs } => {
                format!("reference unbalanced: ZMP up to {:.0} cm outside the feet for {secs:.2} s", worst_m * 100.0)
            }
            Verdict::Balanced { worst_m } if *worst_m > 0.0 => {
                format!("reference balanced (ZMP at most {:.0} cm out, briefly): the policy", worst_m * 100.0)
            }
            Verdict::Balanced { .. } => "reference balanced (ZMP inside the feet): the policy".into(),
        }
    }
}

/// The G1's masses and soles, for [`check_track`].
pub struct Bodies {
    /// Per body: mass (kg) and centre of mass in the body frame.
    mass: Vec<(f64, Vector3<f64>)>,
    /// Per foot: the body and its sole's four bottom corners in the body frame.
    soles: Vec<(usize, [Vector3<f64>; 4])>,
}

impl Bodies {
    pub fn of(model: &G1Model) -> anyhow::Result<Self> {
        let mut soles = Vec::new();
        for foot in ["left_ankle_roll_link", "right_ankle_roll_link"] {
            soles.push(
                model
                    .sole_corners(foot)
                    .ok_or_else(|| anyhow::anyhow!("`{foot}` has no sole box (foot_collider = \"box\" in the twin config)"))?,
            );
        }
        Ok(Self { mass: model.body_masses(), soles })
    }
}

/// Every frame of `track` checked (the track's contact flags when it has them, else a foot
/// whose sole is within 3 cm of the floor).
pub fn check_track(model: &G1Model, bodies: &Bodies, track: &ClipTrack) -> Vec<FrameCheck> {
    let n = track.joint_pos_rad.len();
    let mut kin = Kinematics::new(model);
    let mut com = Vec::with_capacity(n);
    let mut feet: Vec<Vec<Vector2<f64>>> = Vec::with_capacity(n);
    let mut tilt = Vec::with_capacity(n);
    for i in 0..n {
        let base = Isometry3::from_parts(Vector3::from(track.root_pos_m[i]).into(), track.root_rot[i]);
        let wrists = track.wrist_pos_rad.as_ref().map(|w| w[i].to_vec());
        kin.update(&base, &model_q_with_wrists(model, &track.joint_pos_rad[i], wrists.as_deref()));
        let poses = kin.body_poses();
        let (mut m, mut c) = (0.0, Vector3::zeros());
        for (pose, (mass, local)) in poses.iter().zip(&bodies.mass) {
            m += mass;
            c += *mass * transform_of(pose, local);
        }
        com.push(if m > 0.0 { c / m } else { Vector3::zeros() });
        let mut pts = Vec::new();
        for (side, (b, corners)) in bodies.soles.iter().enumerate() {
            let world: Vec<Vector3<f64>> = corners.iter().map(|k| transform_of(&poses[*b], k)).collect();
            let down = match &track.contacts {
                Some(c) => c[i][side],
                None => world.iter().map(|p| p.z).fold(f64::INFINITY, f64::min) < CONTACT_HEIGHT_M,
            };
            if down {
                pts.extend(world.iter().map(|p| Vector2::new(p.x, p.y)));
            }
        }
        feet.push(pts);
        let up = track.root_rot[i] * Vector3::z();
        tilt.push(up.z.clamp(-1.0, 1.0).acos());
    }
    let dt = 1.0 / track.fps;
    // CoM acceleration: central differences of a 5-frame moving average (the clips are at
    // 30-50 fps, their second differences are noisy).
    let smooth: Vec<Vector3<f64>> = (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(2), (i + 2).min(n.saturating_sub(1)));
            com[a..=b].iter().sum::<Vector3<f64>>() / (b - a + 1) as f64
        })
        .collect();
    (0..n)
        .map(|i| {
            let acc = if i > 0 && i + 1 < n { (smooth[i + 1] - 2.0 * smooth[i] + smooth[i - 1]) / (dt * dt) } else { Vector3::zeros() };
            let c = com[i];
            let zmp = Vector2::new(c.x - c.z / G * acc.x, c.y - c.z / G * acc.y);
            FrameCheck {
                com_m: [c.x, c.y, c.z],
                zmp_m: [zmp.x, zmp.y],
                margin_m: (!feet[i].is_empty()).then(|| polygon_margin(&hull(&feet[i]), &zmp)),
                root_height_m: track.root_pos_m[i][2],
                root_tilt_rad: tilt[i],
            }
        })
        .collect()
}

/// The verdict on the [`WINDOW_SECS`] before `fall_secs` (clip time).
pub fn verdict(checks: &[FrameCheck], fps: f64, fall_secs: f64) -> Verdict {
    let end = ((fall_secs * fps).round() as usize).min(checks.len());
    let start = end.saturating_sub((WINDOW_SECS * fps).round() as usize);
    let w = &checks[start..end.max(start)];
    if w.is_empty() {
        return Verdict::Balanced { worst_m: 0.0 };
    }
    if w.iter().any(|c| c.root_height_m < 0.45 || c.root_tilt_rad > 0.8) {
        return Verdict::LeavesStanding;
    }
    let airborne = w.iter().filter(|c| c.margin_m.is_none()).count();
    if airborne * 3 > w.len() {
        return Verdict::Flight;
    }
    let worst = w.iter().filter_map(|c| c.margin_m).map(|m| -m).fold(0.0_f64, f64::max);
    let outside = w.iter().filter(|c| c.margin_m.is_some_and(|m| m < -OUTSIDE_MARGIN_M)).count();
    let secs = outside as f64 / fps;
    if secs >= OUTSIDE_SECS { Verdict::Unbalanced { worst_m: worst, secs } } else { Verdict::Balanced { worst_m: worst } }
}

/// Convex hull (counter-clockwise, Andrew's monotone chain).
pub fn hull(points: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
    let mut p: Vec<Vector2<f64>> = points.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>| (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x);
    let mut lower: Vec<Vector2<f64>> = Vec::new();
    for q in &p {
        while lower.len() >= 2 && cross(&lower[lower.len() - 2], &lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(*q);
    }
    let mut upper: Vec<Vector2<f64>> = Vec::new();
    for q in p.iter().rev() {
        while upper.len() >= 2 && cross(&upper[upper.len() - 2], &upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(*q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Signed distance from `p` to the edge of the convex polygon `poly` (counter-clockwise):
/// positive inside.
pub fn polygon_margin(poly: &[Vector2<f64>], p: &Vector2<f64>) -> f64 {
    match poly.len() {
        0 => f64::NEG_INFINITY,
        1 => -(p - poly[0]).norm(),
        _ => {
            let mut inside = poly.len() >= 3;
            let mut nearest = f64::INFINITY;
            for i in 0..poly.len() {
                let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                let e = b - a;
                let t = ((p - a).dot(&e) / e.norm_squared().max(1e-18)).clamp(0.0, 1.0);
                nearest = nearest.min((a + e * t - p).norm());
                if e.x * (p.y - a.y) - e.y * (p.x - a.x) < 0.0 {
                    inside = false;
                }
            }
            if inside { nearest } else { -nearest }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Vec<Vector2<f64>> {
        hull(&[Vector2::new(0.0, 0.0), Vector2::new(1.0, 0.0), Vector2::new(1.0, 1.0), Vector2::new(0.0, 1.0), Vector2::new(0.5, 0.5)])
    }

    #[test]
    fn hull_and_margin_of_a_square() {
        let sq = square();
        assert_eq!(sq.len(), 4, "{sq:?}");
        assert!((polygon_margin(&sq, &Vector2::new(0.5, 0.5)) - 0.5).abs() < 1e-12);
        assert!((polygon_margin(&sq, &Vector2::new(0.5, 0.9)) - 0.1).abs() < 1e-12);
        assert!((polygon_margin(&sq, &Vector2::new(1.3, 0.5)) + 0.3).abs() < 1e-12);
        assert!((polygon_margin(&sq, &Vector2::new(2.0, 2.0)) + 2f64.sqrt()).abs() < 1e-12);
    }

    fn checks(margins: &[Option<f64>], height: f64) -> Vec<FrameCheck> {
        margins
            .iter()
            .map(|m| FrameCheck { com_m: [0.0; 3], zmp_m: [0.0; 2], margin_m: *m, root_height_m: height, root_tilt_rad: 0.0 })
            .collect()
    }

    #[test]
    fn verdicts_follow_the_window() {
        // 50 fps, fall at 2 s: the window is frames 50..100.
        let mut m = vec![Some(0.05); 100];
        assert_eq!(verdict(&checks(&m, 0.75), 50.0, 2.0), Verdict::Balanced { worst_m: 0.0 });
        for v in &mut m[70..85] {
            *v = Some(-0.06);
        }
        match verdict(&checks(&m, 0.75), 50.0, 2.0) {
            Verdict::Unbalanced { worst_m, secs } => assert!((worst_m - 0.06).abs() < 1e-12 && (secs - 0.3).abs() < 1e-9),
            v => panic!("{v:?}"),
        }
        // Out for 0.1 s only: balanced, with the worst excursion reported.
        let mut short = vec![Some(0.05); 100];
        for v in &mut short[90..95] {
            *v = Some(-0.06);
        }
        assert_eq!(verdict(&checks(&short, 0.75), 50.0, 2.0), Verdict::Balanced { worst_m: 0.06 });
        // Before the window does not count.
        let mut early = vec![Some(0.05); 100];
        for v in &mut early[0..40] {
            *v = Some(-0.2);
        }
        assert_eq!(verdict(&checks(&early, 0.75), 50.0, 2.0), Verdict::Balanced { worst_m: 0.0 });
        assert_eq!(verdict(&checks(&vec![None; 100], 0.75), 50.0, 2.0), Verdict::Flight);
        assert_eq!(verdict(&checks(&vec![Some(0.05); 100], 0.3), 50.0, 2.0), Verdict::LeavesStanding);
    }

    /// The G1 standing still in its default pose: the ZMP (= CoM) lies inside its feet. The
    /// same pose shaken sideways at 2 Hz, ±8 cm (13 m/s² peaks): the ZMP leaves the feet.
    #[test]
    fn a_still_stance_is_balanced_and_a_shaken_one_is_not() {
        let cfg = exbody_twin::TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
        let (model, _, _) = crate::session::load_model(&cfg, None).expect("model");
        let bodies = Bodies::of(&model).expect("bodies");
        let n = 150;
        let track = |shake: f64| ClipTrack {
            name: "stand".into(),
            label: None,
            fps: 50.0,
            root_pos_m: (0..n)
                .map(|i| [0.0, shake * (std::f64::consts::TAU * 2.0 * i as f64 / 50.0).sin(), cfg.sim.spawn_height_m - 0.05])
                .collect(),
            root_rot: vec![nalgebra::UnitQuaternion::identity(); n],
            joint_pos_rad: vec![cfg.default_pose(); n],
            wrist_pos_rad: None,
            keypoints_m: None,
            contacts: Some(vec![[true, true]; n]),
        };
        let still = check_track(&model, &bodies, &track(0.0));
        let m = still[75].margin_m.expect("feet down");
        assert!(m > 0.02, "the still stance's ZMP is {m} m inside its feet");
        assert!(matches!(verdict(&still, 50.0, 2.5), Verdict::Balanced { .. }), "{:?}", verdict(&still, 50.0, 2.5));
        let shaken = check_track(&model, &bodies, &track(0.08));
        match verdict(&shaken, 50.0, 2.5) {
            Verdict::Unbalanced { worst_m, .. } => assert!(worst_m > 0.1, "{worst_m}"),
            v => panic!("shaken: {v:?}"),
        }
        // The CoM of the default pose sits between the feet, about 0.2 m below the pelvis.
        let c = still[75].com_m;
        assert!(c[1].abs() < 0.02 && c[2] > 0.4 && c[2] < cfg.sim.spawn_height_m, "{c:?}");
    }
}
