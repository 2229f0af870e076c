//! What reduced precision or another device costs in answers (issue #8: "state the measured
//! error and the share of frames whose labels or caption change, which must stay ≤ 1%"; "checks
//! CUDA against CPU (1e-3 relative)"): the same model loaded twice — the reference, f32 on the
//! CPU, and the candidate, in `dtype` on `device` — on the same synthetic surgical frames (both
//! domains, boxes from the generator's ground truth), compared answer by answer and feature by
//! feature.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::Device;
use serde::Serialize;

use super::model::{apply_dtype, BenchDtype};
use crate::data::synth::{Domain, SequenceRenderer, SynthConfig};
use crate::model::mtl::{default_weights_dir, MtlModel};
use crate::protocol::{BoxInput, Report};

#[derive(Debug, Clone)]
pub struct PrecisionOptions {
    pub weights: Option<PathBuf>,
    pub dtype: BenchDtype,
    /// Where the candidate runs (`model::device::open`): `cpu`, or `cuda` (f32) against the CPU.
    pub device: String,
    /// Frames in all, split over sequences of both domains.
    pub frames: usize,
    pub frames_per_sequence: usize,
    pub seed: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PrecisionReport {
    pub weights: String,
    pub dtype: BenchDtype,
    /// Where the candidate ran (`cpu`, `cuda:0`); the reference is f32 on the CPU.
    pub device: String,
    pub frames: usize,
    pub edges: usize,
    /// Frames whose interaction label on some edge differs from f32.
    pub frames_label_changed: usize,
    /// Frames whose caption differs from f32.
    pub frames_caption_changed: usize,
    /// Frames with either change, and their share of all frames.
    pub frames_changed: usize,
    pub share_changed: f64,
    /// Largest |p_bf16 − p_f32| over all edges and the 13 interaction probabilities.
    pub max_prob_diff: f32,
    pub mean_prob_diff: f32,
    /// Largest |feature_candidate − feature_reference| over the reference frame's largest
    /// |feature|, over all frames (the extractor's per-box features).
    pub max_feature_rel_diff: f32,
    /// Median extractor ms per frame in each precision (same frames, alternating).
    pub extractor_ms_f32: f64,
    pub extractor_ms_reduced: f64,
    /// Median beam-search ms per frame in each precision (f16 decoder weights when reduced).
    pub beam_search_ms_f32: f64,
    pub beam_search_ms_reduced: f64,
    /// First few frames that changed: (domain, sequence, frame, what).
    pub examples: Vec<String>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    v[v.len() / 2]
}

pub fn run(o: &PrecisionOptions) -> anyhow::Result<PrecisionReport> {
    let device = crate::model::device::open(&o.device)?;
    if o.dtype == BenchDtype::F32 && device.is_cpu() {
        anyhow::bail!("--dtype f32 on the CPU is the reference itself: compare bf16, or another --device");
    }
    let dir = o.weights.clone().unwrap_or_else(default_weights_dir);
    let load = |device: &Device| MtlModel::load(&dir, device).with_context(|| format!("loading the model from {}", dir.display()));
    let reference = load(&Device::Cpu)?;
    let mut reduced = load(&device)?;
    apply_dtype(&mut reduced, o.dtype)?;

    let per_seq = o.frames_per_sequence.max(1);
    let mut r = PrecisionReport {
        weights: dir.display().to_string(),
        dtype: o.dtype,
        device: crate::model::device::name(&device),
        frames: 0,
        edges: 0,
        frames_label_changed: 0,
        frames_caption_changed: 0,
        frames_changed: 0,
        share_changed: 0.0,
        max_prob_diff: 0.0,
        mean_prob_diff: 0.0,
        max_feature_rel_diff: 0.0,
        extractor_ms_f32: 0.0,
        extractor_ms_reduced: 0.0,
        beam_search_ms_f32: 0.0,
        beam_search_ms_reduced: 0.0,
        examples: vec![],
    };
    let (mut prob_sum, mut prob_n) = (0f64, 0usize);
    let (mut ms32, mut ms16) = (vec![], vec![]);
    let (mut beam32, mut beam16) = (vec![], vec![]);
    let mut seq = 0u32;
    while r.frames < o.frames {
        let domain = if seq.is_multiple_of(2) { Domain::Source } else { Domain::Target };
        let mut cfg = SynthConfig::new(domain, o.seed);
        // The camera size the default model was trained on is irrelevant to the comparison;
        // a smaller canvas keeps rendering cheap.
        (cfg.width, cfg.height) = (640, 512);
        let renderer = SequenceRenderer::new(&cfg, seq, per_seq);
        for t in 0..per_seq.min(o.frames - r.frames) {
            let f = renderer.frame(t);
            let boxes: Vec<BoxInput> = f
                .objects
                .iter()
                .map(|a| BoxInput {
                    label: reference.config.node_classes[a.class].clone(),
                    bbox: [a.bbox[0] as f64, a.bbox[1] as f64, a.bbox[2] as f64, a.bbox[3] as f64],
                })
                .collect();
            let a = reference.infer(&f.image, &boxes)?;
            let b = reduced.infer(&f.image, &boxes)?;
            r.max_feature_rel_diff = r.max_feature_rel_diff.max(feature_rel_diff(&reference, &reduced, &f.image, &boxes)?);
            ms32.push(a.timings_ms.get("extractor").copied().unwrap_or(f64::NAN));
            ms16.push(b.timings_ms.get("extractor").copied().unwrap_or(f64::NAN));
            beam32.push(a.timings_ms.get("beam_search").copied().unwrap_or(f64::NAN));
            beam16.push(b.timings_ms.get("beam_search").copied().unwrap_or(f64::NAN));
            let what = compare(&a, &b, &mut r, &mut prob_sum, &mut prob_n);
            if let Some(w) = what {
                if r.examples.len() < 10 {
                    r.examples.push(format!("{domain:?} seq {seq} frame {t}: {w}"));
                }
            }
            r.frames += 1;
        }
        seq += 1;
    }
    r.share_changed = r.frames_changed as f64 / r.frames.max(1) as f64;
    r.mean_prob_diff = if prob_n == 0 { 0.0 } else { (prob_sum / prob_n as f64) as f32 };
    r.extractor_ms_f32 = median(ms32);
    r.extractor_ms_reduced = median(ms16);
    r.beam_search_ms_f32 = median(beam32);
    r.beam_search_ms_reduced = median(beam16);
    Ok(r)
}

/// The two models' per-box features of one frame: largest difference over the reference's
/// largest magnitude.
fn feature_rel_diff(reference: &MtlModel, candidate: &MtlModel, image: &image::RgbImage, boxes: &[BoxInput]) -> anyhow::Result<f32> {
    let valid = reference.validate(image, boxes)?;
    let bxs: Vec<[i64; 4]> = valid.iter().map(|b| b.bbox).collect();
    let features = |m: &MtlModel| -> anyhow::Result<Vec<f32>> {
        let t = m.extractor.features(&m.preprocess(image, &valid)?, &bxs, image.dimensions(), false)?;
        Ok(t.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>()?)
    };
    let (a, b) = (features(reference)?, features(candidate)?);
    let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    Ok(a.iter().zip(&b).map(|(x, y)| (x - y).abs() / scale).fold(0f32, f32::max))
}

/// Tally one frame; `Some(what changed)` if its labels or caption did.
fn compare(a: &Report, b: &Report, r: &mut PrecisionReport, prob_sum: &mut f64, prob_n: &mut usize) -> Option<String> {
    let mut changed = vec![];
    let labels_differ = a.edges.len() != b.edges.len() || a.edges.iter().zip(&b.edges).any(|(x, y)| x.label != y.label);
    for (x, y) in a.edges.iter().zip(&b.edges) {
        for (p, q) in x.scores.iter().zip(&y.scores) {
            let d = (p - q).abs();
            r.max_prob_diff = r.max_prob_diff.max(d);
            *prob_sum += d as f64;
            *prob_n += 1;
        }
    }
    r.edges += a.edges.len();
    if labels_differ {
        r.frames_label_changed += 1;
        let l = |rep: &Report| rep.edges.iter().map(|e| e.label.as_str()).collect::<Vec<_>>().join(",");
        changed.push(format!("labels {} → {}", l(a), l(b)));
    }
    if a.caption != b.caption {
        r.frames_caption_changed += 1;
        changed.push(format!("caption {:?} → {:?}", a.caption, b.caption));
    }
    if changed.is_empty() {
        None
    } else {
        r.frames_changed += 1;
        Some(changed.join("; "))
    }
}

pub fn render_text(r: &PrecisionReport) -> String {
    let pct = |n: usize| 100.0 * n as f64 / r.frames.max(1) as f64;
    let dtype = match r.device.as_str() {
        "cpu" => r.dtype.name().to_string(),
        d => format!("{} on {d}", r.dtype.name()),
    };
    let mut s = format!("{dtype} vs f32 on the CPU, {} synthetic frames ({} edges), weights {}\n", r.frames, r.edges, r.weights);
    s += &format!("frames with a changed label:   {:>5} ({:.2}%)\n", r.frames_label_changed, pct(r.frames_label_changed));
    s += &format!("frames with a changed caption: {:>5} ({:.2}%)\n", r.frames_caption_changed, pct(r.frames_caption_changed));
    s += &format!("frames changed (either):       {:>5} ({:.2}%)\n", r.frames_changed, 100.0 * r.share_changed);
    s += &format!("interaction probabilities: max |Δp| {:.2e}, mean |Δp| {:.2e}\n", r.max_prob_diff, r.mean_prob_diff);
    s += &format!("features: max |Δ| {:.2e} of the largest\n", r.max_feature_rel_diff);
    s += &format!("extractor median: f32 {:.2} ms, {dtype} {:.2} ms\n", r.extractor_ms_f32, r.extractor_ms_reduced);
    s += &format!("beam search median: f32 {:.2} ms, {dtype} {:.2} ms\n", r.beam_search_ms_f32, r.beam_search_ms_reduced);
    for e in &r.examples {
        s += &format!("  changed: {e}\n");
    }
    s
}
