//! A small canonical joint set shared by every human format, for retargeting: each format's
//! joint names map onto it. Positions are joint centres (hip = femur head, ankle = talocrural
//! joint, foot = ball of the foot / toe base, shoulder = glenohumeral joint, not the clavicle).

use crate::human::SourceFormat;

/// A canonical human joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Canon {
    Pelvis,
    Spine,
    Chest,
    Neck,
    Head,
    LeftHip,
    LeftKnee,
    LeftAnkle,
    /// Ball of the foot / toe base.
    LeftFoot,
    RightHip,
    RightKnee,
    RightAnkle,
    RightFoot,
    LeftShoulder,
    LeftElbow,
    LeftWrist,
    RightShoulder,
    RightElbow,
    RightWrist,
}

impl Canon {
    pub const COUNT: usize = 19;

    pub const ALL: [Canon; Canon::COUNT] = [
        Canon::Pelvis,
        Canon::Spine,
        Canon::Chest,
        Canon::Neck,
        Canon::Head,
        Canon::LeftHip,
        Canon::LeftKnee,
        Canon::LeftAnkle,
        Canon::LeftFoot,
        Canon::RightHip,
        Canon::RightKnee,
        Canon::RightAnkle,
        Canon::RightFoot,
        Canon::LeftShoulder,
        Canon::LeftElbow,
        Canon::LeftWrist,
        Canon::RightShoulder,
        Canon::RightElbow,
        Canon::RightWrist,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Canon::Pelvis => "pelvis",
            Canon::Spine => "spine",
            Canon::Chest => "chest",
            Canon::Neck => "neck",
            Canon::Head => "head",
            Canon::LeftHip => "left_hip",
            Canon::LeftKnee => "left_knee",
            Canon::LeftAnkle => "left_ankle",
            Canon::LeftFoot => "left_foot",
            Canon::RightHip => "right_hip",
            Canon::RightKnee => "right_knee",
            Canon::RightAnkle => "right_ankle",
            Canon::RightFoot => "right_foot",
            Canon::LeftShoulder => "left_shoulder",
            Canon::LeftElbow => "left_elbow",
            Canon::LeftWrist => "left_wrist",
            Canon::RightShoulder => "right_shoulder",
            Canon::RightElbow => "right_elbow",
            Canon::RightWrist => "right_wrist",
        }
    }

    fn slot(self) -> usize {
        self as usize
    }
}

/// The skeleton joint index of each canonical joint a source provides, and how far the
/// format's own rest pose tilts the pelvis and torso frames the retargeter builds from them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CanonicalMap {
    index: [Option<usize>; Canon::COUNT],
    rest_tilt_rad: [f64; 2],
}

impl CanonicalMap {
    /// Forward pitch (rad, about the lateral axis; negative: leaning back) of the pelvis frame
    /// and of the torso frame when the source stands in its format's rest pose; the retargeter
    /// removes it, so a person standing as the format's rest skeleton maps to an upright robot.
    /// Zero for formats whose rest skeleton is not known here (the frames are used as built).
    pub fn rest_tilt_rad(&self) -> [f64; 2] {
        self.rest_tilt_rad
    }

    pub fn get(&self, c: Canon) -> Option<usize> {
        self.index[c.slot()]
    }

    pub fn set(&mut self, c: Canon, joint: Option<usize>) {
        self.index[c.slot()] = joint;
    }

    /// The canonical joints present, in [`Canon::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (Canon, usize)> + '_ {
        Canon::ALL.into_iter().filter_map(|c| self.get(c).map(|i| (c, i)))
    }

    pub fn len(&self) -> usize {
        self.index.iter().flatten().count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The canonical joints this source lacks.
    pub fn missing(&self) -> Vec<Canon> {
        Canon::ALL.into_iter().filter(|c| self.get(*c).is_none()).collect()
    }
}

/// CMU ASF bone names. A joint sits at the start of its bone, so `lfemur` is the hip, `ltibia`
/// the knee, `lfoot` the ankle, `ltoes` the toe base, `lhumerus` the shoulder, `lradius` the
/// elbow, `lwrist` the wrist. `lowerback` starts at the root, so the spine is `upperback`.
const CMU_NAMES: [(Canon, &str); Canon::COUNT] = [
    (Canon::Pelvis, "root"),
    (Canon::Spine, "upperback"),
    (Canon::Chest, "thorax"),
    (Canon::Neck, "lowerneck"),
    (Canon::Head, "head"),
    (Canon::LeftHip, "lfemur"),
    (Canon::LeftKnee, "ltibia"),
    (Canon::LeftAnkle, "lfoot"),
    (Canon::LeftFoot, "ltoes"),
    (Canon::RightHip, "rfemur"),
    (Canon::RightKnee, "rtibia"),
    (Canon::RightAnkle, "rfoot"),
    (Canon::RightFoot, "rtoes"),
    (Canon::LeftShoulder, "lhumerus"),
    (Canon::LeftElbow, "lradius"),
    (Canon::LeftWrist, "lwrist"),
    (Canon::RightShoulder, "rhumerus"),
    (Canon::RightElbow, "rradius"),
    (Canon::RightWrist, "rwrist"),
];

/// DeepMimic `humanoid3d`: no spine, head or toe joints (the head body hangs on `neck`).
const DEEPMIMIC_NAMES: [(Canon, &str); 15] = [
    (Canon::Pelvis, "root"),
    (Canon::Chest, "chest"),
    (Canon::Neck, "neck"),
    (Canon::LeftHip, "left_hip"),
    (Canon::LeftKnee, "left_knee"),
    (Canon::LeftAnkle, "left_ankle"),
    (Canon::RightHip, "right_hip"),
    (Canon::RightKnee, "right_knee"),
    (Canon::RightAnkle, "right_ankle"),
    (Canon::LeftShoulder, "left_shoulder"),
    (Canon::LeftElbow, "left_elbow"),
    (Canon::LeftWrist, "left_wrist"),
    (Canon::RightShoulder, "right_shoulder"),
    (Canon::RightElbow, "right_elbow"),
    (Canon::RightWrist, "right_wrist"),
];

/// SMPL-24 (`spine1` is the lowest spine joint, `spine3` the chest; `*_collar` are clavicles).
const SMPL_NAMES: [(Canon, &str); Canon::COUNT] = [
    (Canon::Pelvis, "pelvis"),
    (Canon::Spine, "spine1"),
    (Canon::Chest, "spine3"),
    (Canon::Neck, "neck"),
    (Canon::Head, "head"),
    (Canon::LeftHip, "left_hip"),
    (Canon::LeftKnee, "left_knee"),
    (Canon::LeftAnkle, "left_ankle"),
    (Canon::LeftFoot, "left_foot"),
    (Canon::RightHip, "right_hip"),
    (Canon::RightKnee, "right_knee"),
    (Canon::RightAnkle, "right_ankle"),
    (Canon::RightFoot, "right_foot"),
    (Canon::LeftShoulder, "left_shoulder"),
    (Canon::LeftElbow, "left_elbow"),
    (Canon::LeftWrist, "left_wrist"),
    (Canon::RightShoulder, "right_shoulder"),
    (Canon::RightElbow, "right_elbow"),
    (Canon::RightWrist, "right_wrist"),
];

/// SMPL's joint of each canonical joint, without its rest tilt.
pub(crate) fn smpl_joint_map(names: &[String]) -> CanonicalMap {
    from_table(names, &SMPL_NAMES)
}

fn from_table(names: &[String], table: &[(Canon, &str)]) -> CanonicalMap {
    let mut map = CanonicalMap::default();
    for (c, name) in table {
        map.set(*c, names.iter().position(|n| n == name));
    }
    map
}

/// The canonical map of a skeleton given its format, joint names, parents, and the rest length
/// of each bone (distance to the parent; used to skip zero-length BVH spine joints).
pub(crate) fn canonical_map(
    format: SourceFormat,
    names: &[String],
    parents: &[Option<usize>],
    bone_lengths_m: &[f64],
) -> CanonicalMap {
    match format {
        SourceFormat::CmuAsf => from_table(names, &CMU_NAMES),
        SourceFormat::DeepMimic => from_table(names, &DEEPMIMIC_NAMES),
        SourceFormat::Smpl => {
            let mut map = smpl_joint_map(names);
            map.rest_tilt_rad = crate::import::smpl::rest_tilt_rad();
            map
        }
        SourceFormat::Bvh => guess(names, parents, bone_lengths_m),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Left,
    Right,
}

fn squash(s: &str) -> String {
    s.chars().filter(|c| !matches!(c, '_' | '.' | '-' | ' ')).collect()
}

/// Lower-cased name without a namespace (`mixamorig:LeftArm` → `leftarm`).
fn base_name(name: &str) -> String {
    let lower = name.to_lowercase();
    let base = lower.rsplit(':').next().unwrap_or(&lower);
    base.trim().to_owned()
}

/// Limb part names (squashed), by canonical role.
const HIP_PARTS: [&str; 5] = ["upleg", "thigh", "upperleg", "femur", "hip"];
const KNEE_PARTS: [&str; 6] = ["leg", "knee", "shin", "calf", "lowerleg", "tibia"];
const TOE_PARTS: [&str; 5] = ["toebase", "toe", "toes", "ball", "toe0"];
const SHOULDER_PARTS: [&str; 5] = ["arm", "upperarm", "uparm", "humerus", "shoulder"];
const ELBOW_PARTS: [&str; 5] = ["forearm", "lowerarm", "elbow", "radius", "forarm"];
const WRIST_PARTS: [&str; 2] = ["wrist", "hand"];

fn is_part(rest: &str) -> bool {
    HIP_PARTS
        .iter()
        .chain(&KNEE_PARTS)
        .chain(&TOE_PARTS)
        .chain(&SHOULDER_PARTS)
        .chain(&ELBOW_PARTS)
        .chain(&WRIST_PARTS)
        .chain(&["ankle", "foot"])
        .any(|p| *p == rest)
}

/// Splits a limb joint name into side and squashed part: `LeftUpLeg`, `left_hip`, `l_knee`,
/// `Hip_L`, `thigh.l`, `lfemur` (a bare `l`/`r` prefix only before a known part).
fn side_part(name: &str) -> Option<(Side, String)> {
    let base = base_name(name);
    for (prefix, side) in [("left", Side::Left), ("right", Side::Right)] {
        if let Some(rest) = base.strip_prefix(prefix) {
            return Some((side, squash(rest)));
        }
        if let Some(rest) = base.strip_suffix(prefix) {
            return Some((side, squash(rest)));
        }
    }
    for (letter, side) in [('l', Side::Left), ('r', Side::Right)] {
        for sep in ['_', '.', '-', ' '] {
            if let Some(rest) = base.strip_prefix(&format!("{letter}{sep}")) {
                return Some((side, squash(rest)));
            }
            if let Some(rest) = base.strip_suffix(&format!("{sep}{letter}")) {
                return Some((side, squash(rest)));
            }
        }
        if let Some(rest) = base.strip_prefix(letter) {
            let rest = squash(rest);
            if is_part(&rest) {
                return Some((side, rest));
            }
        }
    }
    None
}

fn first_part(limb: &[(Side, String, usize)], side: Side, parts: &[&str]) -> Option<usize> {
    parts
        .iter()
        .find_map(|p| limb.iter().find(|(s, rest, _)| *s == side && rest == p).map(|(_, _, i)| *i))
}

/// Canonical joints of an arbitrary BVH rig, from names (LAFAN1, Mixamo, CMU-BVH, SMPL-style,
/// CMU bone names) and, for spine and chest, structure: along the chain from the pelvis to the
/// neck, spine is the first joint away from the pelvis (length > 1 cm) and chest the neck's
/// parent.
fn guess(names: &[String], parents: &[Option<usize>], bone_lengths_m: &[f64]) -> CanonicalMap {
    let mut map = CanonicalMap::default();
    let central: Vec<String> = names.iter().map(|n| squash(&base_name(n))).collect();
    let find_central = |cands: &[&str]| cands.iter().find_map(|c| central.iter().position(|n| n == c));

    let pelvis = find_central(&["hips", "pelvis", "hip", "root"]).or(if names.is_empty() { None } else { Some(0) });
    map.set(Canon::Pelvis, pelvis);
    let neck = find_central(&["neck", "lowerneck", "neck1", "neck0"]);
    map.set(Canon::Neck, neck);
    map.set(Canon::Head, find_central(&["head"]));

    let limb: Vec<(Side, String, usize)> =
        names.iter().enumerate().filter_map(|(i, n)| side_part(n).map(|(s, p)| (s, p, i))).collect();
    for (side, hip, knee, ankle, foot, shoulder, elbow, wrist) in [
        (
            Side::Left,
            Canon::LeftHip,
            Canon::LeftKnee,
            Canon::LeftAnkle,
            Canon::LeftFoot,
            Canon::LeftShoulder,
            Canon::LeftElbow,
            Canon::LeftWrist,
        ),
        (
            Side::Right,
            Canon::RightHip,
            Canon::RightKnee,
            Canon::RightAnkle,
            Canon::RightFoot,
            Canon::RightShoulder,
            Canon::RightElbow,
            Canon::RightWrist,
        ),
    ] {
        map.set(hip, first_part(&limb, side, &HIP_PARTS));
        map.set(knee, first_part(&limb, side, &KNEE_PARTS));
        // `ankle` wins over `foot` for the ankle; then `foot` can be the toe (SMPL naming).
        let ankle_named = first_part(&limb, side, &["ankle"]);
        map.set(ankle, ankle_named.or_else(|| first_part(&limb, side, &["foot"])));
        let toe = first_part(&limb, side, &TOE_PARTS)
            .or_else(|| ankle_named.and_then(|_| first_part(&limb, side, &["foot"])));
        map.set(foot, toe);
        map.set(shoulder, first_part(&limb, side, &SHOULDER_PARTS));
        map.set(elbow, first_part(&limb, side, &ELBOW_PARTS));
        map.set(wrist, first_part(&limb, side, &WRIST_PARTS));
    }

    // Spine and chest from the chain pelvis → neck (or head).
    if let (Some(pelvis), Some(top)) = (pelvis, neck.or(map.get(Canon::Head))) {
        let mut chain = Vec::new();
        let mut j = parents.get(top).copied().flatten();
        let mut guard = 0;
        while let Some(i) = j {
            if i == pelvis || guard > names.len() {
                break;
            }
            chain.push(i);
            j = parents.get(i).copied().flatten();
            guard += 1;
        }
        if j == Some(pelvis) && !chain.is_empty() {
            chain.reverse();
            let spine = chain.iter().copied().find(|i| bone_lengths_m.get(*i).copied().unwrap_or(0.0) > 0.01);
            map.set(Canon::Spine, spine.or(chain.first().copied()));
            map.set(Canon::Chest, chain.last().copied());
        }
    }
    map
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| (*s).to_owned()).collect()
    }

    #[test]
    fn lafan_names_map_fully() {
        let n = names(&[
            "Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg", "RightFoot", "RightToe",
            "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
            "RightShoulder", "RightArm", "RightForeArm", "RightHand",
        ]);
        let p = vec![
            None, Some(0), Some(1), Some(2), Some(3), Some(0), Some(5), Some(6), Some(7), Some(0), Some(9), Some(10),
            Some(11), Some(12), Some(11), Some(14), Some(15), Some(16), Some(11), Some(18), Some(19), Some(20),
        ];
        let m = canonical_map(SourceFormat::Bvh, &n, &p, &[0.1; 22]);
        assert!(m.missing().is_empty(), "{:?}", m.missing());
        let at = |c| m.get(c).map(|i| n[i].as_str());
        assert_eq!(at(Canon::LeftHip), Some("LeftUpLeg"));
        assert_eq!(at(Canon::LeftKnee), Some("LeftLeg"));
        assert_eq!(at(Canon::LeftAnkle), Some("LeftFoot"));
        assert_eq!(at(Canon::LeftFoot), Some("LeftToe"));
        assert_eq!(at(Canon::LeftShoulder), Some("LeftArm"));
        assert_eq!(at(Canon::RightWrist), Some("RightHand"));
        assert_eq!(at(Canon::Spine), Some("Spine"));
        assert_eq!(at(Canon::Chest), Some("Spine2"));
    }

    #[test]
    fn smpl_style_and_mixamo_names() {
        let n = names(&["mixamorig:Hips", "mixamorig:LeftUpLeg", "mixamorig:LeftToeBase", "left_ankle", "left_foot"]);
        let m = canonical_map(SourceFormat::Bvh, &n, &[None, Some(0), Some(1), Some(0), Some(3)], &[0.1; 5]);
        assert_eq!(m.get(Canon::Pelvis), Some(0));
        assert_eq!(m.get(Canon::LeftHip), Some(1));
        assert_eq!(m.get(Canon::LeftAnkle), Some(3));
        assert_eq!(m.get(Canon::LeftFoot), Some(2));
        assert_eq!(side_part("Hip_L"), Some((Side::Left, "hip".into())));
        assert_eq!(side_part("thigh.r"), Some((Side::Right, "thigh".into())));
        assert_eq!(side_part("lfemur"), Some((Side::Left, "femur".into())));
        assert_eq!(side_part("lowerback"), None);
        assert_eq!(side_part("LHipJoint"), None);
    }

    #[test]
    fn names_are_unique_and_snake_case() {
        let mut seen = std::collections::HashSet::new();
        for c in Canon::ALL {
            assert!(seen.insert(c.as_str()));
            assert_eq!(Canon::ALL[c.slot()], c);
        }
    }
}
