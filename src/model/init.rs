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
    install_kernels(&varmap, Sigmas::ALL_ONE)?;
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

/// Like [`install_kernels`], for the named variables only (freshly created heads).
pub fn install_kernels_for(varmap: &VarMap, names: &[String], sigma: Sigmas) -> Result<()> {
    let sub = VarMap::new();
    {
        let data = varmap.data().lock().expect("varmap lock");
        let mut s = sub.data().lock().expect("varmap lock");
        for n in names {
            if let Some(v) = data.get(n) {
                s.insert(n.clone(), v.clone());
            }
        }
    }
    install_kernels(&sub, sigma)
}

/// σ of the CBS kernels to (re)build per module; `None` leaves that module's kernels as they
/// are (e.g. MTL fine-tuning never rebuilds them, SPEC §2.3).
#[derive(Debug, Clone, Copy, Default)]
pub struct Sigmas {
    pub extractor: Option<f64>,
    pub caption: Option<f64>,
    pub graph: Option<f64>,
}

impl Sigmas {
    pub const ALL_ONE: Sigmas = Sigmas { extractor: Some(1.0), caption: Some(1.0), graph: Some(1.0) };
}

/// Write CBS kernels built from σ into the variables of every module (SPEC §2.2 placement:
/// LoG in the extractor stem, Gaussian in the blocks, 1-D LoG in caption encoder and graph).
pub fn install_kernels(varmap: &VarMap, sigma: Sigmas) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let dims = var.as_tensor().dims().to_vec();
        let dev = var.as_tensor().device().clone();
        let kernel = match (name.as_str(), sigma) {
            ("feature_extractor.kernel1.weight", Sigmas { extractor: Some(s), .. }) => Some(cbs::log_kernel_2d(s, 3, dims[0], &dev)?),
            (n, Sigmas { extractor: Some(s), .. })
                if n.starts_with("feature_extractor.layer") && (n.ends_with("kernel1.weight") || n.ends_with("kernel2.weight")) =>
            {
                Some(cbs::gaussian_kernel_2d(s, 3, dims[0], &dev)?)
            }
            ("caption.encoder.kernel1.weight", Sigmas { caption: Some(s), .. }) => Some(cbs::log_kernel_1d(s, dims[2], dims[0], &dev)?),
            ("scene_graph.grnn1.gnn.apply_h_h_edge.kernel1.weight", Sigmas { graph: Some(s), .. }) => {
                Some(cbs::log_kernel_1d(s, dims[2], dims[0], &dev)?)
            }
            _ => None,
        };
        if let Some(k) = kernel {
            var.set(&k)?;
        }
    }
    Ok(())
}
