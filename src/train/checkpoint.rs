//! Training state on disk: models as native weights folders (so `infer`/`serve` load any
//! checkpoint), the per-epoch metrics log (JSON lines), the best-graph / best-caption copies
//! (SPEC §7.5) and the resume marker.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::model::config::ModelConfig;
use crate::model::mtl::MtlModel;
use crate::model::seeded_init::SeededVarMap;

/// Tensors of the model proper (drops training-only parts such as the SupCon head).
pub fn model_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .filter(|(k, _)| !k.starts_with("supcon_head."))
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// Write the model in `varmap` as a weights folder.
pub fn save_model(dir: &Path, config: &ModelConfig, varmap: &VarMap) -> anyhow::Result<()> {
    crate::weights::native::write_folder(dir, config, &model_tensors(varmap), DType::F32)
}

/// Load a weights folder as trainable variables. Tensors under `reinit` prefixes are left
/// out and re-created (seeded reference initialisation, σ = 1 kernels): MTL-V's random heads.
pub fn load_trainable(dir: &Path, reinit: &[&str], seed: u64, device: &Device) -> anyhow::Result<(MtlModel, VarMap)> {
    let (config, weights) = crate::weights::native::read_folder(dir)?;
    let tensors = candle_core::safetensors::load(&weights, device).with_context(|| format!("{}: cannot read", weights.display()))?;
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().expect("varmap lock");
        for (k, t) in tensors {
            if reinit.iter().any(|p| k.starts_with(p)) {
                continue;
            }
            data.insert(k, candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?);
        }
    }
    let fresh: Vec<String> = {
        let before: std::collections::HashSet<String> = varmap.data().lock().unwrap().keys().cloned().collect();
        let vb = SeededVarMap::new(varmap.clone(), seed).into_varbuilder(device);
        let _ = MtlModel::from_varbuilder(config.clone(), vb, device, String::new())?;
        varmap.data().lock().unwrap().keys().filter(|k| !before.contains(*k)).cloned().collect()
    };
    if !fresh.is_empty() {
        crate::model::init::install_kernels_for(&varmap, &fresh, crate::model::init::Sigmas::ALL_ONE)?;
    }
    let vb = SeededVarMap::new(varmap.clone(), seed).into_varbuilder(device);
    let hash = crate::weights::native::weights_hash(&weights)?;
    let model = MtlModel::from_varbuilder(config, vb, device, hash)?;
    Ok((model, varmap))
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochRecord {
    pub stage: String,
    pub epoch: usize,
    pub train_loss: f64,
    pub frames_per_s: f64,
    #[serde(flatten)]
    pub val: Option<crate::train::evaluate::EvalScores>,
    pub elapsed_s: f64,
}

/// The output folder of a training command.
pub struct RunDir {
    pub root: PathBuf,
}

/// Progress marker for `--resume`: the last completed epoch of each stage and the bests.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ResumeState {
    pub stage: String,
    pub epoch: usize,
    pub best_acc: f64,
    pub best_cider: f64,
}

impl RunDir {
    pub fn create(root: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(root).with_context(|| format!("{}: cannot create", root.display()))?;
        Ok(Self { root: root.to_path_buf() })
    }

    pub fn log(&self, rec: &EpochRecord) -> anyhow::Result<()> {
        let path = self.root.join("metrics.jsonl");
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("{}", path.display()))?;
        writeln!(f, "{}", serde_json::to_string(rec)?)?;
        Ok(())
    }

    pub fn last(&self) -> PathBuf {
        self.root.join("last")
    }

    pub fn resume_state(&self) -> Option<ResumeState> {
        let text = std::fs::read_to_string(self.root.join("resume.json")).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Save the `last` model and the resume marker; copy to `best_graph` / `best_caption`
    /// when the validation scores improve (ties → the later epoch, as the reference).
    pub fn checkpoint(&self, config: &ModelConfig, varmap: &VarMap, state: &mut ResumeState, val: Option<&crate::train::evaluate::EvalScores>) -> anyhow::Result<()> {
        save_model(&self.last(), config, varmap)?;
        if let Some(v) = val {
            if v.acc >= state.best_acc {
                state.best_acc = v.acc;
                save_model(&self.root.join("best_graph"), config, varmap)?;
            }
            if v.cider >= state.best_cider {
                state.best_cider = v.cider;
                save_model(&self.root.join("best_caption"), config, varmap)?;
            }
        }
        std::fs::write(self.root.join("resume.json"), serde_json::to_string_pretty(state)?)?;
        Ok(())
    }
}
