//! What each fuzz target feeds, once: the cargo-fuzz binaries (`server/fuzz`, nightly, coverage
//! guided) call these, and so does the smoke below, on the stable toolchain in every test run.
//! Every function takes arbitrary bytes and must return (an error inside is fine), never panic.
//!
//! The smoke is not a fuzzer: it runs each target on its committed seed corpus
//! (`server/fuzz/corpus/<target>/`) and on seeded mutations of it ([`mutate`]: bit flips,
//! interesting bytes, truncation, deleted, repeated and spliced ranges, numbers in text
//! replaced by extreme ones). It finds what a shallow change to a good file breaks, fast and
//! the same way every run; the coverage-guided runs find the rest. The mutator is written here
//! (about 60 lines) rather than taken from a fuzzing library: the ones that mutate on stable
//! (libafl's) are a framework far larger than what a deterministic smoke needs.

use exbody_motion::{
    BvhOptions, SmplOptions, parse_amass_npz, parse_amc, parse_asf, parse_bvh, parse_deepmimic_character,
    parse_deepmimic_motion, parse_g1_csv, parse_g1_npz, parse_hybrik_npz, parse_smpl_npz,
};
use exbody_schema::{Control, HumanPoseFrame, LinkPoses, MotionFrame, SessionInfo, TwinState, VelocityCommand, decode, peek_kind};

/// Every wire message kind decoded (and validated) from arbitrary bytes.
pub fn wire(data: &[u8]) {
    let _ = peek_kind(data);
    let _ = decode::<MotionFrame>(data);
    let _ = decode::<HumanPoseFrame>(data);
    let _ = decode::<VelocityCommand>(data);
    let _ = decode::<Control>(data);
    let _ = decode::<TwinState>(data);
    let _ = decode::<SessionInfo>(data);
    let _ = decode::<LinkPoses>(data);
}

/// The text importers (BVH, CMU ASF + AMC, DeepMimic character + motion, G1 CSV): the first
/// byte picks the importer, a NUL splits a two-file input (skeleton, motion).
pub fn text_importers(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else { return };
    let text = String::from_utf8_lossy(rest);
    let (first, second) = text.split_once('\0').unwrap_or((&text, ""));
    match which % 4 {
        0 => {
            let _ = parse_bvh(&text, "fuzz.bvh", &BvhOptions::default());
        }
        1 => {
            if let Ok(asf) = parse_asf(first, "fuzz.asf") {
                let _ = parse_amc(second, &asf, "fuzz.amc", 120.0);
            }
        }
        2 => {
            if let Ok(character) = parse_deepmimic_character(first, "fuzz_character.txt") {
                let _ = parse_deepmimic_motion(second, &character, "fuzz_motion.txt");
            }
        }
        _ => {
            let _ = parse_g1_csv(&text, "fuzz.csv", 30.0);
        }
    }
}

/// The `.npz` importers (G1 npz, SMPL / AMASS / HybrIK npz).
pub fn npz_importers(data: &[u8]) {
    let opts = SmplOptions::default();
    let _ = parse_g1_npz(data, "fuzz.npz", None);
    let _ = parse_smpl_npz(data, "fuzz.npz", &opts);
    let _ = parse_amass_npz(data, "fuzz.npz", &opts);
    let _ = parse_hybrik_npz(data, "fuzz.npz", &opts);
}

/// Motion library files (`.exmotion`).
pub fn library(data: &[u8]) {
    let _ = exbody_motion::library::decode(data);
}

/// The TOML a user hands the server: policy manifests (with observation specs), the policy
/// registry, the recogniser manifest and the twin config; the first byte picks which.
pub fn manifests(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else { return };
    let text = String::from_utf8_lossy(rest);
    match which % 4 {
        0 => {
            if let Ok(m) = exbody_policy::Manifest::from_toml(&text) {
                let _ = m.obs_size();
            }
        }
        1 => {
            let _ = exbody_policy::Registry::parse(&text);
        }
        2 => {
            let _ = exbody_policy::RecogniserManifest::parse(&text);
        }
        _ => {
            let _ = exbody_control::TwinConfig::from_toml(&text);
        }
    }
}

/// Session recordings (`.exrec`). The first byte picks how the rest is read:
/// - even: as a file, as it is (the reader must refuse or stop cleanly on any damage);
/// - odd: as blocks `[kind u8][len u32 LE][body]` that are framed here with the right length
///   and checksum after the magic, so that the mutations reach the CBOR decoding of the
///   header, ticks and footer rather than dying at the first checksum.
///
/// What it reads must write back and read again to the same bytes (a recording that replays
/// differently from how it reads would break bit-exact replay).
pub fn recording(data: &[u8]) {
    use exbody_recording::{MAGIC, encode_block, encode_recording, parse_recording};
    let Some((&mode, rest)) = data.split_first() else { return };
    let bytes = if mode % 2 == 0 {
        rest.to_vec()
    } else {
        let mut out = MAGIC.to_vec();
        let mut pos = 0;
        while rest.len() - pos >= 5 {
            let kind = rest[pos];
            let len = u32::from_le_bytes([rest[pos + 1], rest[pos + 2], rest[pos + 3], rest[pos + 4]]) as usize;
            let body = &rest[pos + 5..(pos + 5).saturating_add(len).min(rest.len())];
            pos += 5 + body.len();
            match encode_block(kind, body) {
                Ok(block) => out.extend(block),
                Err(_) => return,
            }
        }
        out
    };
    let path = std::path::Path::new("fuzz.exrec");
    let Ok(first) = parse_recording(path, &bytes) else { return };
    let Ok(written) = encode_recording(&first) else { return };
    let again = parse_recording(path, &written).unwrap_or_else(|e| panic!("a recording read back does not read again: {e}"));
    let rewritten = encode_recording(&again).unwrap_or_else(|e| panic!("a recording read back does not write again: {e}"));
    assert!(written == rewritten, "a recording read back writes different bytes the second time");
    assert_eq!(again.ticks.len(), first.ticks.len(), "ticks lost between two reads");
    assert!(again.truncated.is_none(), "a recording written whole reads as truncated: {:?}", again.truncated);
}

/// The targets by the names of their cargo-fuzz binaries and corpus folders.
pub const TARGETS: [(&str, fn(&[u8])); 6] = [
    ("wire", wire),
    ("text_importers", text_importers),
    ("npz_importers", npz_importers),
    ("library", library),
    ("manifests", manifests),
    ("recording", recording),
];

/// A small deterministic generator (SplitMix64): the smoke's mutations are the same every run.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`; the modulo bias does not matter here).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// Numbers that break parsers that trust them.
const EXTREME_NUMBERS: [&str; 9] = ["1e308", "-1e308", "nan", "inf", "-1", "0", "4294967296", "18446744073709551616", "1e-320"];
const INTERESTING_BYTES: [u8; 8] = [0, 1, 0x7f, 0x80, 0xff, b'\n', b'"', b'['];

/// One to four random edits of `input` (`other`: another corpus file to splice from).
pub fn mutate(input: &[u8], other: &[u8], rng: &mut SplitMix64) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = out.len();
        match rng.below(8) {
            0 if len > 0 => {
                let i = rng.below(len);
                out[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                out[i] = INTERESTING_BYTES[rng.below(INTERESTING_BYTES.len())];
            }
            2 => out.truncate(rng.below(len + 1)),
            3 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(64)).min(len);
                out.drain(a..b);
            }
            4 if len > 0 => {
                // A range repeated: lists grow, counts stop matching.
                let a = rng.below(len);
                let b = (a + 1 + rng.below(256)).min(len);
                let piece = out[a..b].to_vec();
                let at = rng.below(len + 1);
                for _ in 0..1 + rng.below(8) {
                    out.splice(at..at, piece.iter().copied());
                }
            }
            5 if !other.is_empty() => {
                // The tail from another file: a valid prefix, a foreign rest.
                let cut = rng.below(len + 1);
                let from = rng.below(other.len());
                out.truncate(cut);
                out.extend_from_slice(&other[from..]);
            }
            6 => {
                // A number in text replaced by an extreme one.
                let starts: Vec<usize> =
                    (0..len).filter(|&i| out[i].is_ascii_digit() && (i == 0 || !out[i - 1].is_ascii_digit())).collect();
                if !starts.is_empty() {
                    let a = starts[rng.below(starts.len())];
                    let b = (a..len).find(|&i| !(out[i].is_ascii_digit() || out[i] == b'.')).unwrap_or(len);
                    out.splice(a..b, EXTREME_NUMBERS[rng.below(EXTREME_NUMBERS.len())].bytes());
                }
            }
            _ => {
                let at = rng.below(len + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                out.splice(at..at, bytes);
            }
        }
    }
    out
}

/// Runs `target` on every seed and on `per_seed` mutations of each; a panic propagates with
/// the seed's name and the mutation's number (and the input is written to `failure_dir` for
/// a regression test). Returns the inputs run.
pub fn smoke(
    name: &str,
    target: fn(&[u8]),
    seeds: &[(String, Vec<u8>)],
    per_seed: usize,
    failure_dir: &std::path::Path,
) -> usize {
    let mut runs = 0;
    for (k, (seed_name, seed)) in seeds.iter().enumerate() {
        let other = &seeds[(k + 1) % seeds.len()].1;
        let mut rng = SplitMix64(0x5EED ^ (k as u64) << 32 ^ name.len() as u64);
        for i in 0..=per_seed {
            let input = if i == 0 { seed.clone() } else { mutate(seed, other, &mut rng) };
            let result = std::panic::catch_unwind(|| target(&input));
            runs += 1;
            if let Err(panic) = result {
                let path = failure_dir.join(format!("{name}-{seed_name}-{i}"));
                // Best effort: the panic is what the test reports.
                let _ = std::fs::create_dir_all(failure_dir).and_then(|()| std::fs::write(&path, &input));
                std::panic::resume_unwind(Box::new(format!(
                    "fuzz target {name} panicked on mutation {i} of seed {seed_name} ({} bytes, written to {}): {}",
                    input.len(),
                    path.display(),
                    panic_text(&panic)
                )));
            }
        }
    }
    runs
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>().map(|s| (*s).to_owned()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default()
}
