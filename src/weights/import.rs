//! Import of the authors' PyTorch files (SPEC §1.5, §4.9, §5.6) into the native format:
//! the extractor `.pkl` (`encoder.module.` keys + SupCon head), the caption `.pth`
//! (`state_dict` wrapper), the graph `.pth`, or one MTL checkpoint with
//! `feature_extractor.`/`caption.`/`scene_graph.` prefixes; plus vocabulary and word vectors.
//! Widths are read off the tensor shapes, so the same code imports paper-size and tiny models.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::pickle::Object;
use candle_core::{DType, Device, Tensor};

use crate::model::config::{CaptionConfig, EncoderMask, ExtractorConfig, GraphConfig, ModelConfig, SpatialMode, Variant};
use crate::weights::torch::{dict_get, read_checkpoint, read_pickle};

/// The three modules of the MTL model and their native prefixes.
const MODULES: [&str; 3] = ["feature_extractor", "caption", "scene_graph"];

/// Where the authors' weights come from.
pub enum Sources {
    Separate { extractor: PathBuf, caption: PathBuf, graph: PathBuf },
    Mtl(PathBuf),
}

pub struct ImportOptions {
    pub heads: usize,
    pub word_vectors: Option<PathBuf>,
    pub name: String,
}

/// Tensors of a checkpoint's state dict: the `state_dict` field when the file is a dict
/// wrapper, else the top level; state buffers (`num_batches_tracked`, `running_*` of the
/// decoder) dropped.
fn state_dict(path: &Path) -> anyhow::Result<Vec<(String, Tensor)>> {
    let ck = read_checkpoint(path)?;
    let wrapped = dict_get(&ck.root, "state_dict").is_some();
    let mut out = vec![];
    for (k, t) in ck.tensors {
        let k = if wrapped {
            match k.strip_prefix("state_dict.") {
                Some(k) => k.to_string(),
                None => continue, // optimizer state etc.
            }
        } else {
            k
        };
        let leaf = k.rsplit('.').next().unwrap_or("");
        if leaf == "num_batches_tracked" || leaf.starts_with("running_keys") || leaf.starts_with("running_values") {
            continue;
        }
        if k.ends_with("running_mask_self_attention") || k.ends_with("running_seq") {
            continue;
        }
        out.push((k, t));
    }
    if out.is_empty() {
        bail!("{}: no tensors found in the checkpoint", path.display());
    }
    Ok(out)
}

fn strip_any<'a>(k: &'a str, prefixes: &[&str]) -> &'a str {
    for p in prefixes {
        if let Some(s) = k.strip_prefix(p) {
            return s;
        }
    }
    k
}

/// All native tensors (`<module>.<key>`) from the given sources.
pub fn collect(sources: &Sources) -> anyhow::Result<HashMap<String, Tensor>> {
    let mut out = HashMap::new();
    match sources {
        Sources::Separate { extractor, caption, graph } => {
            for (k, t) in state_dict(extractor)? {
                // SupCon checkpoint: encoder.module.<key> + head.*; DataParallel: module.<key>.
                if k.starts_with("head.") || k.starts_with("linear.") {
                    continue;
                }
                let k = strip_any(&k, &["encoder.module.", "module.encoder.", "encoder.", "module."]);
                out.insert(format!("feature_extractor.{k}"), t);
            }
            for (k, t) in state_dict(caption)? {
                out.insert(format!("caption.{}", strip_any(&k, &["module.", "caption."])), t);
            }
            for (k, t) in state_dict(graph)? {
                out.insert(format!("scene_graph.{}", strip_any(&k, &["module.", "scene_graph."])), t);
            }
        }
        Sources::Mtl(path) => {
            for (k, t) in state_dict(path)? {
                let k = strip_any(&k, &["module."]);
                if MODULES.iter().any(|m| k.starts_with(&format!("{m}."))) {
                    out.insert(k.to_string(), t);
                }
            }
            for m in MODULES {
                if !out.keys().any(|k| k.starts_with(&format!("{m}."))) {
                    bail!("{}: no `{m}.` tensors (is this an MTL checkpoint?)", path.display());
                }
            }
        }
    }
    for t in out.values_mut() {
        if t.dtype() != DType::F32 && t.dtype().is_float() {
            *t = t.to_dtype(DType::F32)?;
        }
    }
    Ok(out)
}

/// Read a vocabulary: plain text (one token per line, index order), a JSON list, or the
/// authors' pickled `Vocab` object (its `itos` list).
pub fn read_vocab(path: &Path) -> anyhow::Result<Vec<String>> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let vocab: Vec<String> = if bytes.first() == Some(&0x80) {
        let obj = read_pickle(path)?;
        let itos = find_itos(&obj).with_context(|| format!("{}: pickle has no `itos` list", path.display()))?;
        itos.iter()
            .map(|o| match o {
                Object::Unicode(s) => Ok(s.clone()),
                other => bail!("{}: itos entry {other:?} is not a string", path.display()),
            })
            .collect::<anyhow::Result<_>>()?
    } else {
        let text = String::from_utf8(bytes).with_context(|| format!("{}: not UTF-8 text", path.display()))?;
        if text.trim_start().starts_with('[') {
            serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON token list", path.display()))?
        } else if text.trim_start().starts_with('{') {
            #[derive(serde::Deserialize)]
            struct V {
                itos: Vec<String>,
            }
            serde_json::from_str::<V>(&text).with_context(|| format!("{}: JSON vocab needs an `itos` list", path.display()))?.itos
        } else {
            text.lines().map(|l| l.trim_end_matches('\r').to_string()).filter(|l| !l.is_empty()).collect()
        }
    };
    let specials = ["<unk>", "<pad>", "<bos>", "<eos>"];
    if vocab.len() < 4 || vocab[..4] != specials {
        bail!("{}: the vocabulary must start with {:?} (SPEC §4.1), got {:?}", path.display(), specials, &vocab[..vocab.len().min(4)]);
    }
    Ok(vocab)
}

fn find_itos(obj: &Object) -> Option<&Vec<Object>> {
    match dict_get(obj, "itos") {
        Some(Object::List(v)) => Some(v),
        _ => match obj {
            Object::Build { args, .. } => find_itos(args),
            Object::Tuple(v) | Object::List(v) => v.iter().find_map(find_itos),
            _ => None,
        },
    }
}

/// The word-vector table from a JSON object `{"kidney": [floats], …}`: row c = the vector of
/// class c's name. Row 0 takes "kidney" (the MTL loader's choice, SPEC §9.16), or "tissue".
pub fn read_word_vectors(path: &Path, classes: &[String], word_dim: usize) -> anyhow::Result<Tensor> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let map: HashMap<String, Vec<f32>> =
        serde_json::from_str(&text).with_context(|| format!("{}: expected a JSON object of name → [floats]", path.display()))?;
    let mut rows = Vec::with_capacity(classes.len() * word_dim);
    for (c, name) in classes.iter().enumerate() {
        let v = map
            .get(name)
            .or_else(|| if c == 0 { map.get("tissue") } else { None })
            .with_context(|| format!("{}: no vector for class {name:?}", path.display()))?;
        if v.len() != word_dim {
            bail!("{}: vector {name:?} has {} values, the graph head expects {word_dim}", path.display(), v.len());
        }
        rows.extend_from_slice(v);
    }
    Ok(Tensor::from_vec(rows, (classes.len(), word_dim), &Device::Cpu)?)
}

fn shape(t: &HashMap<String, Tensor>, key: &str) -> anyhow::Result<Vec<usize>> {
    t.get(key).map(|t| t.dims().to_vec()).with_context(|| format!("missing tensor `{key}`"))
}

fn count_layers(t: &HashMap<String, Tensor>, prefix: &str) -> usize {
    (0..).take_while(|i| t.keys().any(|k| k.starts_with(&format!("{prefix}{i}.")))).count()
}

/// Read the model widths off the tensor shapes and check they fit together.
pub fn infer_config(t: &HashMap<String, Tensor>, vocab: Vec<String>, heads: usize) -> anyhow::Result<ModelConfig> {
    let stem = shape(t, "feature_extractor.conv1.weight")?;
    let base_width = stem[0];
    let variant = if stem[2] == 7 { Variant::Frame } else { Variant::Crop };
    let extractor_cbs = t.contains_key("feature_extractor.kernel1.weight");
    let fc = shape(t, "caption.encoder.fc.weight")?;
    let (d_model, d_in) = (fc[0], fc[1]);
    if d_in != base_width * 8 {
        bail!("caption.encoder.fc.weight is {fc:?}: input {d_in} does not match the extractor's {} features", base_width * 8);
    }
    let emb = shape(t, "caption.decoder.word_emb.weight")?;
    if emb[0] != vocab.len() {
        bail!("caption.decoder.word_emb.weight has {} rows but the vocabulary has {} tokens", emb[0], vocab.len());
    }
    let d_ff = shape(t, "caption.encoder.MLencoder.layers.0.pwff.fc1.weight")?[0];
    let pos = shape(t, "caption.decoder.pos_emb.weight")?;
    let regions = t.get("caption.encoder.kernel1.weight").map(|k| k.dims()[0]).unwrap_or(6);
    if d_model % heads != 0 {
        bail!("d_model {d_model} is not divisible by {heads} heads (pass --heads)");
    }
    let edge_fc = shape(t, "scene_graph.grnn1.gnn.apply_h_h_edge.edge_fc.layers.0.L0.weight")?;
    if edge_fc[1] != 2 * d_in + 16 || edge_fc[0] != d_in {
        bail!("scene_graph edge_fc weight is {edge_fc:?}, expected [{d_in}, {}]", 2 * d_in + 16);
    }
    let word_dim = shape(t, "scene_graph.grnn1.gnn.apply_h_node.node_fc_lang.layers.0.L0.weight")?[0];
    let readout_hidden = shape(t, "scene_graph.edge_readout.classifier.layers.0.L0.weight")?[0];
    let num_interactions = shape(t, "scene_graph.edge_readout.classifier.layers.1.L1.weight")?[0];
    let mut cfg = ModelConfig::paper(variant, vocab);
    cfg.extractor = ExtractorConfig { base_width, cbs: extractor_cbs, ..cfg.extractor };
    cfg.caption = CaptionConfig {
        d_model,
        heads,
        d_ff,
        encoder_layers: count_layers(t, "caption.encoder.MLencoder.layers."),
        decoder_layers: count_layers(t, "caption.decoder.layers."),
        max_len: pos[0] - 1,
        regions,
        cbs: t.contains_key("caption.encoder.kernel1.weight"),
        encoder_mask: EncoderMask::Reference,
        ..cfg.caption
    };
    cfg.graph = GraphConfig {
        word_dim,
        readout_hidden,
        num_interactions,
        cbs: t.contains_key("scene_graph.grnn1.gnn.apply_h_h_edge.kernel1.weight"),
        spatial: SpatialMode::Reference,
    };
    if num_interactions != cfg.interactions.len() {
        bail!("the readout has {num_interactions} outputs; the interaction label set has {}", cfg.interactions.len());
    }
    Ok(cfg)
}
