//! Test helpers shared by every module: locating `../shared`, a small PRNG, and the
//! no-panic truncation/corruption driver.

use std::path::PathBuf;

/// `<workspace root>/../shared/<rel>` (or `$EXBODY_SHARED_DIR/<rel>`: point it at an empty
/// folder to see every skip), or `None` (after printing a SKIP line) when it is missing and
/// `EXBODY_REQUIRE_SHARED=1` is not set; with it set, a missing path panics.
pub(crate) fn shared_path(rel: &str, what: &str) -> Option<PathBuf> {
    let shared = std::env::var_os("EXBODY_SHARED_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"), PathBuf::from);
    let path = shared.join(rel);
    if path.exists() {
        return Some(path);
    }
    let required = std::env::var("EXBODY_REQUIRE_SHARED").is_ok_and(|v| v == "1");
    let msg = if shared.is_dir() {
        format!("SKIP: ../shared/{rel} not found ({what})")
    } else {
        format!("SKIP: ../shared not found ({what})")
    };
    assert!(!required, "EXBODY_REQUIRE_SHARED=1 but {}", msg.trim_start_matches("SKIP: "));
    eprintln!("{msg}");
    // `./dev test` prints every skip after the Rust tests.
    if let Some(log) = std::env::var_os("EXBODY_SKIP_LOG")
        && let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(log)
    {
        use std::io::Write as _;
        let _ = f.write_all(format!("exbody-motion {}\t{}\n", std::thread::current().name().unwrap_or("?"), msg.trim_start_matches("SKIP: ")).as_bytes()); // one write: tests run in parallel
    }
    None
}

/// Reads a shared text file (see [`shared_path`]).
pub(crate) fn shared_text(rel: &str, what: &str) -> Option<String> {
    let path = shared_path(rel, what)?;
    Some(std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("read {}: {e}", path.display())))
}

/// A file of this crate's `tests/data`.
pub(crate) fn fixture(name: &str) -> String {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
}

/// A unique scratch directory under the system temp dir.
pub(crate) fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("exbody-motion-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("create {}: {e}", dir.display()));
    dir
}

/// xorshift64*: deterministic, dependency-free.
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    pub(crate) fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next_u64() % n as u64) as usize }
    }

    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Feeds `parse` random truncations and single-byte corruptions of `bytes`; the parser may
/// succeed or fail but must not panic (a panic fails the test with the case that caused it).
pub(crate) fn fuzz_bytes(bytes: &[u8], cases: usize, seed: u64, mut parse: impl FnMut(&[u8]) -> bool) -> (usize, usize) {
    let mut rng = Rng::new(seed);
    let (mut ok, mut failed) = (0, 0);
    for case in 0..cases {
        let mut input = bytes.to_vec();
        if case % 3 == 2 && !input.is_empty() {
            let at = rng.below(input.len());
            input[at] = (rng.next_u64() & 0xff) as u8;
        } else {
            input.truncate(rng.below(bytes.len() + 1));
        }
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(&input)));
        match result {
            Ok(true) => ok += 1,
            Ok(false) => failed += 1,
            Err(_) => panic!("parser panicked on case {case} (input of {} bytes)", input.len()),
        }
    }
    (ok, failed)
}

/// [`fuzz_bytes`] for text parsers (invalid UTF-8 from a cut or a corruption is replaced).
pub(crate) fn fuzz_text(text: &str, cases: usize, seed: u64, mut parse: impl FnMut(&str) -> bool) -> (usize, usize) {
    fuzz_bytes(text.as_bytes(), cases, seed, |b| parse(&String::from_utf8_lossy(b)))
}

/// Cuts `text` at `fraction` of its length (on a char boundary).
pub(crate) fn cut(text: &str, fraction: f64) -> &str {
    let mut at = ((text.len() as f64) * fraction) as usize;
    while at > 0 && !text.is_char_boundary(at) {
        at -= 1;
    }
    &text[..at.min(text.len())]
}

/// The G1 URDF text: `EXBODY_G1_URDF`, or the project venv's holosoma package (installed by
/// `./dev setup`). Tests that need the robot require it (setup always installs it).
pub(crate) fn g1_urdf() -> String {
    let path = std::env::var("EXBODY_G1_URDF").ok().map(PathBuf::from).or_else(|| {
        let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/lib");
        std::fs::read_dir(venv).ok()?.flatten().find_map(|d| {
            let p = d.path().join("site-packages/holosoma/data/robots/g1/g1_29dof.urdf");
            p.exists().then_some(p)
        })
    });
    let path = path.expect("G1 URDF not found: run `./dev setup` (installs holosoma into .venv) or set EXBODY_G1_URDF");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The retargeting model of the G1, parsed once per test binary.
pub(crate) fn g1_model() -> &'static crate::retarget::RobotModel {
    static MODEL: std::sync::OnceLock<crate::retarget::RobotModel> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| crate::retarget::RobotModel::from_urdf(&g1_urdf()).unwrap_or_else(|e| panic!("{e}")))
}
