//! Building blocks shared by the caption encoder and decoder: linear layers with the authors'
//! initialisation (so a model built on a `VarMap` starts like theirs), LayerNorm / softmax that
//! pick candle's fused kernels at inference and differentiable compositions while training, and
//! the position-wise feed-forward sublayer (SPEC §4.2–§4.4).

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// Dropout probability of every dropout in the caption model (SPEC §4.2).
pub const DROPOUT: f32 = 0.1;
/// LayerNorm epsilon (PyTorch default).
pub const LN_EPS: f64 = 1e-5;

/// Xavier-uniform, the authors' init for every ≥2-D parameter (`Transformer.init_weights`).
pub fn xavier(fan_in: usize, fan_out: usize) -> Init {
    let bound = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// Bias initialisation of a linear layer.
#[derive(Debug, Clone, Copy)]
pub enum BiasInit {
    /// Constant 0 (attention projections and the meshed gates).
    Zero,
    /// PyTorch's `nn.Linear` default U(-1/√fan_in, 1/√fan_in).
    TorchDefault,
}

/// `y = x Wᵀ + b` (PyTorch `nn.Linear`), weight `[out, in]` at `weight`, bias `[out]` at `bias`.
///
/// For fixed (loaded) weights a contiguous `Wᵀ` is kept: candle's CPU matmul re-packs a
/// transposed view of the whole weight on every call, which made a 5-row × 512 × 512 matmul
/// (one beam step's shape) 3–4× slower in isolation. Trainable weights (variables) are
/// transposed per call so optimizer updates are seen.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: LinearWeight,
    bias: Option<Tensor>,
}

#[derive(Debug, Clone)]
enum LinearWeight {
    /// A variable `[out, in]`, transposed at every call.
    Trainable(Tensor),
    /// A fixed weight kept only as contiguous `Wᵀ` `[in, out]`.
    Fixed(Tensor),
}

impl Linear {
    /// `Wᵀ` `[in, out]`, contiguous (a snapshot for the fast inference path).
    pub(crate) fn weight_t(&self) -> Result<Tensor> {
        match &self.weight {
            LinearWeight::Fixed(wt) => Ok(wt.clone()),
            LinearWeight::Trainable(w) => w.t()?.contiguous(),
        }
    }

    pub(crate) fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let weight = if weight.track_op() {
            LinearWeight::Trainable(weight)
        } else {
            LinearWeight::Fixed(weight.t()?.contiguous()?)
        };
        Ok(Self { weight, bias })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let Some((&d_in, lead)) = dims.split_last() else {
            candle_core::bail!("linear: scalar input");
        };
        let rows: usize = lead.iter().product();
        let x2 = x.contiguous()?.reshape((rows, d_in))?;
        let y = match &self.weight {
            LinearWeight::Fixed(wt) => x2.matmul(wt)?,
            LinearWeight::Trainable(w) => x2.matmul(&w.t()?)?,
        };
        let mut out_shape = lead.to_vec();
        out_shape.push(y.dim(1)?);
        let y = y.reshape(out_shape)?;
        match &self.bias {
            None => Ok(y),
            Some(b) => y.broadcast_add(b),
        }
    }
}

/// A [`Linear`] with the authors' initialisation when created on a `VarMap`.
pub fn linear(vb: &VarBuilder, d_in: usize, d_out: usize, bias: Option<BiasInit>) -> Result<Linear> {
    let weight = vb.get_with_hints((d_out, d_in), "weight", xavier(d_in, d_out))?;
    let bias = match bias {
        None => None,
        Some(BiasInit::Zero) => Some(vb.get_with_hints(d_out, "bias", Init::Const(0.0))?),
        Some(BiasInit::TorchDefault) => {
            let b = 1.0 / (d_in as f64).sqrt();
            Some(vb.get_with_hints(d_out, "bias", Init::Uniform { lo: -b, up: b })?)
        }
    };
    Linear::new(weight, bias)
}

/// Inverted dropout with p = 0.1, only when training.
pub fn dropout(x: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        candle_nn::ops::dropout(x, DROPOUT)
    } else {
        Ok(x.clone())
    }
}

/// Softmax over the last axis. candle's fused kernel has no backward pass, so the composed
/// version is used whenever gradients may flow through `x`.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// LayerNorm over the last axis with affine weight and bias (eps 1e-5).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(vb: &VarBuilder, d: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", Init::Const(0.0))?,
        })
    }

    /// `(weight, bias)`, each `[d]`.
    pub(crate) fn params(&self) -> (&Tensor, &Tensor) {
        (&self.weight, &self.bias)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The fused kernel has no backward pass; use it only when nothing needs gradients.
        if x.track_op() || self.weight.track_op() || self.bias.track_op() {
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, LN_EPS as f32)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, LN_EPS as f32)
        }
    }
}

/// `LN(x + Dropout(fc2(Dropout(ReLU(fc1 x)))))` (M2's `PositionWiseFeedForward`).
#[derive(Debug, Clone)]
pub struct PositionWiseFeedForward {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) layer_norm: LayerNorm,
}

impl PositionWiseFeedForward {
    /// `vb` at `…pwff`.
    pub fn new(vb: &VarBuilder, d_model: usize, d_ff: usize) -> Result<Self> {
        Ok(Self {
            fc1: linear(&vb.pp("fc1"), d_model, d_ff, Some(BiasInit::TorchDefault))?,
            fc2: linear(&vb.pp("fc2"), d_ff, d_model, Some(BiasInit::TorchDefault))?,
            layer_norm: LayerNorm::new(&vb.pp("layer_norm"), d_model)?,
        })
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = dropout(&self.fc1.forward(x)?.relu()?, train)?;
        let out = dropout(&self.fc2.forward(&h)?, train)?;
        self.layer_norm.forward(&(x + out)?)
    }
}
