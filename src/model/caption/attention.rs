//! Multi-head attention with the authors' parameter names (SPEC §4.3): `attention.fc_{q,k,v,o}`
//! inside a sublayer that adds the residual and a LayerNorm. Projection of keys/values is a
//! separate step so the decoder can cache projected K/V across beam-search steps and project
//! the fixed encoder levels once.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::layers::{Linear, dropout, linear, softmax_last, BiasInit, LayerNorm};

/// Turns a u8 mask (1 = masked key) into an additive f32 bias (−∞ / 0) of the same shape.
pub fn mask_to_bias(mask: &Tensor) -> Result<Tensor> {
    let zeros = Tensor::zeros(mask.shape(), DType::F32, mask.device())?;
    let neg_inf = Tensor::full(f32::NEG_INFINITY, mask.shape(), mask.device())?;
    mask.where_cond(&neg_inf, &zeros)
}

/// Scaled dot-product attention over `heads` heads (M2's `ScaledDotProductAttention`, no memory
/// slots and no dropout on the attention weights).
#[derive(Debug, Clone)]
pub struct ScaledDotProductAttention {
    pub(crate) fc_q: Linear,
    pub(crate) fc_k: Linear,
    pub(crate) fc_v: Linear,
    pub(crate) fc_o: Linear,
    pub(crate) heads: usize,
    d_k: usize,
}

impl ScaledDotProductAttention {
    /// `vb` at `…attention`.
    pub fn new(vb: &VarBuilder, d_model: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !d_model.is_multiple_of(heads) {
            candle_core::bail!("caption attention: d_model {d_model} is not divisible by heads {heads}");
        }
        let d_k = d_model / heads;
        let proj = |name: &str| linear(&vb.pp(name), d_model, d_model, Some(BiasInit::Zero));
        Ok(Self { fc_q: proj("fc_q")?, fc_k: proj("fc_k")?, fc_v: proj("fc_v")?, fc_o: proj("fc_o")?, heads, d_k })
    }

    /// `[N, L, d_model]` → `[N, heads, L, d_k]`.
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (n, l, _) = x.dims3()?;
        x.reshape((n, l, self.heads, self.d_k))?.transpose(1, 2)?.contiguous()
    }

    /// Projected, head-split queries `[N, heads, Lq, d_k]`.
    pub fn project_q(&self, queries: &Tensor) -> Result<Tensor> {
        self.split_heads(&self.fc_q.forward(queries)?)
    }

    /// Projected, head-split keys and values `[N, heads, Lk, d_k]` each. Row-wise, so
    /// projecting a prefix once and appending new rows equals re-projecting everything.
    pub fn project_kv(&self, keys: &Tensor, values: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((self.split_heads(&self.fc_k.forward(keys)?)?, self.split_heads(&self.fc_v.forward(values)?)?))
    }

    /// softmax(q kᵀ/√d_k + bias) v, heads concatenated, through `fc_o`: `[N, Lq, d_model]`.
    /// `bias` (−∞ for masked keys) broadcasts to `[N, heads, Lq, Lk]`.
    pub fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (n, _, lq, _) = q.dims4()?;
        let scores = (q.matmul(&k.transpose(2, 3)?)? / (self.d_k as f64).sqrt())?;
        let weights = softmax_last(&scores.broadcast_add(bias)?)?;
        let out = weights.matmul(v)?.transpose(1, 2)?.reshape((n, lq, self.heads * self.d_k))?;
        self.fc_o.forward(&out)
    }
}

/// Attention sublayer `LN(Q + Dropout(MHA(Q, K, V)))` (M2's `MultiHeadAttention`).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    pub attention: ScaledDotProductAttention,
    pub(crate) layer_norm: LayerNorm,
}

impl MultiHeadAttention {
    /// `vb` at `…mhatt`, `…self_att` or `…enc_att`.
    pub fn new(vb: &VarBuilder, d_model: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            attention: ScaledDotProductAttention::new(&vb.pp("attention"), d_model, heads)?,
            layer_norm: LayerNorm::new(&vb.pp("layer_norm"), d_model)?,
        })
    }

    /// Full sublayer from raw keys/values.
    pub fn forward(&self, queries: &Tensor, keys: &Tensor, values: &Tensor, bias: &Tensor, train: bool) -> Result<Tensor> {
        let (k, v) = self.attention.project_kv(keys, values)?;
        self.forward_projected(queries, &k, &v, bias, train)
    }

    /// Full sublayer with keys/values already projected by [`ScaledDotProductAttention::project_kv`].
    pub fn forward_projected(&self, queries: &Tensor, k: &Tensor, v: &Tensor, bias: &Tensor, train: bool) -> Result<Tensor> {
        let q = self.attention.project_q(queries)?;
        let att = dropout(&self.attention.attend(&q, k, v, bias)?, train)?;
        self.layer_norm.forward(&(queries + att)?)
    }

    /// The same sublayer applied to several key/value sets (the meshed decoder's one shared
    /// `enc_att` over every encoder level); the queries are projected once.
    pub fn forward_levels(&self, queries: &Tensor, kvs: &[(Tensor, Tensor)], bias: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let q = self.attention.project_q(queries)?;
        kvs.iter()
            .map(|(k, v)| {
                let att = dropout(&self.attention.attend(&q, k, v, bias)?, train)?;
                self.layer_norm.forward(&(queries + att)?)
            })
            .collect()
    }
}
