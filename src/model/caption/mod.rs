//! Caption head: the authors' M2-Transformer variant without memory slots (SPEC §4) — CBS
//! encoder over the 6 region features, meshed decoder, beam search, and the text clean-up of
//! the generated tokens. Parameter names follow the authors' state_dict (SPEC §4.9).

pub mod attention;
pub mod beam;
pub mod decoder;
pub mod encoder;
pub mod fast;
pub mod layers;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::config::CaptionConfig;
use decoder::MeshedDecoder;
use encoder::CaptionEncoder;
use fast::{CaptionBackend, FastCaption};

pub use decoder::PAD;

#[derive(Debug, Clone)]
pub struct CaptionModel {
    encoder: CaptionEncoder,
    decoder: MeshedDecoder,
    /// The inference-only copy eval-mode `encode` and `beam_search` use when present
    /// ([`CaptionModel::set_backend`]); shared by clones.
    fast: Option<std::sync::Arc<FastCaption>>,
}

impl CaptionModel {
    /// `vb` at prefix `caption` of the weights (keys of SPEC §4.9 without `caption.`). The
    /// state buffers `running_*` are not read. Built on a `VarMap`, every parameter is created
    /// with the authors' initialisation (xavier for ≥2-D, including the frozen positional table).
    pub fn new(cfg: &CaptionConfig, d_in: usize, vocab_size: usize, vb: VarBuilder) -> Result<Self> {
        if cfg.encoder_layers == 0 || cfg.decoder_layers == 0 {
            candle_core::bail!("caption config: encoder_layers and decoder_layers must be at least 1");
        }
        Ok(Self {
            encoder: CaptionEncoder::new(cfg, d_in, &vb.pp("encoder"))?,
            decoder: MeshedDecoder::new(cfg, vocab_size, &vb.pp("decoder"))?,
            fast: None,
        })
    }

    /// Picks the eval-mode path. `Fast` snapshots the parameters into the fast path; it stays
    /// on candle for weights that are not on the CPU and for trainable ones (variables, which
    /// training changes under a snapshot; candle also runs other LayerNorm arithmetic for
    /// them). `Candle` drops the snapshot.
    pub fn set_backend(&mut self, backend: CaptionBackend) -> Result<()> {
        let w = &self.decoder.word_emb;
        self.fast = match backend {
            CaptionBackend::Fast if w.device().is_cpu() && !w.is_variable() && !w.track_op() => {
                Some(std::sync::Arc::new(FastCaption::new(&self.encoder, &self.decoder)?))
            }
            _ => None,
        };
        Ok(())
    }

    /// The path eval-mode `encode` and `beam_search` take now.
    pub fn backend(&self) -> CaptionBackend {
        if self.fast.is_some() {
            CaptionBackend::Fast
        } else {
            CaptionBackend::Candle
        }
    }

    /// Reduced precision for the beam search: the fast decoder streams its weights in f16
    /// (`on`) or f32. Returns whether it now does: `false` on the candle path (which is always
    /// f32) or without AVX-512 or AVX2.
    pub fn set_half_decoder_weights(&mut self, on: bool) -> Result<bool> {
        match &mut self.fast {
            Some(fast) => std::sync::Arc::make_mut(fast).decoder.set_half_weights(on),
            None => Ok(false),
        }
    }

    /// The fast path's modules, when [`CaptionBackend::Fast`] is in use.
    pub fn fast(&self) -> Option<&FastCaption> {
        self.fast.as_deref()
    }

    /// `feats` `[B, regions, d_in]` (zero-padded), `n_boxes` per sample (read only by
    /// `EncoderMask::BoxCount`) → encoder levels `[B, layers, regions, d_model]` and the
    /// key mask `[B, 1, 1, regions]` (u8, 1 = masked). Eval mode on inputs that need no
    /// gradient runs the fast path when it is in use.
    pub fn encode(&self, feats: &Tensor, n_boxes: &[usize], train: bool) -> Result<(Tensor, Tensor)> {
        match &self.fast {
            Some(fast) if !train && !feats.track_op() => fast.encoder.forward(feats, n_boxes),
            _ => self.encoder.forward(feats, n_boxes, train),
        }
    }

    /// Teacher forcing: `tokens` `[B, L]` → logits `[B, L, V]` (not log-softmax).
    pub fn forward_teacher(&self, tokens: &Tensor, enc: &Tensor, enc_mask: &Tensor, train: bool) -> Result<Tensor> {
        self.decoder.forward_teacher(tokens, enc, enc_mask, train)
    }

    /// Beam search of SPEC §4.6 over all samples at once; per sample the best beam's
    /// `max_steps` tokens (not cut at `<eos>`) and its total log-probability.
    pub fn beam_search(
        &self,
        enc: &Tensor,
        enc_mask: &Tensor,
        beam_size: usize,
        max_steps: usize,
        bos: u32,
        eos: u32,
    ) -> Result<Vec<(Vec<u32>, f32)>> {
        match &self.fast {
            Some(fast) => fast.beam_search(enc, enc_mask, beam_size, max_steps, bos, eos),
            None => beam::beam_search(&self.decoder, enc, enc_mask, beam_size, max_steps, bos, eos),
        }
    }

    /// Replaces the encoder's CBS kernel `[regions, 1, k]` (training rebuilds it from σ each
    /// epoch); the plain variant has no kernel and ignores this. The fast copy takes it too
    /// (or is dropped, falling back to candle, if it cannot).
    pub fn set_cbs_kernel(&mut self, kernel: Tensor) {
        if let Some(fast) = &mut self.fast {
            if self.encoder.kernel().is_some() && std::sync::Arc::make_mut(fast).encoder.set_kernel(&kernel).is_err() {
                self.fast = None;
            }
        }
        self.encoder.set_kernel(kernel)
    }

    /// The encoder's CBS kernel, if the variant has one.
    pub fn cbs_kernel(&self) -> Option<&Tensor> {
        self.encoder.kernel()
    }

    pub fn vocab_size(&self) -> usize {
        self.decoder.vocab_size()
    }

    /// The decoder, for step-wise decoding outside beam search.
    pub fn decoder(&self) -> &MeshedDecoder {
        &self.decoder
    }
}

/// Cuts at the first `<eos>`, collapses consecutive duplicate words (applied to hypotheses
/// only, SPEC §4.6, §9.27) and joins with spaces. Ids outside `vocab` read as `<unk>`.
pub fn tokens_to_caption(tokens: &[u32], vocab: &[String], eos: u32) -> String {
    let mut words: Vec<&str> = Vec::new();
    for &t in tokens.iter().take_while(|&&t| t != eos) {
        let w = vocab.get(t as usize).map(String::as_str).unwrap_or("<unk>");
        if words.last() != Some(&w) {
            words.push(w);
        }
    }
    words.join(" ")
}

#[cfg(test)]
mod tests;
