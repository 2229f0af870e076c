//! Properties of the candle model that need no reference fixture: BatchNorm folding equals
//! the unfused path, RoIAlign's backward matches finite differences, and the Report of a
//! generated frame has exactly the instrument→tissue edges with normalised scores.

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use surgscene::model::config::{ModelConfig, Variant};
use surgscene::model::extractor::roi_align::roi_align;
use surgscene::model::init::init_model;
use surgscene::protocol::BoxInput;

fn vocab() -> Vec<String> {
    surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect()
}

/// Give BN layers non-trivial running statistics and affine parameters so folding matters.
fn perturb_batchnorm(varmap: &VarMap) {
    let data = varmap.data().lock().unwrap();
    for (i, (name, var)) in data.iter().enumerate() {
        let n = var.as_tensor().elem_count();
        let vals: Vec<f32> = (0..n).map(|k| (((k * 7 + i * 13) % 17) as f32) / 17.0).collect();
        let t = Tensor::from_vec(vals, n, &Device::Cpu).unwrap();
        let new = if name.ends_with("running_var") {
            (t + 0.5).unwrap()
        } else if name.ends_with("running_mean") {
            (t - 0.5).unwrap()
        } else if name.contains(".bn") || name.contains("shortcut.1") || name.contains("downsample.1") {
            if name.ends_with("weight") { (t + 0.5).unwrap() } else { (t - 0.3).unwrap() }
        } else {
            continue;
        };
        var.set(&new.reshape(var.as_tensor().shape()).unwrap()).unwrap();
    }
}

fn frame(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, ((x + y) % 256) as u8]))
}

fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(&b).map(|(x, y)| (x - y).abs() / scale).fold(0f32, f32::max)
}

#[test]
fn folded_batchnorm_equals_unfused_for_both_variants() {
    for variant in [Variant::Crop, Variant::Frame] {
        let (mut model, varmap) = init_model(ModelConfig::tiny(variant, vocab()), 3, None, &Device::Cpu).unwrap();
        perturb_batchnorm(&varmap);
        let img = frame(160, 128);
        let boxes = [[0i64, 0, 159, 127], [10, 12, 60, 90], [70, 20, 150, 110]];
        let input = model.extractor.preprocess(&img, &boxes, &Device::Cpu).unwrap();
        let unfused = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        model.extractor.fold_batchnorm().unwrap();
        let fused = model.extractor.features(&input, &boxes, (160, 128), false).unwrap();
        let d = max_rel_diff(&fused, &unfused);
        assert!(d < 1e-5, "{variant:?}: fused vs unfused differ by {d}");
        // And BN really changed something: the train-mode path gives other features.
        let train = model.extractor.features(&input, &boxes, (160, 128), true).unwrap();
        assert!(max_rel_diff(&train, &unfused) > 1e-3);
    }
}

#[test]
fn roi_align_backward_matches_finite_differences() {
    let dev = Device::Cpu;
    let (c, h, w) = (3, 5, 6);
    let vals: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 23) as f32 / 23.0) - 0.4).collect();
    let x = Var::from_tensor(&Tensor::from_vec(vals.clone(), (c, h, w), &dev).unwrap()).unwrap();
    // Boxes inside, on the border and partly outside the map (torchvision's border rules).
    let boxes = [[4.0f32, 8.0, 130.0, 100.0], [-20.0, -10.0, 60.0, 50.0], [100.0, 90.0, 200.0, 170.0]];
    let weights = Tensor::from_vec((0..3 * 4 * c).map(|i| ((i % 5) as f32) - 2.0).collect::<Vec<_>>(), (3, 4, c), &dev).unwrap();
    let loss = |t: &Tensor| roi_align(t, &boxes, 1.0 / 32.0, 2, 2).unwrap().mul(&weights).unwrap().sum_all().unwrap();
    let grads = loss(x.as_tensor()).backward().unwrap();
    let g = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let eps = 1e-2f32;
    for i in 0..vals.len() {
        let mut p = vals.clone();
        p[i] += eps;
        let mut m = vals.clone();
        m[i] -= eps;
        let fp = loss(&Tensor::from_vec(p, (c, h, w), &dev).unwrap()).to_scalar::<f32>().unwrap();
        let fm = loss(&Tensor::from_vec(m, (c, h, w), &dev).unwrap()).to_scalar::<f32>().unwrap();
        let num = (fp - fm) / (2.0 * eps);
        assert!((num - g[i]).abs() < 1e-3, "grad[{i}]: analytic {} numeric {num}", g[i]);
    }
}

#[test]
fn report_has_exactly_the_instrument_to_tissue_edges() {
    let (mut model, _vm) = init_model(ModelConfig::tiny(Variant::Frame, vocab()), 5, None, &Device::Cpu).unwrap();
    model.extractor.fold_batchnorm().unwrap();
    let img = frame(200, 160);
    let b = |l: &str, bb: [f64; 4]| BoxInput { label: l.into(), bbox: bb };
    let boxes = vec![
        b("kidney", [0., 0., 199., 159.]),
        b("bipolar_forceps", [5., 5., 60., 70.]),
        b("suction", [80., 40., 150., 120.]),
        b("clip_applier", [120., 10., 190., 60.]),
    ];
    let r = model.infer(&img, &boxes).unwrap();
    let pairs: Vec<(usize, usize)> = r.edges.iter().map(|e| (e.subject, e.object)).collect();
    assert_eq!(pairs, vec![(1, 0), (2, 0), (3, 0)]);
    for e in &r.edges {
        assert_eq!(e.scores.len(), 13);
        let s: f32 = e.scores.iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "scores sum to {s}");
        assert_eq!(surgscene::labels::INTERACTIONS.iter().position(|n| *n == e.label), Some(surgscene::model::mtl::argmax(&e.scores).0));
    }
    assert_eq!(r.nodes.len(), 4);
    // More than 6 boxes: all in the graph, the caption note says so.
    let many: Vec<_> = std::iter::once(boxes[0].clone()).chain((0..7).map(|i| b("suction", [10. + i as f64, 10., 50., 50.]))).collect();
    let r = model.infer(&img, &many).unwrap();
    assert_eq!(r.edges.len(), 7);
    assert!(r.notes.iter().any(|n| n.contains("first 6")));
}

/// Finite-difference check of `f` (a scalar function of one tensor) at `x`.
fn check_grad(name: &str, x: &[f32], shape: &[usize], f: &dyn Fn(&Tensor) -> Tensor) {
    let dev = Device::Cpu;
    let var = Var::from_tensor(&Tensor::from_vec(x.to_vec(), shape, &dev).unwrap()).unwrap();
    let g = f(var.as_tensor()).backward().unwrap();
    let g = g.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let eps = 1e-2f32;
    for i in 0..x.len() {
        let at = |d: f32| {
            let mut p = x.to_vec();
            p[i] += d;
            f(&Tensor::from_vec(p, shape, &dev).unwrap()).to_scalar::<f32>().unwrap()
        };
        let num = (at(eps) - at(-eps)) / (2.0 * eps);
        assert!((num - g[i]).abs() < 2e-3 * (1.0 + num.abs()), "{name}: grad[{i}] analytic {} numeric {num}", g[i]);
    }
}

#[test]
fn custom_ops_backward_match_finite_differences() {
    use surgscene::model::extractor::{conv_bn::depthwise3x3, im2col};
    let dev = Device::Cpu;
    let vals = |n: usize, k: usize| -> Vec<f32> { (0..n).map(|i| (((i * 37 + k) % 29) as f32 / 29.0) - 0.45).collect() };
    // The CBS 2-D depthwise kernel between conv and BN (input gradient; the kernel is fixed).
    let kernel = surgscene::model::cbs::log_kernel_2d(0.59049, 3, 2, &dev).unwrap();
    let w = Tensor::from_vec(vals(2 * 2 * 4 * 5, 3), (2, 2, 4, 5), &dev).unwrap();
    check_grad("depthwise3x3", &vals(2 * 2 * 4 * 5, 1), &[2, 2, 4, 5], &|t| depthwise3x3(t, &kernel).unwrap().mul(&w).unwrap().sum_all().unwrap());
    // The 1-D LoG over the graph's edge input / the caption regions.
    let k1 = surgscene::model::cbs::log_kernel_1d(0.739136, 3, 3, &dev).unwrap();
    let w1 = Tensor::from_vec(vals(2 * 3 * 7, 5), (2, 3, 7), &dev).unwrap();
    check_grad("depthwise_conv1d", &vals(2 * 3 * 7, 2), &[2, 3, 7], &|t| {
        surgscene::model::cbs::depthwise_conv1d(t, &k1).unwrap().mul(&w1).unwrap().sum_all().unwrap()
    });
    // The im2col convolution used in training: gradients w.r.t. input and weight.
    let wt = Tensor::from_vec(vals(3 * 2 * 3 * 3, 7), (3, 2, 3, 3), &dev).unwrap();
    let xin = Tensor::from_vec(vals(2 * 5 * 6, 4), (1, 2, 5, 6), &dev).unwrap();
    check_grad("im2col input", &vals(2 * 5 * 6, 4), &[1, 2, 5, 6], &|t| im2col::conv2d(t, &wt, 1, 2).unwrap().sqr().unwrap().sum_all().unwrap());
    check_grad("im2col weight", &vals(3 * 2 * 3 * 3, 7), &[3, 2, 3, 3], &|t| im2col::conv2d(&xin, t, 1, 2).unwrap().sqr().unwrap().sum_all().unwrap());
    // Losses: MultiLabelSoftMargin and the caption CE with label smoothing.
    check_grad("multilabel_soft_margin", &vals(2 * 13, 9), &[2, 13], &|t| surgscene::train::losses::multilabel_soft_margin(t, &[3, 7]).unwrap());
    let tokens = Tensor::new(&[[2u32, 5, 7, 3, 1]], &dev).unwrap();
    check_grad("caption_ce", &vals(5 * 9, 6), &[1, 5, 9], &|t| surgscene::train::losses::caption_ce(t, &tokens, 1, 0.1).unwrap());
    let z = vals(4 * 3, 8);
    check_grad("supcon", &z, &[4, 3], &|t| surgscene::train::losses::supcon(t, &[0, 1, 0, 1], 0.5).unwrap());
}

/// A server batch shares one beam search (`MtlModel::infer_frames`): each frame's answer must
/// be exactly what it gets alone, a frame that fails validation fails alone, and the
/// batch's frames report the shared search's time. In f32 and, where the CPU has AMX, in the
/// reduced precision too (whose f16 decoder rows must stay independent as well).
#[test]
fn a_frame_gets_the_same_answer_alone_and_in_a_batch() {
    use surgscene::bench::input::{synthetic_frame, Encoding};
    use surgscene::model::extractor::Precision;
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights");
    let mut model = surgscene::model::mtl::MtlModel::load(&dir, &Device::Cpu).unwrap();
    let classes = model.config.node_classes.clone();
    let frames: Vec<(image::RgbImage, Vec<BoxInput>)> = (0..5)
        .map(|i| {
            let f = synthetic_frame(320, 256, 1 + i % 4, Encoding::Png, 3, i, &classes).unwrap();
            (image::load_from_memory(&f.encoded).unwrap().to_rgb8(), f.boxes)
        })
        .collect();
    let mut precisions = vec![Precision::F32];
    if surgscene::model::kernels::amx::available().is_ok() {
        precisions.push(Precision::Bf16);
    }
    for p in precisions {
        model.set_precision(p).unwrap();
        let alone: Vec<_> = frames.iter().map(|(img, boxes)| model.infer(img, boxes).unwrap()).collect();
        let captions: std::collections::BTreeSet<_> = alone.iter().map(|r| r.caption.clone()).collect();
        assert!(captions.len() >= 2, "{p:?}: the frames should not all share one caption");
        // The batch, with a frame that fails validation (unknown label) in the middle.
        let bad = vec![BoxInput { label: "no_such_class".into(), bbox: [1., 1., 20., 20.] }];
        let mut batch: Vec<(&image::RgbImage, &[BoxInput], Option<&Tensor>)> = frames.iter().map(|(i, b)| (i, b.as_slice(), None)).collect();
        batch.insert(2, (&frames[0].0, bad.as_slice(), None));
        let mut got = model.infer_frames(&batch);
        assert_eq!(got.len(), 6);
        assert!(matches!(got.remove(2), Err(surgscene::model::error::ModelError::Input(_))), "{p:?}: the bad frame fails alone");
        let got: Vec<_> = got.into_iter().map(Result::unwrap).collect();
        for (i, (a, b)) in alone.iter().zip(&got).enumerate() {
            assert_eq!(a.caption, b.caption, "{p:?} frame {i}: caption");
            assert_eq!(a.nodes.len(), b.nodes.len(), "{p:?} frame {i}: nodes");
            let edges = |r: &surgscene::protocol::Report| r.edges.iter().map(|e| (e.subject, e.object, e.label.clone(), e.scores.clone())).collect::<Vec<_>>();
            assert_eq!(edges(a), edges(b), "{p:?} frame {i}: edges and scores");
        }
        let shared: Vec<f64> = got.iter().map(|r| r.timings_ms["beam_search"]).collect();
        assert!(shared.iter().all(|&t| t == shared[0]), "{p:?}: one shared search time, got {shared:?}");
    }
}
