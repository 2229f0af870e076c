//! A model made from scratch with the reference initialisation (SPEC §1.1, §4.4, §5.6) and
//! the σ = 1 CBS kernels of `get_new_kernels(0)`: the output of `surgscene init` and the
//! start of training.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarMap;

use crate::model::cbs;
use crate::model::config::ModelConfig;
use crate::model::mtl::MtlModel;
use crate::model::seeded_init::SeededVarMap;

/// Build a fresh model. Parameters live in the returned `VarMap` (trainable); `word_vectors`
/// replaces the random word-vector table when given.
pub fn init_model(config: ModelConfig, seed: u64, word_vectors: Option<Tensor>, device: &Device) -> Result<(MtlModel, VarMap)> {
    let varmap = VarMap::new();
    let vb = SeededVarMap::new(varmap.clone(), seed).into_varbuilder(device);
    let model = MtlModel::from_varbuilder(config, vb, device, String::from("untrained"))?;
    install_kernels(&varmap, 1.0, 1.0, 1.0)?;
    if let Some(wv) = word_vectors {
        set_var(&varmap, "word_vectors", &wv.to_device(device)?)?;
    }
    // `Var::set` writes in place, so the modules (holding clones of the same storage) see
    // the installed kernels and word vectors without being rebuilt.
    Ok((model, varmap))
}

fn set_var(varmap: &VarMap, name: &str, value: &Tensor) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    match data.get(name) {
        Some(v) => v.set(value),
        None => candle_core::bail!("no variable {name}"),
    }
}

/// Write CBS kernels built from σ into the variables of every module (SPEC §2.2 placement:
/// LoG in the extractor stem, Gaussian in the blocks, 1-D LoG in caption encoder and graph).
pub fn install_kernels(varmap: &VarMap, sigma_extractor: f64, sigma_caption: f64, sigma_graph: f64) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let dims = var.as_tensor().dims().to_vec();
        let dev = var.as_tensor().device().clone();
        let kernel = if name == "feature_extractor.kernel1.weight" {
            Some(cbs::log_kernel_2d(sigma_extractor, 3, dims[0], &dev)?)
        } else if name.starts_with("feature_extractor.layer") && (name.ends_with("kernel1.weight") || name.ends_with("kernel2.weight")) {
            Some(cbs::gaussian_kernel_2d(sigma_extractor, 3, dims[0], &dev)?)
        } else if name == "caption.encoder.kernel1.weight" {
            Some(cbs::log_kernel_1d(sigma_caption, dims[2], dims[0], &dev)?)
        } else if name == "scene_graph.grnn1.gnn.apply_h_h_edge.kernel1.weight" {
            Some(cbs::log_kernel_1d(sigma_graph, dims[2], dims[0], &dev)?)
        } else {
            None
        };
        if let Some(k) = kernel {
            var.set(&k)?;
        }
    }
    Ok(())
}
