//! Inference-only CPU path of the caption head (issue #8): the encoder and the beam search's
//! decoder step on contiguous f32 buffers, a handful of `gemm` calls per layer (all beams of
//! all samples batched in each) and fused loops in place of dozens of small candle ops per
//! layer per step. The candle modules stay the reference and the training path (autograd);
//! this is a snapshot of their parameters, built when a model is loaded for inference
//! (`CaptionModel::set_backend`), checked against them in `tests/fast_caption.rs`.

pub mod attention;
pub mod decoder;
pub mod encoder;
pub mod ops;
pub mod small_gemm;
pub mod team;

use candle_core::{Result, Tensor};

use super::beam::{self, StepDecoder};
use super::{decoder::MeshedDecoder, encoder::CaptionEncoder};
use crate::model::kernels::in_pool;
pub use decoder::{FastDecoder, FastDecoderState};
pub use encoder::FastEncoder;
use team::PanelTeam;

/// Which code runs the caption head at inference on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CaptionBackend {
    /// This module (the default).
    Fast,
    /// The candle modules: the reference, and the path on other devices and in training.
    Candle,
}

impl CaptionBackend {
    /// The environment variable that picks the backend at load time.
    pub const ENV: &'static str = "SURGSCENE_CAPTION";

    /// `SURGSCENE_CAPTION=candle` picks the candle modules; unset or `fast` this module;
    /// anything else is an error (`model::env_choice`).
    pub fn from_env() -> Result<Self> {
        crate::model::env_choice(Self::ENV, CaptionBackend::Fast, &[("fast", CaptionBackend::Fast), ("candle", CaptionBackend::Candle)])
    }
}

/// Eval-mode copies of the caption encoder and decoder.
#[derive(Debug, Clone)]
pub struct FastCaption {
    pub encoder: FastEncoder,
    pub decoder: FastDecoder,
}

impl FastCaption {
    pub fn new(encoder: &CaptionEncoder, decoder: &MeshedDecoder) -> Result<Self> {
        Ok(Self { encoder: FastEncoder::new(encoder)?, decoder: FastDecoder::new(decoder)? })
    }

    /// Beam search of SPEC §4.6 (the same search as the candle path, `beam::search`).
    pub fn beam_search(&self, enc: &Tensor, enc_mask: &Tensor, beam_size: usize, max_steps: usize, bos: u32, eos: u32) -> Result<Vec<(Vec<u32>, f32)>> {
        let v = self.decoder.vocab_size();
        beam::check_args(v, beam_size, max_steps)?;
        let search = |from: usize, len: usize, team: Option<&PanelTeam>| {
            let state = self.decoder.start(&enc.narrow(0, from, len)?, &enc_mask.narrow(0, from, len)?)?;
            beam::search(&mut FastStepper { decoder: &self.decoder, state, team }, v, beam_size, max_steps, bos, eos)
        };
        let samples = enc.dim(0)?;
        let two_threads = rayon::current_num_threads() >= 2;
        // Where the products split over the pool's two threads (`small_gemm`: the paper widths,
        // and with AVX2 every product of two panels or more), the search runs on a rayon
        // worker with the other one spinning beside it (`team`): a `rayon::join` per product
        // paid a thread wake-up each time. Several samples (a server batch) of a decoder
        // without large products make two searches instead, one per thread, which shares the
        // attention and the beam bookkeeping too (with AVX2, 4 streams × 15 fps: 54–56 frames/s
        // against 46–53 in lockstep, log entry 93); samples never interact, so each keeps its
        // answer. The paper widths' large products keep the lockstep for batches (each weight
        // streamed once for every sample's rows). One sample otherwise runs on the caller's
        // thread.
        if self.decoder.splits() && (samples < 2 || !two_threads || self.decoder.has_large_products()) {
            return in_pool(|| PanelTeam::run(|team| search(0, samples, Some(team))));
        }
        if samples < 2 || !two_threads {
            return search(0, samples, None);
        }
        let half = samples / 2;
        let (a, b) = rayon::join(|| search(0, half, None), || search(half, samples - half, None));
        let mut all = a?;
        all.extend(b?);
        Ok(all)
    }
}

struct FastStepper<'a> {
    decoder: &'a FastDecoder,
    state: FastDecoderState,
    team: Option<&'a PanelTeam>,
}

impl StepDecoder for FastStepper<'_> {
    fn rows(&self) -> usize {
        self.state.rows()
    }

    fn step_log_probs(&mut self, tokens: &[u32]) -> Result<Vec<f32>> {
        let mut logits = self.decoder.step_in(&mut self.state, tokens, self.team)?;
        ops::log_softmax_rows(&mut logits, self.decoder.vocab_size());
        Ok(logits)
    }

    fn select_rows(&mut self, parents: &[u32]) -> Result<()> {
        self.state.select_rows(parents)
    }
}
