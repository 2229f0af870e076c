//! `MtlModel`: the extractor runs once per frame and both heads consume its output
//! (SPEC §7.1). Frames + boxes in, `Report` out.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;

use crate::engine::model::{FrameInput, FrameModel};
use crate::model::caption::{tokens_to_caption, CaptionModel};
use crate::model::config::ModelConfig;
use crate::model::error::{InputError, ModelError};
use crate::model::extractor::Extractor;
use crate::model::graph::{readout_edges, GraphHead, GraphInput};
use crate::model::validate::{validate_boxes, ValidBox};
use crate::protocol::{BoxInput, Edge, ModelInfo, ModelRef, Node, Report};

/// Most boxes one frame may carry (the graph is quadratic in it).
pub const DEFAULT_MAX_BOXES: usize = 32;

pub struct MtlModel {
    pub config: ModelConfig,
    pub extractor: Extractor,
    pub caption: CaptionModel,
    pub graph: GraphHead,
    /// `[num_node_classes, word_dim]`: one word vector per node class (SPEC §5.2).
    pub word_vectors: Tensor,
    pub device: Device,
    pub weights_hash: String,
    pub max_boxes: usize,
}

/// Everything one forward pass produces for a frame, before it becomes a `Report`.
pub struct FrameOutput {
    /// Readout edges (instrument, tissue) in order.
    pub edges: Vec<(usize, usize)>,
    /// Edge logits `[E, 13]`.
    pub edge_logits: Tensor,
    /// Best beam's tokens.
    pub tokens: Vec<u32>,
    pub caption: String,
    pub timings_ms: BTreeMap<String, f64>,
    /// The caption saw only the first `regions` boxes.
    pub caption_truncated: bool,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl MtlModel {
    /// Build from a VarBuilder whose root holds `feature_extractor.*`, `caption.*`,
    /// `scene_graph.*` and `word_vectors`.
    pub fn from_varbuilder(config: ModelConfig, vb: VarBuilder, device: &Device, weights_hash: String) -> candle_core::Result<Self> {
        let f = config.feature_dim();
        let extractor = Extractor::new(config.variant, &config.extractor, vb.pp("feature_extractor"))?;
        let caption = CaptionModel::new(&config.caption, f, config.vocab.len(), vb.pp("caption"))?;
        let graph = GraphHead::new(&config.graph, f, vb.pp("scene_graph"))?;
        let word_vectors = vb.get_with_hints(
            (config.node_classes.len(), config.graph.word_dim),
            "word_vectors",
            candle_nn::init::Init::Randn { mean: 0.0, stdev: 1.0 },
        )?;
        Ok(Self { config, extractor, caption, graph, word_vectors, device: device.clone(), weights_hash, max_boxes: DEFAULT_MAX_BOXES })
    }

    /// Load a native weights folder (`config.json` + `model.safetensors`, mmap'd) for
    /// inference, with BatchNorm folded.
    pub fn load(dir: &Path, device: &Device) -> anyhow::Result<Self> {
        let (config, weights) = crate::weights::native::read_folder(dir)?;
        let hash = crate::weights::native::weights_hash(&weights)?;
        // SAFETY: the weights file is mapped read-only; we do not modify it while mapped.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, device) }
            .map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
        let mut model = Self::from_varbuilder(config, vb, device, hash)
            .map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
        model.extractor.fold_batchnorm()?;
        model.caption.set_backend(crate::model::caption::fast::CaptionBackend::from_env()?)?;
        Ok(model)
    }

    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// Validate the boxes of a frame against this model's label set and limits.
    pub fn validate(&self, image: &RgbImage, boxes: &[BoxInput]) -> Result<Vec<ValidBox>, InputError> {
        if image.width() == 0 || image.height() == 0 {
            return Err(InputError::Image("image is empty (0 pixels)".into()));
        }
        validate_boxes(boxes, image.width(), image.height(), &self.config.node_classes, self.max_boxes)
    }

    /// The forward pass on validated boxes (eval mode).
    pub fn forward(&self, image: &RgbImage, boxes: &[ValidBox]) -> Result<FrameOutput, ModelError> {
        self.forward_prepared(image, boxes, None)
    }

    /// The extractor's input for a frame (`Extractor::preprocess`), for `forward_prepared`.
    pub fn preprocess(&self, image: &RgbImage, boxes: &[ValidBox]) -> Result<Tensor, ModelError> {
        let bxs: Vec<[i64; 4]> = boxes.iter().map(|b| b.bbox).collect();
        Ok(self.extractor.preprocess(image, &bxs, &self.device)?)
    }

    /// `forward` with the extractor input built beforehand (`preprocess` of the same frame and
    /// boxes), e.g. by the engine's preparer thread; None builds it here (timed as `preprocess`).
    pub fn forward_prepared(&self, image: &RgbImage, boxes: &[ValidBox], prepared: Option<&Tensor>) -> Result<FrameOutput, ModelError> {
        let mut timings = BTreeMap::new();
        let bxs: Vec<[i64; 4]> = boxes.iter().map(|b| b.bbox).collect();
        let classes: Vec<usize> = boxes.iter().map(|b| b.class).collect();
        let wh = image.dimensions();

        let built;
        let input = match prepared {
            Some(t) => t,
            None => {
                let t = Instant::now();
                built = self.extractor.preprocess(image, &bxs, &self.device)?;
                timings.insert("preprocess".into(), ms(t));
                &built
            }
        };

        let t = Instant::now();
        let feats = self.extractor.features(input, &bxs, wh, false)?;
        timings.insert("extractor".into(), ms(t));

        // Caption: the first `regions` boxes, zero-padded (SPEC §9.37).
        let t = Instant::now();
        let regions = self.config.caption.regions;
        let n_cap = bxs.len().min(regions);
        let cap_in = feats.narrow(0, 0, n_cap)?;
        let cap_in = if n_cap < regions { cap_in.pad_with_zeros(0, 0, regions - n_cap)? } else { cap_in };
        let (enc, mask) = self.caption.encode(&cap_in.unsqueeze(0)?, &[n_cap], false)?;
        timings.insert("caption_encoder".into(), ms(t));
        let t = Instant::now();
        let beams = self.caption.beam_search(
            &enc,
            &mask,
            self.config.caption.beam_size,
            self.config.caption.max_steps,
            self.config.bos_idx(),
            self.config.eos_idx(),
        )?;
        let tokens = beams.into_iter().next().map(|b| b.0).unwrap_or_default();
        let caption = tokens_to_caption(&tokens, &self.config.vocab, self.config.eos_idx());
        timings.insert("beam_search".into(), ms(t));

        let t = Instant::now();
        let cls_idx: Vec<u32> = classes.iter().map(|&c| c as u32).collect();
        let words = self.word_vectors.index_select(&Tensor::new(cls_idx.as_slice(), &self.device)?, 0)?;
        let edge_logits =
            self.graph.forward_t(&GraphInput { visual: &feats, words: &words, boxes: &bxs, classes: &classes, frame_wh: wh }, false)?;
        timings.insert("graph".into(), ms(t));
        Ok(FrameOutput {
            edges: readout_edges(&classes),
            edge_logits,
            tokens,
            caption,
            timings_ms: timings,
            caption_truncated: bxs.len() > regions,
        })
    }

    /// Validate, run and assemble the `Report` of one frame.
    pub fn infer(&self, image: &RgbImage, boxes: &[BoxInput]) -> Result<Report, ModelError> {
        self.infer_prepared(image, boxes, None)
    }

    /// `infer` with the extractor input built beforehand (see `forward_prepared`).
    pub fn infer_prepared(&self, image: &RgbImage, boxes: &[BoxInput], prepared: Option<&Tensor>) -> Result<Report, ModelError> {
        let t0 = Instant::now();
        let valid = self.validate(image, boxes)?;
        let out = self.forward_prepared(image, &valid, prepared)?;
        // A frame with no instrument has no edges; candle's softmax refuses an empty tensor.
        let probs = if out.edges.is_empty() { vec![] } else { candle_nn::ops::softmax(&out.edge_logits, 1)?.to_vec2::<f32>()? };
        let edges = out
            .edges
            .iter()
            .zip(probs)
            .map(|(&(s, o), scores)| {
                let (best, score) = argmax(&scores);
                Edge { subject: s, object: o, label: self.config.interactions[best].clone(), score, scores }
            })
            .collect();
        let nodes = valid
            .iter()
            .enumerate()
            .map(|(i, v)| Node { index: i, label: self.config.node_classes[v.class].clone(), bbox: boxes[i].bbox })
            .collect();
        let mut timings = out.timings_ms;
        timings.insert("model_total".into(), ms(t0));
        let mut notes = vec![];
        if out.caption_truncated {
            notes.push(format!(
                "{} boxes: the caption used the first {} (SPEC §9.37); the graph used all",
                boxes.len(),
                self.config.caption.regions
            ));
        }
        Ok(Report {
            nodes,
            edges,
            caption: out.caption,
            timings_ms: timings,
            notes,
            model: Some(ModelRef { name: self.config.name.clone(), weights_hash: self.weights_hash.clone() }),
            session: None,
            seq: None,
        })
    }

    pub fn info(&self) -> ModelInfo {
        ModelInfo {
            name: self.config.name.clone(),
            variant: match self.config.variant {
                crate::model::config::Variant::Crop => "crop".into(),
                crate::model::config::Variant::Frame => "frame".into(),
            },
            node_classes: self.config.node_classes.clone(),
            interactions: self.config.interactions.clone(),
            vocab_size: self.config.vocab.len(),
            weights_hash: self.weights_hash.clone(),
            caption_regions: self.config.caption.regions,
            precision: Some(self.extractor.precision().name().into()),
        }
    }
}

/// Index and value of the largest score (first on ties).
pub fn argmax(v: &[f32]) -> (usize, f32) {
    v.iter().enumerate().fold((0, f32::NEG_INFINITY), |acc, (i, &x)| if x > acc.1 { (i, x) } else { acc })
}

impl FrameModel for MtlModel {
    fn info(&self) -> ModelInfo {
        MtlModel::info(self)
    }

    /// Validation and the extractor input (resize/crops, tensor), done on the engine's
    /// preparer thread while the model runs the previous frame.
    fn prepare(&self, frame: &mut FrameInput) -> Result<(), ModelError> {
        let valid = self.validate(&frame.image, &frame.boxes)?;
        frame.prepared = Some(self.preprocess(&frame.image, &valid)?);
        Ok(())
    }

    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
        frames.iter().map(|f| self.infer_prepared(&f.image, &f.boxes, f.prepared.as_ref())).collect()
    }
}

/// The default weights folder: `./weights` if it has a model, else the one in the source tree.
pub fn default_weights_dir() -> PathBuf {
    let local = PathBuf::from("weights");
    if local.join("config.json").exists() {
        local
    } else {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/weights"))
    }
}
