//! The AMX bf16 convolution (`model::kernels::conv_bf16`).
//!
//! Exactness first: with inputs and weights already rounded to bf16, the bf16 path must equal
//! an f32 convolution of those rounded values up to f32 summation order (1e-5 relative), for
//! every conv shape the two trunks use (7×7/2 and 3×3 three-channel stems, 3×3/1, 3×3/2,
//! 1×1/2, Cin 16, output widths below, at and off multiples of 16, odd numbers of 16-channel
//! tiles, batch > 1). Then the real rounding error of a whole extractor, which is stated, not
//! hidden. On a CPU without AMX the tests check that bf16 is refused with a reason instead.

use candle_core::{Device, Tensor};
use surgscene::model::config::{ModelConfig, Variant};
use surgscene::model::extractor::Precision;
use surgscene::model::init::init_model;
use surgscene::model::kernels::amx::{self, bf16_to_f32, f32_to_bf16};
use surgscene::model::kernels::{Bf16Map, ConvWeights, Epilogue, PaddedNhwc};

fn cpu() -> Device {
    Device::Cpu
}

fn rand(shape: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1f32, shape, &cpu()).unwrap()
}

/// The tensor with every value rounded to the nearest bf16.
fn round_bf16(t: &Tensor) -> Tensor {
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(|x| bf16_to_f32(f32_to_bf16(x))).collect();
    Tensor::from_vec(v, t.dims(), &cpu()).unwrap()
}

/// max |a − b| / max |b|.
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(&b).map(|(x, y)| (x - y).abs() / scale).fold(0f32, f32::max)
}

/// Skip-with-a-check: where AMX is missing, bf16 must be refused and say why.
fn amx_or_refusal() -> bool {
    match amx::available() {
        Ok(()) => true,
        Err(why) => {
            let mut w = ConvWeights::from_oihw(&rand(&[16, 16, 3, 3]), None, 1, 1).unwrap();
            let e = w.enable_bf16().unwrap_err().to_string();
            assert!(e.contains("AMX") && e.contains(&why), "{e}");
            assert!(!w.has_bf16());
            eprintln!("AMX unavailable here ({why}): checked the refusal only");
            false
        }
    }
}

struct Case {
    batch: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

#[test]
fn bf16_conv_equals_f32_conv_of_rounded_operands() {
    if !amx_or_refusal() {
        return;
    }
    let cases = [
        // ImageNet stem 7×7/2 on 3 channels (one 32-value chunk per kernel row), width 40 → 20.
        Case { batch: 2, cin: 3, cout: 16, h: 23, w: 40, k: 7, stride: 2, pad: 3 },
        // CIFAR stem 3×3/1 on 3 channels; output 37 wide (two full segments + an overlapping tail).
        Case { batch: 1, cin: 3, cout: 32, h: 9, w: 37, k: 3, stride: 1, pad: 1 },
        // Cin 16 (a kernel row is 48 values: two chunks, the second half zero-weighted), 10 wide (< 16).
        Case { batch: 2, cin: 16, cout: 16, h: 8, w: 10, k: 3, stride: 1, pad: 1 },
        // Three 16-channel output tiles (one pair + one single), exactly 16 wide, 3 segments/task.
        Case { batch: 1, cin: 64, cout: 48, h: 5, w: 16, k: 3, stride: 1, pad: 1 },
        // Downsampling 3×3/2 and the 1×1/2 shortcut.
        Case { batch: 2, cin: 32, cout: 64, h: 17, w: 35, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 32, cout: 64, h: 18, w: 34, k: 1, stride: 2, pad: 0 },
        // Wide input channels (many K chunks).
        Case { batch: 1, cin: 128, cout: 32, h: 6, w: 19, k: 3, stride: 1, pad: 1 },
    ];
    for (i, c) in cases.iter().enumerate() {
        let x = round_bf16(&rand(&[c.batch, c.cin, c.h, c.w]));
        let wt = round_bf16(&rand(&[c.cout, c.cin, c.k, c.k]));
        let bias = rand(&[c.cout]);
        let conv = x.conv2d(&wt, c.pad, c.stride, 1, 1).unwrap();
        let (_, _, oh, ow) = conv.dims4().unwrap();
        let res = rand(&[c.batch, c.cout, oh, ow]);
        let xin = PaddedNhwc::from_nchw(&x, c.pad.max(1)).unwrap();
        let xb = Bf16Map::from_f32(&xin);
        let mut fast = ConvWeights::from_oihw(&wt, Some(&bias), c.stride, c.pad).unwrap();
        fast.enable_bf16().unwrap();
        for (relu, with_res, out_pad) in [(false, false, 1), (true, true, 1), (true, false, 0), (false, true, 2)] {
            let resp = PaddedNhwc::from_nchw(&res, out_pad).unwrap();
            let ep = Epilogue { residual: with_res.then_some(&resp), relu };
            let got = fast.forward_bf16(&xin, &xb, ep, out_pad).unwrap();
            assert_eq!((got.h, got.w, got.c, got.pad), (oh, ow, c.cout, out_pad));
            let mut want = conv.broadcast_add(&bias.reshape((1, c.cout, 1, 1)).unwrap()).unwrap();
            if with_res {
                want = (want + &res).unwrap();
            }
            if relu {
                want = want.relu().unwrap();
            }
            let d = rel_diff(&got.to_nchw(&cpu()).unwrap(), &want);
            assert!(d <= 1e-5, "case {i} (relu {relu}, residual {with_res}, out_pad {out_pad}): rel diff {d}");
            // Border pixels stay zero: the next conv reads them as padding.
            let g = &got;
            let border: f32 = (0..g.batch)
                .flat_map(|b| (0..g.hp()).flat_map(move |y| (0..g.wp()).map(move |x| (b, y, x))))
                .filter(|&(_, y, x)| !(out_pad..out_pad + oh).contains(&y) || !(out_pad..out_pad + ow).contains(&x))
                .map(|(b, y, x)| g.data[g.offset(b, y, x)..][..g.c].iter().map(|v| v.abs()).sum::<f32>())
                .sum();
            assert_eq!(border, 0.0, "case {i}: non-zero border");
        }
    }
}

#[test]
fn bf16_needs_sixteen_channel_outputs_and_a_matching_map() {
    if !amx_or_refusal() {
        return;
    }
    let mut w = ConvWeights::from_oihw(&rand(&[24, 16, 3, 3]), None, 1, 1).unwrap();
    let e = w.enable_bf16().unwrap_err().to_string();
    assert!(e.contains("multiple of 16"), "{e}");
    let mut w = ConvWeights::from_oihw(&rand(&[16, 16, 3, 3]), None, 1, 1).unwrap();
    let x = PaddedNhwc::zeros(1, 8, 8, 16, 1);
    let e = w.forward_bf16(&x, &Bf16Map::from_f32(&x), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("enable_bf16"), "{e}");
    w.enable_bf16().unwrap();
    let other = PaddedNhwc::zeros(1, 8, 9, 16, 1);
    let e = w.forward_bf16(&x, &Bf16Map::from_f32(&other), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("geometry"), "{e}");
}

/// The real error of bf16: a whole (random-weight) extractor in bf16 against f32. Stated
/// bound: 3e-2 of the largest feature; and it must differ at all (bf16 really ran).
#[test]
fn bf16_extractor_stays_close_to_f32_and_switches_back() {
    if !amx_or_refusal() {
        return;
    }
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    for variant in [Variant::Crop, Variant::Frame] {
        let mut cfg = ModelConfig::tiny(variant, vocab.clone());
        cfg.extractor.base_width = 16;
        if variant == Variant::Crop {
            cfg.extractor.crop_size = 48;
        }
        let (mut model, _) = init_model(cfg, 9, None, &cpu()).unwrap();
        model.extractor.fold_batchnorm().unwrap();
        let img = image::RgbImage::from_fn(160, 128, |x, y| image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, ((x * y + 7) % 256) as u8]));
        let boxes = [[0i64, 0, 159, 127], [10, 12, 60, 90], [70, 20, 150, 110]];
        let input = model.extractor.preprocess(&img, &boxes, &cpu()).unwrap();
        let f32_feats = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        model.extractor.set_precision(Precision::Bf16).unwrap();
        assert_eq!(model.extractor.precision(), Precision::Bf16);
        let bf16_feats = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        let d = rel_diff(&bf16_feats, &f32_feats);
        assert!(d > 0.0 && d <= 3e-2, "{variant:?}: bf16 vs f32 rel diff {d}");
        model.extractor.set_precision(Precision::F32).unwrap();
        let back = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        assert_eq!(rel_diff(&back, &f32_feats), 0.0, "{variant:?}: f32 again after switching back");
    }
}
