//! The fuzz corpus (`fuzz/corpus/`) replays without a panic, and a short seeded campaign of
//! mutants finds none; long campaigns run with `cargo run --release --example fuzz`.

use std::path::PathBuf;

use depthfill::fuzz::{self, Target};

fn corpus(target: Target) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target.name());
    let c = fuzz::read_corpus(&dir).unwrap_or_default();
    assert!(!c.is_empty(), "{} has no corpus", dir.display());
    c
}

#[test]
fn the_seeds_reach_frame_assembly() {
    // Otherwise the campaigns would only exercise early rejections.
    let scratch = tempfile::tempdir().unwrap();
    // (Plain images as disparity carry no f/t: they reach assembly and are refused there.)
    let seeds = fuzz::seeds(Target::Message);
    let (_, disparity) = seeds.iter().find(|(n, _)| n == "disparity_cdr").unwrap();
    assert_eq!(fuzz::message(disparity), 1);
    for (name, bytes) in fuzz::seeds(Target::Log) {
        assert_eq!(
            fuzz::log(&bytes, &scratch.path().join("x.mcap")),
            2,
            "{name}"
        );
    }
}

/// The corpus and `mutants` seeded mutants of it run without a panic.
fn never_panics(target: Target, mutants: u64) {
    let scratch = tempfile::tempdir().unwrap();
    let found = fuzz::campaign(
        target,
        &corpus(target),
        mutants,
        7,
        &scratch.path().join("input.mcap"),
        |_| {},
    );
    let report: Vec<String> = found.iter().map(|f| f.panic.clone()).collect();
    assert!(found.is_empty(), "{report:?}");
}

#[test]
fn message_corpus_and_mutants_never_panic() {
    never_panics(Target::Message, 20_000);
}

#[test]
fn log_corpus_and_mutants_never_panic() {
    never_panics(Target::Log, 1_000);
}
