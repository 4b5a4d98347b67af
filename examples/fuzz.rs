//! Long fuzzing campaigns: `cargo run --release --example fuzz -- TARGET ITERATIONS [SEED]`
//! (targets: message, log). Starts from `fuzz/corpus/TARGET/` (written from the built-in
//! seeds when empty) and saves panicking inputs to `fuzz/findings/TARGET/`.
use std::path::PathBuf;

use depthfill::fuzz::{self, Target};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let target = args
        .next()
        .and_then(|t| Target::parse(&t))
        .ok_or_else(|| anyhow::anyhow!("usage: fuzz message|log ITERATIONS [SEED]"))?;
    let iterations: u64 = args.next().map_or(Ok(100_000), |s| s.parse())?;
    let seed: u64 = args.next().map_or(Ok(0), |s| s.parse())?;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let corpus_dir = root.join("corpus").join(target.name());
    std::fs::create_dir_all(&corpus_dir)?;
    if fuzz::read_corpus(&corpus_dir)?.is_empty() {
        for (name, bytes) in fuzz::seeds(target) {
            std::fs::write(corpus_dir.join(name), bytes)?;
        }
    }
    let corpus = fuzz::read_corpus(&corpus_dir)?;
    // The log target's current input lives here, so an abort (not a panic) leaves it behind.
    let scratch = root.join("findings").join(target.name());
    std::fs::create_dir_all(&scratch)?;
    let t = std::time::Instant::now();
    let findings = fuzz::campaign(
        target,
        &corpus,
        iterations,
        seed,
        &scratch.join("last_input.mcap"),
        |i| {
            if i % 100_000 == 0 {
                eprintln!("{i} inputs, {:.0} s", t.elapsed().as_secs_f64());
            }
        },
    );
    let out = root.join("findings").join(target.name());
    for (k, f) in findings.iter().enumerate() {
        std::fs::create_dir_all(&out)?;
        let p = out.join(format!("finding_{seed}_{k}"));
        std::fs::write(&p, &f.input)?;
        println!("{}: {}", p.display(), f.panic);
    }
    println!(
        "{}: {} inputs ({} corpus + {iterations} mutants, seed {seed}) in {:.1} s, {} panics",
        target.name(),
        corpus.len() as u64 + iterations,
        corpus.len(),
        t.elapsed().as_secs_f64(),
        findings.len()
    );
    Ok(())
}
