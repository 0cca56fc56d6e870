//! Motion labels: a small taxonomy, the rules that derive a label from clip metadata, and the
//! CMU clip list (`clips.csv`).

use std::fmt;
use std::str::FromStr;

use crate::MotionError;

/// What a clip shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Label {
    Walk,
    Run,
    Dance,
    Jump,
    Kick,
    /// Punches, kung fu, boxing.
    Punch,
    /// Squats and exercise (jumping jacks, stretches).
    Squat,
    /// Standing idle and gestures (waving, pointing).
    Idle,
    Balance,
    /// Ball sports and the like (basketball, soccer, golf).
    Sport,
    /// Backflips, cartwheels, rolls, spins.
    Acrobatic,
    Crawl,
    /// Getting up from the floor.
    Getup,
    Other,
}

impl Label {
    pub const ALL: [Label; 14] = [
        Label::Walk,
        Label::Run,
        Label::Dance,
        Label::Jump,
        Label::Kick,
        Label::Punch,
        Label::Squat,
        Label::Idle,
        Label::Balance,
        Label::Sport,
        Label::Acrobatic,
        Label::Crawl,
        Label::Getup,
        Label::Other,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Label::Walk => "walk",
            Label::Run => "run",
            Label::Dance => "dance",
            Label::Jump => "jump",
            Label::Kick => "kick",
            Label::Punch => "punch",
            Label::Squat => "squat",
            Label::Idle => "idle",
            Label::Balance => "balance",
            Label::Sport => "sport",
            Label::Acrobatic => "acrobatic",
            Label::Crawl => "crawl",
            Label::Getup => "getup",
            Label::Other => "other",
        }
    }
}

impl fmt::Display for Label {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A string that is not a label name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown label `{0}`")]
pub struct UnknownLabel(pub String);

impl FromStr for Label {
    type Err = UnknownLabel;

    /// The names of [`Label::as_str`], case-insensitive, plus the aliases `kungfu` (punch),
    /// `exercise` (squat), `gesture` (idle), `acrobatics`, `get_up`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.trim().to_ascii_lowercase();
        if let Some(l) = Label::ALL.into_iter().find(|l| l.as_str() == lower) {
            return Ok(l);
        }
        match lower.as_str() {
            "kungfu" | "kung_fu" | "boxing" => Ok(Label::Punch),
            "exercise" => Ok(Label::Squat),
            "gesture" => Ok(Label::Idle),
            "acrobatics" => Ok(Label::Acrobatic),
            "get_up" | "get-up" => Ok(Label::Getup),
            _ => Err(UnknownLabel(s.to_owned())),
        }
    }
}

/// Keyword rules, most specific first: the first rule with a keyword in the text wins
/// (`spinkick` is a kick, `jumping jacks` exercise, `run/jog` a run).
const KEYWORDS: [(Label, &[&str]); 13] = [
    (Label::Getup, &["getup", "get up", "get_up", "get-up", "stand up"]),
    (Label::Crawl, &["crawl"]),
    (Label::Squat, &["squat", "exercise", "jumping jack", "jumpingjack", "stretch", "lunge", "pushup", "push up"]),
    (Label::Kick, &["kick"]),
    (Label::Punch, &["punch", "kungfu", "kung fu", "box", "martial"]),
    (Label::Acrobatic, &["backflip", "flip", "cartwheel", "roll", "spin", "somersault", "handstand", "acrobat"]),
    (Label::Sport, &["basketball", "soccer", "football", "golf", "tennis", "baseball", "dribble", "sport"]),
    (Label::Dance, &["dance", "lambada", "lindy", "salsa", "ballet", "pirouette", "charleston"]),
    (Label::Balance, &["balance"]),
    (Label::Jump, &["jump", "hop", "leap"]),
    (Label::Run, &["run", "jog", "sprint"]),
    (Label::Walk, &["walk", "march", "limp", "stroll", "step"]),
    (Label::Idle, &["idle", "gesture", "wave", "stand", "pose", "talk"]),
];

fn by_keywords(text: &str) -> Option<Label> {
    let lower = text.to_lowercase();
    KEYWORDS.iter().find(|(_, words)| words.iter().any(|w| lower.contains(w))).map(|(l, _)| *l)
}

/// The label of a clip. A known category decides (CMU: `walk`, `run`, `dance`, `jump`,
/// `jump turn`, `exercise…`, `basketball`, `kick`, `balance`; a category that is itself a label
/// name); otherwise keywords of the description, then of the file name (DeepMimic clips are
/// named after their motion: `humanoid3d_spinkick`), decide; otherwise [`Label::Other`].
pub fn label_from_metadata(category: Option<&str>, description: Option<&str>, file_name: &str) -> Label {
    if let Some(cat) = category {
        let norm: String =
            cat.trim().to_lowercase().chars().map(|c| if c == '_' || c == '-' { ' ' } else { c }).collect();
        let exact = match norm.as_str() {
            "walk" => Some(Label::Walk),
            "run" => Some(Label::Run),
            "dance" => Some(Label::Dance),
            "jump" | "jump turn" => Some(Label::Jump),
            "basketball" => Some(Label::Sport),
            "kick" => Some(Label::Kick),
            "balance" => Some(Label::Balance),
            n if n.starts_with("exercise") => Some(Label::Squat),
            n => n.parse::<Label>().ok().filter(|l| *l != Label::Other),
        };
        if let Some(l) = exact.or_else(|| by_keywords(&norm)) {
            return l;
        }
    }
    if let Some(l) = description.and_then(by_keywords) {
        return l;
    }
    let file = file_name.rsplit(['/', '\\']).next().unwrap_or(file_name);
    by_keywords(file).unwrap_or(Label::Other)
}

/// One row of the CMU `clips.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipMeta {
    /// `02_01`.
    pub clip: String,
    pub subject: String,
    pub category: String,
    pub description: String,
    pub frames: usize,
    /// The AMC path relative to the CSV's folder (`amc/02/02_01.amc`).
    pub file: String,
    /// Any other columns, by header name.
    pub extra: Vec<(String, String)>,
}

impl ClipMeta {
    pub fn label(&self) -> Label {
        label_from_metadata(Some(&self.category), Some(&self.description), &self.file)
    }
}

/// Splits CSV text (RFC 4180: quoted fields, `""` escapes, newlines inside quotes) into records
/// with the line each starts on.
fn csv_records(text: &str, source_name: &str) -> Result<Vec<(usize, Vec<String>)>, MotionError> {
    let mut records = Vec::new();
    let mut field = String::new();
    let mut record: Vec<String> = Vec::new();
    let mut in_quotes = false;
    let mut line = 1;
    let mut start_line = 1;
    let mut chars = text.chars().peekable();
    let mut any = false;
    while let Some(c) = chars.next() {
        if in_quotes {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => in_quotes = false,
                '\n' => {
                    line += 1;
                    field.push('\n');
                }
                c => field.push(c),
            }
            continue;
        }
        match c {
            '"' if field.is_empty() => {
                in_quotes = true;
                any = true;
            }
            ',' => {
                record.push(std::mem::take(&mut field));
                any = true;
            }
            '\r' => {}
            '\n' => {
                if any || !field.is_empty() {
                    record.push(std::mem::take(&mut field));
                    records.push((start_line, std::mem::take(&mut record)));
                }
                any = false;
                line += 1;
                start_line = line;
            }
            c => {
                field.push(c);
                any = true;
            }
        }
    }
    if in_quotes {
        return Err(MotionError::line(source_name, start_line, "unterminated quoted field (truncated?)"));
    }
    if any || !field.is_empty() {
        record.push(field);
        records.push((start_line, record));
    }
    Ok(records)
}

/// Parses the CMU clip list: a header with at least `clip, subject, category, desc, frames,
/// file`, then one row per clip.
pub fn parse_cmu_clips_csv(text: &str, source_name: &str) -> Result<Vec<ClipMeta>, MotionError> {
    let records = csv_records(text, source_name)?;
    let Some((_, header)) = records.first() else {
        return Err(MotionError::invalid(source_name, "empty input"));
    };
    let column = |name: &str| {
        header
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| MotionError::line(source_name, 1, format!("no `{name}` column")))
    };
    let (c_clip, c_subject, c_category, c_desc, c_frames, c_file) =
        (column("clip")?, column("subject")?, column("category")?, column("desc")?, column("frames")?, column("file")?);
    let mut clips = Vec::with_capacity(records.len().saturating_sub(1));
    for (line, row) in &records[1..] {
        if row.len() != header.len() {
            return Err(MotionError::line(
                source_name,
                *line,
                format!("expected {} fields, got {}", header.len(), row.len()),
            ));
        }
        let frames_txt = row[c_frames].trim();
        let frames = frames_txt
            .parse()
            .map_err(|_| MotionError::line(source_name, *line, format!("frames `{}` is not a count", crate::import::show(frames_txt))))?;
        let known = [c_clip, c_subject, c_category, c_desc, c_frames, c_file];
        clips.push(ClipMeta {
            clip: row[c_clip].trim().to_owned(),
            subject: row[c_subject].trim().to_owned(),
            category: row[c_category].trim().to_owned(),
            description: row[c_desc].trim().to_owned(),
            frames,
            file: row[c_file].trim().to_owned(),
            extra: header
                .iter()
                .zip(row)
                .enumerate()
                .filter(|(i, _)| !known.contains(i))
                .map(|(_, (h, v))| (h.clone(), v.clone()))
                .collect(),
        });
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{fuzz_text, shared_text};

    #[test]
    fn names_round_trip_and_aliases() {
        for l in Label::ALL {
            assert_eq!(l.as_str().parse::<Label>(), Ok(l));
            assert_eq!(l.to_string().to_uppercase().parse::<Label>(), Ok(l));
        }
        assert_eq!("kungfu".parse::<Label>(), Ok(Label::Punch));
        assert_eq!("gesture".parse::<Label>(), Ok(Label::Idle));
        assert_eq!("exercise".parse::<Label>(), Ok(Label::Squat));
        assert!("flying".parse::<Label>().is_err());
    }

    #[test]
    fn deepmimic_file_names() {
        let expect = [
            ("humanoid3d_backflip.txt", Label::Acrobatic),
            ("humanoid3d_cartwheel.txt", Label::Acrobatic),
            ("humanoid3d_crawl.txt", Label::Crawl),
            ("humanoid3d_dance_a.txt", Label::Dance),
            ("humanoid3d_getup_facedown.txt", Label::Getup),
            ("humanoid3d_getup_faceup.txt", Label::Getup),
            ("humanoid3d_jump.txt", Label::Jump),
            ("humanoid3d_kick.txt", Label::Kick),
            ("humanoid3d_punch.txt", Label::Punch),
            ("humanoid3d_roll.txt", Label::Acrobatic),
            ("humanoid3d_run.txt", Label::Run),
            ("humanoid3d_spin.txt", Label::Acrobatic),
            ("humanoid3d_spinkick.txt", Label::Kick),
            ("humanoid3d_walk.txt", Label::Walk),
        ];
        for (f, l) in expect {
            assert_eq!(label_from_metadata(None, None, f), l, "{f}");
        }
        assert_eq!(label_from_metadata(None, None, "x/clip_0001.bvh"), Label::Other);
    }

    #[test]
    fn cmu_categories() {
        assert_eq!(label_from_metadata(Some("jump_turn"), Some("Jump Turn"), "a.amc"), Label::Jump);
        assert_eq!(label_from_metadata(Some("jump turn"), None, "a.amc"), Label::Jump);
        assert_eq!(label_from_metadata(Some("exercise_squat_jumpingjacks"), Some("jumping jacks"), "a.amc"), Label::Squat);
        assert_eq!(label_from_metadata(Some("basketball"), None, "a.amc"), Label::Sport);
        assert_eq!(label_from_metadata(Some("kick"), Some("soccer - kick ball"), "a.amc"), Label::Kick);
        assert_eq!(label_from_metadata(Some("misc"), Some("mummyWalk"), "a.amc"), Label::Walk);
    }

    #[test]
    fn csv_quotes_and_errors() {
        let text = "clip,subject,category,desc,frames,file\n01_01,01,dance,\"a, \"\"b\"\"\",10,amc/01/01_01.amc\r\n";
        let c = parse_cmu_clips_csv(text, "t.csv").expect("parse");
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].description, "a, \"b\"");
        assert_eq!(c[0].frames, 10);
        let e = parse_cmu_clips_csv("clip,subject,category,desc,frames,file\n1,2,3,4,x,6\n", "t.csv").expect_err("refused");
        assert_eq!(e.to_string(), "t.csv line 2: frames `x` is not a count");
        let e = parse_cmu_clips_csv("clip,subject,category,desc,frames,file\n1,2,\"3,4,5,6\n", "t.csv").expect_err("refused");
        assert!(e.to_string().contains("line 2: unterminated"), "{e}");
        assert!(parse_cmu_clips_csv("", "t.csv").is_err());
        assert!(parse_cmu_clips_csv("a,b\n", "t.csv").expect_err("refused").to_string().contains("no `clip` column"));
    }

    #[test]
    fn every_real_cmu_clip_gets_a_label() {
        let Some(text) = shared_text("data/mocap/cmu/clips.csv", "CMU clip list") else { return };
        let clips = parse_cmu_clips_csv(&text, "clips.csv").expect("clips.csv parses");
        assert_eq!(clips.len(), 151);
        let mut counts = std::collections::BTreeMap::new();
        for c in &clips {
            let l = c.label();
            assert_ne!(l, Label::Other, "{} ({}, {})", c.clip, c.category, c.description);
            *counts.entry(l).or_insert(0) += 1;
        }
        assert_eq!(counts.get(&Label::Walk), Some(&38));
        assert_eq!(counts.get(&Label::Jump), Some(&(24 + 15)));
        assert_eq!(counts.get(&Label::Sport), Some(&4));
        let (ok, _) = fuzz_text(&text, 60, 11, |t| parse_cmu_clips_csv(t, "clips.csv").is_ok());
        assert!(ok > 0);
    }
}
