//! Per-layer speed of the fast convolutions, f32 (the default: 3×3/1 convs as Winograd F(2×2,
//! 3×3), `conv_winograd`; the direct AVX-512 kernel, `conv_direct`, beside it, timed in turn) vs
//! bf16 (AMX), on the shapes of the ImageNet ResNet18 trunk at a given frame size (paper widths):
//! where the extractor's time goes, layer by layer (issue #8). Random weights; the bf16 column
//! is the conv alone, the rounding of its input map to bf16 is its own column (the total adds
//! it, as the trunk does).
//!
//! ```text
//! RAYON_NUM_THREADS=2 [CONV_LAYERS_STAT=min] cargo run --release --example conv_layers -- [W H] [iters]
//! RAYON_NUM_THREADS=2 cargo run --release --example conv_layers -- crop [iters]
//! ```
//!
//! `CONV_LAYERS_BATCH=N` runs every layer on N images at once (six crops: `crop` with `N=6`).
//! `CONV_LAYERS_BASE=N` scales the widths to base width N (the default model's 16) instead of
//! the paper's 64. The `f32 ms` column is the path `forward` takes (Winograd, the direct
//! kernel or the `gemm` crate, `conv_direct::chosen_for`), `direct ms` the direct kernel
//! forced, `gemm ms` the `gemm` crate's path (`forward_gemm`), timed in turn.
//!
//! `crop`: the paper crop variant's trunk instead (CIFAR-stem ResNet18 on one 224×224 crop,
//! stride 1 until layer 2); its CBS blurs are not convolutions of this table.

use std::time::Instant;

use candle_core::{Device, Tensor};
use surgscene::model::kernels::{amx, Bf16Map, ConvWeights, Epilogue, PaddedNhwc};

/// The median, or with `CONV_LAYERS_STAT=min` the minimum: on a shared host whose load moves
/// medians by ±50 %, the fastest of many runs is the steadier measure of the kernel itself.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if std::env::var("CONV_LAYERS_STAT").is_ok_and(|s| s == "min") {
        return v[0];
    }
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let crop = args.first().is_some_and(|a| a == "crop");
    if crop {
        args.remove(0);
    }
    let args: Vec<usize> = args.iter().map(|a| a.parse()).collect::<Result<_, _>>()?;
    let (w, h, iters) = if crop {
        (224, 224, args.first().copied().unwrap_or(7))
    } else {
        (args.first().copied().unwrap_or(640), args.get(1).copied().unwrap_or(512), args.get(2).copied().unwrap_or(7))
    };
    let bf16 = amx::available();
    if let Err(why) = &bf16 {
        eprintln!("bf16 column skipped: {why}");
    }
    // (name, cin, cout, k, stride, pad, input h, input w, count in the trunk)
    let (h2, w2) = (h / 2, w / 2);
    let (h4, w4) = (h / 4, w / 4);
    let crop_layers = [
        ("stem 3x3/1", 3, 64, 3, 1, 1, h, w, 1),
        ("l1 3x3/1", 64, 64, 3, 1, 1, h, w, 4),
        ("l2 3x3/2", 64, 128, 3, 2, 1, h, w, 1),
        ("l2 1x1/2", 64, 128, 1, 2, 0, h, w, 1),
        ("l2 3x3/1", 128, 128, 3, 1, 1, h2, w2, 3),
        ("l3 3x3/2", 128, 256, 3, 2, 1, h2, w2, 1),
        ("l3 1x1/2", 128, 256, 1, 2, 0, h2, w2, 1),
        ("l3 3x3/1", 256, 256, 3, 1, 1, h4, w4, 3),
        ("l4 3x3/2", 256, 512, 3, 2, 1, h4, w4, 1),
        ("l4 1x1/2", 256, 512, 1, 2, 0, h4, w4, 1),
        ("l4 3x3/1", 512, 512, 3, 1, 1, h4 / 2, w4 / 2, 3),
    ];
    let frame_layers = [
        ("stem 7x7/2", 3, 64, 7, 2, 3, h, w, 1),
        ("l1 3x3/1", 64, 64, 3, 1, 1, h4, w4, 4),
        ("l2 3x3/2", 64, 128, 3, 2, 1, h4, w4, 1),
        ("l2 1x1/2", 64, 128, 1, 2, 0, h4, w4, 1),
        ("l2 3x3/1", 128, 128, 3, 1, 1, h4 / 2, w4 / 2, 3),
        ("l3 3x3/2", 128, 256, 3, 2, 1, h4 / 2, w4 / 2, 1),
        ("l3 1x1/2", 128, 256, 1, 2, 0, h4 / 2, w4 / 2, 1),
        ("l3 3x3/1", 256, 256, 3, 1, 1, h4 / 4, w4 / 4, 3),
        ("l4 3x3/2", 256, 512, 3, 2, 1, h4 / 4, w4 / 4, 1),
        ("l4 1x1/2", 256, 512, 1, 2, 0, h4 / 4, w4 / 4, 1),
        ("l4 3x3/1", 512, 512, 3, 1, 1, h4 / 8, w4 / 8, 3),
    ];
    let base: usize = std::env::var("CONV_LAYERS_BASE").ok().map(|v| v.parse()).transpose()?.unwrap_or(64);
    let scale = |c: usize| if c == 3 { 3 } else { c * base / 64 };
    let layers = (if crop { crop_layers } else { frame_layers }).map(|(name, cin, cout, k, s, p, ih, iw, count)| (name, scale(cin), scale(cout), k, s, p, ih, iw, count));
    let batch: usize = std::env::var("CONV_LAYERS_BATCH").ok().map(|v| v.parse()).transpose()?.unwrap_or(1);
    let stat = if std::env::var("CONV_LAYERS_STAT").is_ok_and(|s| s == "min") { "min" } else { "median" };
    println!("{batch} × {w}x{h}, base width {base}, {} threads, {stat} of {iters}", rayon::current_num_threads());
    println!("{:<12} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}", "layer", "count", "GFLOP", "f32 ms", "direct ms", "gemm ms", "bf16 ms", "f32 GF/s", "bf16 GF/s", "round ms");
    let (mut tot32, mut totd, mut totgemm, mut tot16, mut totg) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (name, cin, cout, k, s, p, ih, iw, count) in layers {
        let x = Tensor::randn(0f32, 1f32, (batch, cin, ih, iw), &Device::Cpu)?;
        let wt = Tensor::randn(0f32, 0.1f32, (cout, cin, k, k), &Device::Cpu)?;
        let b = Tensor::zeros(cout, candle_core::DType::F32, &Device::Cpu)?;
        let xin = PaddedNhwc::from_nchw(&x, p.max(1))?;
        let mut conv = ConvWeights::from_oihw(&wt, Some(&b), s, p)?;
        let (oh, ow) = conv.out_size(ih, iw)?;
        let gflop = 2.0 * (batch * oh * ow * cout * cin * k * k) as f64 / 1e9;
        let ep = Epilogue { residual: None, relu: true };
        let mut direct = conv.clone();
        direct.disable_winograd();
        direct.force_direct();
        // f32, direct and gemm in turn, so a drift of the host's speed reaches all three.
        let (mut t32, mut td, mut tg) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..iters {
            for (conv, times) in [(&conv, &mut t32), (&direct, &mut td)] {
                let t = Instant::now();
                std::hint::black_box(conv.forward(&xin, ep, 1).unwrap());
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let t = Instant::now();
            std::hint::black_box(conv.forward_gemm(&xin, ep, 1).unwrap());
            tg.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let (t32, td, tgemm) = (median(t32), median(td), median(tg));
        let mut round_ms = f64::NAN;
        let t16 = if bf16.is_ok() {
            conv.enable_bf16()?;
            let xb = Bf16Map::from_f32(&xin);
            round_ms = median((0..iters).map(|_| {
                let t = Instant::now();
                std::hint::black_box(Bf16Map::from_f32(&xin));
                t.elapsed().as_secs_f64() * 1e3
            }).collect());
            median((0..iters).map(|_| {
                let t = Instant::now();
                std::hint::black_box(conv.forward_bf16(&xb, ep, 1).unwrap());
                t.elapsed().as_secs_f64() * 1e3
            }).collect())
        } else {
            f64::NAN
        };
        println!("{name:<12} {count:>6} {gflop:>9.3} {t32:>9.2} {td:>9.2} {tgemm:>9.2} {t16:>9.2} {:>9.1} {:>9.1} {round_ms:>9.2}", gflop / t32 * 1e3, gflop / t16 * 1e3);
        totgemm += tgemm * count as f64;
        tot16 += round_ms * count as f64;
        tot32 += t32 * count as f64;
        totd += td * count as f64;
        tot16 += t16 * count as f64;
        totg += gflop * count as f64;
    }
    println!("{:<12} {:>6} {totg:>9.3} {tot32:>9.2} {totd:>9.2} {totgemm:>9.2} {tot16:>9.2} {:>9.1} {:>9.1}", "all convs", "", totg / tot32 * 1e3, totg / tot16 * 1e3);
    println!("(GFLOP as a direct conv counts them: the f32 column's rate is an effective one where Winograd runs)");
    Ok(())
}
