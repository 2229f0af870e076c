//! `config.json` of a native weights folder: every width of the model is here, so the same
//! code runs the paper's sizes and the tiny fixtures of the test suite.

use serde::{Deserialize, Serialize};

/// Which feature extractor feeds both heads (issue #2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// The paper's: CIFAR-style ResNet18 with CBS kernels run on each 224×224 box crop.
    Crop,
    /// Ours: ImageNet-stem ResNet18 run once over the whole frame, RoIAlign per box.
    Frame,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtractorConfig {
    /// Channels of layer1 (64 in the paper); layers 2–4 double it. Feature dim = 8 × base_width.
    pub base_width: usize,
    /// CBS kernels between each conv and its BN (crop variant; SPEC §1.1). Always true for the paper.
    pub cbs: bool,
    /// Crop variant: side of the square crop (224).
    pub crop_size: usize,
    /// Frame variant: the frame is resized to this (width, height) before the trunk.
    pub frame_size: [usize; 2],
    /// Frame variant: RoIAlign output side (bins per axis), averaged to one vector.
    pub roi_size: usize,
    /// Frame variant: RoIAlign sampling ratio (samples per bin per axis).
    pub roi_sampling_ratio: usize,
}

/// Encoder pad mask (SPEC §4.3, §9.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderMask {
    /// Reproduce the reference: a region is masked only if its post-LayerNorm row sums to exactly 0.
    Reference,
    /// Mask the padded regions by the true box count.
    BoxCount,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptionConfig {
    pub d_model: usize,
    pub heads: usize,
    pub d_ff: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    /// Decoder `max_len` (54); the positional table has max_len + 1 rows.
    pub max_len: usize,
    /// Region slots of the encoder input (6).
    pub regions: usize,
    /// CBS encoder variant (`MemoryAugmentedEncoder_CBS`) or the plain one.
    pub cbs: bool,
    pub encoder_mask: EncoderMask,
    pub beam_size: usize,
    pub max_steps: usize,
}

/// Spatial edge features (SPEC §5.2, §9.8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpatialMode {
    /// Inherited quirks: (W, H) swapped, widths without +1, the `c_i - c_j/W` precedence bug.
    Reference,
    /// (W, H) as the frame, centre offset (c_i - c_j)/W.
    Fixed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphConfig {
    /// Word-vector width (300 for word2vec).
    pub word_dim: usize,
    /// Hidden width of the readout MLP (512).
    pub readout_hidden: usize,
    pub num_interactions: usize,
    /// 1-D LoG kernel over the 1040-d edge input (SPEC §2.2).
    pub cbs: bool,
    pub spatial: SpatialMode,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Human-readable model name (shown in reports).
    pub name: String,
    pub variant: Variant,
    pub extractor: ExtractorConfig,
    pub caption: CaptionConfig,
    pub graph: GraphConfig,
    /// Node class names, index order (SPEC §6.1).
    pub node_classes: Vec<String>,
    /// Interaction class names, graph output order.
    pub interactions: Vec<String>,
    /// Caption vocabulary, index order (`<unk> <pad> <bos> <eos> …`).
    pub vocab: Vec<String>,
    /// Where the word-vector table came from (e.g. "word2vec GoogleNews via surgicalscene_word2vec.hdf5").
    pub word_vectors_source: String,
    /// Free-form provenance: how these weights were made (command, data, seed).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl ModelConfig {
    /// Width of the per-box feature vector shared by both heads.
    pub fn feature_dim(&self) -> usize {
        self.extractor.base_width * 8
    }

    /// The paper's sizes (SPEC §1, §4.2, §5.3) for the given variant.
    pub fn paper(variant: Variant, vocab: Vec<String>) -> Self {
        Self {
            name: "surgscene-mtl".into(),
            variant,
            extractor: ExtractorConfig {
                base_width: 64,
                cbs: variant == Variant::Crop,
                crop_size: 224,
                frame_size: [640, 512],
                roi_size: 4,
                roi_sampling_ratio: 2,
            },
            caption: CaptionConfig {
                d_model: 512,
                heads: 8,
                d_ff: 512,
                encoder_layers: 3,
                decoder_layers: 3,
                max_len: 54,
                regions: 6,
                cbs: true,
                encoder_mask: EncoderMask::Reference,
                beam_size: 5,
                max_steps: 20,
            },
            graph: GraphConfig {
                word_dim: 300,
                readout_hidden: 512,
                num_interactions: 13,
                cbs: true,
                spatial: SpatialMode::Reference,
            },
            node_classes: crate::labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect(),
            interactions: crate::labels::INTERACTIONS.iter().map(|s| s.to_string()).collect(),
            vocab,
            word_vectors_source: String::new(),
            provenance: serde_json::Value::Null,
        }
    }

    pub fn pad_idx(&self) -> u32 {
        1
    }
    pub fn bos_idx(&self) -> u32 {
        2
    }
    pub fn eos_idx(&self) -> u32 {
        3
    }
}

impl ModelConfig {
    /// Small widths with the paper's structure, for tests and quick experiments: ResNet base
    /// width 8 (64-d features), d_model 64, 8 heads, d_ff 64, word vectors 16-d, readout 32.
    pub fn tiny(variant: Variant, vocab: Vec<String>) -> Self {
        let mut c = Self::paper(variant, vocab);
        c.name = "surgscene-tiny".into();
        c.extractor.base_width = 8;
        c.extractor.frame_size = [128, 96];
        c.caption.d_model = 64;
        c.caption.d_ff = 64;
        c.graph.word_dim = 16;
        c.graph.readout_hidden = 32;
        c
    }
}
