//! The session recording format (`.exrec`): self-describing, append-only, crash-tolerant.
//!
//! Layout: the magic `EXREC\0v1`, then blocks `[kind u8][len u32 LE][crc32 u32 LE][CBOR body]`:
//! one header block (schema version, full twin config, model hash, controllers, start time,
//! host, the loop's options), then tick blocks (about one second of [`TickEntry`] each: every
//! control applied, every reference frame used, the velocity command and the twin state), then
//! a footer when the session ends cleanly. The reader ([`parse_recording`]) stops at the first
//! truncated or corrupt block and says where and why.
//!
//! Bytes only: the server (`exbody::recording`) writes the files, flushing each block, and
//! reads them. Here so that the format builds without the server (the fuzz targets read it).

mod options;

pub use options::*;

use std::path::{Path, PathBuf};

use exbody_schema::{Control, MotionFrame, TwinState};
use serde::{Deserialize, Serialize};

/// Why a recording could not be read at all (a damaged tail is not an error: see
/// [`Recording::truncated`]), or a block not encoded.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct FormatError(pub String);

pub const MAGIC: &[u8; 8] = b"EXREC\0v1";
pub const FORMAT_VERSION: u32 = 1;
/// Tick entries per block: one second at 50 Hz.
pub const TICKS_PER_BLOCK: usize = 50;

pub const BLOCK_HEADER: u8 = 1;
pub const BLOCK_TICKS: u8 = 2;
pub const BLOCK_FOOTER: u8 = 3;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingHeader {
    pub format_version: u32,
    pub schema_version: u16,
    pub exbody_version: String,
    pub session_id: String,
    pub started_unix_secs: f64,
    /// The twin config TOML exactly as used.
    pub twin_config_toml: String,
    /// FNV-1a 64 of the URDF text the model was built from.
    pub urdf_hash: String,
    /// Controllers available, in order (the first is the default), with content hashes.
    pub controllers: Vec<ControllerInfo>,
    pub initial_source: String,
    /// The controller selected at the start (`serve --controller`); `None`: the default.
    #[serde(default)]
    pub initial_controller: Option<String>,
    pub control_hz: f64,
    pub physics_hz: f64,
    /// What the recording machine was (replays are bit-exact on the same build and machine).
    pub host: String,
    /// Set when this file was cut from a longer recording.
    pub trimmed_from: Option<String>,
    /// Set in a clip (`start_recording` … `stop_recording`): the clip starts at this tick. The
    /// file still holds every tick from 0 (the twin cannot be restored mid-run), so a replay
    /// steps to here without showing anything, then plays.
    #[serde(default)]
    pub clip_from_tick: Option<u64>,
    /// Reference shaping and balance takeover as the session ran (absent in recordings made
    /// before them: replayed without).
    #[serde(default)]
    pub loop_options: LoopOptions,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerInfo {
    pub name: String,
    pub hash: String,
    /// The policy manifest it was loaded from (`None`: built in).
    #[serde(default)]
    pub manifest: Option<String>,
}

/// Everything that entered the loop in one tick, and what came out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TickEntry {
    pub tick: u64,
    pub controls: Vec<Control>,
    /// The reference when it changed this tick (`reference_changed`), else `None`.
    pub reference: Option<MotionFrame>,
    pub reference_changed: bool,
    pub reference_stale: bool,
    pub velocity_cmd: [f64; 3],
    /// The base height command given with it; absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_height_cmd: Option<f64>,
    pub state: TwinState,
    pub compute_us: f64,
    /// How late the tick started against its schedule (µs, wall clock), in live sessions;
    /// absent in replays, headless runs and recordings made before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_late_us: Option<f64>,
    /// Age of the reference at this tick: the server's Unix time less the frame's capture
    /// stamp, ms, for live bus sources (camera or headset to the loop; `None` otherwise).
    #[serde(default)]
    pub reference_age_ms: Option<f64>,
    /// The active controller's inference was abandoned here (the hang guard); absent: no.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub inference_abandoned: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingFooter {
    pub ticks: u64,
    pub ended_unix_secs: f64,
    /// Records the recorder's queue had to drop (0 means the recording is complete).
    pub dropped_records: u64,
}

/// A recording read back.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    pub header: RecordingHeader,
    pub ticks: Vec<TickEntry>,
    pub footer: Option<RecordingFooter>,
    /// Why reading stopped early (a crash-truncated tail), if it did.
    pub truncated: Option<String>,
}

/// A recording as `exbody recordings dump` writes it: one CBOR map of what
/// [`parse_recording`] read.
#[derive(Debug, Serialize)]
pub struct Dump<'a> {
    pub header: &'a RecordingHeader,
    pub ticks: &'a [TickEntry],
    pub footer: Option<&'a RecordingFooter>,
    pub truncated: Option<&'a str>,
}

impl<'a> Dump<'a> {
    pub fn of(rec: &'a Recording) -> Self {
        Dump { header: &rec.header, ticks: &rec.ticks, footer: rec.footer.as_ref(), truncated: rec.truncated.as_deref() }
    }
}

impl Recording {
    pub fn duration_secs(&self) -> f64 {
        self.ticks.len() as f64 / self.header.control_hz
    }
}

/// FNV-1a 64-bit, for content hashes in headers (not cryptographic).
pub fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// A value as a block body (CBOR).
pub fn encode_body<T: Serialize>(value: &T) -> Result<Vec<u8>, FormatError> {
    let mut out = Vec::new();
    ciborium::into_writer(value, &mut out).map_err(|e| FormatError(format!("encoding a recording block: {e}")))?;
    Ok(out)
}

/// One block: kind, length, checksum, body.
pub fn encode_block(kind: u8, body: &[u8]) -> Result<Vec<u8>, FormatError> {
    let len = u32::try_from(body.len()).map_err(|_| FormatError("recording block over 4 GiB".into()))?;
    let mut out = Vec::with_capacity(body.len() + 9);
    out.push(kind);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
    out.extend_from_slice(body);
    Ok(out)
}

/// A whole recording as bytes (what the server writes a block at a time).
pub fn encode_recording(rec: &Recording) -> Result<Vec<u8>, FormatError> {
    let mut out = MAGIC.to_vec();
    out.extend(encode_block(BLOCK_HEADER, &encode_body(&rec.header)?)?);
    for chunk in rec.ticks.chunks(TICKS_PER_BLOCK) {
        out.extend(encode_block(BLOCK_TICKS, &encode_body(&chunk)?)?);
    }
    if let Some(f) = &rec.footer {
        out.extend(encode_block(BLOCK_FOOTER, &encode_body(f)?)?);
    }
    Ok(out)
}

/// Reads a recording from its bytes; `path` names it in messages and in the result. A
/// truncated or corrupt tail ends the read with `truncated` set; a file that is not a
/// recording, has no header first or another format version is an error.
pub fn parse_recording(path: &Path, bytes: &[u8]) -> Result<Recording, FormatError> {
    let name = path.display();
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(FormatError(format!("{name}: not an exbody recording (bad magic)")));
    }
    let mut pos = MAGIC.len();
    let mut header: Option<RecordingHeader> = None;
    let mut ticks: Vec<TickEntry> = Vec::new();
    let mut footer = None;
    let mut truncated = None;
    let mut block_index = 0usize;
    fn cbor<T: serde::de::DeserializeOwned>(body: &[u8], what: &str) -> Result<T, String> {
        ciborium::from_reader(body).map_err(|e| format!("{what}: {e}"))
    }
    while pos < bytes.len() {
        if bytes.len() - pos < 9 {
            truncated = Some(format!("block {block_index} at byte {pos}: incomplete block header"));
            break;
        }
        let kind = bytes[pos];
        let len = u32::from_le_bytes([bytes[pos + 1], bytes[pos + 2], bytes[pos + 3], bytes[pos + 4]]) as usize;
        let crc = u32::from_le_bytes([bytes[pos + 5], bytes[pos + 6], bytes[pos + 7], bytes[pos + 8]]);
        let start = pos + 9;
        if bytes.len() - start < len {
            truncated = Some(format!("block {block_index} at byte {pos}: {} of {len} bytes present", bytes.len() - start));
            break;
        }
        let body = &bytes[start..start + len];
        if crc32fast::hash(body) != crc {
            truncated = Some(format!("block {block_index} at byte {pos}: checksum mismatch"));
            break;
        }
        let decoded: Result<(), String> = match kind {
            BLOCK_HEADER => cbor(body, "header").map(|h| header = Some(h)),
            BLOCK_TICKS => cbor::<Vec<TickEntry>>(body, "ticks").map(|mut entries| ticks.append(&mut entries)),
            BLOCK_FOOTER => cbor(body, "footer").map(|f| footer = Some(f)),
            other => Err(format!("unknown block kind {other}")),
        };
        if let Err(e) = decoded {
            truncated = Some(format!("block {block_index} at byte {pos}: {e}"));
            break;
        }
        if header.is_none() {
            return Err(FormatError(format!("{name}: the first block is not a header")));
        }
        pos = start + len;
        block_index += 1;
    }
    let header = header.ok_or_else(|| FormatError(format!("{name}: no header (file truncated at {} bytes)", bytes.len())))?;
    if header.format_version != FORMAT_VERSION {
        return Err(FormatError(format!(
            "{name}: recording format {} is not supported (this build reads {FORMAT_VERSION})",
            header.format_version
        )));
    }
    Ok(Recording { path: path.to_path_buf(), header, ticks, footer, truncated })
}
