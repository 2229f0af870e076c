//! Meshed decoder (SPEC §4.4, §4.5): masked self-attention, one cross-attention module shared
//! across the encoder levels, sigmoid gates `fc_alpha1..N` mixing the levels, feed-forward, all
//! rows of `<pad>` queries zeroed. Two ways to run it: teacher forcing over whole sequences,
//! and incremental decoding with per-layer caches of the projected self-attention keys/values
//! (the reference re-projects every previous input each step; projection is row-wise, so the
//! cache gives the same numbers without the quadratic work).

use candle_core::{bail, DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::attention::{mask_to_bias, MultiHeadAttention};
use super::layers::{Linear, linear, xavier, BiasInit, PositionWiseFeedForward};
use crate::model::config::CaptionConfig;

/// Vocabulary index of `<pad>` (SPEC §4.1; the decoder's `padding_idx`).
pub const PAD: u32 = 1;

#[derive(Debug, Clone)]
pub(crate) struct DecoderLayer {
    pub(crate) self_att: MultiHeadAttention,
    pub(crate) enc_att: MultiHeadAttention,
    pub(crate) pwff: PositionWiseFeedForward,
    /// One gate per encoder level (`fc_alpha1`, `fc_alpha2`, …), `[d_model, 2·d_model]`.
    pub(crate) fc_alpha: Vec<Linear>,
}

impl DecoderLayer {
    fn new(vb: &VarBuilder, cfg: &CaptionConfig) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_att: MultiHeadAttention::new(&vb.pp("self_att"), d, cfg.heads)?,
            enc_att: MultiHeadAttention::new(&vb.pp("enc_att"), d, cfg.heads)?,
            pwff: PositionWiseFeedForward::new(&vb.pp("pwff"), d, cfg.d_ff)?,
            fc_alpha: (1..=cfg.encoder_layers)
                .map(|i| linear(&vb.pp(format!("fc_alpha{i}")), 2 * d, d, Some(BiasInit::Zero)))
                .collect::<Result<Vec<_>>>()?,
        })
    }

    /// One layer given the self-attention keys/values already projected (prefix + current rows)
    /// and the projected encoder levels.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &Tensor,
        self_k: &Tensor,
        self_v: &Tensor,
        self_bias: &Tensor,
        enc_kv: &[(Tensor, Tensor)],
        enc_bias: &Tensor,
        mask_pad: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let s = self.self_att.forward_projected(x, self_k, self_v, self_bias, train)?.broadcast_mul(mask_pad)?;
        let levels = self.enc_att.forward_levels(&s, enc_kv, enc_bias, train)?;
        let mut mixed: Option<Tensor> = None;
        for (c, gate) in levels.iter().zip(&self.fc_alpha) {
            let c = c.broadcast_mul(mask_pad)?;
            let alpha = candle_nn::ops::sigmoid(&gate.forward(&Tensor::cat(&[&s, &c], D::Minus1)?)?)?;
            let term = (c * alpha)?;
            mixed = Some(match mixed {
                None => term,
                Some(m) => (m + term)?,
            });
        }
        let Some(mixed) = mixed else { bail!("caption decoder: no encoder levels") };
        let g = (mixed / (self.fc_alpha.len() as f64).sqrt())?.broadcast_mul(mask_pad)?;
        self.pwff.forward(&g, train)?.broadcast_mul(mask_pad)
    }
}

/// Running state of incremental decoding for `rows` sequences (beams of all samples).
#[derive(Debug, Clone)]
pub struct DecoderState {
    /// Per layer: projected self-attention keys and values `[rows, heads, t, d_k]`.
    self_kv: Vec<Option<(Tensor, Tensor)>>,
    /// −∞ for every earlier `<pad>` key, `[rows, 1, 1, t]`.
    key_bias: Option<Tensor>,
    /// Tokens consumed so far (the position counter of the reference).
    steps: usize,
    /// Per layer, per encoder level: projected keys/values `[rows, heads, regions, d_k]`.
    enc_kv: Vec<Vec<(Tensor, Tensor)>>,
    /// `[rows, 1, 1, regions]`.
    enc_bias: Tensor,
    rows: usize,
}

impl DecoderState {
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Keeps (and duplicates) rows: new row i continues old row `parents[i]`.
    pub fn select_rows(&mut self, parents: &[u32]) -> Result<()> {
        if let Some(&bad) = parents.iter().find(|&&p| p as usize >= self.rows) {
            bail!("caption decoder: parent row {bad} out of range for {} rows", self.rows);
        }
        let idx = Tensor::from_slice(parents, parents.len(), self.enc_bias.device())?;
        let pick = |t: &Tensor| t.index_select(&idx, 0);
        for kv in self.self_kv.iter_mut().flatten() {
            *kv = (pick(&kv.0)?, pick(&kv.1)?);
        }
        if let Some(b) = &self.key_bias {
            self.key_bias = Some(pick(b)?);
        }
        for layer in &mut self.enc_kv {
            for kv in layer.iter_mut() {
                *kv = (pick(&kv.0)?, pick(&kv.1)?);
            }
        }
        self.enc_bias = pick(&self.enc_bias)?;
        self.rows = parents.len();
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct MeshedDecoder {
    pub(crate) word_emb: Tensor,
    /// Frozen `[max_len + 1, d_model]` table, loaded as stored (xavier-overwritten, SPEC §9.25).
    pub(crate) pos_emb: Tensor,
    pub(crate) layers: Vec<DecoderLayer>,
    pub(crate) fc: Linear,
    pub(crate) max_len: usize,
    pub(crate) d_model: usize,
    pub(crate) levels: usize,
}

impl MeshedDecoder {
    /// `vb` at `caption.decoder`.
    pub fn new(cfg: &CaptionConfig, vocab_size: usize, vb: &VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        let word_emb = vb.pp("word_emb").get_with_hints((vocab_size, d), "weight", xavier(d, vocab_size))?;
        let rows = cfg.max_len + 1;
        let pos_emb = vb.pp("pos_emb").get_with_hints((rows, d), "weight", xavier(d, rows))?;
        let layers = (0..cfg.decoder_layers)
            .map(|i| DecoderLayer::new(&vb.pp("layers").pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            word_emb,
            pos_emb,
            layers,
            fc: linear(&vb.pp("fc"), d, vocab_size, None)?,
            max_len: cfg.max_len,
            d_model: d,
            levels: cfg.encoder_layers,
        })
    }

    pub fn vocab_size(&self) -> usize {
        self.word_emb.dims()[0]
    }

    /// Word embedding + positional embedding of `tokens` `[n·l]` at `positions`, `[n, l, d]`.
    fn embed(&self, tokens: &[u32], positions: &[u32], n: usize, l: usize, device: &Device) -> Result<Tensor> {
        let vocab = self.word_emb.dim(0)?;
        if let Some(&bad) = tokens.iter().find(|&&t| t as usize >= vocab) {
            bail!("caption decoder: token {bad} outside the vocabulary of {vocab}");
        }
        let ids = Tensor::from_slice(tokens, tokens.len(), device)?;
        let mut words = self.word_emb.index_select(&ids, 0)?;
        if self.word_emb.track_op() {
            // nn.Embedding(padding_idx=<pad>): the <pad> row receives no gradient.
            let is_pad: Vec<u8> = tokens.iter().map(|&t| u8::from(t == PAD)).collect();
            let is_pad = Tensor::from_vec(is_pad, (tokens.len(), 1), device)?.broadcast_as(words.shape())?;
            words = is_pad.where_cond(&words.detach(), &words)?;
        }
        let pos = Tensor::from_slice(positions, positions.len(), device)?;
        let pos = self.pos_emb.detach().index_select(&pos, 0)?;
        (words + pos)?.reshape((n, l, self.d_model))
    }

    fn check_encoder(&self, enc: &Tensor, enc_mask: &Tensor) -> Result<(usize, usize)> {
        let (n, levels, r, d) = enc.dims4()?;
        if levels != self.levels || d != self.d_model {
            bail!("caption decoder: encoder output {:?}, expected [B, {}, regions, {}]", enc.dims(), self.levels, self.d_model);
        }
        if enc_mask.dims() != [n, 1, 1, r] {
            bail!("caption decoder: encoder mask {:?}, expected [{n}, 1, 1, {r}]", enc_mask.dims());
        }
        Ok((n, r))
    }

    /// Projected keys/values of every encoder level for every layer's `enc_att`.
    fn project_encoder(&self, enc: &Tensor) -> Result<Vec<Vec<(Tensor, Tensor)>>> {
        let levels: Vec<Tensor> = (0..self.levels).map(|l| enc.narrow(1, l, 1)?.squeeze(1)).collect::<Result<_>>()?;
        self.layers
            .iter()
            .map(|layer| levels.iter().map(|o| layer.enc_att.attention.project_kv(o, o)).collect())
            .collect()
    }

    fn mask_bias(enc_mask: &Tensor) -> Result<Tensor> {
        mask_to_bias(&enc_mask.to_dtype(DType::U8)?)
    }

    /// Teacher forcing: `tokens` `[B, L]` → logits `[B, L, V]`.
    pub fn forward_teacher(&self, tokens: &Tensor, enc: &Tensor, enc_mask: &Tensor, train: bool) -> Result<Tensor> {
        let (b, l) = tokens.dims2()?;
        let (n, _) = self.check_encoder(enc, enc_mask)?;
        if n != b {
            bail!("caption decoder: {b} token rows for {n} encoded samples");
        }
        if l == 0 || l > self.max_len {
            bail!("caption decoder: sequence length {l} must be in 1..={}", self.max_len);
        }
        let device = enc.device();
        let toks: Vec<u32> = tokens.to_dtype(DType::U32)?.flatten_all()?.to_vec1()?;
        // Positions 1..L, 0 for <pad>; keys masked if in the future or <pad>.
        let mut positions = Vec::with_capacity(b * l);
        let mut keep = Vec::with_capacity(b * l);
        let mut bias = Vec::with_capacity(b * l * l);
        for row in toks.chunks(l) {
            for (i, &t) in row.iter().enumerate() {
                positions.push(if t == PAD { 0 } else { i as u32 + 1 });
                keep.push(if t == PAD { 0f32 } else { 1.0 });
                bias.extend(row.iter().enumerate().map(|(j, &tj)| if j > i || tj == PAD { f32::NEG_INFINITY } else { 0.0 }));
            }
        }
        let mask_pad = Tensor::from_vec(keep, (b, l, 1), device)?.to_dtype(enc.dtype())?;
        let self_bias = Tensor::from_vec(bias, (b, 1, l, l), device)?;
        let enc_bias = Self::mask_bias(enc_mask)?;
        let enc_kv = self.project_encoder(enc)?;
        let mut x = self.embed(&toks, &positions, b, l, device)?;
        for (layer, kv) in self.layers.iter().zip(&enc_kv) {
            let (k, v) = layer.self_att.attention.project_kv(&x, &x)?;
            x = layer.forward(&x, &k, &v, &self_bias, kv, &enc_bias, &mask_pad, train)?;
        }
        self.fc.forward(&x)
    }

    /// Fresh incremental state, one row per encoded sample.
    pub fn start(&self, enc: &Tensor, enc_mask: &Tensor) -> Result<DecoderState> {
        let (n, _) = self.check_encoder(enc, enc_mask)?;
        Ok(DecoderState {
            self_kv: vec![None; self.layers.len()],
            key_bias: None,
            steps: 0,
            enc_kv: self.project_encoder(enc)?,
            enc_bias: Self::mask_bias(enc_mask)?,
            rows: n,
        })
    }

    /// Feeds one token per row, extends the caches, returns logits `[rows, V]` (eval mode).
    /// The position is the running counter even for a `<pad>` token, whose output row is
    /// zeroed and whose key stays masked for all later steps (SPEC §11.3).
    pub fn step(&self, state: &mut DecoderState, tokens: &[u32]) -> Result<Tensor> {
        let n = state.rows;
        if tokens.len() != n {
            bail!("caption decoder: {} tokens for {n} decoding rows", tokens.len());
        }
        let pos = state.steps + 1;
        if pos > self.max_len {
            bail!("caption decoder: step {pos} beyond the positional table (max_len {})", self.max_len);
        }
        let device = state.enc_bias.device().clone();
        let positions = vec![pos as u32; n];
        let keep: Vec<f32> = tokens.iter().map(|&t| if t == PAD { 0.0 } else { 1.0 }).collect();
        let new_bias: Vec<f32> = tokens.iter().map(|&t| if t == PAD { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mut x = self.embed(tokens, &positions, n, 1, &device)?;
        let mask_pad = Tensor::from_vec(keep, (n, 1, 1), &device)?.to_dtype(x.dtype())?;
        let new_bias = Tensor::from_vec(new_bias, (n, 1, 1, 1), &device)?;
        let key_bias = match &state.key_bias {
            None => new_bias,
            Some(b) => Tensor::cat(&[b, &new_bias], 3)?,
        };
        for (i, layer) in self.layers.iter().enumerate() {
            let (k_new, v_new) = layer.self_att.attention.project_kv(&x, &x)?;
            let (k, v) = match &state.self_kv[i] {
                None => (k_new, v_new),
                Some((k, v)) => (Tensor::cat(&[k, &k_new], 2)?, Tensor::cat(&[v, &v_new], 2)?),
            };
            x = layer.forward(&x, &k, &v, &key_bias, &state.enc_kv[i], &state.enc_bias, &mask_pad, false)?;
            state.self_kv[i] = Some((k, v));
        }
        state.key_bias = Some(key_bias);
        state.steps = pos;
        self.fc.forward(&x)?.squeeze(1)
    }
}
