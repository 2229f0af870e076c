//! The native weights format: a folder with `config.json` (every width, the label sets, the
//! vocabulary, provenance) and `model.safetensors` (f32 or f16 tensors, mmap-loaded).
//!
//! Tensor names: `feature_extractor.<resnet key>`, `caption.<key>`, `scene_graph.<key>` (the
//! authors' module paths, SPEC §1.5, §4.9, §5.6) and `word_vectors` `[classes, word_dim]`.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Tensor};
use sha2::{Digest, Sha256};

use crate::model::config::ModelConfig;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// Read and check `config.json`; returns it with the path of the weights file.
pub fn read_folder(dir: &Path) -> anyhow::Result<(ModelConfig, PathBuf)> {
    let cfg_path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("{}: cannot read the model config (is {} a weights folder?)", cfg_path.display(), dir.display()))?;
    let config: ModelConfig =
        serde_json::from_str(&text).with_context(|| format!("{}: invalid model config", cfg_path.display()))?;
    if config.vocab.len() < 4 {
        bail!("{}: vocab has {} tokens; it needs at least <unk> <pad> <bos> <eos>", cfg_path.display(), config.vocab.len());
    }
    if config.node_classes.is_empty() || config.interactions.len() != config.graph.num_interactions {
        bail!(
            "{}: {} interaction names for graph.num_interactions = {}",
            cfg_path.display(),
            config.interactions.len(),
            config.graph.num_interactions
        );
    }
    let weights = dir.join(WEIGHTS_FILE);
    if !weights.exists() {
        bail!("{}: missing weights file", weights.display());
    }
    Ok((config, weights))
}

/// SHA-256 of the weights file, first 16 hex characters: names the exact weights in reports.
pub fn weights_hash(path: &Path) -> anyhow::Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize())[..16].to_string())
}

/// Write a weights folder. `dtype` F16 halves the file (compute stays f32: the loader
/// converts on load).
pub fn write_folder(dir: &Path, config: &ModelConfig, tensors: &HashMap<String, Tensor>, dtype: DType) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let converted: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), if v.dtype().is_float() { v.to_dtype(dtype)? } else { v.clone() })))
        .collect::<candle_core::Result<_>>()?;
    let weights = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(&converted, &weights).with_context(|| format!("{}: cannot write", weights.display()))?;
    let cfg = dir.join(CONFIG_FILE);
    std::fs::write(&cfg, serde_json::to_string_pretty(config)? + "\n").with_context(|| format!("{}: cannot write", cfg.display()))?;
    Ok(())
}
