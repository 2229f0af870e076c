//! Consistency tests of the caption head on small random models (seeded, no fixture needed):
//! cached decoding versus teacher forcing, beam search versus an independent re-computing
//! beam search, masks, trainability. Parity with the authors' code is in `tests/caption.rs`.

use candle_core::{DType, Device, IndexOp, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::model::config::EncoderMask;

const V: usize = 41;
const D_IN: usize = 64;
const BOS: u32 = 2;

fn tiny_config(mask: EncoderMask, cbs: bool) -> CaptionConfig {
    CaptionConfig {
        d_model: 64,
        heads: 8,
        d_ff: 64,
        encoder_layers: 3,
        decoder_layers: 3,
        max_len: 54,
        regions: 6,
        cbs,
        encoder_mask: mask,
        beam_size: 5,
        max_steps: 20,
    }
}

/// A model on a VarMap whose variables are then overwritten with seeded values (VarMap's own
/// initialisation draws from an unseeded RNG).
fn seeded_model(cfg: &CaptionConfig, seed: u64) -> (CaptionModel, VarMap) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = CaptionModel::new(cfg, D_IN, V, vb).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let vals: Vec<f32> = if name.ends_with("kernel1.weight") {
            // The CBS kernel is a fixed buffer: σ = 1, as `model::init` installs it.
            crate::model::cbs::log_kernel_1d(1.0, dims[2], dims[0], &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        } else if dims.len() >= 2 {
            let a = (6.0 / (dims[0] + dims[1]) as f32).sqrt();
            (0..n).map(|_| rng.random_range(-a..a)).collect()
        } else if name.ends_with("layer_norm.weight") {
            (0..n).map(|_| 1.0 + rng.random_range(-0.2f32..0.2)).collect()
        } else {
            (0..n).map(|_| rng.random_range(-0.2f32..0.2)).collect()
        };
        var.set(&Tensor::from_vec(vals, dims, &Device::Cpu).unwrap()).unwrap();
    }
    drop(data);
    (model, varmap)
}

/// `b` samples with `n_boxes[i]` random rows, zero-padded to 6.
fn features(n_boxes: &[usize], seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = Vec::new();
    for &n in n_boxes {
        for r in 0..6 {
            for _ in 0..D_IN {
                v.push(if r < n { rng.random_range(0f32..2.0) } else { 0.0 });
            }
        }
    }
    Tensor::from_vec(v, (n_boxes.len(), 6, D_IN), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn shapes_and_reference_mask_never_masks_padding() {
    let cfg = tiny_config(EncoderMask::Reference, true);
    let (model, _vm) = seeded_model(&cfg, 1);
    let (enc, mask) = model.encode(&features(&[2, 6], 3), &[2, 6], false).unwrap();
    assert_eq!(enc.dims(), &[2, 3, 6, 64]);
    assert_eq!(mask.dims(), &[2, 1, 1, 6]);
    assert_eq!(mask.dtype(), DType::U8);
    let m: Vec<u8> = mask.flatten_all().unwrap().to_vec1().unwrap();
    assert!(m.iter().all(|&x| x == 0), "post-LayerNorm rows of padding are non-zero: {m:?}");
}

#[test]
fn box_count_mask_hides_padding() {
    let cfg = tiny_config(EncoderMask::BoxCount, true);
    let (model, _vm) = seeded_model(&cfg, 1);
    let feats = features(&[2, 6], 3);
    let (enc, mask) = model.encode(&feats, &[2, 6], false).unwrap();
    let m: Vec<u8> = mask.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(m, vec![0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]);
    // The real regions' outputs do not depend on what the padded rows contain ... except via the
    // CBS kernel, which mixes features within a row only, so perturbing padded rows is invisible.
    let mut garbage = features(&[6, 6], 9);
    garbage = Tensor::cat(&[&feats.i((.., 0..2, ..)).unwrap(), &garbage.i((.., 2..6, ..)).unwrap()], 1).unwrap();
    let (enc2, _) = model.encode(&garbage, &[2, 6], false).unwrap();
    let real = |e: &Tensor| e.i((0, .., 0..2, ..)).unwrap();
    assert!(max_abs_diff(&real(&enc), &real(&enc2)) < 1e-5);
    // With the reference mask the padded rows are attended, so the real rows change.
    let (model_ref, _vm2) = seeded_model(&tiny_config(EncoderMask::Reference, true), 1);
    let (e1, _) = model_ref.encode(&feats, &[2, 6], false).unwrap();
    let (e2, _) = model_ref.encode(&garbage, &[2, 6], false).unwrap();
    assert!(max_abs_diff(&real(&e1), &real(&e2)) > 1e-3);
}

#[test]
fn rejects_bad_inputs() {
    let (model, _vm) = seeded_model(&tiny_config(EncoderMask::BoxCount, true), 1);
    assert!(model.encode(&features(&[2], 3), &[0], false).is_err());
    assert!(model.encode(&features(&[2], 3), &[2, 2], false).is_err());
    let wrong = Tensor::zeros((1, 5, D_IN), DType::F32, &Device::Cpu).unwrap();
    let err = model.encode(&wrong, &[2], false).unwrap_err().to_string();
    assert!(err.contains("[B, 6, 64]"), "{err}");
    let (enc, mask) = model.encode(&features(&[2], 3), &[2], false).unwrap();
    let bad_tok = Tensor::new(&[[2u32, 41]], &Device::Cpu).unwrap();
    assert!(model.forward_teacher(&bad_tok, &enc, &mask, false).is_err());
    assert!(model.beam_search(&enc, &mask, 0, 20, BOS, 3).is_err());
    assert!(model.beam_search(&enc, &mask, 5, 55, BOS, 3).is_err());
}

#[test]
fn cbs_kernel_is_a_saved_variable_and_can_be_replaced() {
    let cfg = tiny_config(EncoderMask::Reference, true);
    let (mut model, varmap) = seeded_model(&cfg, 1);
    let k = model.cbs_kernel().unwrap();
    assert_eq!(k.dims(), &[6, 1, 3]);
    let taps: Vec<f32> = k.i((0, 0)).unwrap().to_vec1().unwrap();
    assert!((taps[1] - 0.622459).abs() < 1e-6 && (taps[0] - 0.188770).abs() < 1e-6);
    // A variable (so it is saved with the weights and the curriculum rewrites it in place);
    // `train::step::trainable_vars` keeps it out of the optimiser.
    assert!(varmap.data().lock().unwrap().contains_key("encoder.kernel1.weight"), "kernel is saved with the weights");
    let feats = features(&[3], 5);
    let (e1, _) = model.encode(&feats, &[3], false).unwrap();
    model.set_cbs_kernel(crate::model::cbs::log_kernel_1d(0.985f64.powi(24), 3, 6, &Device::Cpu).unwrap());
    let (e2, _) = model.encode(&feats, &[3], false).unwrap();
    assert!(max_abs_diff(&e1, &e2) > 1e-3);
    // The plain variant has no kernel.
    let (plain, _vm) = seeded_model(&tiny_config(EncoderMask::Reference, false), 1);
    assert!(plain.cbs_kernel().is_none());
    assert_eq!(plain.encode(&feats, &[3], false).unwrap().0.dims(), &[1, 3, 6, 64]);
}

/// Incremental decoding with cached keys/values gives the teacher-forced logits at every
/// position, including a `<pad>` in the middle (its row is zero in both, SPEC §11.3).
#[test]
#[allow(clippy::needless_range_loop)]
fn cached_steps_equal_teacher_forcing() {
    let cfg = tiny_config(EncoderMask::BoxCount, true);
    let (model, _vm) = seeded_model(&cfg, 2);
    let (enc, mask) = model.encode(&features(&[3, 5], 4), &[3, 5], false).unwrap();
    let seqs: [[u32; 7]; 2] = [[2, 7, 12, 1, 30, 4, 9], [2, 5, 5, 40, 0, 3, 17]];
    let tokens = Tensor::new(&seqs, &Device::Cpu).unwrap();
    let tf = model.forward_teacher(&tokens, &enc, &mask, false).unwrap();
    assert_eq!(tf.dims(), &[2, 7, V]);
    let mut state = model.decoder().start(&enc, &mask).unwrap();
    for t in 0..7 {
        let step = model.decoder().step(&mut state, &[seqs[0][t], seqs[1][t]]).unwrap();
        let want = tf.i((.., t, ..)).unwrap();
        let d = max_abs_diff(&step, &want);
        assert!(d < 1e-5, "position {t}: max diff {d}");
    }
    let pad_row: Vec<f32> = tf.i((0, 3)).unwrap().to_vec1().unwrap();
    assert!(pad_row.iter().all(|&x| x == 0.0));
}

/// Greedy decoding by hand with the reference's finished-beam rule (after `<eos>` only token 0).
fn greedy(model: &CaptionModel, enc: &Tensor, mask: &Tensor, steps: usize, eos: u32) -> (Vec<u32>, f32) {
    let mut state = model.decoder().start(enc, mask).unwrap();
    let (mut word, mut score, mut done, mut out) = (BOS, 0f32, false, Vec::new());
    for _ in 0..steps {
        let logits = model.decoder().step(&mut state, &[word]).unwrap();
        let lp: Vec<f32> = candle_nn::ops::log_softmax(&logits, D::Minus1).unwrap().squeeze(0).unwrap().to_vec1().unwrap();
        done |= !out.is_empty() && word == eos;
        word = if done {
            0
        } else {
            let mut best = 0;
            for (i, &x) in lp.iter().enumerate() {
                if x > lp[best] {
                    best = i;
                }
            }
            score += lp[best];
            best as u32
        };
        out.push(word);
    }
    (out, score)
}

#[test]
fn beam_one_is_greedy() {
    let (model, _vm) = seeded_model(&tiny_config(EncoderMask::Reference, true), 3);
    let (enc, mask) = model.encode(&features(&[4], 6), &[4], false).unwrap();
    // Use the third greedy word as <eos> so the finished-beam rule is exercised.
    let eos = greedy(&model, &enc, &mask, 20, u32::MAX).0[2];
    let (want_tokens, want_score) = greedy(&model, &enc, &mask, 20, eos);
    assert_eq!(want_tokens[2], eos);
    assert!(want_tokens[3..].iter().all(|&t| t == 0));
    let got = model.beam_search(&enc, &mask, 1, 20, BOS, eos).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].0, want_tokens);
    assert_eq!(got[0].1, want_score);
}

/// An independent beam search: per beam, the whole prefix is re-run by teacher forcing.
fn recomputing_beam(model: &CaptionModel, enc: &Tensor, mask: &Tensor, beam: usize, steps: usize, eos: u32) -> (Vec<u32>, f32) {
    struct Hyp {
        tokens: Vec<u32>,
        score: f32,
        alive: bool,
    }
    let mut beams = vec![Hyp { tokens: vec![], score: 0.0, alive: true }];
    for t in 0..steps {
        let mut cands: Vec<(f32, usize, usize, bool)> = Vec::new(); // score, flat, parent, alive
        for (bi, h) in beams.iter().enumerate() {
            let alive = h.alive && !(t > 0 && h.tokens.last() == Some(&eos));
            let lp: Vec<f32> = if alive {
                let mut seq = vec![BOS];
                seq.extend(&h.tokens);
                let toks = Tensor::from_vec(seq.clone(), (1, seq.len()), &Device::Cpu).unwrap();
                let logits = model.forward_teacher(&toks, enc, mask, false).unwrap();
                let last = logits.i((0, seq.len() - 1)).unwrap();
                candle_nn::ops::log_softmax(&last, D::Minus1).unwrap().to_vec1().unwrap()
            } else {
                vec![0.0; V]
            };
            for (w, &x) in lp.iter().enumerate() {
                let s = if alive { h.score + x } else if w == 0 { h.score } else { -999.0 };
                cands.push((s, bi * V + w, bi, alive));
            }
        }
        cands.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap().then(a.1.cmp(&b.1)));
        beams = cands
            .into_iter()
            .take(beam)
            .map(|(s, flat, parent, alive)| {
                let mut tokens = beams[parent].tokens.clone();
                tokens.push((flat % V) as u32);
                Hyp { tokens, score: s, alive }
            })
            .collect();
    }
    let best = beams.iter().enumerate().fold(0, |b, (i, h)| if h.score > beams[b].score { i } else { b });
    (beams[best].tokens.clone(), beams[best].score)
}

#[test]
fn batched_cached_beam_search_equals_recomputing_one() {
    let (model, _vm) = seeded_model(&tiny_config(EncoderMask::BoxCount, true), 4);
    let (enc, mask) = model.encode(&features(&[2, 6, 4], 8), &[2, 6, 4], false).unwrap();
    // <eos> := a word the first sample's best beam emits early, so beams finish mid-search.
    let first = model.beam_search(&enc.i(0..1).unwrap(), &mask.i(0..1).unwrap(), 5, 20, BOS, u32::MAX).unwrap();
    let eos = first[0].0[1];
    let got = model.beam_search(&enc, &mask, 5, 20, BOS, eos).unwrap();
    assert_eq!(got.len(), 3);
    let mut finished = 0;
    for (s, (tokens, score)) in got.iter().enumerate() {
        let (want_tokens, want_score) = recomputing_beam(&model, &enc.i(s..s + 1).unwrap(), &mask.i(s..s + 1).unwrap(), 5, 20, eos);
        assert_eq!(tokens.len(), 20);
        assert_eq!(tokens, &want_tokens, "sample {s}");
        assert!((score - want_score).abs() < 1e-4, "sample {s}: {score} vs {want_score}");
        finished += usize::from(tokens.contains(&eos));
    }
    assert!(finished >= 1, "the test should cover a finished beam");
}

#[test]
fn tokens_to_caption_cuts_and_collapses() {
    let vocab: Vec<String> = ["<unk>", "<pad>", "<bos>", "<eos>", "is", "tissue", "forceps", "and"].iter().map(|s| s.to_string()).collect();
    assert_eq!(tokens_to_caption(&[6, 4, 4, 5, 7, 6, 3, 0, 0], &vocab, 3), "forceps is tissue and forceps");
    assert_eq!(tokens_to_caption(&[3, 6], &vocab, 3), "");
    assert_eq!(tokens_to_caption(&[0, 0, 99], &vocab, 3), "<unk>");
}

/// Gradients reach every trainable parameter but not the frozen positional table or the
/// `<pad>` embedding row, and a few SGD steps lower the caption loss.
#[test]
fn trainable_with_varmap() {
    use candle_nn::{Optimizer, SGD};
    let (model, varmap) = seeded_model(&tiny_config(EncoderMask::BoxCount, true), 5);
    let feats = features(&[3, 2], 11);
    let tokens = Tensor::new(&[[2u32, 6, 4, 5, 3, 1], [2, 7, 8, 3, 1, 1]], &Device::Cpu).unwrap();
    let loss_of = |train: bool| {
        let (enc, mask) = model.encode(&feats, &[3, 2], train).unwrap();
        let logits = model.forward_teacher(&tokens.i((.., 0..5)).unwrap(), &enc, &mask, train).unwrap();
        candle_nn::loss::cross_entropy(&logits.reshape((10, V)).unwrap(), &tokens.i((.., 1..6)).unwrap().flatten_all().unwrap()).unwrap()
    };
    let loss = loss_of(true);
    let grads = loss.backward().unwrap();
    let vars = varmap.all_vars();
    let data = varmap.data().lock().unwrap();
    for name in ["encoder.fc.weight", "encoder.MLencoder.layers.0.mhatt.attention.fc_q.weight", "decoder.layers.2.fc_alpha3.weight", "decoder.layers.0.enc_att.attention.fc_k.bias", "decoder.fc.weight"] {
        let g = grads.get(data[name].as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{name}");
    }
    assert!(grads.get(data["decoder.pos_emb.weight"].as_tensor()).is_none());
    let g_emb = grads.get(data["decoder.word_emb.weight"].as_tensor()).unwrap();
    let pad_row: f32 = g_emb.i(1).unwrap().abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
    let word_row: f32 = g_emb.i(6).unwrap().abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
    assert_eq!(pad_row, 0.0);
    assert!(word_row > 0.0);
    drop(data);
    let before: f32 = loss_of(false).to_scalar().unwrap();
    let mut opt = SGD::new(vars, 0.05).unwrap();
    for _ in 0..5 {
        opt.backward_step(&loss_of(false)).unwrap();
    }
    let after: f32 = loss_of(false).to_scalar().unwrap();
    assert!(after < before, "loss {before} -> {after}");
}
