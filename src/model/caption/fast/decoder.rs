//! The meshed decoder's incremental step (SPEC §4.4, §4.5) in eval mode on row-major buffers,
//! all decoding rows (beams × samples) in every GEMM. Differences from `caption::decoder` are
//! in bookkeeping only, not arithmetic:
//! - the encoder levels' `enc_att` keys/values are projected once per image and stay per
//!   sample; a decoding row finds its sample through `row_sample`, so nothing is copied when
//!   beams are re-selected;
//! - the self-attention cache keeps each step's projected rows where they were computed, and
//!   each row keeps its ancestry (`path[row][t]` = its ancestor's row at step t); selecting
//!   beams copies those index lists, never the cached keys/values.

use candle_core::{bail, DType, Result, Tensor};

use super::attention::attend_row;
use super::team::PanelTeam;
use super::ops::{add_gated, relu_in_place, values, zero_rows, Dense, Norm};
use crate::model::caption::decoder::{DecoderLayer, MeshedDecoder, PAD};

#[derive(Debug, Clone)]
struct FastDecoderLayer {
    /// `fc_q | fc_k | fc_v` of `self_att`: `[d, 3d]`.
    self_qkv: Dense,
    self_o: Dense,
    self_norm: Norm,
    enc_q: Dense,
    /// `fc_k | fc_v` of `enc_att`, applied to the encoder levels once per image.
    enc_kv: Dense,
    enc_o: Dense,
    enc_norm: Norm,
    /// `fc_alpha1..L`, each `[2d, d]`.
    gates: Vec<Dense>,
    ff1: Dense,
    ff2: Dense,
    ff_norm: Norm,
}

impl FastDecoderLayer {
    fn new(layer: &DecoderLayer) -> Result<Self> {
        let (sa, ea) = (&layer.self_att.attention, &layer.enc_att.attention);
        Ok(Self {
            self_qkv: Dense::concat(&[&sa.fc_q, &sa.fc_k, &sa.fc_v])?.packed(),
            self_o: Dense::new(&sa.fc_o)?.packed(),
            self_norm: Norm::new(&layer.self_att.layer_norm)?,
            enc_q: Dense::new(&ea.fc_q)?.packed(),
            enc_kv: Dense::concat(&[&ea.fc_k, &ea.fc_v])?,
            enc_o: Dense::new(&ea.fc_o)?.packed(),
            enc_norm: Norm::new(&layer.enc_att.layer_norm)?,
            gates: layer.fc_alpha.iter().map(|g| Ok(Dense::new(g)?.packed())).collect::<Result<_>>()?,
            ff1: Dense::new(&layer.pwff.fc1)?.packed(),
            ff2: Dense::new(&layer.pwff.fc2)?.packed(),
            ff_norm: Norm::new(&layer.pwff.layer_norm)?,
        })
    }
}

/// An eval-mode copy of a [`MeshedDecoder`]'s parameters.
#[derive(Debug, Clone)]
pub struct FastDecoder {
    word_emb: Vec<f32>,
    pos_emb: Vec<f32>,
    layers: Vec<FastDecoderLayer>,
    fc: Dense,
    vocab: usize,
    d_model: usize,
    heads: usize,
    levels: usize,
    max_len: usize,
    /// Some product of a beam step splits over two threads (`small_gemm`); fixed by the shapes
    /// and the CPU.
    splits: bool,
    /// Some product of a beam step is large enough to split on any CPU (the paper widths,
    /// `small_gemm::PARALLEL_MIN_WEIGHTS`).
    large: bool,
}

/// Running state of incremental decoding (the fast counterpart of `DecoderState`).
#[derive(Debug, Clone)]
pub struct FastDecoderState {
    regions: usize,
    /// The sample each decoding row belongs to.
    row_sample: Vec<usize>,
    /// Per layer: the projected encoder keys|values `[samples, levels, regions, 2d]`.
    enc_kv: Vec<Vec<f32>>,
    /// `[samples, regions]`: 0, or −∞ for a masked region.
    enc_bias: Vec<f32>,
    /// Per layer, per step: that step's projected queries|keys|values `[rows_t, 3d]`.
    self_qkv: Vec<Vec<Vec<f32>>>,
    /// Per step: which rows fed `<pad>` (their keys stay masked).
    pad: Vec<Vec<bool>>,
    /// Per current row: its ancestor's row index at every step so far.
    path: Vec<Vec<u32>>,
}

impl FastDecoderState {
    pub fn rows(&self) -> usize {
        self.path.len()
    }

    /// Keeps (and duplicates) rows: new row i continues old row `parents[i]`.
    pub fn select_rows(&mut self, parents: &[u32]) -> Result<()> {
        let rows = self.rows();
        if let Some(&bad) = parents.iter().find(|&&p| p as usize >= rows) {
            bail!("caption decoder: parent row {bad} out of range for {rows} rows");
        }
        self.path = parents.iter().map(|&p| self.path[p as usize].clone()).collect();
        self.row_sample = parents.iter().map(|&p| self.row_sample[p as usize]).collect();
        Ok(())
    }
}

impl FastDecoder {
    pub fn new(dec: &MeshedDecoder) -> Result<Self> {
        let heads = match dec.layers.first() {
            Some(l) => l.self_att.attention.heads,
            None => bail!("caption decoder: no layers"),
        };
        let mut d = Self {
            word_emb: values(&dec.word_emb)?,
            pos_emb: values(&dec.pos_emb)?,
            layers: dec.layers.iter().map(FastDecoderLayer::new).collect::<Result<_>>()?,
            fc: Dense::new(&dec.fc)?.packed(),
            vocab: dec.vocab_size(),
            d_model: dec.d_model,
            heads,
            levels: dec.levels,
            max_len: dec.max_len,
            splits: false,
            large: false,
        };
        let splits = d.packed_layers_mut().any(|l| l.splits());
        let large = d.packed_layers_mut().any(|l| l.splits_on_any_cpu());
        (d.splits, d.large) = (splits, large);
        Ok(d)
    }

    pub fn vocab_size(&self) -> usize {
        self.vocab
    }

    /// Every product of a beam step (the packed layers and the vocabulary projection) streams
    /// its weight in f16 (`on`) or f32: reduced precision, see `small_gemm`. The encoder-level
    /// keys/values (`enc_kv`, once per image) stay f32. All or nothing: on an error every layer
    /// is back in f32. Returns whether the layers now stream f16 (`false` without AVX-512 or AVX2).
    pub fn set_half_weights(&mut self, on: bool) -> Result<bool> {
        let result = self.packed_layers_mut().try_fold(true, |all, d| Ok::<_, candle_core::Error>(d.set_half(on)? && all));
        match result {
            Ok(all) => Ok(on && all),
            Err(e) => {
                self.packed_layers_mut().for_each(|d| {
                    let _ = d.set_half(false);
                });
                Err(e)
            }
        }
    }

    /// Whether some product of a beam step splits over two threads (see `small_gemm`): only
    /// then is the search worth running on a rayon worker, where those joins are cheap.
    pub fn splits(&self) -> bool {
        self.splits
    }

    /// Whether some product of a beam step is large enough to split on any CPU (the paper
    /// widths; with AVX2 smaller ones split too, `small_gemm::PARALLEL_MIN_WEIGHTS_AVX2`).
    pub fn has_large_products(&self) -> bool {
        self.large
    }

    /// Every product of a beam step: the packed layers and the vocabulary projection.
    fn packed_layers_mut(&mut self) -> impl Iterator<Item = &mut Dense> {
        self.layers
            .iter_mut()
            .flat_map(|l| {
                [&mut l.self_qkv, &mut l.self_o, &mut l.enc_q, &mut l.enc_o, &mut l.ff1, &mut l.ff2].into_iter().chain(l.gates.iter_mut())
            })
            .chain(std::iter::once(&mut self.fc))
    }

    /// Fresh state, one row per encoded sample: `enc` `[B, levels, regions, d]`, `enc_mask`
    /// `[B, 1, 1, regions]` (1 = masked).
    pub fn start(&self, enc: &Tensor, enc_mask: &Tensor) -> Result<FastDecoderState> {
        let (n, levels, r, d) = enc.dims4()?;
        if levels != self.levels || d != self.d_model {
            bail!("caption decoder: encoder output {:?}, expected [B, {}, regions, {}]", enc.dims(), self.levels, self.d_model);
        }
        if enc_mask.dims() != [n, 1, 1, r] {
            bail!("caption decoder: encoder mask {:?}, expected [{n}, 1, 1, {r}]", enc_mask.dims());
        }
        let enc_vals = values(enc)?;
        // Sample by sample: `gemm` picks its blocking from the row count, so projecting all
        // samples at once could round a sample's keys differently depending on which other
        // frames share its batch. Per sample, a frame's caption is the same alone or batched.
        let per = levels * r;
        let enc_kv = self
            .layers
            .iter()
            .map(|layer| {
                let (mut kv, mut part) = (Vec::with_capacity(n * per * 2 * d), Vec::new());
                for sample in enc_vals.chunks_exact(per * d) {
                    layer.enc_kv.forward(sample, per, &mut part);
                    kv.extend_from_slice(&part);
                }
                kv
            })
            .collect();
        let mask: Vec<u8> = enc_mask.flatten_all()?.to_dtype(DType::U8)?.to_vec1()?;
        Ok(FastDecoderState {
            regions: r,
            row_sample: (0..n).collect(),
            enc_kv,
            enc_bias: mask.iter().map(|&m| if m != 0 { f32::NEG_INFINITY } else { 0.0 }).collect(),
            self_qkv: vec![Vec::new(); self.layers.len()],
            pad: Vec::new(),
            path: vec![Vec::new(); n],
        })
    }

    /// Feeds one token per row, extends the caches, returns the logits `[rows, V]` row-major.
    /// Same contract as `MeshedDecoder::step` (a `<pad>` token's row is zeroed and its key
    /// stays masked).
    pub fn step(&self, state: &mut FastDecoderState, tokens: &[u32]) -> Result<Vec<f32>> {
        self.step_in(state, tokens, None)
    }

    /// [`Self::step`] with the large products' panels shared with a [`PanelTeam`]'s helper
    /// (the same logits to the bit).
    pub fn step_in(&self, state: &mut FastDecoderState, tokens: &[u32], team: Option<&PanelTeam>) -> Result<Vec<f32>> {
        let n = state.rows();
        if tokens.len() != n {
            bail!("caption decoder: {} tokens for {n} decoding rows", tokens.len());
        }
        let t = state.pad.len();
        let pos = t + 1;
        if pos > self.max_len {
            bail!("caption decoder: step {pos} beyond the positional table (max_len {})", self.max_len);
        }
        if let Some(&bad) = tokens.iter().find(|&&w| w as usize >= self.vocab) {
            bail!("caption decoder: token {bad} outside the vocabulary of {}", self.vocab);
        }
        let (d, levels, r) = (self.d_model, self.levels, state.regions);
        let keep: Vec<bool> = tokens.iter().map(|&w| w != PAD).collect();
        state.pad.push(keep.iter().map(|&k| !k).collect());
        for (row, p) in state.path.iter_mut().enumerate() {
            p.push(row as u32);
        }
        let mut x = Vec::with_capacity(n * d);
        let pos_row = &self.pos_emb[pos * d..(pos + 1) * d];
        for &w in tokens {
            let w = w as usize;
            x.extend(self.word_emb[w * d..(w + 1) * d].iter().zip(pos_row).map(|(a, b)| a + b));
        }
        let scale = (1.0 / ((d / self.heads) as f64).sqrt()) as f32;
        let mix_scale = (1.0 / (levels as f64).sqrt()) as f32;
        let (mut qkv, mut att, mut o, mut q2, mut cat, mut gate, mut f) =
            (Vec::new(), vec![0f32; n * d], Vec::new(), Vec::new(), vec![0f32; n * 2 * d], Vec::new(), Vec::new());
        let mut att2 = vec![0f32; levels * n * d];
        let mut scores = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            // Masked self-attention over this row's own history.
            layer.self_qkv.forward_in(&x, n, &mut qkv, team);
            state.self_qkv[i].push(std::mem::take(&mut qkv));
            let cache = &state.self_qkv[i];
            for (row, out) in att.chunks_exact_mut(d).enumerate() {
                let path = &state.path[row];
                let q = &cache[t][row * 3 * d..row * 3 * d + d];
                let kv = |j: usize| {
                    let base = path[j] as usize * 3 * d;
                    (&cache[j][base + d..base + 2 * d], &cache[j][base + 2 * d..base + 3 * d])
                };
                let bias = |j: usize| if state.pad[j][path[j] as usize] { f32::NEG_INFINITY } else { 0.0 };
                attend_row(q, t + 1, kv, bias, self.heads, scale, &mut scores, out);
            }
            layer.self_o.forward_in(&att, n, &mut o, team);
            let mut s = x;
            layer.self_norm.add_apply(&mut s, &o, Some(&keep));
            // One cross-attention (shared weights) per encoder level, all levels in one GEMM.
            layer.enc_q.forward_in(&s, n, &mut q2, team);
            let enc_kv = &state.enc_kv[i];
            for l in 0..levels {
                for row in 0..n {
                    let sample = state.row_sample[row];
                    let base = (sample * levels + l) * r * 2 * d;
                    let kv = |j: usize| (&enc_kv[base + j * 2 * d..base + j * 2 * d + d], &enc_kv[base + j * 2 * d + d..base + (j + 1) * 2 * d]);
                    let bias = |j: usize| state.enc_bias[sample * r + j];
                    let out = &mut att2[(l * n + row) * d..(l * n + row + 1) * d];
                    attend_row(&q2[row * d..(row + 1) * d], r, kv, bias, self.heads, scale, &mut scores, out);
                }
            }
            layer.enc_o.forward_in(&att2, levels * n, &mut o, team);
            let mut mixed = vec![0f32; n * d];
            for (l, gate_fc) in layer.gates.iter().enumerate() {
                let c = &mut o[l * n * d..(l + 1) * n * d];
                layer.enc_norm.add_apply(c, &s, Some(&keep));
                for row in 0..n {
                    cat[row * 2 * d..row * 2 * d + d].copy_from_slice(&s[row * d..(row + 1) * d]);
                    cat[row * 2 * d + d..(row + 1) * 2 * d].copy_from_slice(&c[row * d..(row + 1) * d]);
                }
                gate_fc.forward_in(&cat, n, &mut gate, team);
                add_gated(&mut mixed, c, &gate);
            }
            for v in mixed.iter_mut() {
                *v *= mix_scale;
            }
            zero_rows(&mut mixed, d, &keep);
            layer.ff1.forward_in(&mixed, n, &mut f, team);
            relu_in_place(&mut f);
            layer.ff2.forward_in(&f, n, &mut o, team);
            layer.ff_norm.add_apply(&mut mixed, &o, Some(&keep));
            x = mixed;
            s.clear();
        }
        let mut logits = Vec::new();
        self.fc.forward_in(&x, n, &mut logits, team);
        Ok(logits)
    }
}
