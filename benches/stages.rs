//! `cargo bench --bench stages [-- --json FILE]`: throughput of the pipeline stages on synth
//! frames, each next to a baseline measured in the same process (a memcpy of the bytes the
//! stage must touch), so ratios stay meaningful on a shared, noisy machine.

use std::time::{Duration, Instant};

use depthfill::geometry::{self, MeshConfig};
use depthfill::inpaint::{classical::Harmonic, Inpainter};
use depthfill::synth::{Sequence, SynthConfig};

/// Median seconds per call over enough repetitions to fill `budget`.
fn time(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while start.elapsed() < budget || samples.len() < 5 {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64());
    }
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

fn main() {
    let json_out = std::env::args().skip_while(|a| a != "--json").nth(1);
    let budget = Duration::from_secs(3);
    let mut results = serde_json::Map::new();
    let mut put = |k: &str, v: f64| {
        println!("{k:<44} {v:>12.4}");
        results.insert(k.into(), v.into());
    };

    // synth: one input + ground-truth pair at 1024×512 (issue target ≥ 10 fps).
    let seq = Sequence::new(SynthConfig {
        width: 1024,
        height: 512,
        frames: 100,
        seed: 2_000_000,
        ..SynthConfig::default()
    })
    .unwrap();
    let mut i = 0;
    let s = time(budget, || {
        std::hint::black_box(seq.frame(i % 100));
        i += 1;
    });
    put("synth_1024x512_pairs_per_s", 1.0 / s);

    // Reprojection at 2048×1024 against its memory-bound floor: a copy of the disparity it
    // reads and the points it writes.
    let big = Sequence::new(SynthConfig {
        width: 2048,
        height: 1024,
        frames: 1,
        seed: 2_000_000,
        ..SynthConfig::default()
    })
    .unwrap()
    .frame(0);
    let cam = big.camera;
    let n = big.disparity.data.len();
    let rs = time(budget, || {
        std::hint::black_box(geometry::reproject(
            &big.disparity,
            &cam,
            Some(&big.mask),
            1e9,
        ));
    });
    let src = vec![0u8; n * 4 + n * (12 + 1 + 4)];
    let mut dst = vec![0u8; src.len()];
    let ms = time(budget, || {
        dst.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(&dst);
    });
    put("reproject_2048x1024_mpixel_per_s", n as f64 / rs / 1e6);
    put("reproject_over_memcpy_floor", rs / ms);

    // Hole filling and meshing on a 1024×512 frame with its obstacle mask.
    let f = seq.frame(5);
    let hs = time(budget, || {
        std::hint::black_box(Harmonic::default().inpaint(&f.disparity, &f.mask).unwrap());
    });
    put("harmonic_fill_1024x512_ms", hs * 1e3);
    put("harmonic_fill_hole_pixels", f.mask.count() as f64);
    let filled = Harmonic::default().inpaint(&f.disparity, &f.mask).unwrap();
    let cfg = MeshConfig::default();
    let gs = time(budget, || {
        std::hint::black_box(geometry::mesh::grid_mesh(&filled, &f.camera, None, &cfg));
    });
    let (adaptive, stats) = geometry::mesh::adaptive_mesh(&filled, &f.camera, None, &cfg);
    let as_ = time(budget, || {
        std::hint::black_box(geometry::mesh::adaptive_mesh(
            &filled, &f.camera, None, &cfg,
        ));
    });
    let grid = geometry::mesh::grid_mesh(&filled, &f.camera, None, &cfg);
    put(
        "grid_mesh_1024x512_mpixel_per_s",
        (1024.0 * 512.0) / gs / 1e6,
    );
    put(
        "adaptive_mesh_1024x512_mpixel_per_s",
        (1024.0 * 512.0) / as_ / 1e6,
    );
    put("grid_triangles", grid.triangles.len() as f64);
    put("adaptive_triangles", adaptive.triangles.len() as f64);
    put("adaptive_max_depth_deviation", stats.max_deviation as f64);
    put("adaptive_mean_depth_deviation", stats.mean_deviation as f64);

    if let Some(p) = json_out {
        std::fs::write(&p, serde_json::to_string_pretty(&results).unwrap()).unwrap();
        println!("wrote {p}");
    }
}
