//! The fast NHWC inference kernels (`model::kernels`) against candle's own ops, kernel by
//! kernel (random shapes: stride 2, padding, odd sizes, batch > 1) and as whole extractors
//! (fast vs candle, both variants): all within 1e-4 relative to the largest reference value.
//!
//! The AMX bf16 convolution (`kernels::conv_bf16`), exactness first: with inputs and weights
//! already rounded to bf16 it must equal an f32 convolution of those rounded values up to f32
//! summation order (1e-5 relative), for every conv shape the two trunks use (7×7/2 and 3×3
//! three-channel stems, 3×3/1, 3×3/2, 1×1/2, Cin 16, output widths below, at and off multiples
//! of 16, odd numbers of 16-channel tiles, batch > 1). Then the real rounding error of a whole
//! extractor, which is stated, not hidden. On a CPU without AMX the bf16 tests check that bf16
//! is refused with a reason instead.

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use surgscene::model::config::{ModelConfig, Variant};
use surgscene::model::extractor::conv_bn::depthwise3x3;
use surgscene::model::extractor::roi_align;
use surgscene::model::extractor::ConvBackend;
use surgscene::model::init::init_model;
use surgscene::model::extractor::Precision;
use surgscene::model::kernels::amx::{self, bf16_to_f32, f32_to_bf16};
use surgscene::model::kernels::{conv_direct, conv_pooled, conv_winograd, conv_smoothed, pool, Bf16Map, Bf16Outputs, ConvWeights, DepthwiseWeights, Epilogue, PaddedNhwc, Residual};

const TOL: f32 = 1e-4;

fn cpu() -> Device {
    Device::Cpu
}

fn rand(shape: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1f32, shape, &cpu()).unwrap()
}

/// max |a − b| / max |b|.
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(&b).map(|(x, y)| (x - y).abs() / scale).fold(0f32, f32::max)
}

fn relu_if(t: Tensor, relu: bool) -> Tensor {
    if relu {
        t.relu().unwrap()
    } else {
        t
    }
}

/// Largest |value| on the border of a padded map.
fn border_max(p: &PaddedNhwc) -> f32 {
    let mut m = 0f32;
    for b in 0..p.batch {
        for y in 0..p.hp() {
            for x in 0..p.wp() {
                let inside = (p.pad..p.pad + p.h).contains(&y) && (p.pad..p.pad + p.w).contains(&x);
                if !inside {
                    let o = p.offset(b, y, x);
                    m = p.data[o..o + p.c].iter().fold(m, |m, v| m.max(v.abs()));
                }
            }
        }
    }
    m
}

#[derive(Debug)]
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

/// The tensors of one case: input, weight, bias, the plain conv, and a residual of its shape.
fn case_tensors(c: &Case, round: fn(&Tensor) -> Tensor) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
    let x = round(&rand(&[c.batch, c.cin, c.h, c.w]));
    let wt = round(&rand(&[c.cout, c.cin, c.k, c.k]));
    let bias = rand(&[c.cout]);
    let conv = x.conv2d(&wt, c.pad, c.stride, 1, 1).unwrap();
    let (_, _, oh, ow) = conv.dims4().unwrap();
    let res = rand(&[c.batch, c.cout, oh, ow]);
    (x, wt, bias, conv, res)
}

/// `act(conv + bias [+ res])`, the reference of a fused epilogue.
fn reference_epilogue(conv: &Tensor, bias: &Tensor, res: &Tensor, with_res: bool, relu: bool) -> Tensor {
    let cout = bias.dims1().unwrap();
    let mut want = conv.broadcast_add(&bias.reshape((1, cout, 1, 1)).unwrap()).unwrap();
    if with_res {
        want = (want + res).unwrap();
    }
    relu_if(want, relu)
}

/// The (relu, residual, output border) combinations every conv case runs with.
const EPILOGUES: [(bool, bool, usize); 4] = [(false, false, 1), (true, true, 1), (true, false, 0), (false, true, 2)];

/// Every case × every epilogue: the fast conv (f32, or bf16 on AMX) against candle's conv2d
/// of the same (possibly pre-rounded) operands, within `tol` of the largest value, with a
/// zero border (the next conv reads it as its padding). The input border is wider than the
/// padding, as the shortcut sees it.
fn check_conv_cases(cases: &[Case], round: fn(&Tensor) -> Tensor, tol: f32, bf16: bool) {
    for (i, c) in cases.iter().enumerate() {
        let (x, wt, bias, conv, res) = case_tensors(c, round);
        let (_, _, oh, ow) = conv.dims4().unwrap();
        let xin = PaddedNhwc::from_nchw(&x, c.pad.max(1)).unwrap();
        let mut fast = ConvWeights::from_oihw(&wt, Some(&bias), c.stride, c.pad).unwrap();
        let xb = bf16.then(|| {
            fast.enable_bf16().unwrap();
            assert!(!fast.is_direct(), "case {i}: the f32 panels are kept beside the bf16 tiles");
            Bf16Map::from_f32(&xin)
        });
        for (relu, with_res, out_pad) in EPILOGUES {
            let resp = PaddedNhwc::from_nchw(&res, out_pad).unwrap();
            let ep = Epilogue { residual: with_res.then_some(Residual::F32(&resp)), relu };
            let got = match &xb {
                Some(xb) => {
                    let got = fast.forward_bf16(xb, ep, out_pad).unwrap();
                    // The copy rounded in the epilogue is the rounded output, border and
                    // slack included, written alone or beside the f32 output, which does
                    // not change.
                    let (same, both) = fast.forward_bf16_to(xb, ep, out_pad, Bf16Outputs::Both).unwrap();
                    let (none, alone) = fast.forward_bf16_to(xb, ep, out_pad, Bf16Outputs::Bf16).unwrap();
                    assert!(none.is_none());
                    assert_eq!(same.unwrap().data, got.data, "case {i}: rounding in the epilogue changed the f32 output");
                    let want16 = Bf16Map::from_f32(&got);
                    for rounded in [both.unwrap(), alone.unwrap()] {
                        assert_eq!(rounded.geometry(), want16.geometry());
                        assert!(rounded.values() == want16.values(), "case {i}: the epilogue's bf16 copy differs from rounding the output");
                    }
                    if with_res {
                        check_bf16_residual(&format!("case {i}"), &res, out_pad, |r| fast.forward_bf16_to(xb, Epilogue { residual: Some(r), relu }, out_pad, Bf16Outputs::Both).unwrap());
                        check_onto_residual(&format!("case {i}"), &fast, xb, &res, relu, out_pad);
                    }
                    got
                }
                None => {
                    // The direct kernel where it applies and is chosen (`conv_direct::chosen_for`:
                    // every such conv with AVX-512, fewer with AVX2), forced where it applies,
                    // and the GEMM fallback always.
                    let chosen = conv_direct::available() && c.cout % 16 == 0 && conv_direct::chosen_for(c.k, c.stride, c.cin);
                    assert_eq!(fast.is_direct(), chosen, "case {i}: which f32 kernel runs");
                    let want = reference_epilogue(&conv, &bias, &res, with_res, relu);
                    let mut forced = fast.clone();
                    forced.disable_winograd();
                    forced.force_direct();
                    assert_eq!(forced.is_direct(), conv_direct::available() && c.cout % 16 == 0, "case {i}: forced direct kernel");
                    for (path, got) in [("GEMM path", fast.forward_gemm(&xin, ep, out_pad).unwrap()), ("forced direct kernel", forced.forward(&xin, ep, out_pad).unwrap())] {
                        let d = rel_diff(&got.to_nchw(&cpu()).unwrap(), &want);
                        assert!(d <= tol, "case {i} (relu {relu}, residual {with_res}, out_pad {out_pad}): {path} rel diff {d}");
                        assert_eq!(border_max(&got), 0.0, "case {i}: {path}: non-zero border");
                    }
                    fast.forward(&xin, ep, out_pad).unwrap()
                }
            };
            assert_eq!((got.h, got.w, got.c, got.pad), (oh, ow, c.cout, out_pad));
            let want = reference_epilogue(&conv, &bias, &res, with_res, relu);
            let d = rel_diff(&got.to_nchw(&cpu()).unwrap(), &want);
            assert!(d <= tol, "case {i} (relu {relu}, residual {with_res}, out_pad {out_pad}): rel diff {d}");
            assert_eq!(border_max(&got), 0.0, "case {i}: non-zero border");
        }
    }
}

/// A bf16 residual (the bf16 trunk's residual stream) adds exactly what an f32 residual of the
/// same values adds: `run` with `res` rounded to bf16, given once as a bf16 map and once as an
/// f32 map of the rounded values, writes the same bits into both outputs.
fn check_bf16_residual(name: &str, res: &Tensor, out_pad: usize, run: impl Fn(Residual) -> (Option<PaddedNhwc>, Option<Bf16Map>)) {
    let rounded = PaddedNhwc::from_nchw(&round_bf16(res), out_pad).unwrap();
    let res16 = Bf16Map::from_f32(&rounded);
    let (want, want16) = run(Residual::F32(&rounded));
    let (got, got16) = run(Residual::Bf16(&res16));
    assert!(got.unwrap().data == want.unwrap().data, "{name}: a bf16 residual adds other values than the same residual in f32");
    assert!(got16.unwrap().values() == want16.unwrap().values(), "{name}: bf16 residual: the rounded output differs");
}

/// The bf16 conv written over its residual's own map (`forward_bf16_onto`, the bf16 trunk's
/// residual add) gives the bits of the same residual added into a fresh map, border and slack
/// included: on row plans every row's last segment recomputes pixels of the one before, which
/// must not get the residual twice.
fn check_onto_residual(name: &str, conv: &ConvWeights, xb: &Bf16Map, res: &Tensor, relu: bool, out_pad: usize) {
    let res16 = Bf16Map::from_f32(&PaddedNhwc::from_nchw(res, out_pad).unwrap());
    let (_, want) = conv.forward_bf16_to(xb, Epilogue { residual: Some(Residual::Bf16(&res16)), relu }, out_pad, Bf16Outputs::Bf16).unwrap();
    let want = want.unwrap();
    let got = conv.forward_bf16_onto(xb, relu, Bf16Map::from_f32(&PaddedNhwc::from_nchw(res, out_pad).unwrap())).unwrap();
    assert_eq!(got.geometry(), want.geometry(), "{name}: onto the residual: geometry");
    assert!(got.values() == want.values(), "{name} (relu {relu}, out_pad {out_pad}): onto the residual differs from adding it into a new map");
}

#[test]
fn conv_matches_candle_conv2d_with_fused_epilogue() {
    let cases = [
        // 3×3/1 with ≥ 16 channels: the implicit (no-im2col) path, batch 2, odd sizes.
        Case { batch: 2, cin: 16, cout: 24, h: 9, w: 11, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 32, cout: 16, h: 7, w: 5, k: 3, stride: 1, pad: 1 },
        Case { batch: 3, cin: 64, cout: 64, h: 14, w: 13, k: 3, stride: 1, pad: 1 },
        // im2col path: 3×3/2, 1×1/2 shortcut, 7×7/2 stem, 3-channel 3×3/1 stem, no padding.
        Case { batch: 2, cin: 16, cout: 32, h: 9, w: 11, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 16, cout: 32, h: 10, w: 7, k: 1, stride: 2, pad: 0 },
        Case { batch: 2, cin: 3, cout: 16, h: 13, w: 17, k: 7, stride: 2, pad: 3 },
        Case { batch: 3, cin: 3, cout: 8, h: 10, w: 9, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 8, cout: 8, h: 6, w: 8, k: 3, stride: 1, pad: 0 },
        // The direct kernel's other shapes: an odd number of 16-channel tiles (the last unit
        // one tile wide), segments shorter than a unit on a row plan, weights ≥ 2× the input
        // (tasks split channels), and panels over 1 MB (channels outer within a task).
        Case { batch: 2, cin: 16, cout: 48, h: 5, w: 30, k: 3, stride: 1, pad: 1 },
        Case { batch: 2, cin: 32, cout: 32, h: 9, w: 7, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 64, cout: 128, h: 2, w: 3, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 512, cout: 64, h: 18, w: 18, k: 3, stride: 1, pad: 1 },
        // Row plans of each unit width: rows of 28 (two 14-pixel units), 16 (12-pixel units, the
        // last moved back) and 13 (one 13-pixel unit, on intrinsics).
        Case { batch: 2, cin: 16, cout: 32, h: 5, w: 56, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 16, cout: 32, h: 6, w: 32, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 16, cout: 32, h: 4, w: 26, k: 3, stride: 2, pad: 1 },
    ];
    check_conv_cases(&cases, |t| t.clone(), TOL, false);
}

/// F(2×2, 3×3) (`conv_winograd`) against candle's conv2d and against the direct kernel on the
/// same operands, every epilogue: within 1e-5 of the largest value of the direct kernel's
/// output (only the order of the sums differs), 1e-4 of candle's. Blocks of 14 tiles (12 with
/// AVX2) that end mid-image and past the last tile, batches, 16 to 512 input channels
/// (`conv_winograd::chosen_for`), ranges of one pair of output tiles (256 channels of 512
/// inputs); odd maps stay on the direct kernel.
#[test]
fn winograd_conv_matches_the_direct_kernel_and_candle() {
    let cases = [
        Case { batch: 1, cin: 16, cout: 32, h: 2, w: 2, k: 3, stride: 1, pad: 1 },
        Case { batch: 2, cin: 64, cout: 64, h: 10, w: 16, k: 3, stride: 1, pad: 1 },
        Case { batch: 3, cin: 32, cout: 96, h: 8, w: 6, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 128, cout: 128, h: 28, w: 28, k: 3, stride: 1, pad: 1 },
        Case { batch: 2, cin: 512, cout: 256, h: 4, w: 6, k: 3, stride: 1, pad: 1 },
        // Blocks of 12 tiles (AVX2): 10 tiles, one block of 12 whose second 6-tile unit runs
        // partly past the last tile; 30 tiles, three blocks, the last one partial.
        Case { batch: 1, cin: 256, cout: 32, h: 2, w: 20, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 256, cout: 64, h: 10, w: 12, k: 3, stride: 1, pad: 1 },
        // Odd sizes: the direct kernel.
        Case { batch: 1, cin: 32, cout: 32, h: 7, w: 8, k: 3, stride: 1, pad: 1 },
    ];
    for c in &cases {
        let (x, wt, bias, conv, res) = case_tensors(c, |t| t.clone());
        let fast = ConvWeights::from_oihw(&wt, Some(&bias), c.stride, c.pad).unwrap();
        let mut direct = fast.clone();
        direct.disable_winograd();
        for in_pad in [1, 2] {
            let xin = PaddedNhwc::from_nchw(&x, in_pad).unwrap();
            let even = c.h % 2 == 0 && c.w % 2 == 0;
            assert_eq!(fast.uses_winograd(&xin), conv_winograd::chosen_for(c.cin) && even, "{c:?}: which kernel runs");
            assert!(!direct.uses_winograd(&xin));
            for (relu, with_res, out_pad) in EPILOGUES {
                let resp = PaddedNhwc::from_nchw(&res, out_pad).unwrap();
                let ep = Epilogue { residual: with_res.then_some(Residual::F32(&resp)), relu };
                let got = fast.forward(&xin, ep, out_pad).unwrap();
                let by_direct = direct.forward(&xin, ep, out_pad).unwrap();
                assert_eq!((got.h, got.w, got.c, got.pad), (c.h, c.w, c.cout, out_pad));
                assert_eq!(border_max(&got), 0.0, "{c:?}: non-zero border");
                let got = got.to_nchw(&cpu()).unwrap();
                let d_direct = rel_diff(&got, &by_direct.to_nchw(&cpu()).unwrap());
                assert!(d_direct <= 1e-5, "{c:?} (relu {relu}, residual {with_res}, out_pad {out_pad}, in_pad {in_pad}): {d_direct} from the direct kernel");
                if !fast.uses_winograd(&xin) {
                    assert_eq!(d_direct, 0.0, "{c:?}: an odd map runs the direct kernel itself");
                }
                let d = rel_diff(&got, &reference_epilogue(&conv, &bias, &res, with_res, relu));
                assert!(d <= TOL, "{c:?} (relu {relu}, residual {with_res}, out_pad {out_pad}): {d} from candle");
            }
        }
    }
}

#[test]
fn conv_without_bias_and_shape_errors() {
    let x = rand(&[1, 16, 6, 6]);
    let wt = rand(&[8, 16, 3, 3]);
    let fast = ConvWeights::from_oihw(&wt, None, 1, 1).unwrap();
    let got = fast.forward(&PaddedNhwc::from_nchw(&x, 1).unwrap(), Epilogue::default(), 1).unwrap();
    let d = rel_diff(&got.to_nchw(&cpu()).unwrap(), &x.conv2d(&wt, 1, 1, 1, 1).unwrap());
    assert!(d <= TOL, "no bias: {d}");
    // Wrong channel count, too narrow a border, mismatched residual: errors that say so.
    let e = fast.forward(&PaddedNhwc::zeros(1, 6, 6, 8, 1), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("channels"), "{e}");
    let e = fast.forward(&PaddedNhwc::zeros(1, 6, 6, 16, 0), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("border"), "{e}");
    let bad = PaddedNhwc::zeros(1, 5, 6, 8, 1);
    let e = fast
        .forward(&PaddedNhwc::zeros(1, 6, 6, 16, 1), Epilogue { residual: Some(Residual::F32(&bad)), relu: false }, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("residual"), "{e}");
    // The f32 conv adds f32 residuals only.
    let res16 = Bf16Map::from_f32(&PaddedNhwc::zeros(1, 6, 6, 8, 1));
    let e = fast
        .forward(&PaddedNhwc::zeros(1, 6, 6, 16, 1), Epilogue { residual: Some(Residual::Bf16(&res16)), relu: false }, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bf16 residual"), "{e}");
}

#[test]
fn depthwise_matches_the_candle_cbs_kernel() {
    // Channel counts that take the 16-, 8- and 1-channel runs of the row kernel.
    for (b, c, h, w) in [(2, 16, 7, 9), (1, 3, 5, 4), (3, 64, 12, 11), (1, 24, 6, 5), (2, 43, 4, 7)] {
        let x = rand(&[b, c, h, w]);
        let k = rand(&[c, 1, 3, 3]);
        let bias = rand(&[c]);
        let res = rand(&[b, c, h, w]);
        let dw = DepthwiseWeights::from_kernel(&k, &bias).unwrap();
        let base = depthwise3x3(&x, &k).unwrap().broadcast_add(&bias.reshape((1, c, 1, 1)).unwrap()).unwrap();
        let resp = PaddedNhwc::from_nchw(&res, 1).unwrap();
        let xp = PaddedNhwc::from_nchw(&x, 1).unwrap();
        let ep = Epilogue { residual: Some(Residual::F32(&resp)), relu: true };
        let got = dw.forward(&xp, ep, 1).unwrap();
        check_bf16_residual(&format!("depthwise {b}×{c}×{h}×{w}"), &res, 1, |r| dw.forward_to(&xp, Epilogue { residual: Some(r), relu: true }, 1, Bf16Outputs::Both).unwrap());
        assert_eq!(border_max(&got), 0.0, "depthwise border");
        // Both maps in one pass: the same f32 output and its exact bf16 rounding; the bf16 map
        // alone: the same rounding.
        let (same, rounded) = dw.forward_to(&xp, ep, 1, Bf16Outputs::Both).unwrap();
        assert_eq!(same.unwrap().data, got.data);
        assert!(rounded.unwrap().values() == Bf16Map::from_f32(&got).values(), "depthwise {b}×{c}×{h}×{w}: rounded copy differs");
        let (none, alone) = dw.forward_to(&xp, ep, 1, Bf16Outputs::Bf16).unwrap();
        assert!(none.is_none());
        assert!(alone.unwrap().values() == Bf16Map::from_f32(&got).values(), "depthwise {b}×{c}×{h}×{w}: bf16-only map differs");
        let want = (&base + &res).unwrap().relu().unwrap();
        let d = rel_diff(&got.to_nchw(&cpu()).unwrap(), &want);
        assert!(d <= TOL, "depthwise {b}×{c}×{h}×{w}: {d}");
        // Without residual or ReLU, and into a wider border.
        let plain = dw.forward(&xp, Epilogue::default(), 2).unwrap();
        assert_eq!((plain.pad, border_max(&plain)), (2, 0.0));
        let d = rel_diff(&plain.to_nchw(&cpu()).unwrap(), &base);
        assert!(d <= TOL, "depthwise {b}×{c}×{h}×{w} without epilogue: {d}");
    }
}

#[test]
fn pools_match_candle() {
    for (b, c, h, w) in [(2, 8, 9, 11), (1, 16, 8, 10), (1, 3, 5, 4)] {
        let x = rand(&[b, c, h, w]).relu().unwrap();
        let p = PaddedNhwc::from_nchw(&x, 1).unwrap();
        let pooled = pool::max_pool_3x3_s2(&p, 1).unwrap();
        let got = pooled.to_nchw(&cpu()).unwrap();
        let want = x.pad_with_zeros(2, 1, 1).unwrap().pad_with_zeros(3, 1, 1).unwrap().max_pool2d_with_stride(3, 2).unwrap();
        assert_eq!(rel_diff(&got, &want), 0.0, "max-pool {b}×{c}×{h}×{w}");
        // Rounded in the same pass: the same f32 output and its exact bf16 rounding.
        let (same, rounded) = pool::max_pool_3x3_s2_and_round(&p, 1).unwrap();
        assert_eq!(same.data, pooled.data);
        assert!(rounded.values() == Bf16Map::from_f32(&pooled).values(), "max-pool {b}×{c}×{h}×{w}: rounded copy differs");
        let got = pool::global_avg_pool(&p, &cpu()).unwrap();
        let want = x.mean((2, 3)).unwrap();
        assert!(rel_diff(&got, &want) <= 1e-6, "avg-pool {b}×{c}×{h}×{w}");
    }
}

/// Non-trivial BN statistics so the folded bias and scale matter.
fn perturb_batchnorm(varmap: &VarMap) {
    let data = varmap.data().lock().unwrap();
    for (i, (name, var)) in data.iter().enumerate() {
        let n = var.as_tensor().elem_count();
        let vals: Vec<f32> = (0..n).map(|k| (((k * 7 + i * 13) % 17) as f32) / 17.0).collect();
        let t = Tensor::from_vec(vals, n, &cpu()).unwrap();
        let new = if name.ends_with("running_var") {
            (t + 0.5).unwrap()
        } else if name.ends_with("running_mean") {
            (t - 0.5).unwrap()
        } else if name.contains(".bn") || name.contains("shortcut.1") || name.contains("downsample.1") {
            if name.ends_with("weight") {
                (t + 0.5).unwrap()
            } else {
                (t - 0.3).unwrap()
            }
        } else {
            continue;
        };
        var.set(&new.reshape(var.as_tensor().shape()).unwrap()).unwrap();
    }
}

fn frame(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, ((x * y + 7) % 256) as u8]))
}

#[test]
fn fast_extractor_matches_candle_for_both_variants() {
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    // Base width 8 (tiny) keeps layer1 on the im2col path; 16 puts every 3×3/1 conv on the
    // implicit one; 64 gives layer 3 256 input channels. Both run layer 3 as F(2×2, 3×3)
    // (`conv_winograd::chosen_for`).
    for (variant, base) in [(Variant::Crop, 8), (Variant::Frame, 8), (Variant::Crop, 16), (Variant::Frame, 16), (Variant::Crop, 64)] {
        let mut cfg = ModelConfig::tiny(variant, vocab.clone());
        cfg.extractor.base_width = base;
        if variant == Variant::Crop {
            cfg.extractor.crop_size = 40;
        }
        let (mut model, varmap) = init_model(cfg, 5, None, &cpu()).unwrap();
        perturb_batchnorm(&varmap);
        model.extractor.fold_batchnorm().unwrap();
        assert_eq!(model.extractor.conv_backend(), ConvBackend::Fast, "fast is the default after folding");
        let img = frame(160, 128);
        let boxes = [[0i64, 0, 159, 127], [10, 12, 60, 90], [70, 20, 150, 110]];
        let input = model.extractor.preprocess(&img, &boxes, &cpu()).unwrap();
        let fast = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        model.extractor.set_conv_backend(ConvBackend::Candle).unwrap();
        assert_eq!(model.extractor.conv_backend(), ConvBackend::Candle);
        let plain = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        assert_eq!(fast.dims(), [3, 8 * base]);
        let d = rel_diff(&fast, &plain);
        assert!(d <= TOL, "{variant:?} base {base}: fast vs candle {d}");
        // Without Winograd (`SURGSCENE_CONV=direct`): every f32 conv on the direct kernel.
        model.extractor.set_conv_backend(ConvBackend::Direct).unwrap();
        assert_eq!(model.extractor.conv_backend(), ConvBackend::Direct);
        let direct = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        let d = rel_diff(&direct, &plain);
        assert!(d <= TOL, "{variant:?} base {base}: direct vs candle {d}");
        // Layer 3's 3×3/1 convs (4·base input channels) run on even maps at these sizes.
        if base >= 16 && conv_winograd::chosen_for(4 * base) {
            assert!(direct.flatten_all().unwrap().to_vec1::<f32>().unwrap() != fast.flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{variant:?}: Winograd ran somewhere");
        }
        // Train mode never takes the fast path (it needs autograd): same as before switching back.
        model.extractor.set_conv_backend(ConvBackend::Fast).unwrap();
        let t1 = model.extractor.features(&input, &boxes, (160, 128), true).unwrap();
        assert!(rel_diff(&t1, &plain) > 1e-3, "{variant:?}: train mode uses batch statistics");
    }
}

#[test]
fn fast_backend_needs_folded_weights() {
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    let (mut model, _) = init_model(ModelConfig::tiny(Variant::Frame, vocab), 1, None, &cpu()).unwrap();
    let e = model.extractor.set_conv_backend(ConvBackend::Fast).unwrap_err().to_string();
    assert!(e.contains("fold"), "{e}");
    model.extractor.fold_batchnorm().unwrap();
    model.extractor.unfold_batchnorm();
    assert_eq!(model.extractor.conv_backend(), ConvBackend::Candle, "unfolding drops the fast copy");
}

// ---- AMX bf16 ----

/// The tensor with every value rounded to the nearest bf16.
fn round_bf16(t: &Tensor) -> Tensor {
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(|x| bf16_to_f32(f32_to_bf16(x))).collect();
    Tensor::from_vec(v, t.dims(), &cpu()).unwrap()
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
        // The crops' last stage, 7×7, batch 3: with out_pad 1 the flat plan (61 positions per
        // image across row ends, the last segment tied), with out_pad 0/2 the row plan.
        Case { batch: 3, cin: 32, cout: 32, h: 7, w: 7, k: 3, stride: 1, pad: 1 },
        // A flat run shorter than one tile (8 positions: 8-row tiles).
        Case { batch: 2, cin: 16, cout: 16, h: 2, w: 3, k: 3, stride: 1, pad: 1 },
        // Weight tiles over the L2 budget (17 × 3 × 24 tiles of 1 KB): channels outer, 17 tiles
        // (8 pairs + 1); every case above runs pixels outer. The weights are 20× the input map,
        // so the tasks split the output channels (`channel_split`; ranges of 4, the last of 1).
        Case { batch: 1, cin: 256, cout: 272, h: 4, w: 18, k: 3, stride: 1, pad: 1 },
    ];
    check_conv_cases(&cases, round_bf16, 1e-5, true);
}

/// A random input for case `c` (zero border `input_pad`), rounded to bf16, and a random conv
/// (with a bias if `bias`) ready for bf16.
fn bf16_input_and_conv(c: &Case, input_pad: usize, bias: bool) -> (Bf16Map, ConvWeights) {
    let x = PaddedNhwc::from_nchw(&rand(&[c.batch, c.cin, c.h, c.w]), input_pad).unwrap();
    let bias = bias.then(|| rand(&[c.cout]));
    let mut conv = ConvWeights::from_oihw(&rand(&[c.cout, c.cin, c.k, c.k]), bias.as_ref(), c.stride, c.pad).unwrap();
    conv.enable_bf16().unwrap();
    (Bf16Map::from_f32(&x), conv)
}

/// A bf16 conv with nothing to add or clamp and an f32 output stores its accumulator tiles
/// straight into the map (no epilogue pass): the values of the epilogue path (the same conv
/// with a zero bias), on flat and row plans, an odd number of 16-channel tiles, and batches.
#[test]
fn bf16_conv_without_epilogue_stores_what_the_epilogue_would() {
    if !amx_or_refusal() {
        return;
    }
    let cases = [
        Case { batch: 2, cin: 16, cout: 64, h: 19, w: 23, k: 3, stride: 1, pad: 1 },
        Case { batch: 1, cin: 32, cout: 48, h: 9, w: 40, k: 3, stride: 1, pad: 1 },
        Case { batch: 2, cin: 32, cout: 32, h: 17, w: 13, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 3, cout: 16, h: 21, w: 30, k: 3, stride: 1, pad: 1 },
    ];
    for c in cases {
        let x = Bf16Map::from_f32(&PaddedNhwc::from_nchw(&rand(&[c.batch, c.cin, c.h, c.w]), 1).unwrap());
        let wt = rand(&[c.cout, c.cin, c.k, c.k]);
        let mut plain = ConvWeights::from_oihw(&wt, None, c.stride, c.pad).unwrap();
        let mut zero_bias = ConvWeights::from_oihw(&wt, Some(&Tensor::zeros(c.cout, candle_core::DType::F32, &cpu()).unwrap()), c.stride, c.pad).unwrap();
        plain.enable_bf16().unwrap();
        zero_bias.enable_bf16().unwrap();
        let got = plain.forward_bf16(&x, Epilogue::default(), 1).unwrap();
        let want = zero_bias.forward_bf16(&x, Epilogue::default(), 1).unwrap();
        assert!(got.data == want.data, "{c:?}: the stored tiles differ from the epilogue's values");
        assert_eq!(border_max(&got), 0.0, "{c:?}: non-zero border");
    }
}

/// A banded pass's maps against the two passes': present exactly as `outputs` asks, and equal
/// to `want` / `want16` bit for bit.
fn check_banded_maps(name: &str, outputs: Bf16Outputs, (got, got16): (Option<PaddedNhwc>, Option<Bf16Map>), want: &PaddedNhwc, want16: &Bf16Map) {
    assert_eq!((got.is_some(), got16.is_some()), (outputs != Bf16Outputs::Bf16, outputs != Bf16Outputs::F32), "{name}: {outputs:?}");
    if let Some(got) = got {
        assert!(got.data == want.data, "{name} {outputs:?}: f32 map differs");
    }
    if let Some(got16) = got16 {
        assert!(got16.values() == want16.values(), "{name} {outputs:?}: bf16 map differs");
    }
}

/// The shapes of the smoothed-unit tests: wide maps (several bands per strip), narrow ones
/// (more rows of slack), the 3-channel stem, stride 2, a 1×1/2 shortcut with an odd tile count,
/// and weights over 2 MB (the larger scratch of streamed weights: three bands in the strip).
const SMOOTHED_CASES: [Case; 6] = [
    Case { batch: 1, cin: 16, cout: 64, h: 40, w: 200, k: 3, stride: 1, pad: 1 },
    Case { batch: 1, cin: 256, cout: 512, h: 12, w: 60, k: 3, stride: 1, pad: 1 },
    Case { batch: 3, cin: 32, cout: 32, h: 9, w: 5, k: 3, stride: 1, pad: 1 },
    Case { batch: 2, cin: 3, cout: 16, h: 37, w: 21, k: 3, stride: 1, pad: 1 },
    Case { batch: 2, cin: 32, cout: 64, h: 35, w: 41, k: 3, stride: 2, pad: 1 },
    Case { batch: 1, cin: 32, cout: 48, h: 34, w: 30, k: 1, stride: 2, pad: 0 },
];

/// The shapes of the pooled-stem tests.
const POOLED_CASES: [Case; 4] = [
    Case { batch: 1, cin: 3, cout: 64, h: 100, w: 640, k: 7, stride: 2, pad: 3 },
    Case { batch: 3, cin: 3, cout: 16, h: 37, w: 29, k: 7, stride: 2, pad: 3 },
    Case { batch: 2, cin: 3, cout: 32, h: 21, w: 34, k: 7, stride: 2, pad: 3 },
    Case { batch: 1, cin: 16, cout: 32, h: 23, w: 19, k: 3, stride: 1, pad: 1 },
];

/// The paper crop variant's bf16 unit in row bands (`conv_smoothed`) against the two passes it
/// replaces (the bf16 conv's f32 map, then the depthwise): the same values, bit for bit, in
/// every map asked for. Shapes: several strips and bands per image (200 wide: bands of 8 rows),
/// maps narrower than a tile (more rows of slack), both segment plans, the 3-channel stem.
#[test]
fn smoothed_bf16_unit_equals_conv_then_depthwise() {
    if !amx_or_refusal() {
        return;
    }
    for c in SMOOTHED_CASES {
        let name = format!("{c:?}");
        let (xb, conv) = bf16_input_and_conv(&c, 1, false);
        let dw = DepthwiseWeights::from_kernel(&rand(&[c.cout, 1, 3, 3]), &rand(&[c.cout])).unwrap();
        let (oh, ow) = conv.out_size(c.h, c.w).unwrap();
        let res = PaddedNhwc::from_nchw(&rand(&[c.batch, c.cout, oh, ow]), 1).unwrap();
        check_bf16_residual(&name, &res.to_nchw(&cpu()).unwrap(), 1, |r| conv_smoothed::forward_bf16_smoothed(&conv, &dw, &xb, Epilogue { residual: Some(r), relu: true }, 1, Bf16Outputs::Both).unwrap());
        // Written over the residual's own map (the bf16 trunk's add in place): the same bits.
        let res16 = Bf16Map::from_f32(&res);
        let (_, want16) = conv_smoothed::forward_bf16_smoothed(&conv, &dw, &xb, Epilogue { residual: Some(Residual::Bf16(&res16)), relu: true }, 1, Bf16Outputs::Bf16).unwrap();
        let got16 = conv_smoothed::forward_bf16_smoothed_onto(&conv, &dw, &xb, true, Bf16Map::from_f32(&res)).unwrap();
        assert!(got16.values() == want16.unwrap().values(), "{name}: onto the residual differs from adding it into a new map");
        for ep in [Epilogue { residual: Some(Residual::F32(&res)), relu: true }, Epilogue::default()] {
            let y = conv.forward_bf16(&xb, Epilogue::default(), 1).unwrap();
            let (want, want16) = dw.forward_to(&y, ep, 1, Bf16Outputs::Both).unwrap();
            let (want, want16) = (want.unwrap(), want16.unwrap());
            for outputs in [Bf16Outputs::Both, Bf16Outputs::F32, Bf16Outputs::Bf16] {
                check_banded_maps(&name, outputs, conv_smoothed::forward_bf16_smoothed(&conv, &dw, &xb, ep, 1, outputs).unwrap(), &want, &want16);
            }
        }
    }
    // A depthwise kernel for other channels than the conv's, or a residual of another shape.
    let x = Bf16Map::from_f32(&PaddedNhwc::zeros(1, 8, 8, 16, 1));
    let mut conv = ConvWeights::from_oihw(&rand(&[32, 16, 3, 3]), None, 1, 1).unwrap();
    conv.enable_bf16().unwrap();
    let dw = DepthwiseWeights::from_kernel(&rand(&[16, 1, 3, 3]), &rand(&[16])).unwrap();
    let e = conv_smoothed::forward_bf16_smoothed(&conv, &dw, &x, Epilogue::default(), 1, Bf16Outputs::Both).err().expect("a channel mismatch").to_string();
    assert!(e.contains("channels"), "{e}");
    let dw = DepthwiseWeights::from_kernel(&rand(&[32, 1, 3, 3]), &rand(&[32])).unwrap();
    let bad = PaddedNhwc::zeros(1, 7, 8, 32, 1);
    let e = conv_smoothed::forward_bf16_smoothed(&conv, &dw, &x, Epilogue { residual: Some(Residual::F32(&bad)), relu: false }, 1, Bf16Outputs::Both).err().expect("a residual mismatch").to_string();
    assert!(e.contains("residual"), "{e}");
    let e = conv_smoothed::forward_bf16_smoothed_onto(&conv, &dw, &x, false, Bf16Map::from_f32(&bad)).err().expect("a residual mismatch").to_string();
    assert!(e.contains("residual"), "{e}");
}

/// The ImageNet stem in bf16 with its max-pool in row bands (`conv_pooled`) against the two
/// passes it replaces (the bf16 conv's f32 map, then `max_pool_3x3_s2[_and_round]`): the same
/// values, bit for bit. Shapes: several strips and bands per image (100×640: four strips of
/// bands of 2 pool rows at 64 channels), odd sizes (the pool's last row and column read the bottom and right
/// border), a batch of three, a stride-1 conv (the flat segment plan).
#[test]
fn pooled_bf16_stem_equals_conv_then_max_pool() {
    if !amx_or_refusal() {
        return;
    }
    for c in POOLED_CASES {
        let name = format!("{c:?}");
        let (xb, conv) = bf16_input_and_conv(&c, c.pad, true);
        let ep = Epilogue { residual: None, relu: true };
        let y = conv.forward_bf16(&xb, ep, 1).unwrap();
        let (want, want16) = pool::max_pool_3x3_s2_and_round(&y, 1).unwrap();
        for outputs in [Bf16Outputs::F32, Bf16Outputs::Bf16, Bf16Outputs::Both] {
            check_banded_maps(&name, outputs, conv_pooled::forward_bf16_pooled(&conv, &xb, ep, 1, outputs).unwrap(), &want, &want16);
        }
    }
    let x = Bf16Map::from_f32(&PaddedNhwc::zeros(1, 8, 8, 16, 1));
    let mut conv = ConvWeights::from_oihw(&rand(&[16, 16, 3, 3]), None, 1, 1).unwrap();
    conv.enable_bf16().unwrap();
    let res = PaddedNhwc::zeros(1, 8, 8, 16, 1);
    let e = conv_pooled::forward_bf16_pooled(&conv, &x, Epilogue { residual: Some(Residual::F32(&res)), relu: true }, 1, Bf16Outputs::Both).err().expect("a residual").to_string();
    assert!(e.contains("residual"), "{e}");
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
    let e = w.forward_bf16(&Bf16Map::from_f32(&x), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("enable_bf16"), "{e}");
    w.enable_bf16().unwrap();
    let other = PaddedNhwc::zeros(1, 8, 8, 32, 1);
    let e = w.forward_bf16(&Bf16Map::from_f32(&other), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("32 channels"), "{e}");
    let narrow = PaddedNhwc::zeros(1, 8, 8, 16, 0);
    let e = w.forward_bf16(&Bf16Map::from_f32(&narrow), Epilogue::default(), 1).unwrap_err().to_string();
    assert!(e.contains("border"), "{e}");
    let res = PaddedNhwc::zeros(1, 8, 9, 16, 1);
    let e = w.forward_bf16(&Bf16Map::from_f32(&x), Epilogue { residual: Some(Residual::F32(&res)), relu: false }, 1).unwrap_err().to_string();
    assert!(e.contains("residual"), "{e}");
    let e = w.forward_bf16_onto(&Bf16Map::from_f32(&x), false, Bf16Map::from_f32(&res)).err().expect("a residual mismatch").to_string();
    assert!(e.contains("residual"), "{e}");
}

/// The real error of bf16: a whole (random-weight) extractor in bf16 against f32. Stated
/// bound: 3e-2 of the largest feature; and it must differ at all (bf16 really ran).
/// A tiny model of `variant` at base width 16 (crops of 48²): widths the bf16 convs take.
fn tiny_base16(variant: Variant, seed: u64) -> (surgscene::model::mtl::MtlModel, VarMap) {
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    let mut cfg = ModelConfig::tiny(variant, vocab);
    cfg.extractor.base_width = 16;
    if variant == Variant::Crop {
        cfg.extractor.crop_size = 48;
    }
    init_model(cfg, seed, None, &cpu()).unwrap()
}

#[test]
fn bf16_extractor_stays_close_to_f32_and_switches_back() {
    if !amx_or_refusal() {
        return;
    }
    for variant in [Variant::Crop, Variant::Frame] {
        let (mut model, _) = tiny_base16(variant, 9);
        model.extractor.fold_batchnorm().unwrap();
        let img = frame(160, 128);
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

/// The engine hands the fast trunk the input's bytes (`preprocess_pixels`), which it converts
/// while laying out its first map: the same features bit for bit as from `preprocess`'s f32
/// tensor, on every backend and precision, in eval and train mode.
#[test]
fn pixel_input_gives_the_f32_inputs_features_bit_for_bit() {
    let bits = |t: &Tensor| -> Vec<u32> { t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
    for variant in [Variant::Crop, Variant::Frame] {
        let (mut model, varmap) = tiny_base16(variant, 11);
        perturb_batchnorm(&varmap);
        let img = frame(160, 128);
        let boxes = [[0i64, 0, 159, 127], [10, 12, 60, 90], [70, 20, 150, 110]];
        let floats = model.extractor.preprocess(&img, &boxes, &cpu()).unwrap();
        let pixels = model.extractor.preprocess_pixels(&img, &boxes, &cpu()).unwrap();
        assert_eq!(pixels.dtype(), candle_core::DType::U8);
        assert_eq!(pixels.dims(), floats.dims());
        let same = |model: &surgscene::model::mtl::MtlModel, train: bool, what: &str| {
            let want = model.extractor.features(&floats, &boxes, (160, 128), train).unwrap();
            let got = model.extractor.features(&pixels, &boxes, (160, 128), train).unwrap();
            assert_eq!(bits(&got), bits(&want), "{variant:?} {what}");
        };
        same(&model, true, "train mode (candle, batch statistics)");
        model.extractor.fold_batchnorm().unwrap();
        assert!(model.extractor.reads_pixels());
        same(&model, false, "fast f32");
        if amx::available().is_ok() {
            model.extractor.set_precision(Precision::Bf16).unwrap();
            same(&model, false, "fast bf16");
            model.extractor.set_precision(Precision::F32).unwrap();
        }
        model.extractor.set_conv_backend(ConvBackend::Direct).unwrap();
        same(&model, false, "direct f32");
        model.extractor.set_conv_backend(ConvBackend::Candle).unwrap();
        assert!(!model.extractor.reads_pixels());
        same(&model, false, "candle conv2d");
    }
}

/// The fast frame path hands RoIAlign the NHWC map's pixel rows (`PaddedNhwc::to_rows`) instead
/// of an NCHW map it would transpose back: the same operand, so the same features bit for bit.
#[test]
fn roi_align_on_pixel_rows_equals_roi_align_on_the_nchw_map() {
    for (b, c, h, w) in [(1, 16, 5, 7), (2, 8, 3, 4)] {
        let x = rand(&[b, c, h, w]);
        let p = PaddedNhwc::from_nchw(&x, 1).unwrap();
        let rows = p.to_rows(&cpu()).unwrap();
        assert_eq!(rows.dims(), [b * h * w, c]);
        let want = x.permute((0, 2, 3, 1)).unwrap().reshape((b * h * w, c)).unwrap();
        assert_eq!(rel_diff(&rows, &want), 0.0, "rows {b}×{c}×{h}×{w}");
    }
    let x = rand(&[1, 32, 6, 9]);
    let rows = PaddedNhwc::from_nchw(&x, 1).unwrap().to_rows(&cpu()).unwrap();
    let rois = [[0.0f32, 0.0, 288.0, 192.0], [12.5, 30.0, 200.0, 150.5], [250.0, 100.0, 290.0, 190.0]];
    let want = roi_align::roi_features(&x.squeeze(0).unwrap(), &rois, 1.0 / 32.0, 4, 2).unwrap();
    let got = roi_align::roi_features_rows(&rows, (6, 9), &rois, 1.0 / 32.0, 4, 2).unwrap();
    let (want, got) = (want.flatten_all().unwrap().to_vec1::<f32>().unwrap(), got.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert!(want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "RoIAlign on rows differs");
    let e = roi_align::roi_features_rows(&rows, (6, 8), &rois, 1.0 / 32.0, 4, 2).unwrap_err().to_string();
    assert!(e.contains("6×8"), "{e}");
}

/// The input's one layout change, from a tensor in any layout (read in place): each pixel's
/// channels land in the padded NHWC interior,
/// the border stays zero, and the bf16 map built straight from the tensor is the rounding of
/// the f32 one.
#[test]
fn nchw_input_lands_in_the_padded_maps() {
    let x = rand(&[2, 3, 5, 7]);
    // The model's input: a view of HWC pixels (each row one run), and another view.
    let hwc = rand(&[2, 5, 7, 3]).permute((0, 3, 1, 2)).unwrap();
    let transposed = rand(&[2, 3, 7, 5]).transpose(2, 3).unwrap();
    assert!(!hwc.is_contiguous() && !transposed.is_contiguous());
    for (name, t) in [("contiguous", &x), ("hwc view", &hwc), ("transposed", &transposed)] {
        let p = PaddedNhwc::from_nchw(t, 3).unwrap();
        assert_eq!((p.batch, p.h, p.w, p.c, p.pad), (2, 5, 7, 3, 3));
        assert_eq!(border_max(&p), 0.0, "{name}: border");
        assert_eq!(rel_diff(&p.to_nchw(&cpu()).unwrap(), t), 0.0, "{name}: values");
        let b = Bf16Map::from_nchw(t, 3).unwrap();
        assert_eq!(b.geometry(), (2, 5, 7, 3, 3));
        assert!(b.values() == Bf16Map::from_f32(&p).values(), "{name}: bf16 map differs from rounding the f32 one");
    }
}

/// The f32 banded unit (direct kernel) gives the two passes' maps bit for bit: the same
/// shapes as the bf16 test, plus rows of each unit width.
#[test]
fn smoothed_f32_unit_equals_conv_then_depthwise() {
    let unit_widths = [
        Case { batch: 2, cin: 16, cout: 32, h: 30, w: 56, k: 3, stride: 2, pad: 1 },
        Case { batch: 1, cin: 16, cout: 32, h: 24, w: 32, k: 3, stride: 2, pad: 1 },
    ];
    for c in SMOOTHED_CASES.into_iter().chain(unit_widths) {
        let name = format!("{c:?}");
        let x = PaddedNhwc::from_nchw(&rand(&[c.batch, c.cin, c.h, c.w]), 1).unwrap();
        let mut conv = ConvWeights::from_oihw(&rand(&[c.cout, c.cin, c.k, c.k]), None, c.stride, c.pad).unwrap();
        // The bands run the direct kernel: the two passes of the same kernel are the reference
        // (the model takes the bands only where F(2×2, 3×3) does not run, `f32_bands_pay`).
        conv.disable_winograd();
        // Where this CPU would take the `gemm` path for it (AVX2, `conv_direct::chosen_for`).
        conv.force_direct();
        let dw = DepthwiseWeights::from_kernel(&rand(&[c.cout, 1, 3, 3]), &rand(&[c.cout])).unwrap();
        if !conv.is_direct() {
            let e = conv_smoothed::forward_smoothed(&conv, &dw, &x, Epilogue::default(), 1, Bf16Outputs::F32).err().expect("no direct kernel").to_string();
            assert!(e.contains("direct"), "{name}: {e}");
            continue;
        }
        let (oh, ow) = conv.out_size(c.h, c.w).unwrap();
        let res = PaddedNhwc::from_nchw(&rand(&[c.batch, c.cout, oh, ow]), 1).unwrap();
        for ep in [Epilogue { residual: Some(Residual::F32(&res)), relu: true }, Epilogue::default()] {
            let y = conv.forward(&x, Epilogue::default(), 1).unwrap();
            let (want, want16) = dw.forward_to(&y, ep, 1, Bf16Outputs::Both).unwrap();
            let (want, want16) = (want.unwrap(), want16.unwrap());
            for outputs in [Bf16Outputs::Both, Bf16Outputs::F32, Bf16Outputs::Bf16] {
                check_banded_maps(&name, outputs, conv_smoothed::forward_smoothed(&conv, &dw, &x, ep, 1, outputs).unwrap(), &want, &want16);
            }
        }
    }
}

/// The f32 banded stem (direct kernel) gives the conv-then-pool maps bit for bit.
#[test]
fn pooled_f32_stem_equals_conv_then_max_pool() {
    for c in POOLED_CASES {
        let name = format!("{c:?}");
        let x = PaddedNhwc::from_nchw(&rand(&[c.batch, c.cin, c.h, c.w]), c.pad).unwrap();
        let mut conv = ConvWeights::from_oihw(&rand(&[c.cout, c.cin, c.k, c.k]), Some(&rand(&[c.cout])), c.stride, c.pad).unwrap();
        // Where this CPU would take the `gemm` path for it (AVX2, `conv_direct::chosen_for`).
        conv.force_direct();
        let ep = Epilogue { residual: None, relu: true };
        if !conv.is_direct() {
            assert!(conv_pooled::forward_pooled(&conv, &x, ep, 1, Bf16Outputs::F32).is_err(), "{name}: no direct kernel");
            continue;
        }
        let y = conv.forward(&x, ep, 1).unwrap();
        let (want, want16) = pool::max_pool_3x3_s2_and_round(&y, 1).unwrap();
        for outputs in [Bf16Outputs::F32, Bf16Outputs::Bf16, Bf16Outputs::Both] {
            check_banded_maps(&name, outputs, conv_pooled::forward_pooled(&conv, &x, ep, 1, outputs).unwrap(), &want, &want16);
        }
    }
}
