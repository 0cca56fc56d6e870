//! What the integration test files share.

#![allow(dead_code)]

use std::path::PathBuf;

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A file or a visible skip (`SKIP: ...` on stderr; with `EXBODY_REQUIRE_SHARED=1` a panic).
pub fn needed(rel_to_repo: &str, what: &str) -> Option<PathBuf> {
    // `$EXBODY_SHARED_DIR` stands in for `../shared` (an empty folder shows every skip).
    let p = match (rel_to_repo.strip_prefix("../shared/"), std::env::var_os("EXBODY_SHARED_DIR")) {
        (Some(rest), Some(dir)) => PathBuf::from(dir).join(rest),
        _ => repo_root().join(rel_to_repo),
    };
    if p.exists() {
        return Some(p);
    }
    let msg = format!("SKIP: {} not found ({what})", p.display());
    assert!(std::env::var("EXBODY_REQUIRE_SHARED").as_deref() != Ok("1"), "EXBODY_REQUIRE_SHARED=1 but {msg}");
    eprintln!("{msg}");
    if let Some(log) = std::env::var_os("EXBODY_SKIP_LOG")
        && let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(log)
    {
        use std::io::Write as _;
        let _ = f.write_all(format!("exbody {}\t{}\n", std::thread::current().name().unwrap_or("?"), msg.trim_start_matches("SKIP: ")).as_bytes()); // one write: tests run in parallel
    }
    None
}
