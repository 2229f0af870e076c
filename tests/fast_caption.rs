//! The fast caption path (`model::caption::fast`) against the candle modules it replaces at
//! inference: encoder levels and mask, per-step decoder logits (with beams re-selected between
//! steps and a `<pad>` fed mid-way), and whole beam searches — identical tokens, scores within
//! 1e-4 — on the real default weights (`weights/`), the tiny fixture, and freshly initialised
//! models of other caption variants (plain encoder, box-count mask).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, IndexOp, Tensor, D};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use surgscene::model::caption::fast::CaptionBackend;
use surgscene::model::caption::{CaptionModel, PAD};
use surgscene::model::config::{EncoderMask, ModelConfig};
use surgscene::model::mtl::MtlModel;

const TOL: f32 = 1e-4;

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// The caption head of a native weights folder, on the candle path.
fn load_caption(dir: &str) -> (ModelConfig, CaptionModel) {
    let dir = repo(dir);
    let cfg: ModelConfig = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    // SAFETY: the weights file is not modified while the test runs.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu) }.unwrap();
    let model = CaptionModel::new(&cfg.caption, cfg.feature_dim(), cfg.vocab.len(), vb.pp("caption")).unwrap();
    (cfg, model)
}

/// The same model on both paths.
fn both(model: &CaptionModel) -> (CaptionModel, CaptionModel) {
    let mut candle = model.clone();
    candle.set_backend(CaptionBackend::Candle).unwrap();
    let mut fast = model.clone();
    fast.set_backend(CaptionBackend::Fast).unwrap();
    assert_eq!((candle.backend(), fast.backend()), (CaptionBackend::Candle, CaptionBackend::Fast));
    (candle, fast)
}

/// One sample of `n` random non-negative region features (like pooled ReLU maps), zero-padded
/// to `regions` rows.
fn random_features(n: usize, regions: usize, d_in: usize, scale: f32, rng: &mut ChaCha8Rng) -> Tensor {
    let v: Vec<f32> = (0..regions * d_in).map(|i| if i / d_in < n { rng.random_range(0f32..scale) } else { 0.0 }).collect();
    Tensor::from_vec(v, (1, regions, d_in), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

fn max_abs_diff_slices(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Encoder outputs, then the whole beam search, agree between the paths for one input.
/// Returns the candle path's best tokens (for the caller's coverage checks).
fn check_input(candle: &CaptionModel, fast: &CaptionModel, cfg: &ModelConfig, eos: u32, feats: &Tensor, n: usize, what: &str) -> Vec<u32> {
    let (enc_c, mask_c) = candle.encode(feats, &[n], false).unwrap();
    let (enc_f, mask_f) = fast.encode(feats, &[n], false).unwrap();
    let d = max_abs_diff(&enc_c, &enc_f);
    assert!(d <= TOL, "{what}: encoder levels differ by {d}");
    let (mc, mf): (Vec<u8>, Vec<u8>) = (mask_c.flatten_all().unwrap().to_vec1().unwrap(), mask_f.flatten_all().unwrap().to_vec1().unwrap());
    assert_eq!(mc, mf, "{what}: encoder mask");
    let c = &cfg.caption;
    // Both searches start from the candle encoding, so only the decoders are compared here.
    let want = candle.beam_search(&enc_c, &mask_c, c.beam_size, c.max_steps, cfg.bos_idx(), eos).unwrap();
    let got = fast.beam_search(&enc_c, &mask_c, c.beam_size, c.max_steps, cfg.bos_idx(), eos).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].0, want[0].0, "{what}: beam tokens");
    assert!((got[0].1 - want[0].1).abs() <= TOL, "{what}: score {} vs {}", got[0].1, want[0].1);
    // And the fast path end to end (its own encoding) gives the same caption.
    let (enc_f, mask_f) = fast.encode(feats, &[n], false).unwrap();
    let end_to_end = fast.beam_search(&enc_f, &mask_f, c.beam_size, c.max_steps, cfg.bos_idx(), eos).unwrap();
    assert_eq!(end_to_end[0].0, want[0].0, "{what}: fast encoder + fast beam search");
    want[0].0.clone()
}

/// Step by step on several rows: the same tokens into both decoders, the same (shuffled,
/// duplicating) beam re-selection between steps; logits must agree at every step.
fn check_steps(candle: &CaptionModel, fast: &CaptionModel, enc: &Tensor, mask: &Tensor, steps: usize, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v = candle.vocab_size() as u32;
    let fd = fast.fast().expect("fast path built");
    let mut cs = candle.decoder().start(enc, mask).unwrap();
    let mut fs = fd.decoder.start(enc, mask).unwrap();
    let samples = enc.dim(0).unwrap();
    let mut rows = samples;
    for t in 0..steps {
        let tokens: Vec<u32> = (0..rows).map(|r| if t == 0 { 2 } else if t == 3 && r % 2 == 1 { PAD } else { rng.random_range(0..v) }).collect();
        let lc: Vec<f32> = candle.decoder().step(&mut cs, &tokens).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let lf = fd.decoder.step(&mut fs, &tokens).unwrap();
        let d = max_abs_diff_slices(&lc, &lf);
        assert!(d <= TOL, "step {t}: logits differ by {d}");
        if t == 3 {
            let pad_row = &lf[v as usize..2 * v as usize];
            assert!(pad_row.iter().all(|&x| x == 0.0), "a <pad> query's logits are zero");
        }
        // Re-select: 3 rows per sample from that sample's current rows, any order, repeats allowed.
        let per = rows / samples;
        let parents: Vec<u32> = (0..samples).flat_map(|s| (0..3).map(move |_| s)).map(|s| (s * per + rng.random_range(0..per)) as u32).collect();
        cs.select_rows(&parents).unwrap();
        fs.select_rows(&parents).unwrap();
        rows = parents.len();
    }
}

/// Region features for the default model: 8 synthetic frames through its extractor, then 16
/// random sets of several scales and box counts. `(features [1, regions, d_in], boxes, what)`.
fn default_model_inputs(cfg: &ModelConfig) -> Vec<(Tensor, usize, String)> {
    let (regions, d_in) = (cfg.caption.regions, cfg.feature_dim());
    let mut inputs: Vec<(Tensor, usize, String)> = Vec::new();
    // Real region features: synthetic frames through the default model's extractor.
    let mtl = MtlModel::load(&repo("weights"), &Device::Cpu).unwrap();
    for i in 0..8 {
        let frame = surgscene::bench::input::synthetic_frame(320, 256, 1 + i % 6, surgscene::bench::input::Encoding::Png, 7, i, &cfg.node_classes).unwrap();
        let img = image::load_from_memory(&frame.encoded).unwrap().to_rgb8();
        let valid = mtl.validate(&img, &frame.boxes).unwrap();
        let bxs: Vec<[i64; 4]> = valid.iter().map(|b| b.bbox).collect();
        let input = mtl.extractor.preprocess(&img, &bxs, &Device::Cpu).unwrap();
        let feats = mtl.extractor.features(&input, &bxs, img.dimensions(), false).unwrap();
        let n = bxs.len().min(regions);
        let f = feats.narrow(0, 0, n).unwrap().pad_with_zeros(0, 0, regions - n).unwrap().unsqueeze(0).unwrap();
        inputs.push((f, n, format!("synthetic frame {i} ({n} boxes)")));
    }
    // Random region features of several scales and box counts.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for i in 0..16 {
        let n = 1 + i % regions;
        let scale = [0.5f32, 2.0, 4.0][i % 3];
        inputs.push((random_features(n, regions, d_in, scale, &mut rng), n, format!("random features {i} ({n} rows, scale {scale})")));
    }
    inputs
}

#[test]
fn default_weights_fast_path_equals_candle() {
    let (cfg, model) = load_caption("weights");
    let (candle, fast) = both(&model);
    let inputs = default_model_inputs(&cfg);
    let mut captions = std::collections::BTreeSet::new();
    for (feats, n, what) in &inputs {
        captions.insert(check_input(&candle, &fast, &cfg, cfg.eos_idx(), feats, *n, what));
    }
    assert!(captions.len() >= 3, "the inputs should produce several different captions, got {}", captions.len());
    // All inputs as one batch (several samples' beams in each GEMM).
    let all = Tensor::cat(&inputs.iter().map(|i| &i.0).collect::<Vec<_>>(), 0).unwrap();
    let ns: Vec<usize> = inputs.iter().map(|i| i.1).collect();
    let (enc, mask) = candle.encode(&all, &ns, false).unwrap();
    let c = &cfg.caption;
    let want = candle.beam_search(&enc, &mask, c.beam_size, c.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap();
    let got = fast.beam_search(&enc, &mask, c.beam_size, c.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap();
    for (s, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.0, w.0, "batched sample {s}");
        assert!((g.1 - w.1).abs() <= TOL, "batched sample {s}: {} vs {}", g.1, w.1);
    }
    check_steps(&candle, &fast, &enc.i(0..4).unwrap(), &mask.i(0..4).unwrap(), 12, 5);
}

/// Reduced precision (`MtlModel::set_precision(Bf16)`): the beam search's decoder streams f16
/// weights. Its logits move by the weights' rounding only, the best beam stays the same on
/// almost every input, and switching back restores the exact f32 path.
#[test]
fn default_weights_half_decoder_stays_close_to_f32() {
    let (cfg, model) = load_caption("weights");
    let (candle, fast) = both(&model);
    let mut half = fast.clone();
    if !half.set_half_decoder_weights(true).unwrap() {
        eprintln!("no AVX-512 on this CPU: the decoder streams f32 weights only");
        return;
    }
    let inputs = default_model_inputs(&cfg);
    let all = Tensor::cat(&inputs.iter().map(|i| &i.0).collect::<Vec<_>>(), 0).unwrap();
    let ns: Vec<usize> = inputs.iter().map(|i| i.1).collect();
    let (enc, mask) = candle.encode(&all, &ns, false).unwrap();
    let c = &cfg.caption;
    let search = |m: &CaptionModel| m.beam_search(&enc, &mask, c.beam_size, c.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap();
    let (want, got) = (search(&fast), search(&half));
    let changed = want.iter().zip(&got).filter(|(w, g)| w.0 != g.0).count();
    let worst_score = want.iter().zip(&got).filter(|(w, g)| w.0 == g.0).map(|(w, g)| (w.1 - g.1).abs()).fold(0f32, f32::max);
    eprintln!("f16 decoder weights: {changed} of {} captions changed; same-caption scores within {worst_score:.2e}", want.len());
    assert!(changed <= 1, "{changed} of {} captions changed with f16 decoder weights", want.len());
    assert!(worst_score <= 5e-3, "beam scores moved by {worst_score}");
    // Step by step: logits close to the f32 decoder's, but not equal (the f16 panels are used).
    let (fd, hd) = (fast.fast().unwrap(), half.fast().unwrap());
    let (mut fs, mut hs) = (fd.decoder.start(&enc, &mask).unwrap(), hd.decoder.start(&enc, &mask).unwrap());
    let mut tokens = vec![cfg.bos_idx(); inputs.len()];
    let mut worst = 0f32;
    for t in 0..8 {
        let lf = fd.decoder.step(&mut fs, &tokens).unwrap();
        let lh = hd.decoder.step(&mut hs, &tokens).unwrap();
        worst = worst.max(max_abs_diff_slices(&lf, &lh));
        tokens = (0..inputs.len() as u32).map(|r| 3 + (r + t) % (cfg.vocab.len() as u32 - 3)).collect();
    }
    eprintln!("f16 decoder weights: logits within {worst:.2e} of f32 over 8 steps");
    assert!(worst > 0.0 && worst <= 1e-2, "f16 decoder logits differ from f32 by {worst}");
    // And back to f32: the exact fast path again.
    assert!(!half.set_half_decoder_weights(false).unwrap());
    assert_eq!(search(&half), want);
}

#[test]
fn loaded_models_use_the_backend_the_environment_picks() {
    let mtl = MtlModel::load(&repo("tests/fixtures/tiny_frame/native"), &Device::Cpu).unwrap();
    assert_eq!(mtl.caption.backend(), CaptionBackend::from_env().unwrap());
    // Trainable parameters (a fresh model on a VarMap) stay on candle.
    let (mut fresh, _varmap) = surgscene::model::init::init_model(mtl.config.clone(), 1, None, &Device::Cpu).unwrap();
    fresh.caption.set_backend(CaptionBackend::Fast).unwrap();
    assert_eq!(fresh.caption.backend(), CaptionBackend::Candle);
}

/// Fast and candle agree on `model` for 20 random inputs, step by step and in beam search.
fn check_small_model(cfg: &ModelConfig, model: &CaptionModel, seed: u64) {
    let (candle, fast) = both(model);
    let (regions, d_in) = (cfg.caption.regions, cfg.feature_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inputs: Vec<(Tensor, usize)> = (0..20).map(|i| (random_features(1 + i % regions, regions, d_in, 2.0, &mut rng), 1 + i % regions)).collect();
    // An untrained model need not emit <eos>: then the word the first input's best beam emits
    // second plays <eos>, so beams finish mid-search and the finished-beam rule is compared.
    let (enc, mask) = candle.encode(&inputs[0].0, &[inputs[0].1], false).unwrap();
    let first = candle.beam_search(&enc, &mask, cfg.caption.beam_size, cfg.caption.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap();
    let eos = if first[0].0.contains(&cfg.eos_idx()) { cfg.eos_idx() } else { first[0].0[1] };
    let mut finished = 0;
    for (i, (feats, n)) in inputs.iter().enumerate() {
        let tokens = check_input(&candle, &fast, cfg, eos, feats, *n, &format!("input {i}"));
        finished += usize::from(tokens.contains(&eos));
    }
    assert!(finished >= 1, "some beam should finish (<eos>) so the finished-beam rule is compared");
    let feats = Tensor::cat(&(0..3).map(|i| random_features(2 + i, regions, d_in, 2.0, &mut rng)).collect::<Vec<_>>(), 0).unwrap();
    let (enc, mask) = candle.encode(&feats, &[2, 3, 4], false).unwrap();
    check_steps(&candle, &fast, &enc, &mask, 15, seed);
}

#[test]
fn tiny_fixture_fast_path_equals_candle() {
    let (cfg, model) = load_caption("tests/fixtures/tiny_frame/native");
    check_small_model(&cfg, &model, 21);
}

/// Fresh (random-init) tiny models, also of the variants the default weights do not cover:
/// the plain encoder (no CBS kernel) and the box-count mask, which masks padded regions in
/// the cross-attention. With fresh LayerNorms (weight 1, bias 0) the reference mask's
/// exact-zero row-sum test is decided by rounding (~10 % of these inputs mask some row), so
/// this also checks that the fast encoder reproduces candle's values bit for bit there.
#[test]
fn random_init_variants_fast_path_equals_candle() {
    let (base, _) = load_caption("tests/fixtures/tiny_frame/native");
    for (seed, cbs, mask) in [(1u64, false, EncoderMask::BoxCount), (2, true, EncoderMask::BoxCount), (3, false, EncoderMask::Reference), (4, true, EncoderMask::Reference)] {
        let mut cfg = base.clone();
        cfg.caption.cbs = cbs;
        cfg.caption.encoder_mask = mask;
        // `surgscene init`'s parameters, loaded as fixed tensors (as a saved init is loaded).
        let (_mtl, varmap) = surgscene::model::init::init_model(cfg.clone(), seed, None, &Device::Cpu).unwrap();
        let tensors: HashMap<String, Tensor> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let model = CaptionModel::new(&cfg.caption, cfg.feature_dim(), cfg.vocab.len(), vb.pp("caption")).unwrap();
        check_small_model(&cfg, &model, 100 + seed);
    }
}

/// A new CBS kernel reaches the fast copy too.
#[test]
fn replaced_cbs_kernel_reaches_the_fast_path() {
    let (cfg, model) = load_caption("tests/fixtures/tiny_frame/native");
    let (mut candle, mut fast) = both(&model);
    let r = cfg.caption.regions;
    let taps: Vec<f32> = (0..r).flat_map(|i| [0.2 + 0.05 * i as f32, 0.5, -0.1]).collect();
    let kernel = Tensor::from_vec(taps, (r, 1, 3), &Device::Cpu).unwrap();
    let feats = random_features(4, cfg.caption.regions, cfg.feature_dim(), 2.0, &mut ChaCha8Rng::seed_from_u64(3));
    let before = fast.encode(&feats, &[4], false).unwrap().0;
    candle.set_cbs_kernel(kernel.clone());
    fast.set_cbs_kernel(kernel);
    assert_eq!(fast.backend(), CaptionBackend::Fast);
    let (a, b) = (candle.encode(&feats, &[4], false).unwrap().0, fast.encode(&feats, &[4], false).unwrap().0);
    assert!(max_abs_diff(&a, &b) <= TOL);
    let changed = max_abs_diff(&a, &before);
    assert!(changed > 1e-3, "the kernel change is visible: {changed}");
}

/// Log-probabilities as the beam search sees them: the fast step's logits through the same
/// log-softmax agree with candle's.
#[test]
fn fast_log_softmax_matches_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let v = 41;
    let mut x: Vec<f32> = (0..3 * v).map(|_| rng.random_range(-30f32..30.0)).collect();
    let want: Vec<f32> = candle_nn::ops::log_softmax(&Tensor::from_vec(x.clone(), (3, v), &Device::Cpu).unwrap(), D::Minus1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    surgscene::model::caption::fast::ops::log_softmax_rows(&mut x, v);
    assert!(max_abs_diff_slices(&x, &want) <= 1e-5);
}

/// Decoders whose products split over two threads: the paper's 512 widths on every CPU, and
/// with AVX2 the default model's 256 too (`small_gemm::PARALLEL_MIN_WEIGHTS_AVX2`). The search
/// gives the same tokens and scores, to the bit, on one thread and on two (where the second
/// thread shares every split product through `fast::team`, or, for two samples of the
/// 256-wide decoder on AVX2, runs the second sample's search), in f32 and with the f16 decoder
/// weights; in f32 the candle path's answer.
#[test]
fn a_split_decoder_gives_the_same_bits_on_one_and_two_threads() {
    const { assert!(512 * 512 >= surgscene::model::caption::fast::small_gemm::PARALLEL_MIN_WEIGHTS, "the products must be large enough to split") };
    const { assert!(256 * 256 >= surgscene::model::caption::fast::small_gemm::PARALLEL_MIN_WEIGHTS_AVX2, "with AVX2 they split at 256") };
    let (base, _) = load_caption("tests/fixtures/tiny_frame/native");
    for (width, samples) in [(512, 2), (256, 1), (256, 2)] {
        let mut cfg = base.clone();
        cfg.caption.d_model = width;
        cfg.caption.d_ff = width;
        cfg.caption.encoder_layers = 1;
        cfg.caption.decoder_layers = 1;
        cfg.caption.max_steps = 8;
        let (_mtl, varmap) = surgscene::model::init::init_model(cfg.clone(), 9, None, &Device::Cpu).unwrap();
        let tensors: HashMap<String, Tensor> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let model = CaptionModel::new(&cfg.caption, cfg.feature_dim(), cfg.vocab.len(), vb.pp("caption")).unwrap();
        let (candle, mut fast) = both(&model);
        let mut rng = ChaCha8Rng::seed_from_u64(77);
        let (regions, d_in) = (cfg.caption.regions, cfg.feature_dim());
        let feats = Tensor::cat(&(0..samples).map(|i| random_features(2 + i, regions, d_in, 2.0, &mut rng)).collect::<Vec<_>>(), 0).unwrap();
        let counts: Vec<usize> = (0..samples).map(|i| 2 + i).collect();
        for half in [false, true] {
            fast.set_half_decoder_weights(half).unwrap();
            let (enc, mask) = fast.encode(&feats, &counts, false).unwrap();
            let search = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                pool.install(|| fast.beam_search(&enc, &mask, cfg.caption.beam_size, cfg.caption.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap())
            };
            let one = search(1);
            assert_eq!(one.len(), samples);
            for _ in 0..3 {
                assert_eq!(search(2), one, "width {width}, {samples} samples, f16 weights: {half}");
            }
            if !half {
                // And right, not only repeatable: the candle path's tokens, scores within TOL.
                let want = candle.beam_search(&enc, &mask, cfg.caption.beam_size, cfg.caption.max_steps, cfg.bos_idx(), cfg.eos_idx()).unwrap();
                for ((wt, ws), (gt, gs)) in want.iter().zip(&one) {
                    assert_eq!(wt, gt, "width {width}, {samples} samples");
                    assert!((ws - gs).abs() <= TOL, "width {width}: scores {ws} vs {gs}");
                }
            }
        }
    }
}
