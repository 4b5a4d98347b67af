//! `cargo bench --bench stages`: criterion statistics for every pipeline stage on synth
//! frames, each group with its baseline in the same run (a memcpy of the bytes reprojection
//! must touch; classical fills beside the GAN). Whole-pipeline figures and a JSON summary
//! come from `depthfill bench --json FILE`.

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use depthfill::bench::three_car_holes;
use depthfill::geometry::{self, MeshConfig};
use depthfill::inpaint::classical::{Harmonic, RowBackground, Telea};
use depthfill::inpaint::gan::GanInpainter;
use depthfill::inpaint::Inpainter;
use depthfill::synth::{Sequence, SynthConfig};

fn sequence(width: usize, height: usize, frames: usize) -> Sequence {
    Sequence::new(SynthConfig {
        width,
        height,
        frames,
        seed: 2_000_000,
        ..SynthConfig::default()
    })
    .expect("valid synth configuration")
}

fn synth(c: &mut Criterion) {
    let seq = sequence(1024, 512, 100);
    let mut g = c.benchmark_group("synth");
    g.throughput(Throughput::Elements(1));
    let mut i = 0;
    g.bench_function("frame_1024x512", |b| {
        b.iter(|| {
            i += 1;
            seq.frame(i % 100)
        })
    });
    g.finish();
}

fn reproject(c: &mut Criterion) {
    let f = sequence(2048, 1024, 1).frame(0);
    let n = f.disparity.data.len();
    let mut g = c.benchmark_group("reproject_2048x1024");
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("reproject", |b| {
        b.iter(|| geometry::reproject(&f.disparity, &f.camera, Some(&f.mask), 1e9))
    });
    // The floor: disparity in, points (xyz f32), colour and flags out.
    let src = vec![1u8; n * 4 + n * (12 + 1 + 4)];
    let mut dst = vec![0u8; src.len()];
    g.bench_function("memcpy_floor", |b| {
        b.iter(|| dst.copy_from_slice(std::hint::black_box(&src)))
    });
    g.finish();
}

fn fill(c: &mut Criterion) {
    let f = sequence(1242, 375, 1).frame(0);
    let holes = three_car_holes(1242, 375);
    let model =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/depthfill-urban-v2.safetensors");
    let gan = GanInpainter::load(&model).expect("shipped model");
    let methods: Vec<(&str, Box<dyn Inpainter>)> = vec![
        ("row", Box::new(RowBackground)),
        ("harmonic", Box::new(Harmonic::default())),
        ("telea", Box::new(Telea::default())),
        ("gan", Box::new(gan)),
    ];
    let mut g = c.benchmark_group("fill_1242x375_3_car_holes");
    g.sample_size(10);
    g.throughput(Throughput::Elements(holes.count() as u64));
    for (name, m) in &methods {
        g.bench_with_input(BenchmarkId::from_parameter(name), &(), |b, _| {
            b.iter(|| m.inpaint(&f.ground_truth, &holes).expect("valid inputs"))
        });
    }
    g.finish();
}

fn mesh(c: &mut Criterion) {
    let f = sequence(1242, 375, 1).frame(0);
    let filled = Harmonic::default()
        .inpaint(&f.disparity, &f.mask)
        .expect("valid inputs");
    let cfg = MeshConfig::default();
    let mut g = c.benchmark_group("mesh_1242x375");
    g.sample_size(10);
    g.throughput(Throughput::Elements((1242 * 375) as u64));
    g.bench_function("grid", |b| {
        b.iter(|| geometry::mesh::grid_mesh(&filled, &f.camera, None, &cfg))
    });
    g.bench_function("adaptive", |b| {
        b.iter(|| geometry::mesh::adaptive_mesh(&filled, &f.camera, None, &cfg))
    });
    g.finish();
}

criterion_group!(stages, synth, reproject, fill, mesh);
criterion_main!(stages);
