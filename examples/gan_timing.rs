//! Times one generator forward, and forward + backward, at the training size.
//! `gan_timing WIDTH BATCH [forward]`.
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use depthfill::inpaint::gan::{Config, Generator};

fn main() -> anyhow::Result<()> {
    let width: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(16);
    let batch: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(4);
    let forward_only = std::env::args().nth(3).as_deref() == Some("forward");
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let g = Generator::new(
        Config::variant("full", width, 128).unwrap(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )?;
    let x = Tensor::randn(0f32, 0.5, (batch, 1, 128, 128), &dev)?;
    let mut m = vec![0f32; batch * 128 * 128];
    for v in m.iter_mut().skip(40 * 128).take(40 * 128) {
        *v = 1.0;
    }
    let mask = Tensor::from_vec(m, (batch, 1, 128, 128), &dev)?;
    for _ in 0..if forward_only { 10 } else { 2 } {
        let t = std::time::Instant::now();
        let (_, f) = g.forward(&x, &mask, None)?;
        let fwd = t.elapsed().as_secs_f64();
        if forward_only {
            println!("width {width} batch {batch}: forward {fwd:.3} s");
            continue;
        }
        let t = std::time::Instant::now();
        let _ = f.sum_all()?.backward()?;
        println!(
            "width {width} batch {batch}: forward {:.3} s, backward {:.3} s",
            fwd,
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
