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
use crate::model::extractor::{Extractor, Precision};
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

/// One frame as `forward_batch` takes it: the image, its validated boxes, and optionally the
/// extractor input built beforehand (`preprocess`).
#[derive(Clone, Copy)]
pub struct FrameRef<'a> {
    pub image: &'a RgbImage,
    pub boxes: &'a [ValidBox],
    pub prepared: Option<&'a Tensor>,
}

/// A frame between its caption encoder and its beam search.
struct EncodedFrame {
    feats: Tensor,
    enc: Tensor,
    mask: Tensor,
    bxs: Vec<[i64; 4]>,
    classes: Vec<usize>,
    wh: (u32, u32),
    timings: BTreeMap<String, f64>,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Milliseconds since `t` once `device` has finished the work queued so far: a GPU runs its
/// ops asynchronously, so without the wait a stage's time would land in the next one that
/// reads a result back. (A no-op on the CPU.)
fn ms_on(device: &Device, t: Instant) -> candle_core::Result<f64> {
    device.synchronize()?;
    Ok(ms(t))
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
        let model = Self::from_varbuilder(config, vb, device, hash)
            .map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
        Ok(model.for_inference()?)
    }

    /// An inference copy of a trainable model's current values (e.g. a fresh `init_model`),
    /// built as `load` builds one from a file: plain tensors, BatchNorm folded, the fast caption
    /// head (which refuses trainable variables). The benches use it for random-init models.
    pub fn frozen(config: ModelConfig, varmap: &candle_nn::VarMap, device: &Device, weights_hash: String) -> candle_core::Result<Self> {
        let tensors = varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        Self::from_varbuilder(config, vb, device, weights_hash)?.for_inference()
    }

    /// BatchNorm folded and the caption backend `SURGSCENE_CAPTION` picks (the fast one by default).
    fn for_inference(mut self) -> candle_core::Result<Self> {
        self.extractor.fold_batchnorm()?;
        self.caption.set_backend(crate::model::caption::fast::CaptionBackend::from_env()?)?;
        Ok(self)
    }

    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// The model's arithmetic at inference (issue #8). `Bf16` is the reduced-precision mode:
    /// the extractor's convolutions take bf16 products on AMX, and the beam search's decoder
    /// streams its weights as f16 (products and sums stay f32 in both). It needs AMX; on an
    /// error the whole model is left in f32 and the error says why. (On the candle caption
    /// path, `SURGSCENE_CAPTION=candle`, the decoder stays f32.)
    pub fn set_precision(&mut self, p: Precision) -> candle_core::Result<()> {
        let result = self.extractor.set_precision(p).and_then(|()| self.caption.set_half_decoder_weights(p == Precision::Bf16).map(|_| ()));
        if result.is_err() {
            let _ = self.extractor.set_precision(Precision::F32);
            let _ = self.caption.set_half_decoder_weights(false);
        }
        result
    }

    /// The precision set by [`Self::set_precision`] (`F32` unless it succeeded with `Bf16`).
    pub fn precision(&self) -> Precision {
        self.extractor.precision()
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

    /// The extractor's input for a frame, for `forward_prepared`: its bytes where the fast
    /// trunk reads them as they are (`Extractor::preprocess_pixels`), else the f32 tensor.
    pub fn preprocess(&self, image: &RgbImage, boxes: &[ValidBox]) -> Result<Tensor, ModelError> {
        let bxs: Vec<[i64; 4]> = boxes.iter().map(|b| b.bbox).collect();
        Ok(self.extractor_input(image, &bxs)?)
    }

    fn extractor_input(&self, image: &RgbImage, boxes: &[[i64; 4]]) -> candle_core::Result<Tensor> {
        if self.extractor.reads_pixels() {
            self.extractor.preprocess_pixels(image, boxes, &self.device)
        } else {
            self.extractor.preprocess(image, boxes, &self.device)
        }
    }

    /// `forward` with the extractor input built beforehand (`preprocess` of the same frame and
    /// boxes), e.g. by the engine's preparer thread; None builds it here (timed as `preprocess`).
    pub fn forward_prepared(&self, image: &RgbImage, boxes: &[ValidBox], prepared: Option<&Tensor>) -> Result<FrameOutput, ModelError> {
        self.forward_batch(&[FrameRef { image, boxes, prepared }]).pop().expect("one result per frame")
    }

    /// The forward pass for several frames (a server batch), one result each, in order. Each
    /// frame runs the extractor, the caption encoder and the graph on its own; the beam
    /// searches of all frames run as one, so each step's decoder weights are read once for
    /// the whole batch instead of once per frame (the search is bound by that traffic). A
    /// frame's answer does not depend on its batch: the search treats samples independently
    /// and the fast head's products are row by row (checked in `tests/model_consistency.rs`;
    /// the candle head, `SURGSCENE_CAPTION=candle`, agrees to rounding). Each frame's
    /// `beam_search` timing is the shared search's.
    pub fn forward_batch(&self, frames: &[FrameRef<'_>]) -> Vec<Result<FrameOutput, ModelError>> {
        // On a rayon worker throughout, so the passes' parallel loops never put this thread
        // to sleep and wake it again (`in_pool`).
        crate::model::kernels::in_pool(|| self.forward_batch_here(frames))
    }

    fn forward_batch_here(&self, frames: &[FrameRef<'_>]) -> Vec<Result<FrameOutput, ModelError>> {
        let encoded: Vec<Result<EncodedFrame, ModelError>> = frames.iter().map(|f| self.encode_frame(f)).collect();
        let ready: Vec<&EncodedFrame> = encoded.iter().filter_map(|e| e.as_ref().ok()).collect();
        // The graph head needs only the extractor's features, so it runs on the pool's other
        // thread while this one searches: at the default widths the search keeps one core busy
        // and leaves the other idle. (At the paper widths the search's helper thread, `team`,
        // joins it once the graphs are done; it never waits for it.) Same answers either way.
        let ((searched, search_ms), mut graphs) = rayon::join(
            || {
                let t = Instant::now();
                (if ready.is_empty() { Ok(vec![]) } else { self.search(&ready) }, ms(t))
            },
            || encoded.iter().map(|e| e.as_ref().ok().map(|e| self.graph_logits(e))).collect::<Vec<_>>(),
        );
        graphs.reverse();
        // A failed joint search is retried frame by frame, so each frame gets its own answer.
        let mut tokens: Vec<Result<Vec<u32>, ModelError>> = match searched {
            Ok(all) => all.into_iter().map(Ok).collect(),
            Err(_) => ready.iter().map(|e| self.search(&[*e]).map(|mut v| v.pop().unwrap_or_default())).collect(),
        };
        tokens.reverse();
        encoded
            .into_iter()
            .map(|e| {
                let graph = graphs.pop().expect("one graph slot per frame");
                let e = e?;
                let tokens = tokens.pop().expect("one search result per encoded frame")?;
                let graph = graph.expect("a graph for every encoded frame")?;
                Ok(self.finish_frame(e, tokens, search_ms, graph))
            })
            .collect()
    }

    /// Extractor and caption encoder of one frame: everything before the beam search.
    fn encode_frame(&self, f: &FrameRef<'_>) -> Result<EncodedFrame, ModelError> {
        let mut timings = BTreeMap::new();
        let bxs: Vec<[i64; 4]> = f.boxes.iter().map(|b| b.bbox).collect();
        let classes: Vec<usize> = f.boxes.iter().map(|b| b.class).collect();
        let wh = f.image.dimensions();

        let built;
        let input = match f.prepared {
            Some(t) => t,
            None => {
                let t = Instant::now();
                built = self.extractor_input(f.image, &bxs)?;
                timings.insert("preprocess".into(), ms_on(&self.device, t)?);
                &built
            }
        };

        let t = Instant::now();
        let feats = self.extractor.features(input, &bxs, wh, false)?;
        timings.insert("extractor".into(), ms_on(&self.device, t)?);

        // Caption: the first `regions` boxes, zero-padded (SPEC §9.37).
        let t = Instant::now();
        let regions = self.config.caption.regions;
        let n_cap = bxs.len().min(regions);
        let cap_in = feats.narrow(0, 0, n_cap)?;
        let cap_in = if n_cap < regions { cap_in.pad_with_zeros(0, 0, regions - n_cap)? } else { cap_in };
        let (enc, mask) = self.caption.encode(&cap_in.unsqueeze(0)?, &[n_cap], false)?;
        timings.insert("caption_encoder".into(), ms_on(&self.device, t)?);
        Ok(EncodedFrame { feats, enc, mask, bxs, classes, wh, timings })
    }

    /// One beam search over the given frames' encodings; the best beam's tokens of each.
    fn search(&self, frames: &[&EncodedFrame]) -> Result<Vec<Vec<u32>>, ModelError> {
        let cat = |pick: fn(&EncodedFrame) -> &Tensor| -> candle_core::Result<Tensor> {
            match frames {
                [one] => Ok(pick(one).clone()),
                _ => Tensor::cat(&frames.iter().map(|e| pick(e)).collect::<Vec<_>>(), 0),
            }
        };
        let (enc, mask) = (cat(|e| &e.enc)?, cat(|e| &e.mask)?);
        let c = &self.config.caption;
        let beams = self.caption.beam_search(&enc, &mask, c.beam_size, c.max_steps, self.config.bos_idx(), self.config.eos_idx())?;
        if beams.len() != frames.len() {
            return Err(ModelError::Other(format!("beam search returned {} captions for {} frames", beams.len(), frames.len())));
        }
        Ok(beams.into_iter().map(|b| b.0).collect())
    }

    /// The graph head of one encoded frame: its edge logits and the milliseconds it took.
    fn graph_logits(&self, e: &EncodedFrame) -> Result<(Tensor, f64), ModelError> {
        let t = Instant::now();
        let cls_idx: Vec<u32> = e.classes.iter().map(|&c| c as u32).collect();
        let words = self.word_vectors.index_select(&Tensor::new(cls_idx.as_slice(), &self.device)?, 0)?;
        let edge_logits =
            self.graph.forward_t(&GraphInput { visual: &e.feats, words: &words, boxes: &e.bxs, classes: &e.classes, frame_wh: e.wh }, false)?;
        Ok((edge_logits, ms_on(&self.device, t)?))
    }

    /// One frame's answer from its encoding, its beam search's tokens and its graph.
    fn finish_frame(&self, e: EncodedFrame, tokens: Vec<u32>, search_ms: f64, (edge_logits, graph_ms): (Tensor, f64)) -> FrameOutput {
        let EncodedFrame { bxs, classes, mut timings, .. } = e;
        let caption = tokens_to_caption(&tokens, &self.config.vocab, self.config.eos_idx());
        timings.insert("beam_search".into(), search_ms);
        timings.insert("graph".into(), graph_ms);
        FrameOutput {
            edges: readout_edges(&classes),
            edge_logits,
            tokens,
            caption,
            timings_ms: timings,
            caption_truncated: bxs.len() > self.config.caption.regions,
        }
    }

    /// Validate, run and assemble the `Report` of one frame.
    pub fn infer(&self, image: &RgbImage, boxes: &[BoxInput]) -> Result<Report, ModelError> {
        self.infer_prepared(image, boxes, None)
    }

    /// `infer` with the extractor input built beforehand (see `forward_prepared`).
    pub fn infer_prepared(&self, image: &RgbImage, boxes: &[BoxInput], prepared: Option<&Tensor>) -> Result<Report, ModelError> {
        self.infer_frames(&[(image, boxes, prepared)]).pop().expect("one report per frame")
    }

    /// Validate, run (one joint beam search, see `forward_batch`) and assemble the `Report`
    /// of each frame. A frame that fails validation fails alone.
    pub fn infer_frames(&self, frames: &[(&RgbImage, &[BoxInput], Option<&Tensor>)]) -> Vec<Result<Report, ModelError>> {
        let t0 = Instant::now();
        let valid: Vec<Result<Vec<ValidBox>, ModelError>> =
            frames.iter().map(|(image, boxes, _)| self.validate(image, boxes).map_err(ModelError::from)).collect();
        let refs: Vec<FrameRef<'_>> = frames
            .iter()
            .zip(&valid)
            .filter_map(|(&(image, _, prepared), v)| v.as_ref().ok().map(|boxes| FrameRef { image, boxes, prepared }))
            .collect();
        let mut outputs = self.forward_batch(&refs);
        outputs.reverse();
        frames
            .iter()
            .zip(valid)
            .map(|(&(_, boxes, _), v)| {
                let valid = v?;
                let out = outputs.pop().expect("one output per valid frame")?;
                self.report(boxes, &valid, out, t0)
            })
            .collect()
    }

    /// A frame's `Report` from its forward pass (`t0`: when its model work began).
    fn report(&self, boxes: &[BoxInput], valid: &[ValidBox], out: FrameOutput, t0: Instant) -> Result<Report, ModelError> {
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
            precision: Some(self.precision().name().into()),
            device: Some(crate::model::device::name(&self.device)),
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

    /// The frames of a batch share one beam search (`forward_batch`).
    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
        let refs: Vec<(&RgbImage, &[BoxInput], Option<&Tensor>)> =
            frames.iter().map(|f| (&f.image, f.boxes.as_slice(), f.prepared.as_ref())).collect();
        self.infer_frames(&refs)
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
