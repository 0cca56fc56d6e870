//! The fuzz smoke: every fuzz target on its committed seed corpus and on seeded mutations of
//! it, on the stable toolchain (see the crate's docs for what this is and is not). A panic
//! fails the test with the seed, the mutation and where the input was written.

use std::path::PathBuf;

/// Mutations per seed file: about five seconds for all targets in a release build.
const PER_SEED: usize = 10_000;

fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus").join(target);
    let mut seeds: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("the seed corpus {} is committed: {e}", dir.display()))
        .map(|e| {
            let path = e.expect("a corpus entry").path();
            let name = path.file_name().expect("a file name").to_string_lossy().into_owned();
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
            (name, bytes)
        })
        .collect();
    seeds.sort();
    seeds
}

#[test]
fn every_fuzz_target_survives_its_corpus_and_seeded_mutations() {
    let failures = std::env::temp_dir().join("exbody-fuzz-smoke");
    for (name, target) in exbody_fuzz_targets::TARGETS {
        let seeds = corpus(name);
        assert!(!seeds.is_empty(), "no seeds for {name}");
        let t0 = std::time::Instant::now();
        let runs = exbody_fuzz_targets::smoke(name, target, &seeds, PER_SEED, &failures);
        assert_eq!(runs, seeds.len() * (PER_SEED + 1));
        println!("fuzz smoke {name}: {runs} inputs from {} seeds in {:.2} s", seeds.len(), t0.elapsed().as_secs_f64());
    }
}

#[test]
fn the_mutations_change_the_input_and_repeat_from_the_seed() {
    use exbody_fuzz_targets::{SplitMix64, mutate};
    let seed = b"HIERARCHY\nROOT Hips\n{\n OFFSET 0.0 1.0 2.5\n}\n".to_vec();
    let run = |s| {
        let mut rng = SplitMix64(s);
        (0..200).map(|_| mutate(&seed, b"other", &mut rng)).collect::<Vec<_>>()
    };
    let a = run(7);
    assert_eq!(a, run(7), "the same seed gives the same mutations");
    assert_ne!(a, run(8));
    let changed = a.iter().filter(|m| **m != seed).count();
    assert!(changed > 150, "only {changed} of 200 mutations changed the input");
    assert!(a.iter().any(|m| m.len() < seed.len()) && a.iter().any(|m| m.len() > seed.len()));
    assert!(a.iter().any(|m| String::from_utf8_lossy(m).contains("1e308") || String::from_utf8_lossy(m).contains("nan")));
}

/// The smoke reports a panicking target, with the input that did it on disk.
#[test]
fn a_panicking_target_is_reported_with_its_input() {
    fn fragile(data: &[u8]) {
        assert!(!data.contains(&0xff), "a byte the parser did not expect");
    }
    let dir = std::env::temp_dir().join(format!("exbody-fuzz-smoke-test-{}", std::process::id()));
    let seeds = vec![("s".to_owned(), b"abcdefgh".to_vec())];
    let r = std::panic::catch_unwind(|| exbody_fuzz_targets::smoke("fragile", fragile, &seeds, 2000, &dir));
    let msg = r.expect_err("a mutation writes 0xff").downcast::<String>().map(|b| *b).unwrap_or_default();
    assert!(msg.contains("fuzz target fragile panicked") && msg.contains("a byte the parser did not expect"), "{msg}");
    let written: Vec<_> = std::fs::read_dir(&dir).expect("the input is written").collect();
    assert_eq!(written.len(), 1);
    std::fs::remove_dir_all(&dir).ok();
}
