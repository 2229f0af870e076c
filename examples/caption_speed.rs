//! Caption head speed, fast path vs candle, interleaved in one process so both see the same
//! machine load (issue #8): the default model's caption encoder and beam search on random
//! region features of 3 boxes, one frame at a time (as `MtlModel::infer` runs them).
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release --example caption_speed -- [weights_dir] [rounds] [fast|candle|both|half] [frames]
//! ```
//! Prints the median and p95 ms of each stage per backend and the speed-up. `half`: the fast
//! path with f32 and with f16 decoder weights (the reduced precision of `--precision bf16`).
//! `frames` (default 1): captions searched together, as a server batch does; times are per
//! search (divide by `frames` for per-frame cost).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use surgscene::model::caption::fast::CaptionBackend;
use surgscene::model::caption::CaptionModel;
use surgscene::model::config::ModelConfig;

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(args.get(1).map(String::as_str).unwrap_or("weights"));
    let rounds: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let cfg: ModelConfig = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json"))?)?;
    // SAFETY: the weights file is not modified while this runs.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu)? };
    let model = CaptionModel::new(&cfg.caption, cfg.feature_dim(), cfg.vocab.len(), vb.pp("caption"))?;
    let which = args.get(3).map(String::as_str).unwrap_or("both");
    let frames: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let backends = match which {
        "fast" => vec![(CaptionBackend::Fast, false)],
        "candle" => vec![(CaptionBackend::Candle, false)],
        "half" => vec![(CaptionBackend::Fast, false), (CaptionBackend::Fast, true)],
        _ => vec![(CaptionBackend::Fast, false), (CaptionBackend::Candle, false)],
    };
    let mut models = Vec::new();
    for (backend, half) in backends {
        let mut m = model.clone();
        m.set_backend(backend)?;
        let name = if half && m.set_half_decoder_weights(true)? { "Fast-f16".to_string() } else { format!("{backend:?}") };
        models.push((name, m));
    }
    let (r, d_in, n) = (cfg.caption.regions, cfg.feature_dim(), 3);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let c = &cfg.caption;
    let mut times = vec![(Vec::new(), Vec::new()); models.len()];
    for round in 0..rounds + 2 {
        let feats: Vec<f32> = (0..frames * r * d_in).map(|i| if (i / d_in) % r < n { 2.0 * next() } else { 0.0 }).collect();
        let feats = Tensor::from_vec(feats, (frames, r, d_in), &Device::Cpu)?;
        for (i, (_, m)) in models.iter().enumerate() {
            let t = Instant::now();
            let (enc, mask) = m.encode(&feats, &vec![n; frames], false)?;
            let t_enc = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            m.beam_search(&enc, &mask, c.beam_size, c.max_steps, cfg.bos_idx(), cfg.eos_idx())?;
            let t_beam = t.elapsed().as_secs_f64() * 1e3;
            if round >= 2 {
                times[i].0.push(t_enc);
                times[i].1.push(t_beam);
            }
        }
    }
    println!("threads {} | {} rounds, interleaved | {frames} frame(s) per search", rayon::current_num_threads(), rounds);
    println!("{:<8} {:>12} {:>12} {:>12} {:>12}", "backend", "enc p50", "enc p95", "beam p50", "beam p95");
    let mut p50 = Vec::new();
    for ((name, _), (enc, beam)) in models.iter().zip(times.iter_mut()) {
        let row = (quantile(enc, 0.5), quantile(enc, 0.95), quantile(beam, 0.5), quantile(beam, 0.95));
        println!("{:<8} {:>12.3} {:>12.3} {:>12.3} {:>12.3}", name, row.0, row.1, row.2, row.3);
        p50.push(row);
    }
    if p50.len() == 2 {
        println!("p50 ratio {} / {}: encoder {:.2}x, beam search {:.2}x", models[1].0, models[0].0, p50[1].0 / p50[0].0, p50[1].2 / p50[0].2);
    }
    Ok(())
}
