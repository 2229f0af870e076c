//! `surgscene bench model`: one frame through every stage, `iters` times, on one thread count;
//! per-stage order statistics, frames/s, the extractor's GFLOP/s next to the machine's peaks
//! measured in the same run, and peak RSS.
//!
//! Stage times come from the model's own `Report::timings_ms` (the ones the server reports),
//! plus decode and serialise, which happen outside the model; nothing is timed twice.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::Tensor;
use serde::Serialize;

use super::input::{synthetic_frame, Encoding};
use super::peak::{measure_all, PeakOptions, Peaks};
use super::stats::{format_header, format_row, Summary};
use crate::model::config::{ModelConfig, Variant};
use crate::model::extractor::{Extractor, Precision};
use crate::model::mtl::{default_weights_dir, MtlModel};

/// Numeric precision of the model's compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchDtype {
    F32,
    F16,
    Bf16,
}

impl BenchDtype {
    /// The name `--dtype` takes and the JSON reports (`bf16`).
    pub fn name(self) -> &'static str {
        match self {
            BenchDtype::F32 => "f32",
            BenchDtype::F16 => "f16",
            BenchDtype::Bf16 => "bf16",
        }
    }
}

/// What to run. `weights: None` with `variant: Some(_)` benches a randomly initialised model
/// of the paper's widths (so any variant and size can be measured without trained weights).
#[derive(Debug, Clone)]
pub struct ModelBenchOptions {
    pub weights: Option<PathBuf>,
    pub variant: Option<Variant>,
    /// Network input `(w, h)`: the crop side (w == h) for `crop`, the resized frame for `frame`.
    pub size: Option<(u32, u32)>,
    /// The synthetic camera frame `(w, h)` that is decoded and cropped/resized.
    pub frame: (u32, u32),
    pub boxes: usize,
    pub encoding: Encoding,
    pub threads: usize,
    /// `--device`: `cpu`, `cuda` or `cuda:N` (`model::device::open`).
    pub device: String,
    pub dtype: BenchDtype,
    pub iters: usize,
    pub warmup: usize,
    /// `None`: skip the peak measurements.
    pub peaks: Option<PeakOptions>,
    /// Write the extractor's input and output of the frame (and the frame, boxes, classes) as
    /// safetensors, for `bench/peers.py` to check that the peers compute the same thing.
    pub save_io: Option<PathBuf>,
    /// Also report every iteration's value per stage (for medians across runs, bench/peers.py).
    pub keep_samples: bool,
    pub seed: u64,
}

/// Per-stage order statistics (ms). `crop_resize` is the model's `preprocess` (crops + resize
/// to 224² for `crop`, the whole-frame resize for `frame`); `heads` = caption encoder, then the
/// beam search and the graph, which run side by side (the longer of the two), of the same
/// iteration; `model_total` includes validation; `total` is one
/// iteration end to end (decode → serialised JSON). `extractor_alone`: the extractor on the
/// same input again and again after those iterations, nothing in between — how the peers of
/// `bench/compare.sh` are timed; in the pipeline the heads run between two frames and evict
/// the extractor's weights and maps from the caches (log entry 53).
#[derive(Debug, Clone, Serialize)]
pub struct Stages {
    pub decode: Summary,
    pub crop_resize: Summary,
    pub extractor: Summary,
    pub extractor_alone: Summary,
    pub caption_encoder: Summary,
    pub beam_search: Summary,
    pub graph: Summary,
    pub heads: Summary,
    pub serialise: Summary,
    pub model_total: Summary,
    pub total: Summary,
}

impl Stages {
    pub fn rows(&self) -> [(&'static str, &Summary); 11] {
        [
            ("decode", &self.decode),
            ("crop_resize", &self.crop_resize),
            ("extractor", &self.extractor),
            ("extractor_alone", &self.extractor_alone),
            ("caption_encoder", &self.caption_encoder),
            ("beam_search", &self.beam_search),
            ("graph", &self.graph),
            ("heads", &self.heads),
            ("serialise", &self.serialise),
            ("model_total", &self.model_total),
            ("total", &self.total),
        ]
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelDesc {
    pub name: String,
    pub variant: String,
    /// The weights folder, or `random init (paper widths, seed N)`.
    pub weights: String,
    pub weights_hash: String,
    /// Bytes of the parameters as stored (the safetensors file; f32 count × 4 for random init).
    pub weights_bytes: u64,
    pub base_width: usize,
    pub feature_dim: usize,
    /// Network input `[w, h]` (crop side twice for `crop`).
    pub input: [usize; 2],
    pub boxes: usize,
}

/// The extractor's throughput, from its convolution MACs (see `bench::flops`) and its p50 time.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractorRate {
    pub gmac: f64,
    pub gflop: f64,
    /// GFLOP / p50 seconds.
    pub gflops: f64,
    /// `gflops` over the FMA loop's rate (None when that peak was not measured).
    pub share_of_fp32_fma_peak: Option<f64>,
    pub share_of_candle_matmul: Option<f64>,
    pub share_of_amx_bf16_peak: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MemoryFigures {
    pub peak_rss_bytes: Option<u64>,
    pub rss_end_bytes: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelBenchReport {
    pub bench: &'static str,
    pub surgscene_version: &'static str,
    pub cpu: String,
    pub threads: usize,
    /// Whether the compute workers were pinned to cores of their own (`SURGSCENE_PIN_THREADS`).
    pub threads_pinned: bool,
    /// Where the model ran: `cpu` or `cuda:N` (stage times on a GPU wait for its queue to
    /// drain, `mtl::ms_on`, so each stage is its own).
    pub device: String,
    pub dtype: BenchDtype,
    pub iters: usize,
    pub warmup: usize,
    pub model: ModelDesc,
    /// The camera frame `[w, h]`, its encoding and encoded size.
    pub frame: [u32; 2],
    pub encoding: Encoding,
    pub encoded_bytes: usize,
    pub caption: String,
    pub stages: Stages,
    /// `1000 / mean(total)`: frames one thread of the caller gets through per second.
    pub frames_per_s: f64,
    pub extractor: ExtractorRate,
    pub peaks: Option<Peaks>,
    pub memory: MemoryFigures,
    /// Per stage, every timed iteration's ms in order (only with `keep_samples`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub samples: Option<std::collections::BTreeMap<&'static str, Vec<f64>>>,
}

/// The one place reduced precision plugs in: convert the model for `dtype` or say clearly why
/// it cannot run. bf16 is the model's reduced precision (`MtlModel::set_precision`); f16 is
/// refused: there is no model-wide f16 mode (candle's CPU f16 element-wise ops are scalar, see
/// PERF_BASELINE.md; f16 appears only as the caption decoder's weight storage inside bf16).
pub fn apply_dtype(model: &mut MtlModel, dtype: BenchDtype) -> anyhow::Result<()> {
    match dtype {
        BenchDtype::F32 => Ok(()),
        // bf16 products on AMX with f32 accumulation in the extractor's convolutions, f16
        // decoder weights in the beam search (`MtlModel::set_precision`). An error (not a
        // silent f32 run) where AMX is missing.
        BenchDtype::Bf16 => model.set_precision(Precision::Bf16).map_err(|e| anyhow::anyhow!("--dtype bf16: {}", crate::model::error::without_backtrace(e))),
        BenchDtype::F16 => anyhow::bail!("--dtype f16: no model-wide f16 mode (the reduced precision is --dtype bf16: AMX bf16 convolutions with f16 caption-decoder weights); use --dtype bf16 or f32"),
    }
}

/// Load (or randomly initialise) the model the options describe, with BN folded.
fn build_model(o: &ModelBenchOptions) -> anyhow::Result<(MtlModel, String, u64)> {
    let device = crate::model::device::open(&o.device)?;
    let (mut model, origin, bytes) = match (&o.weights, o.variant) {
        (None, Some(variant)) => {
            let vocab = crate::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect();
            let config = ModelConfig::paper(variant, vocab);
            let (_, varmap) = crate::model::init::init_model(config.clone(), o.seed, None, &device)?;
            // The inference paths a loaded model runs (fast caption head included).
            let model = MtlModel::frozen(config, &varmap, &device, String::from("untrained"))?;
            let params: usize = varmap.all_vars().iter().map(|v| v.as_tensor().elem_count()).sum();
            (model, format!("random init (paper widths, seed {})", o.seed), params as u64 * 4)
        }
        (weights, variant) => {
            let dir = weights.clone().unwrap_or_else(default_weights_dir);
            let model = MtlModel::load(&dir, &device).with_context(|| format!("loading the model from {}", dir.display()))?;
            if let Some(v) = variant {
                if v != model.config.variant {
                    anyhow::bail!("--variant {}: the weights in {} are the {} variant", variant_name(v), dir.display(), variant_name(model.config.variant));
                }
            }
            let bytes = std::fs::metadata(dir.join(crate::weights::native::WEIGHTS_FILE)).map(|m| m.len()).unwrap_or(0);
            (model, dir.display().to_string(), bytes)
        }
    };
    if let Some((w, h)) = o.size {
        set_input_size(&mut model, w as usize, h as usize)?;
    }
    apply_dtype(&mut model, o.dtype)?;
    Ok((model, origin, bytes))
}

fn variant_name(v: Variant) -> &'static str {
    match v {
        Variant::Crop => "crop",
        Variant::Frame => "frame",
    }
}

/// Change the network input size (convolutions and the global pool / RoIAlign take any size).
fn set_input_size(model: &mut MtlModel, w: usize, h: usize) -> anyhow::Result<()> {
    match &mut model.extractor {
        Extractor::Crop { crop_size, .. } => {
            if w != h {
                anyhow::bail!("--size {w}x{h}: crops are square (SPEC §1.3), give e.g. 224x224");
            }
            *crop_size = w;
            model.config.extractor.crop_size = w;
        }
        Extractor::Frame { cfg, .. } => {
            if w < 32 || h < 32 {
                anyhow::bail!("--size {w}x{h}: the frame trunk has stride 32, give at least 32x32");
            }
            cfg.frame_size = [w, h];
            model.config.extractor.frame_size = [w, h];
        }
    }
    Ok(())
}

/// The network input `[w, h]` of the model.
fn input_size(model: &MtlModel) -> [usize; 2] {
    match &model.extractor {
        Extractor::Crop { crop_size, .. } => [*crop_size, *crop_size],
        Extractor::Frame { cfg, .. } => cfg.frame_size,
    }
}

/// The model's timing of `key` in a report, or a clear error if the model stopped reporting it.
fn stage(report: &crate::protocol::Report, key: &str) -> anyhow::Result<f64> {
    report.timings_ms.get(key).copied().ok_or_else(|| anyhow::anyhow!("the model's report has no `{key}` timing (timings: {:?})", report.timings_ms.keys()))
}

/// Run the benchmark.
pub fn run(o: &ModelBenchOptions) -> anyhow::Result<ModelBenchReport> {
    if o.iters == 0 {
        anyhow::bail!("--iters 0: need at least one timed iteration");
    }
    let (model, origin, weights_bytes) = build_model(o)?;
    let frame = synthetic_frame(o.frame.0, o.frame.1, o.boxes, o.encoding, o.seed, 0, &model.config.node_classes)?;

    // The server's own header check and decoder (JPEG/PNG via `image`, PPM by one copy).
    let limits = crate::server::limits::Limits::default();
    let decode_frame = || {
        crate::server::limits::check_image(&frame.encoded, &limits)
            .and_then(|checked| crate::server::limits::decode(&checked, &limits))
            .map_err(|e| anyhow::anyhow!("decoding the benchmark frame: {}", e.message))
    };
    let mut samples: HashMap<&'static str, Vec<f64>> = HashMap::new();
    let mut caption = String::new();
    for i in 0..o.warmup + o.iters {
        let t0 = Instant::now();
        let image = decode_frame()?;
        let decode = t0.elapsed().as_secs_f64() * 1e3;
        let report = model.infer(&image, &frame.boxes).map_err(|e| anyhow::anyhow!("the model refused the benchmark frame: {e}"))?;
        let t = Instant::now();
        let json = serde_json::to_vec(&report)?;
        let serialise = t.elapsed().as_secs_f64() * 1e3;
        std::hint::black_box(&json);
        let total = t0.elapsed().as_secs_f64() * 1e3;
        // Back to the pool the decoder draws from, as the server's frames go when dropped: the
        // next decode then writes into a mapped buffer instead of a fresh zero-filled 4 MB.
        crate::engine::model::FRAME_PIXELS.give(image.into_raw());
        if i < o.warmup {
            continue;
        }
        let (enc, beam, graph) = (stage(&report, "caption_encoder")?, stage(&report, "beam_search")?, stage(&report, "graph")?);
        for (k, v) in [
            ("decode", decode),
            ("crop_resize", stage(&report, "preprocess")?),
            ("extractor", stage(&report, "extractor")?),
            ("caption_encoder", enc),
            ("beam_search", beam),
            ("graph", graph),
            // The graph runs beside the search (`MtlModel::forward_batch`): wall time.
            ("heads", enc + beam.max(graph)),
            ("serialise", serialise),
            ("model_total", stage(&report, "model_total")?),
            ("total", total),
        ] {
            samples.entry(k).or_default().push(v);
        }
        caption = report.caption;
    }
    // The extractor alone, back to back on the same input, as the peers are timed.
    {
        let image = decode_frame()?;
        let bxs: Vec<[i64; 4]> = model.validate(&image, &frame.boxes)?.iter().map(|b| b.bbox).collect();
        let input = model.extractor.preprocess(&image, &bxs, &model.device)?;
        let wh = image.dimensions();
        for i in 0..o.warmup + o.iters {
            let t = Instant::now();
            std::hint::black_box(model.extractor.features(&input, &bxs, wh, false)?);
            if i >= o.warmup {
                samples.entry("extractor_alone").or_default().push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    let s = |k: &str| Summary::of(&samples[k]).expect("iters ≥ 1");
    let stages = Stages {
        decode: s("decode"),
        crop_resize: s("crop_resize"),
        extractor: s("extractor"),
        extractor_alone: s("extractor_alone"),
        caption_encoder: s("caption_encoder"),
        beam_search: s("beam_search"),
        graph: s("graph"),
        heads: s("heads"),
        serialise: s("serialise"),
        model_total: s("model_total"),
        total: s("total"),
    };

    if let Some(path) = &o.save_io {
        save_io(&model, &frame.encoded, &frame.boxes, path)?;
    }

    let input = input_size(&model);
    let macs = super::flops::extractor_macs(model.config.variant, model.config.extractor.base_width, input[0], input[1], frame.boxes.len());
    // The peaks are the CPU's: beside a GPU's extractor they would mean nothing.
    let peaks = o.peaks.filter(|_| model.device.is_cpu()).map(measure_all);
    let gflop = 2.0 * macs as f64 / 1e9;
    let gflops = gflop / (stages.extractor.p50 / 1e3);
    let share = |g: Option<f64>| g.map(|p| gflops / p);
    let extractor = ExtractorRate {
        gmac: macs as f64 / 1e9,
        gflop,
        gflops,
        share_of_fp32_fma_peak: share(peaks.as_ref().and_then(|p| p.fp32_fma.gflops)),
        share_of_candle_matmul: share(peaks.as_ref().and_then(|p| p.fp32_matmul_candle.gflops)),
        share_of_amx_bf16_peak: share(peaks.as_ref().and_then(|p| p.amx_bf16.gflops)),
    };
    let rss = super::rss::read();
    Ok(ModelBenchReport {
        bench: "model",
        surgscene_version: env!("CARGO_PKG_VERSION"),
        cpu: super::cpu_model(),
        threads: o.threads,
        threads_pinned: crate::model::kernels::threads::pinned(),
        device: crate::model::device::name(&model.device),
        dtype: o.dtype,
        iters: o.iters,
        warmup: o.warmup,
        model: ModelDesc {
            name: model.config.name.clone(),
            variant: variant_name(model.config.variant).into(),
            weights: origin,
            weights_hash: model.weights_hash.clone(),
            weights_bytes,
            base_width: model.config.extractor.base_width,
            feature_dim: model.config.feature_dim(),
            input,
            boxes: frame.boxes.len(),
        },
        frame: [frame.width, frame.height],
        encoding: frame.encoding,
        encoded_bytes: frame.encoded.len(),
        caption,
        frames_per_s: 1e3 / stages.total.mean,
        stages,
        extractor,
        peaks,
        memory: MemoryFigures { peak_rss_bytes: rss.map(|r| r.peak_bytes), rss_end_bytes: rss.map(|r| r.current_bytes) },
        samples: o.keep_samples.then(|| samples.into_iter().collect()),
    })
}

/// Write the extractor's input/output for the frame (untimed) plus what the heads need.
fn save_io(model: &MtlModel, encoded: &[u8], boxes: &[crate::protocol::BoxInput], path: &std::path::Path) -> anyhow::Result<()> {
    let image = image::load_from_memory(encoded)?.to_rgb8();
    let valid = model.validate(&image, boxes)?;
    let bxs: Vec<[i64; 4]> = valid.iter().map(|b| b.bbox).collect();
    let wh = image.dimensions();
    let dev = &model.device;
    let input = model.extractor.preprocess(&image, &bxs, dev)?;
    let features = model.extractor.features(&input, &bxs, wh, false)?;
    let n = bxs.len();
    let mut t: HashMap<String, Tensor> = HashMap::new();
    t.insert("frame".into(), Tensor::from_vec(image.into_raw(), (wh.1 as usize, wh.0 as usize, 3), dev)?);
    t.insert("input".into(), input);
    t.insert("features".into(), features);
    t.insert("boxes".into(), Tensor::from_vec(bxs.iter().flatten().copied().collect::<Vec<i64>>(), (n, 4), dev)?);
    t.insert("labels".into(), Tensor::from_vec(valid.iter().map(|b| b.class as i64).collect::<Vec<i64>>(), n, dev)?);
    if let Extractor::Frame { cfg, .. } = &model.extractor {
        let rois = crate::model::extractor::frame_rois(&bxs, wh, cfg.frame_size);
        t.insert("rois".into(), Tensor::from_vec(rois.iter().flatten().copied().collect::<Vec<f32>>(), (n, 4), dev)?);
    }
    candle_core::safetensors::save(&t, path).with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}

/// The readable table `bench model` prints without `--json`.
pub fn render_text(r: &ModelBenchReport) -> String {
    let mut s = format!(
        "surgscene bench model: {} ({} variant, {}), input {}x{}, {} boxes, frame {}x{} {} ({} bytes)\n",
        r.model.name, r.model.variant, r.model.weights, r.model.input[0], r.model.input[1], r.model.boxes, r.frame[0], r.frame[1], r.encoding.name(), r.encoded_bytes
    );
    s += &format!(
        "cpu: {} | device {} | threads {}{} | dtype {} | {} iterations after {} warm-up\n",
        r.cpu,
        r.device,
        r.threads,
        if r.threads_pinned { " (pinned)" } else { "" },
        r.dtype.name(),
        r.iters,
        r.warmup
    );
    s += &format!("caption: {}\n\n{} (ms)\n", r.caption, format_header(16));
    for (name, st) in r.stages.rows() {
        s += &format_row(name, st, 16);
        s.push('\n');
    }
    s += &format!("\nframes/s: {:.2} (1000 / mean total)\n", r.frames_per_s);
    let pct = |v: Option<f64>| v.map(|x| format!("{:.1}%", 100.0 * x)).unwrap_or_else(|| "not measured".into());
    s += &format!(
        "extractor: {:.2} GMAC = {:.2} GFLOP per frame (as a direct conv counts them), {:.1} GFLOP/s at p50 = {} of the fp32 FMA peak, {} of candle matmul, {} of the AMX bf16 peak (f32 runs 3x3/1 convs as Winograd F(2x2,3x3): an effective rate)\n",
        r.extractor.gmac,
        r.extractor.gflop,
        r.extractor.gflops,
        pct(r.extractor.share_of_fp32_fma_peak),
        pct(r.extractor.share_of_candle_matmul),
        pct(r.extractor.share_of_amx_bf16_peak)
    );
    if let Some(p) = &r.peaks {
        for peak in [&p.fp32_fma, &p.fp32_matmul_candle, &p.amx_bf16] {
            match peak.gflops {
                Some(g) => s += &format!("peak: {:.1} GFLOP/s  {} ({} threads)\n", g, peak.what, peak.threads),
                None => s += &format!("peak: not measured  {} ({})\n", peak.what, peak.note.as_deref().unwrap_or("")),
            }
        }
    }
    let mb = |b: Option<u64>| b.map(|v| format!("{:.1} MiB", super::rss::mib(v))).unwrap_or_else(|| "unknown".into());
    s += &format!(
        "memory: peak RSS {}, RSS at end {}, weights {:.1} MiB\n",
        mb(r.memory.peak_rss_bytes),
        mb(r.memory.rss_end_bytes),
        super::rss::mib(r.model.weights_bytes)
    );
    s
}

#[cfg(test)]
mod tests {
    use super::BenchDtype;

    /// The text report names a dtype as `--dtype` and the JSON do.
    #[test]
    fn dtype_names_are_the_flag_values_and_the_json_ones() {
        crate::bench::tests::names_are_the_flag_values_and_the_json_ones(|d: &BenchDtype| d.name());
    }
}
