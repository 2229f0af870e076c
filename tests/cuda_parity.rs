//! CUDA against the CPU (issue #8; `bench/gpu.sh` runs it): the same weights on both devices
//! give the same features and edge logits to 1e-3 of each tensor's largest value, and the
//! trained default model the same captions. The CPU side is the model as it is served there
//! (our kernels, f32; within 1e-4 of candle's, `tests/fast_kernels.rs`); the GPU side runs
//! candle's CUDA kernels. Compiled only with `--features cuda`, and needs an NVIDIA GPU.
#![cfg(feature = "cuda")]

use candle_core::{Device, Tensor};
use image::RgbImage;
use surgscene::bench::input::{synthetic_frame, Encoding};
use surgscene::model::config::{ModelConfig, Variant};
use surgscene::model::mtl::MtlModel;
use surgscene::protocol::BoxInput;

/// Largest difference over the CPU tensor's largest magnitude (the "1e-3 relative").
const TOL: f32 = 1e-3;

fn rel_diff(gpu: &Tensor, cpu: &Tensor) -> f32 {
    let g = gpu.to_device(&Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let c = cpu.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(g.len(), c.len());
    let scale = c.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    g.iter().zip(&c).map(|(a, b)| (a - b).abs() / scale).fold(0f32, f32::max)
}

fn cuda() -> Device {
    Device::new_cuda(0).expect("an NVIDIA GPU (this test is built only with --features cuda)")
}

/// Synthetic frames of `w`×`h` with 1..=6 boxes.
fn frames(model: &MtlModel, (w, h): (u32, u32), n: usize) -> Vec<(RgbImage, Vec<BoxInput>)> {
    (0..n)
        .map(|i| {
            let f = synthetic_frame(w, h, 1 + i % 6, Encoding::Png, 11, i, &model.config.node_classes).unwrap();
            (image::load_from_memory(&f.encoded).unwrap().to_rgb8(), f.boxes)
        })
        .collect()
}

/// Compare every frame on both models; returns how many captions agreed.
fn compare(what: &str, cpu: &MtlModel, gpu: &MtlModel, frames: &[(RgbImage, Vec<BoxInput>)]) -> usize {
    assert!(gpu.device.is_cuda() && cpu.device.is_cpu());
    let (mut worst_feat, mut worst_logit, mut same) = (0f32, 0f32, 0);
    for (i, (img, boxes)) in frames.iter().enumerate() {
        let valid = cpu.validate(img, boxes).unwrap();
        let bxs: Vec<[i64; 4]> = valid.iter().map(|b| b.bbox).collect();
        let features = |m: &MtlModel| m.extractor.features(&m.preprocess(img, &valid).unwrap(), &bxs, img.dimensions(), false).unwrap();
        let d_feat = rel_diff(&features(gpu), &features(cpu));
        let (a, b) = (gpu.forward(img, &valid).unwrap(), cpu.forward(img, &valid).unwrap());
        let d_logit = if b.edges.is_empty() { 0.0 } else { rel_diff(&a.edge_logits, &b.edge_logits) };
        assert!(d_feat <= TOL && d_logit <= TOL, "{what} frame {i}: features differ by {d_feat:.2e}, edge logits by {d_logit:.2e} (tolerance {TOL:e})");
        worst_feat = worst_feat.max(d_feat);
        worst_logit = worst_logit.max(d_logit);
        same += usize::from(a.tokens == b.tokens);
    }
    println!("{what}: {} frames, features ≤ {worst_feat:.2e}, edge logits ≤ {worst_logit:.2e} of scale, same caption on {same}", frames.len());
    same
}

#[test]
fn the_default_model_gives_the_cpus_answers_on_cuda() {
    // ./weights where the binary runs from a repository root (bench/gpu.sh on a machine it was
    // copied to), else this checkout's.
    let here = std::path::PathBuf::from("weights");
    let dir = if here.join("model.safetensors").is_file() { here } else { std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights") };
    let cpu = MtlModel::load(&dir, &Device::Cpu).unwrap();
    let gpu = MtlModel::load(&dir, &cuda()).unwrap();
    let frames = frames(&cpu, (1280, 1024), 12);
    // Trained weights leave the beams clear margins: every caption must match.
    assert_eq!(compare("default model", &cpu, &gpu, &frames), frames.len(), "captions differ between CUDA and the CPU");
}

#[test]
fn paper_width_models_give_the_cpus_features_and_logits_on_cuda() {
    let vocab: Vec<String> = surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
    for variant in [Variant::Crop, Variant::Frame] {
        let config = ModelConfig::paper(variant, vocab.clone());
        let (_, varmap) = surgscene::model::init::init_model(config.clone(), 5, None, &Device::Cpu).unwrap();
        let cpu = MtlModel::frozen(config.clone(), &varmap, &Device::Cpu, "paper".into()).unwrap();
        let gpu = MtlModel::frozen(config, &varmap, &cuda(), "paper".into()).unwrap();
        // Random weights can tie beams, so the captions are reported, not required.
        compare(&format!("paper {variant:?}"), &cpu, &gpu, &frames(&cpu, (1280, 1024), 4));
    }
}
