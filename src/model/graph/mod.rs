//! The interaction head: VS-GAT adaptation `AGRNN` (SPEC §5). One round of graph attention
//! over a fully connected graph of the frame's boxes (visual + word-vector streams), then a
//! readout MLP on every instrument→tissue edge giving 13 interaction logits.
//!
//! Parameter paths are the authors' (`grnn1.gnn.apply_h_h_edge.edge_fc.layers.0.L0`, …).
//! The graph is complete, so the per-destination softmax over incoming edges is computed on
//! dense N×N matrices with the diagonal (self loops, absent in the reference) masked out.

pub mod spatial;

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

use crate::model::config::{GraphConfig, SpatialMode};

const DROPOUT: f32 = 0.3;

/// One `Linear → activation → Dropout(0.3)` layer of the authors' MLP blocks.
struct MlpLayer {
    linear: Linear,
    act: Act,
}

#[derive(Clone, Copy)]
enum Act {
    Relu,
    LeakyRelu,
    Identity,
}

impl MlpLayer {
    fn new(din: usize, dout: usize, act: Act, vb: VarBuilder) -> Result<Self> {
        Ok(Self { linear: linear_default_init(din, dout, vb)?, act })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.linear.forward(x)?;
        let y = match self.act {
            Act::Relu => y.relu()?,
            Act::LeakyRelu => candle_nn::ops::leaky_relu(&y, 0.2)?,
            Act::Identity => y,
        };
        if train {
            candle_nn::ops::dropout(&y, DROPOUT)
        } else {
            Ok(y)
        }
    }
}

/// PyTorch's default Linear init (kaiming-uniform a=√5 ⇒ U(±1/√fan_in) for weight and bias).
fn linear_default_init(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (din as f64).sqrt();
    let init = candle_nn::init::Init::Uniform { lo: -bound, up: bound };
    let w = vb.get_with_hints((dout, din), "weight", init)?;
    let b = vb.get_with_hints(dout, "bias", init)?;
    Ok(Linear::new(w, Some(b)))
}

pub struct GraphHead {
    edge_fc: MlpLayer,
    edge_fc_lang: MlpLayer,
    /// 1-D LoG kernel `[1, 1, 3]` over the concatenated edge input (SPEC §2.2, §9.7).
    kernel: Option<Tensor>,
    attn_fc: MlpLayer,
    attn_fc_lang: MlpLayer,
    node_fc: MlpLayer,
    node_fc_lang: MlpLayer,
    readout1: MlpLayer,
    readout2: MlpLayer,
    spatial: SpatialMode,
}

/// A frame's graph inputs.
pub struct GraphInput<'a> {
    /// Visual features `[N, F]`.
    pub visual: &'a Tensor,
    /// Word vectors `[N, word_dim]`.
    pub words: &'a Tensor,
    /// Inclusive pixel boxes.
    pub boxes: &'a [[i64; 4]],
    /// Node classes (0 = tissue).
    pub classes: &'a [usize],
    pub frame_wh: (u32, u32),
}

/// The readout edges of SPEC §5.1: for every tissue t (ascending), every non-tissue i
/// (ascending), the edge (i → t).
pub fn readout_edges(classes: &[usize]) -> Vec<(usize, usize)> {
    let mut v = vec![];
    for (t, &ct) in classes.iter().enumerate() {
        if ct != crate::labels::TISSUE {
            continue;
        }
        for (i, &ci) in classes.iter().enumerate() {
            if ci != crate::labels::TISSUE {
                v.push((i, t));
            }
        }
    }
    v
}

impl GraphHead {
    /// `vb` at prefix `scene_graph`; `f` is the visual feature width.
    pub fn new(cfg: &GraphConfig, f: usize, vb: VarBuilder) -> Result<Self> {
        let wd = cfg.word_dim;
        let gnn = vb.pp("grnn1.gnn");
        fn l0<'a>(vb: VarBuilder<'a>) -> VarBuilder<'a> {
            vb.pp("layers.0.L0")
        }
        let kernel = if cfg.cbs {
            Some(gnn.pp("apply_h_h_edge.kernel1").get_with_hints((1, 1, 3), "weight", candle_nn::init::Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            edge_fc: MlpLayer::new(2 * f + 16, f, Act::Relu, l0(gnn.pp("apply_h_h_edge.edge_fc")))?,
            edge_fc_lang: MlpLayer::new(2 * wd, f, Act::Relu, l0(gnn.pp("apply_h_h_edge.edge_fc_lang")))?,
            kernel,
            attn_fc: MlpLayer::new(f, 1, Act::LeakyRelu, l0(gnn.pp("apply_edge_attn1.attn_fc")))?,
            attn_fc_lang: MlpLayer::new(f, 1, Act::LeakyRelu, l0(gnn.pp("apply_edge_attn1.attn_fc_lang")))?,
            node_fc: MlpLayer::new(2 * f, f, Act::Relu, l0(gnn.pp("apply_h_node.node_fc")))?,
            node_fc_lang: MlpLayer::new(2 * wd, wd, Act::Relu, l0(gnn.pp("apply_h_node.node_fc_lang")))?,
            readout1: MlpLayer::new(2 * f + 2 * wd + 16, cfg.readout_hidden, Act::Relu, vb.pp("edge_readout.classifier.layers.0.L0"))?,
            readout2: MlpLayer::new(
                cfg.readout_hidden,
                cfg.num_interactions,
                Act::Identity,
                vb.pp("edge_readout.classifier.layers.1.L1"),
            )?,
            spatial: cfg.spatial,
        })
    }

    /// Replace the edge CBS kernel (curriculum).
    pub fn set_cbs_kernel(&mut self, kernel: Tensor) {
        if self.kernel.is_some() {
            self.kernel = Some(kernel);
        }
    }

    /// The dense spatial features `[N, N, 16]` (row i = source, col j = destination; the
    /// diagonal holds i = j features that are masked out of the attention).
    fn dense_spatial(&self, boxes: &[[i64; 4]], (w, h): (u32, u32), device: &Device) -> Result<Tensor> {
        let n = boxes.len();
        let mut v = Vec::with_capacity(n * n * 16);
        for bi in boxes {
            for bj in boxes {
                v.extend(spatial::pair_features(*bi, *bj, w, h, self.spatial));
            }
        }
        Tensor::from_vec(v, (n, n, 16), device)
    }

    /// The CBS 1-D kernel over the whole edge input (zero padding 1), SPEC §9.7.
    fn smooth(&self, x: &Tensor) -> Result<Tensor> {
        let Some(k) = &self.kernel else { return Ok(x.clone()) };
        let (e, len) = x.dims2()?;
        crate::model::cbs::depthwise_conv1d(&x.reshape((e, 1, len))?, k)?.reshape((e, len))
    }

    /// Edge logits `[E, 13]` for the readout edges of `readout_edges(classes)`, in that order.
    pub fn forward_t(&self, g: &GraphInput, train: bool) -> Result<Tensor> {
        let n = g.boxes.len();
        let dev = g.visual.device();
        let f = g.visual.dim(1)?;
        let v = g.visual;
        let w = g.words;
        let s = self.dense_spatial(g.boxes, g.frame_wh, dev)?; // [N(src), N(dst), 16]
        // Edge inputs u_ij = [v_i ; s_ij ; v_j] for all ordered pairs (dense).
        let vi = v.unsqueeze(1)?.broadcast_as((n, n, f))?;
        let vj = v.unsqueeze(0)?.broadcast_as((n, n, f))?;
        let u = Tensor::cat(&[&vi, &s, &vj], 2)?.reshape((n * n, 2 * f + 16))?;
        let e = self.edge_fc.forward_t(&self.smooth(&u)?, train)?; // [N*N, F]
        let wd = w.dim(1)?;
        let wi = w.unsqueeze(1)?.broadcast_as((n, n, wd))?;
        let wj = w.unsqueeze(0)?.broadcast_as((n, n, wd))?;
        let l = self.edge_fc_lang.forward_t(&Tensor::cat(&[&wi, &wj], 2)?.reshape((n * n, 2 * wd))?, train)?;
        let a = self.attn_fc.forward_t(&e, train)?.reshape((n, n))?; // [src, dst]
        let a_lang = self.attn_fc_lang.forward_t(&l, train)?.reshape((n, n))?;
        // Softmax over incoming edges of each destination j (over sources i ≠ j).
        let eye = Tensor::eye(n, DType::F32, dev)?;
        let mask = (eye * -1e30)?;
        let alpha = candle_nn::ops::softmax(&(a.t()? + &mask)?, D::Minus1)?; // [dst, src]
        let alpha_lang = candle_nn::ops::softmax(&(a_lang.t()? + &mask)?, D::Minus1)?;
        // z_j = Σ_i α_ji (v_i + e_ij);  z'_j = Σ_i α'_ji w_i
        let e_t = e.reshape((n, n, f))?.transpose(0, 1)?; // [dst, src, F]
        let z = (alpha.matmul(v)? + alpha.unsqueeze(2)?.broadcast_mul(&e_t)?.sum(1)?)?;
        let z_lang = alpha_lang.matmul(w)?;
        let v_new = self.node_fc.forward_t(&Tensor::cat(&[v, &z], 1)?, train)?;
        let w_new = self.node_fc_lang.forward_t(&Tensor::cat(&[w, &z_lang], 1)?, train)?;
        // Readout r = [ṽ_t ; w̃_t ; s_it ; w̃_i ; ṽ_i] per instrument→tissue edge.
        let edges = readout_edges(g.classes);
        if edges.is_empty() {
            return Tensor::zeros((0, self_num_classes(&self.readout2)), DType::F32, dev);
        }
        let src: Vec<u32> = edges.iter().map(|e| e.0 as u32).collect();
        let dst: Vec<u32> = edges.iter().map(|e| e.1 as u32).collect();
        let src = Tensor::new(src.as_slice(), dev)?;
        let dst = Tensor::new(dst.as_slice(), dev)?;
        let pair: Vec<u32> = edges.iter().map(|(i, t)| (i * n + t) as u32).collect();
        let s_it = s.reshape((n * n, 16))?.index_select(&Tensor::new(pair.as_slice(), dev)?, 0)?;
        let r = Tensor::cat(
            &[
                &v_new.index_select(&dst, 0)?,
                &w_new.index_select(&dst, 0)?,
                &s_it,
                &w_new.index_select(&src, 0)?,
                &v_new.index_select(&src, 0)?,
            ],
            1,
        )?;
        let h = self.readout1.forward_t(&r, train)?;
        self.readout2.forward_t(&h, train)
    }
}

fn self_num_classes(l: &MlpLayer) -> usize {
    l.linear.weight().dim(0).unwrap_or(13)
}
