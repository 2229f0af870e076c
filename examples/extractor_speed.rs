//! Extractor speed, fast NHWC kernels vs candle's conv2d, interleaved in one process so both
//! see the same machine load (issue #8). Paper sizes (base width 64), random weights, folded BN.
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release --example extractor_speed -- [rounds]
//! ```
//! Prints per case the median ms of each backend, GFLOP/s and the share of the 2-thread fp32
//! FMA peak measured on the reference machine (176 GFLOP/s per thread, PERF_BASELINE.md).

use std::time::Instant;

use candle_core::Device;
use surgscene::model::config::{ModelConfig, Variant};
use surgscene::model::extractor::ConvBackend;
use surgscene::model::init::init_model;

/// Multiply-accumulates of the trunk, from docs/PERF_BASELINE (2 FLOP each).
fn gflop(variant: Variant) -> f64 {
    match variant {
        Variant::Crop => 54.4,
        Variant::Frame => 23.7,
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// GFLOP/s of one plain 1024³ f32 GEMM per thread (the `gemm` crate, the f32 convs' fallback
/// where AVX-512 is missing), run in the same rounds: on a shared machine it says what the
/// cores deliver now.
fn gemm_gflops(threads: usize) -> f64 {
    let n = 1024;
    let (a, b) = (vec![1.0f32; n * n], vec![0.5f32; n * n]);
    let mut c = vec![0f32; n * n];
    let t = Instant::now();
    // SAFETY: three n × n row-major buffers.
    unsafe {
        gemm::gemm(
            n, n, n, c.as_mut_ptr(), 1, n as isize, false, a.as_ptr(), 1, n as isize, b.as_ptr(), 1, n as isize,
            0.0, 1.0, false, false, false, gemm::Parallelism::Rayon(threads),
        );
    }
    2.0 * (n * n * n) as f64 / t.elapsed().as_secs_f64() / 1e9
}

fn main() -> anyhow::Result<()> {
    let rounds: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let threads = rayon::current_num_threads();
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    println!("threads {threads}, rounds {rounds}");
    println!(
        "| case | threads | candle ms | fast ms | speed-up | fast GFLOP/s | % of {:.0} GFLOP/s peak | plain GEMM GFLOP/s now | fast / GEMM | max rel diff |",
        176.0 * threads as f64
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for variant in [Variant::Frame, Variant::Crop] {
        let (mut model, _) = init_model(ModelConfig::paper(variant, vocab.clone()), 7, None, &Device::Cpu)?;
        model.extractor.fold_batchnorm()?;
        let (w, h) = (1280u32, 1024u32);
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x ^ y) % 256) as u8]));
        // One box: one 224² crop (crop variant), one RoI (frame variant; the trunk dominates).
        let boxes = [[100i64, 80, 600, 500]];
        let input = model.extractor.preprocess(&img, &boxes, &Device::Cpu)?;
        let mut times = [vec![], vec![]];
        let mut gemm_now = vec![];
        let mut outs = [None, None];
        for r in 0..=rounds {
            gemm_now.push(gemm_gflops(threads));
            for (i, backend) in [ConvBackend::Candle, ConvBackend::Fast].into_iter().enumerate() {
                model.extractor.set_conv_backend(backend)?;
                let t = Instant::now();
                let f = model.extractor.features(&input, &boxes, (w, h), false)?;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if r > 0 {
                    times[i].push(ms); // round 0 warms up
                }
                outs[i] = Some(f);
            }
        }
        let (a, b) = (outs[0].take().unwrap(), outs[1].take().unwrap());
        let scale = a.abs()?.max_all()?.to_scalar::<f32>()?;
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()? / scale;
        let (c, f) = (median(&mut times[0]), median(&mut times[1]));
        let gf = gflop(variant) / (f / 1e3);
        let g = median(&mut gemm_now);
        let name = match variant {
            Variant::Crop => "crop 224² (paper CIFAR ResNet18 + CBS)",
            Variant::Frame => "frame 640×512 (ImageNet ResNet18 trunk)",
        };
        println!(
            "| {name} | {threads} | {c:.1} | {f:.1} | {:.2}× | {gf:.0} | {:.0}% | {g:.0} | {:.0}% | {diff:.1e} |",
            c / f,
            100.0 * gf / (176.0 * threads as f64),
            100.0 * gf / g
        );
    }
    Ok(())
}
