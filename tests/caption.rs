//! Parity of the caption head with the PyTorch reference on the tiny fixture
//! (`tests/fixtures/tiny`, made by `tests/reference/make_fixtures.py`): encoder levels and
//! mask, teacher-forced logits, beam-search tokens, score and caption, CBS kernel tables.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use surgscene::model::caption::{tokens_to_caption, CaptionModel};
use surgscene::model::cbs;
use surgscene::model::config::ModelConfig;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny").join(name)
}

struct Fixture {
    cfg: ModelConfig,
    model: CaptionModel,
    golden: HashMap<String, Tensor>,
    json: serde_json::Value,
}

fn load() -> Fixture {
    let cfg: ModelConfig = serde_json::from_str(&std::fs::read_to_string(fixture("native/config.json")).unwrap()).unwrap();
    // SAFETY: the fixture file is not modified while the test runs.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[fixture("native/model.safetensors")], DType::F32, &Device::Cpu) }.unwrap();
    let model = CaptionModel::new(&cfg.caption, cfg.feature_dim(), cfg.vocab.len(), vb.pp("caption")).unwrap();
    let golden = candle_core::safetensors::load(fixture("golden.safetensors"), &Device::Cpu).unwrap();
    let json = serde_json::from_str(&std::fs::read_to_string(fixture("golden.json")).unwrap()).unwrap();
    Fixture { cfg, model, golden, json }
}

/// Checks `|got − want| ≤ RTOL·|want| + ATOL` everywhere (numpy `allclose`) and returns the
/// largest absolute difference. f32 results of a differently ordered computation differ by a
/// few ulps of the tensor's scale (~1e-6 here), so a purely relative test is meaningless near 0.
fn assert_close(got: &Tensor, want: &Tensor, what: &str) -> f32 {
    const RTOL: f32 = 1e-4;
    const ATOL: f32 = 1e-5;
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    let g: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
    let mut max_abs = 0f32;
    for (i, (a, b)) in g.iter().zip(&w).enumerate() {
        assert!((a - b).abs() <= RTOL * b.abs() + ATOL, "{what}: element {i}: {a} vs {b}");
        max_abs = max_abs.max((a - b).abs());
    }
    eprintln!("{what}: max |diff| {max_abs:e}");
    max_abs
}

const FRAMES: [&str; 2] = ["a", "b"];

#[test]
fn encoder_matches_reference() {
    let f = load();
    for x in FRAMES {
        let feats = &f.golden[&format!("{x}_caption_input")];
        let rows = f.json["frames"][x]["caption_input_rows_used"].as_u64().unwrap() as usize;
        let (enc, mask) = f.model.encode(feats, &[rows], false).unwrap();
        assert_close(&enc, &f.golden[&format!("{x}_enc_out")], &format!("frame {x} encoder"));
        let want_mask: Vec<u8> = f.golden[&format!("{x}_enc_mask")].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(mask.flatten_all().unwrap().to_vec1::<u8>().unwrap(), want_mask, "frame {x}");
    }
}

#[test]
fn teacher_forced_logits_match_reference() {
    let f = load();
    for x in FRAMES {
        let tokens = f.golden[&format!("{x}_tf_tokens")].to_dtype(DType::U32).unwrap();
        let want = &f.golden[&format!("{x}_tf_logits")];
        // Decoder alone on the reference encoder output, then end to end.
        let enc = &f.golden[&format!("{x}_enc_out")];
        let mask = &f.golden[&format!("{x}_enc_mask")];
        let logits = f.model.forward_teacher(&tokens, enc, mask, false).unwrap();
        assert_close(&logits, want, &format!("frame {x} decoder logits"));
        let (enc, mask) = f.model.encode(&f.golden[&format!("{x}_caption_input")], &[6], false).unwrap();
        let logits = f.model.forward_teacher(&tokens, &enc, &mask, false).unwrap();
        assert_close(&logits, want, &format!("frame {x} end-to-end logits"));
    }
}

#[test]
fn beam_search_matches_reference() {
    let f = load();
    let (bos, eos) = (f.cfg.bos_idx(), f.cfg.eos_idx());
    let c = &f.cfg.caption;
    for x in FRAMES {
        let (enc, mask) = f.model.encode(&f.golden[&format!("{x}_caption_input")], &[6], false).unwrap();
        let out = f.model.beam_search(&enc, &mask, c.beam_size, c.max_steps, bos, eos).unwrap();
        assert_eq!(out.len(), 1);
        let (tokens, score) = &out[0];
        let want: Vec<u32> = f.golden[&format!("{x}_beam_tokens")].to_dtype(DType::U32).unwrap().to_vec1().unwrap();
        assert_eq!(tokens, &want, "frame {x}");
        let want_score: f32 = f.golden[&format!("{x}_beam_logprob")].to_vec1::<f32>().unwrap()[0];
        assert!((score - want_score).abs() <= 1e-4 * want_score.abs(), "frame {x}: {score} vs {want_score}");
        let caption = tokens_to_caption(tokens, &f.cfg.vocab, eos);
        assert_eq!(caption, f.json["frames"][x]["caption"].as_str().unwrap(), "frame {x}");
    }
}

#[test]
fn both_frames_batched_give_the_same_beams() {
    let f = load();
    let feats = Tensor::cat(&[&f.golden["a_caption_input"], &f.golden["b_caption_input"]], 0).unwrap();
    let (enc, mask) = f.model.encode(&feats, &[4, 6], false).unwrap();
    let out = f.model.beam_search(&enc, &mask, 5, 20, f.cfg.bos_idx(), f.cfg.eos_idx()).unwrap();
    for (i, x) in FRAMES.iter().enumerate() {
        let want: Vec<u32> = f.golden[&format!("{x}_beam_tokens")].to_dtype(DType::U32).unwrap().to_vec1().unwrap();
        assert_eq!(out[i].0, want, "frame {x}");
    }
}

#[test]
fn cbs_kernels_match_reference_tables() {
    let f = load();
    let tables = &f.json["kernel_tables"];
    for (kind, build) in [
        ("log2d", cbs::log_2d_values as fn(f64, usize) -> candle_core::Result<Vec<f64>>),
        ("gauss2d", cbs::gaussian_2d_values),
        ("log1d", cbs::log_1d_values),
    ] {
        for (sigma, key) in tables[kind].as_object().unwrap() {
            let want: Vec<f64> = f.golden[key.as_str().unwrap()].flatten_all().unwrap().to_vec1().unwrap();
            let got = build(sigma.parse().unwrap(), 3).unwrap();
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-12, "{kind} sigma {sigma}: {got:?} vs {want:?}");
            }
        }
    }
    // The stored caption kernel is the 1-D LoG at the fixture's σ (f32).
    let sigma = f.json["cbs_sigma"]["caption"].as_f64().unwrap();
    let built = cbs::log_kernel_1d(sigma, 3, 6, &Device::Cpu).unwrap();
    let stored = f.model.cbs_kernel().unwrap();
    let diff: f32 = (built - stored).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
    assert!(diff < 1e-6, "stored kernel differs from the formula by {diff}");
}

/// Timing of one beam search (1 frame, beam 5, 20 steps) at the tiny sizes and at the paper's
/// sizes with random weights. Not a check; run with
/// `cargo test --release --test caption -- --ignored --nocapture beam_search_timing`
/// (`SKIP_VARMAP=1` skips the variable-backed model, which runs the slower trainable paths).
#[test]
#[ignore]
fn beam_search_timing() {
    use candle_nn::VarMap;
    use std::time::Instant;
    fn time_it(label: &str, model: &CaptionModel, feats: &Tensor) {
        let (enc, mask) = model.encode(feats, &[6], false).unwrap();
        model.beam_search(&enc, &mask, 5, 20, 2, 3).unwrap();
        let mut enc_ms = Vec::new();
        let mut beam_ms = Vec::new();
        for _ in 0..10 {
            let t = Instant::now();
            let (enc, mask) = model.encode(feats, &[6], false).unwrap();
            enc_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            model.beam_search(&enc, &mask, 5, 20, 2, 3).unwrap();
            beam_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        enc_ms.sort_by(f64::total_cmp);
        beam_ms.sort_by(f64::total_cmp);
        eprintln!("{label}: encoder median {:.2} ms, beam search median {:.2} ms (min {:.2})", enc_ms[5], beam_ms[5], beam_ms[0]);
    }
    let f = load();
    time_it("tiny (d_model 64)", &f.model, &f.golden["a_caption_input"]);
    let paper = ModelConfig::paper(surgscene::model::config::Variant::Crop, f.cfg.vocab.clone());
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = CaptionModel::new(&paper.caption, 512, 41, vb).unwrap();
    // Detached copies: inference without gradient tracking, as a loaded model runs.
    let frozen: HashMap<String, Tensor> =
        varmap.data().lock().unwrap().iter().map(|(k, v)| (format!("caption.{k}"), v.as_tensor().detach())).collect();
    let model_frozen = CaptionModel::new(&paper.caption, 512, 41, VarBuilder::from_tensors(frozen, DType::F32, &Device::Cpu).pp("caption")).unwrap();
    let feats = Tensor::rand(0f32, 1.0, (1, 6, 512), &Device::Cpu).unwrap();
    if std::env::var_os("SKIP_VARMAP").is_none() {
        time_it("paper sizes (d_model 512, V 41), VarMap", &model, &feats);
    }
    time_it("paper sizes (d_model 512, V 41), loaded", &model_frozen, &feats);
}
