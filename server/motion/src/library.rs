//! The motion library format: one retargeted clip per file, so training and the demo load
//! references instead of retargeting again; and the cache key that names such a file.
//!
//! A file is one CBOR map (RFC 8949) with text keys:
//!
//! | key | CBOR type | meaning |
//! |---|---|---|
//! | `magic` | text | `"exbody-motion-clip"` |
//! | `format` | uint | [`LIBRARY_FORMAT_VERSION`]; any other is refused |
//! | `name`, `label`, `source_file` | text | clip name, [`Label`] name, human source file |
//! | `source_fps`, `fps` | float | source and clip frame rates (> 0) |
//! | `retarget_version` | uint | [`crate::RETARGET_VERSION`] of the producing code |
//! | `num_frames` | uint | ≥ 1 |
//! | `frame_layout` | text | [`FRAME_LAYOUT`], the per-frame record below |
//! | `frames` | bytes | `num_frames` records of [`FRAME_BYTES`] bytes |
//!
//! A frame record is 72 little-endian `f32`: root position (3, m), root quaternion (4, wxyz),
//! 23 joints (rad, ExBody2 order), 12 × 3 local key bodies (m), local linear velocity (3, m/s),
//! local angular velocity (3, rad/s); then one byte of contact bits (1 = left, 2 = right).
//! `f32` halves the size; its 1e-7 relative precision is far below any tracking error.
//!
//! Decoding is strict: unknown, missing or duplicate keys, a wrong magic or version, a byte
//! count that does not match, non-finite or out-of-range values, non-unit quaternions and
//! trailing bytes are all errors.

use ciborium::Value;

use exbody_schema::{ACTION_DIM, MAX_ABS_VALUE, NUM_KEY_BODIES};

use crate::labels::Label;
use crate::retarget::{RETARGET_VERSION, RefFrame, RetargetConfig, RetargetedClip};

/// Version of this file layout.
pub const LIBRARY_FORMAT_VERSION: u64 = 1;

const MAGIC: &str = "exbody-motion-clip";

/// Floats per frame record.
pub const FRAME_FLOATS: usize = 3 + 4 + ACTION_DIM + 3 * NUM_KEY_BODIES + 3 + 3;

/// Bytes per frame record (the floats plus the contact byte).
pub const FRAME_BYTES: usize = 4 * FRAME_FLOATS + 1;

/// The per-frame record, as stored in `frame_layout`.
pub const FRAME_LAYOUT: &str = "f32le root_pos_m[3] root_quat_wxyz[4] joint_pos_rad[23] keypoints_local_m[12][3] root_lin_vel_local_mps[3] root_ang_vel_local_radps[3]; u8 contact(1=left,2=right)";

/// Largest clip accepted (frames): an hour at 50 Hz.
pub const MAX_FRAMES: u64 = 180_000;

const KEYS: [&str; 11] = [
    "magic",
    "format",
    "name",
    "label",
    "source_file",
    "source_fps",
    "fps",
    "retarget_version",
    "num_frames",
    "frame_layout",
    "frames",
];

/// Why a library file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LibraryError {
    #[error("not a CBOR item (or truncated): {0}")]
    Cbor(String),
    #[error("not a motion library clip: {0}")]
    NotAClip(String),
    #[error("library format version {got} is not supported (this build reads {LIBRARY_FORMAT_VERSION})")]
    Version { got: u64 },
    #[error("`{field}`: {msg}")]
    Field { field: &'static str, msg: String },
    #[error("frame {frame}: `{field}` {msg}")]
    Value { frame: usize, field: &'static str, msg: String },
}

fn field(field: &'static str, msg: impl Into<String>) -> LibraryError {
    LibraryError::Field { field, msg: msg.into() }
}

fn check_rate(name: &'static str, v: f64) -> Result<(), LibraryError> {
    if v.is_finite() && v > 0.0 && v <= 10_000.0 {
        Ok(())
    } else {
        Err(field(name, format!("{v} is not a frame rate")))
    }
}

/// Checks one frame's values (finite, within the schema's bound, unit quaternion).
fn check_frame(i: usize, f: &RefFrame) -> Result<(), LibraryError> {
    let groups = f.value_groups();
    for (name, values) in groups {
        if let Some(v) = values.iter().find(|v| !(v.is_finite() && v.abs() <= MAX_ABS_VALUE)) {
            return Err(LibraryError::Value { frame: i, field: name, msg: format!("holds {v}") });
        }
    }
    let norm = f.root_quat_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(LibraryError::Value { frame: i, field: "root_quat_wxyz", msg: format!("has norm {norm}") });
    }
    Ok(())
}

/// Encodes a clip; refuses one that [`decode`] would refuse.
pub fn encode(clip: &RetargetedClip) -> Result<Vec<u8>, LibraryError> {
    check_rate("fps", clip.fps)?;
    check_rate("source_fps", clip.source_fps)?;
    if clip.frames.is_empty() || clip.frames.len() as u64 > MAX_FRAMES {
        return Err(field("num_frames", format!("{} frames (1 to {MAX_FRAMES} allowed)", clip.frames.len())));
    }
    let mut data = Vec::with_capacity(clip.frames.len() * FRAME_BYTES);
    for (i, f) in clip.frames.iter().enumerate() {
        check_frame(i, f)?;
        for v in f.value_groups().iter().flat_map(|(_, g)| g.iter()) {
            data.extend_from_slice(&(*v as f32).to_le_bytes());
        }
        data.push(u8::from(f.contact[0]) | (u8::from(f.contact[1]) << 1));
    }
    let text = |s: &str| Value::Text(s.to_owned());
    let map = Value::Map(vec![
        (text("magic"), text(MAGIC)),
        (text("format"), Value::Integer(LIBRARY_FORMAT_VERSION.into())),
        (text("name"), text(&clip.name)),
        (text("label"), text(clip.label.as_str())),
        (text("source_file"), text(&clip.source_file)),
        (text("source_fps"), Value::Float(clip.source_fps)),
        (text("fps"), Value::Float(clip.fps)),
        (text("retarget_version"), Value::Integer(clip.retarget_version.into())),
        (text("num_frames"), Value::Integer((clip.frames.len() as u64).into())),
        (text("frame_layout"), text(FRAME_LAYOUT)),
        (text("frames"), Value::Bytes(data)),
    ]);
    let mut out = Vec::with_capacity(clip.frames.len() * FRAME_BYTES + 512);
    ciborium::ser::into_writer(&map, &mut out).map_err(|e| LibraryError::Cbor(e.to_string()))?;
    Ok(out)
}

/// Decodes and validates a clip.
pub fn decode(bytes: &[u8]) -> Result<RetargetedClip, LibraryError> {
    let mut reader = bytes;
    let value: Value = ciborium::de::from_reader(&mut reader).map_err(|e| LibraryError::Cbor(e.to_string()))?;
    if !reader.is_empty() {
        return Err(LibraryError::Cbor(format!("{} bytes after the clip", reader.len())));
    }
    let Value::Map(entries) = value else {
        return Err(LibraryError::NotAClip("the top-level item is not a map".into()));
    };
    let mut slots: [Option<Value>; KEYS.len()] = Default::default();
    for (k, v) in entries {
        let Value::Text(k) = k else {
            return Err(LibraryError::NotAClip("a key is not text".into()));
        };
        let Some(i) = KEYS.iter().position(|x| *x == k) else {
            return Err(LibraryError::NotAClip(format!("unknown key `{}`", k.chars().take(40).collect::<String>())));
        };
        if slots[i].replace(v).is_some() {
            return Err(LibraryError::NotAClip(format!("key `{k}` appears twice")));
        }
    }
    let mut take = |name: &'static str| -> Result<Value, LibraryError> {
        let i = KEYS.iter().position(|x| *x == name).unwrap_or(0);
        slots[i].take().ok_or_else(|| field(name, "missing"))
    };
    let text = |name: &'static str, v: Value| match v {
        Value::Text(s) => Ok(s),
        _ => Err(field(name, "is not text")),
    };
    let uint = |name: &'static str, v: Value| -> Result<u64, LibraryError> {
        match v {
            Value::Integer(i) => u64::try_from(i).map_err(|_| field(name, "is not an unsigned integer")),
            _ => Err(field(name, "is not an integer")),
        }
    };
    let float = |name: &'static str, v: Value| match v {
        Value::Float(f) => Ok(f),
        _ => Err(field(name, "is not a float")),
    };

    let magic = text("magic", take("magic")?)?;
    if magic != MAGIC {
        return Err(LibraryError::NotAClip(format!("magic `{}`", magic.chars().take(40).collect::<String>())));
    }
    let format = uint("format", take("format")?)?;
    if format != LIBRARY_FORMAT_VERSION {
        return Err(LibraryError::Version { got: format });
    }
    let name = text("name", take("name")?)?;
    let label_text = text("label", take("label")?)?;
    let label: Label = label_text.parse().map_err(|e: crate::labels::UnknownLabel| field("label", e.to_string()))?;
    let source_file = text("source_file", take("source_file")?)?;
    let source_fps = float("source_fps", take("source_fps")?)?;
    check_rate("source_fps", source_fps)?;
    let fps = float("fps", take("fps")?)?;
    check_rate("fps", fps)?;
    let retarget_version = u32::try_from(uint("retarget_version", take("retarget_version")?)?)
        .map_err(|_| field("retarget_version", "does not fit 32 bits"))?;
    let num_frames = uint("num_frames", take("num_frames")?)?;
    if num_frames == 0 || num_frames > MAX_FRAMES {
        return Err(field("num_frames", format!("{num_frames} (1 to {MAX_FRAMES} allowed)")));
    }
    if text("frame_layout", take("frame_layout")?)? != FRAME_LAYOUT {
        return Err(field("frame_layout", "is not the layout this build reads"));
    }
    let Value::Bytes(data) = take("frames")? else {
        return Err(field("frames", "is not a byte string"));
    };
    let expected = num_frames as usize * FRAME_BYTES;
    if data.len() != expected {
        return Err(field("frames", format!("{} bytes, {num_frames} frames need {expected}", data.len())));
    }
    let mut frames = Vec::with_capacity(num_frames as usize);
    for (i, rec) in data.chunks_exact(FRAME_BYTES).enumerate() {
        let mut floats =
            rec[..4 * FRAME_FLOATS].chunks_exact(4).map(|b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
        let mut next = || floats.next().unwrap_or(f64::NAN);
        let root_pos_m = std::array::from_fn(|_| next());
        let mut root_quat_wxyz: [f64; 4] = std::array::from_fn(|_| next());
        let joint_pos_rad = std::array::from_fn(|_| next());
        let keypoints_local_m = std::array::from_fn(|_| std::array::from_fn(|_| next()));
        let root_lin_vel_local_mps = std::array::from_fn(|_| next());
        let root_ang_vel_local_radps = std::array::from_fn(|_| next());
        let bits = rec[4 * FRAME_FLOATS];
        if bits > 3 {
            return Err(LibraryError::Value { frame: i, field: "contact", msg: format!("byte {bits} is not 0-3") });
        }
        let mut f = RefFrame {
            root_pos_m,
            root_quat_wxyz,
            joint_pos_rad,
            keypoints_local_m,
            root_lin_vel_local_mps,
            root_ang_vel_local_radps,
            contact: [bits & 1 != 0, bits & 2 != 0],
        };
        check_frame(i, &f)?;
        let norm = root_quat_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
        for v in &mut root_quat_wxyz {
            *v /= norm;
        }
        f.root_quat_wxyz = root_quat_wxyz;
        frames.push(f);
    }
    Ok(RetargetedClip { name, label, source_file, source_fps, fps, retarget_version, frames })
}

/// Whether a decoded clip was made by this build's retargeting.
pub fn is_current(clip: &RetargetedClip) -> bool {
    clip.retarget_version == RETARGET_VERSION
}

/// The name of a cached retargeted clip: a 128-bit FNV-1a hash (32 hex digits) of the
/// retargeting version, this format's version, every config setting and the source bytes.
/// Not cryptographic; it only has to change whenever any input changes.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CacheKey(pub String);

impl std::fmt::Display for CacheKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// 128-bit FNV-1a.
struct Fnv128(u128);

impl Fnv128 {
    const OFFSET: u128 = 0x6c62_272e_07bb_0142_62b8_2175_6295_c58d;
    const PRIME: u128 = 0x0000_0000_0100_0000_0000_0000_0000_013b;

    fn new() -> Self {
        Self(Self::OFFSET)
    }

    fn bytes(&mut self, b: &[u8]) {
        for x in b {
            self.0 ^= u128::from(*x);
            self.0 = self.0.wrapping_mul(Self::PRIME);
        }
    }

    /// Length-prefixed, so that parts cannot run into each other.
    fn part(&mut self, b: &[u8]) {
        self.bytes(&(b.len() as u64).to_le_bytes());
        self.bytes(b);
    }
}

/// The cache key of retargeting `sources` (every input file's bytes, in a fixed order: e.g.
/// the AMC and its ASF, or a BVH) with `config`. The G1 description is pinned by the project
/// (`server/config/g1_twin.toml`); pass its bytes as one more source to key on it as well.
pub fn cache_key(sources: &[&[u8]], config: &RetargetConfig) -> CacheKey {
    let mut h = Fnv128::new();
    h.part(b"exbody-motion retarget cache");
    h.part(&RETARGET_VERSION.to_le_bytes());
    h.part(&LIBRARY_FORMAT_VERSION.to_le_bytes());
    h.part(config.fingerprint().as_bytes());
    h.part(&(sources.len() as u64).to_le_bytes());
    for s in sources {
        h.part(s);
    }
    CacheKey(format!("{:032x}", h.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::fuzz_bytes;

    fn clip(n: usize) -> RetargetedClip {
        let frames = (0..n)
            .map(|i| {
                let t = i as f64 * 0.02;
                let half = 0.5 * t;
                RefFrame {
                    root_pos_m: [t, -0.5 * t, 0.75],
                    root_quat_wxyz: [half.cos(), 0.0, 0.0, half.sin()],
                    joint_pos_rad: std::array::from_fn(|j| 0.01 * j as f64 - t),
                    keypoints_local_m: std::array::from_fn(|k| [0.1 * k as f64, -0.05, 0.3 - 0.01 * k as f64]),
                    root_lin_vel_local_mps: [1.0, 0.0, -0.1],
                    root_ang_vel_local_radps: [0.0, 0.2, 0.5],
                    contact: [i % 2 == 0, i % 3 == 0],
                }
            })
            .collect();
        RetargetedClip {
            name: "02_01".into(),
            label: Label::Walk,
            source_file: "amc/02/02_01.amc".into(),
            source_fps: 120.0,
            fps: 50.0,
            retarget_version: RETARGET_VERSION,
            frames,
        }
    }

    fn close(a: &RetargetedClip, b: &RetargetedClip) {
        assert_eq!(
            (&a.name, a.label, &a.source_file, a.retarget_version),
            (&b.name, b.label, &b.source_file, b.retarget_version)
        );
        assert_eq!((a.fps, a.source_fps, a.frames.len()), (b.fps, b.source_fps, b.frames.len()));
        for (x, y) in a.frames.iter().zip(&b.frames) {
            assert_eq!(x.contact, y.contact);
            let xs = x.root_pos_m.iter().chain(&x.joint_pos_rad).chain(x.keypoints_local_m.as_flattened());
            let ys = y.root_pos_m.iter().chain(&y.joint_pos_rad).chain(y.keypoints_local_m.as_flattened());
            for (u, v) in xs.zip(ys) {
                assert!((u - v).abs() <= 1e-6 * (1.0 + u.abs()), "{u} vs {v}");
            }
            for (u, v) in x.root_quat_wxyz.iter().zip(&y.root_quat_wxyz) {
                assert!((u - v).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn round_trip_is_exact_to_f32() {
        let c = clip(120);
        let bytes = encode(&c).expect("encode");
        assert!(bytes.len() < 120 * FRAME_BYTES + 600, "compact: {} bytes", bytes.len());
        let d = decode(&bytes).expect("decode");
        close(&c, &d);
        assert!(is_current(&d));
        // Decoding what was decoded and encoded again is byte-identical.
        assert_eq!(encode(&d).expect("re-encode"), encode(&decode(&encode(&d).expect("e")).expect("d")).expect("e"));
    }

    #[test]
    fn malformed_input_is_refused_with_a_reason() {
        let c = clip(10);
        let bytes = encode(&c).expect("encode");
        // Truncated anywhere.
        for cut in [0, 1, bytes.len() / 3, bytes.len() - 1] {
            let e = decode(&bytes[..cut]).expect_err("truncated");
            assert!(matches!(e, LibraryError::Cbor(_)), "{cut}: {e}");
        }
        // Trailing bytes.
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(decode(&longer).expect_err("trailing").to_string().contains("after the clip"));
        // Wrong format version.
        let rebuild = |edit: &dyn Fn(&mut Vec<(Value, Value)>)| {
            let v: Value = ciborium::de::from_reader(bytes.as_slice()).expect("cbor");
            let Value::Map(mut m) = v else { panic!("map") };
            edit(&mut m);
            let mut out = Vec::new();
            ciborium::ser::into_writer(&Value::Map(m), &mut out).expect("write");
            out
        };
        let set = |key: &'static str, value: Value| {
            move |m: &mut Vec<(Value, Value)>| {
                for (k, v) in m.iter_mut() {
                    if *k == Value::Text(key.into()) {
                        *v = value.clone();
                    }
                }
            }
        };
        let e = decode(&rebuild(&set("format", Value::Integer(2.into())))).expect_err("version");
        assert_eq!(e, LibraryError::Version { got: 2 });
        assert!(e.to_string().contains("version 2"));
        let e = decode(&rebuild(&set("magic", Value::Text("something".into())))).expect_err("magic");
        assert!(matches!(e, LibraryError::NotAClip(_)), "{e}");
        let e = decode(&rebuild(&set("label", Value::Text("flying".into())))).expect_err("label");
        assert!(e.to_string().contains("flying"), "{e}");
        let e = decode(&rebuild(&set("num_frames", Value::Integer(11.into())))).expect_err("count");
        assert!(e.to_string().contains("frames"), "{e}");
        let e = decode(&rebuild(&set("fps", Value::Float(f64::NAN)))).expect_err("nan fps");
        assert!(e.to_string().contains("fps"), "{e}");
        let e = decode(&rebuild(&|m: &mut Vec<(Value, Value)>| m.retain(|(k, _)| *k != Value::Text("name".into()))))
            .expect_err("missing");
        assert_eq!(e.to_string(), "`name`: missing");
        let e = decode(&rebuild(&|m: &mut Vec<(Value, Value)>| m.push((Value::Text("extra".into()), Value::Null))))
            .expect_err("unknown key");
        assert!(e.to_string().contains("extra"), "{e}");
        // A NaN inside the frames (a joint of frame 3).
        let nan = rebuild(&|m: &mut Vec<(Value, Value)>| {
            for (k, v) in m.iter_mut() {
                if *k == Value::Text("frames".into()) {
                    if let Value::Bytes(b) = v {
                        let at = 3 * FRAME_BYTES + 4 * 10;
                        b[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                    }
                }
            }
        });
        let e = decode(&nan).expect_err("nan");
        assert!(matches!(e, LibraryError::Value { frame: 3, field: "joint_pos_rad", .. }), "{e}");
        // Encoding refuses a NaN too.
        let mut bad = clip(4);
        bad.frames[2].root_pos_m[1] = f64::NAN;
        assert!(matches!(encode(&bad), Err(LibraryError::Value { frame: 2, field: "root_pos_m", .. })));
        // Random corruption never panics.
        let (ok, failed) = fuzz_bytes(&bytes, 400, 11, |b| decode(b).is_ok());
        assert!(failed > 0 && ok + failed == 400);
    }

    #[test]
    fn cache_key_changes_with_every_input() {
        let cfg = RetargetConfig::default();
        let k = cache_key(&[b"amc bytes", b"asf bytes"], &cfg);
        assert_eq!(k.0.len(), 32);
        assert_eq!(k, cache_key(&[b"amc bytes", b"asf bytes"], &cfg), "deterministic");
        assert_ne!(k, cache_key(&[b"amc bytes", b"asf bytez"], &cfg));
        assert_ne!(k, cache_key(&[b"amc bytesasf bytes"], &cfg), "parts are length-prefixed");
        let mut other = cfg.clone();
        other.smoothing_sigma_frames = 2.0;
        assert_ne!(k, cache_key(&[b"amc bytes", b"asf bytes"], &other));
        // FNV-1a 128 of the empty string is the offset basis.
        assert_eq!(Fnv128::new().0, Fnv128::OFFSET);
    }
}
