//! Convolution → (optional CBS depthwise kernel) → BatchNorm, the unit both ResNets are made
//! of, with BatchNorm folded into the preceding linear op for inference.
//!
//! With CBS the kernel sits *between* the conv and its BN (SPEC §1.1), so BN is folded into
//! the depthwise kernel (per-channel scale) plus a bias; without CBS into the conv itself.
//! The unfused path stays for training (batch statistics) and for the test that proves the
//! two agree.

use candle_core::{ModuleT, Result, Tensor, D};
use candle_nn::{BatchNorm, BatchNormConfig, VarBuilder};

/// Apply a depthwise 3×3 kernel `[C, 1, 3, 3]` (zero padding 1, stride 1) to `x [B, C, H, W]`.
/// Written as nine shifted multiply-adds: candle's grouped conv would run C separate convs.
pub fn depthwise3x3(x: &Tensor, kernel: &Tensor) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let xp = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let k = kernel.reshape((c, 9))?;
    let mut acc: Option<Tensor> = None;
    for dy in 0..3 {
        let rows = xp.narrow(2, dy, h)?;
        for dx in 0..3 {
            let tap = k.narrow(1, dy * 3 + dx, 1)?.reshape((1, c, 1, 1))?;
            let term = rows.narrow(3, dx, w)?.broadcast_mul(&tap)?;
            acc = Some(match acc {
                None => term,
                Some(a) => (a + term)?,
            });
        }
    }
    Ok(acc.expect("nine taps"))
}

/// Inference weights with BN folded in.
#[derive(Clone)]
struct Folded {
    /// Conv weight (scaled by BN when there is no CBS kernel).
    conv: Tensor,
    /// CBS kernel scaled by BN, when there is one.
    cbs: Option<Tensor>,
    /// Per-channel bias `[1, C, 1, 1]`.
    bias: Tensor,
}

#[derive(Clone)]
pub struct ConvBn {
    conv: Tensor,
    stride: usize,
    padding: usize,
    cbs: Option<Tensor>,
    bn: BatchNorm,
    bn_eps: f64,
    /// BN affine weight and bias (the running statistics live inside `bn`, which updates them
    /// in training).
    bn_affine: [Tensor; 2],
    folded: Option<Folded>,
}

pub struct ConvSpec {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvBn {
    /// `conv_vb` holds `weight` [cout, cin, k, k]; `bn_vb` the BN (`weight`, `bias`,
    /// `running_mean`, `running_var`); `cbs_vb`, when given, a `weight` [cout, 1, 3, 3].
    pub fn new(spec: ConvSpec, conv_vb: VarBuilder, cbs_vb: Option<VarBuilder>, bn_vb: VarBuilder) -> Result<Self> {
        let init = candle_nn::init::Init::Kaiming {
            dist: candle_nn::init::NormalOrUniform::Normal,
            fan: candle_nn::init::FanInOut::FanIn,
            non_linearity: candle_nn::init::NonLinearity::ReLU,
        };
        let conv = conv_vb.get_with_hints((spec.cout, spec.cin, spec.k, spec.k), "weight", init)?;
        let cbs = match cbs_vb {
            Some(vb) => Some(vb.get_with_hints((spec.cout, 1, 3, 3), "weight", unset_kernel_init())?),
            None => None,
        };
        let cfg = BatchNormConfig { eps: 1e-5, remove_mean: true, affine: true, momentum: 0.1 };
        let bn = candle_nn::batch_norm(spec.cout, cfg, bn_vb.clone())?;
        let bn_affine = [bn_vb.get(spec.cout, "weight")?, bn_vb.get(spec.cout, "bias")?];
        Ok(Self { conv, stride: spec.stride, padding: spec.padding, cbs, bn, bn_eps: 1e-5, bn_affine, folded: None })
    }

    /// Fold BN (running statistics) into the conv / CBS kernel. Call after loading weights;
    /// afterwards eval-mode forwards use the folded path.
    pub fn fold(&mut self) -> Result<()> {
        let [gamma, beta] = &self.bn_affine;
        let (mean, var) = (self.bn.running_mean(), self.bn.running_var());
        let scale = gamma.broadcast_div(&(var + self.bn_eps)?.sqrt()?)?;
        let bias = (beta - mean.mul(&scale)?)?;
        let c = scale.dim(0)?;
        let s4 = scale.reshape((c, 1, 1, 1))?;
        let (conv, cbs) = match &self.cbs {
            Some(k) => (self.conv.detach(), Some(k.broadcast_mul(&s4)?.detach())),
            None => (self.conv.broadcast_mul(&s4)?.detach(), None),
        };
        self.folded = Some(Folded { conv, cbs, bias: bias.reshape((1, c, 1, 1))?.detach() });
        Ok(())
    }

    /// Drop the folded weights (e.g. before training).
    pub fn unfold(&mut self) {
        self.folded = None;
    }

    /// Replace the CBS kernel (curriculum: rebuilt from σ at epoch boundaries).
    pub fn set_cbs_kernel(&mut self, kernel: Tensor) {
        if self.cbs.is_some() {
            self.cbs = Some(kernel);
            self.folded = None;
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            if let Some(f) = &self.folded {
                let y = x.conv2d(&f.conv, self.padding, self.stride, 1, 1)?;
                let y = match &f.cbs {
                    Some(k) => depthwise3x3(&y, k)?,
                    None => y,
                };
                return y.broadcast_add(&f.bias);
            }
        }
        // Training: im2col + matmul (fast backward). Eval without folding: candle's conv2d.
        let y = if train {
            super::im2col::conv2d(x, &self.conv, self.padding, self.stride)?
        } else {
            x.conv2d(&self.conv, self.padding, self.stride, 1, 1)?
        };
        let y = match &self.cbs {
            Some(k) => depthwise3x3(&y, k)?,
            None => y,
        };
        self.bn.forward_t(&y, train)
    }
}

/// A freshly created CBS kernel is all zeros until `surgscene init` or the curriculum writes
/// the σ-built kernel into it (loaded weights always carry their kernels, SPEC §2.3).
fn unset_kernel_init() -> candle_nn::init::Init {
    candle_nn::init::Init::Const(0.0)
}

impl ConvBn {
    /// The running statistics (mean, var), updated by training forwards.
    pub fn running_stats(&self) -> (Tensor, Tensor) {
        (self.bn.running_mean().clone(), self.bn.running_var().clone())
    }
}

/// Global average pool `[B, C, H, W]` → `[B, C]`.
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    x.mean(D::Minus1)?.mean(D::Minus1)
}

/// The folded inference weights of one unit, for the fast kernels to repack.
pub struct FoldedWeights<'a> {
    /// `[Cout, Cin, k, k]`, BN scale included unless there is a CBS kernel.
    pub conv: &'a Tensor,
    /// `[Cout, 1, 3, 3]` CBS kernel with the BN scale in it.
    pub cbs: Option<&'a Tensor>,
    /// `[Cout]`.
    pub bias: Tensor,
    pub stride: usize,
    pub padding: usize,
}

impl ConvBn {
    /// The folded weights, once `fold` has run (None before, or after a change that unfolded).
    pub fn folded_weights(&self) -> Result<Option<FoldedWeights<'_>>> {
        let Some(f) = &self.folded else { return Ok(None) };
        Ok(Some(FoldedWeights { conv: &f.conv, cbs: f.cbs.as_ref(), bias: f.bias.flatten_all()?, stride: self.stride, padding: self.padding }))
    }

    pub fn out_channels(&self) -> usize {
        self.conv.dims()[0]
    }
}
