//! The training losses of the paper's code (SPEC §3.3, §3.4, §4.7, §5.4, §5.5, §7.4).

use candle_core::{DType, Result, Tensor, D};

/// Supervised contrastive loss (Khosla et al.), contrast mode "all", τ = base τ (SPEC §3.3).
/// `z [M, D]` L2-normalised projections of every view, `labels` one per row. For each
/// anchor i: positives P(i) = {p ≠ i : y_p = y_i}, denominator over all a ≠ i; the loss is
/// the mean over anchors of −mean_{p∈P(i)} log softmax. Anchors without positives add 0
/// (cannot happen with two views, which always pair up).
pub fn supcon(z: &Tensor, labels: &[usize], tau: f64) -> Result<Tensor> {
    let m = z.dim(0)?;
    let dev = z.device();
    let logits = (z.matmul(&z.t()?)? / tau)?;
    // Max-subtract for stability (does not change the loss).
    let logits = logits.broadcast_sub(&logits.max_keepdim(1)?.detach())?;
    let mut not_self = vec![1f32; m * m];
    let mut pos = vec![0f32; m * m];
    for i in 0..m {
        not_self[i * m + i] = 0.0;
        for j in 0..m {
            if i != j && labels[i] == labels[j] {
                pos[i * m + j] = 1.0;
            }
        }
    }
    let not_self = Tensor::from_vec(not_self, (m, m), dev)?;
    let pos = Tensor::from_vec(pos, (m, m), dev)?;
    let exp = logits.exp()?.mul(&not_self)?;
    let log_prob = logits.broadcast_sub(&exp.sum_keepdim(1)?.log()?)?;
    let npos = pos.sum(1)?;
    let npos_safe = npos.maximum(1.0)?;
    let mean_log_prob_pos = log_prob.mul(&pos)?.sum(1)?.div(&npos_safe)?;
    mean_log_prob_pos.neg()?.mean_all()
}

/// The incremental distillation term (SPEC §3.4): SupCon between the old model's and the new
/// model's projections of the same view, averaged over the two views.
pub fn incremental_distillation(new_v1: &Tensor, new_v2: &Tensor, old_v1: &Tensor, old_v2: &Tensor, labels: &[usize], tau: f64) -> Result<Tensor> {
    let l2: Vec<usize> = labels.iter().chain(labels.iter()).copied().collect();
    let a = supcon(&Tensor::cat(&[&old_v1.detach(), new_v1], 0)?, &l2, tau)?;
    let b = supcon(&Tensor::cat(&[&old_v2.detach(), new_v2], 0)?, &l2, tau)?;
    (a + b)? * 0.5
}

/// Caption cross-entropy with label smoothing ε spread over all V classes (SPEC §4.7).
/// `logits [B, L, V]` from teacher forcing on `tokens [B, L]`; targets are tokens 1..L−1,
/// predictions positions 0..L−2; positions whose target is `<pad>` are dropped.
pub fn caption_ce(logits: &Tensor, tokens: &Tensor, pad: u32, epsilon: f64) -> Result<Tensor> {
    let (b, l, v) = logits.dims3()?;
    let pred = logits.narrow(1, 0, l - 1)?.reshape((b * (l - 1), v))?;
    let tgt = tokens.narrow(1, 1, l - 1)?.flatten_all()?.to_vec1::<u32>()?;
    let keep: Vec<u32> = tgt.iter().enumerate().filter(|(_, &t)| t != pad).map(|(i, _)| i as u32).collect();
    if keep.is_empty() {
        return Tensor::zeros((), DType::F32, logits.device());
    }
    let idx = Tensor::new(keep.as_slice(), logits.device())?;
    let pred = pred.index_select(&idx, 0)?;
    let tgt_kept: Vec<u32> = keep.iter().map(|&i| tgt[i as usize]).collect();
    let tgt = Tensor::new(tgt_kept.as_slice(), logits.device())?;
    let logp = candle_nn::ops::log_softmax(&pred, D::Minus1)?;
    let nll = logp.gather(&tgt.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?;
    if epsilon == 0.0 {
        return nll.mean_all();
    }
    // q = (1−ε)·onehot + ε/V  ⇒  loss = (1−ε)·nll + ε·mean_v(−log p_v)
    let smooth = logp.neg()?.mean(D::Minus1)?;
    ((nll * (1.0 - epsilon))? + (smooth * epsilon)?)?.mean_all()
}

/// `MultiLabelSoftMarginLoss` against one-hot labels (SPEC §5.4): per edge
/// −(1/C)Σ_c [y_c log σ(x_c) + (1−y_c) log(1−σ(x_c))], mean over edges.
pub fn multilabel_soft_margin(logits: &Tensor, labels: &[usize]) -> Result<Tensor> {
    let (e, c) = logits.dims2()?;
    let mut y = vec![0f32; e * c];
    for (i, &l) in labels.iter().enumerate() {
        y[i * c + l] = 1.0;
    }
    let y = Tensor::from_vec(y, (e, c), logits.device())?;
    // log σ(x) = −softplus(−x), log(1−σ(x)) = −softplus(x)
    let log_sig = softplus(&logits.neg()?)?.neg()?;
    let log_one_minus = softplus(logits)?.neg()?;
    let per = (y.mul(&log_sig)? + (1.0 - &y)?.mul(&log_one_minus)?)?;
    per.mean(1)?.neg()?.mean_all()
}

/// Numerically stable softplus log(1 + eˣ) = max(x, 0) + log(1 + e^−|x|).
fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The KD term as the authors' code computes it (SPEC §7.4, PyTorch ≤ 1.10 `kl_div` on raw
/// logits): elementwise t·(log t − s) where t > 0, else 0; mean over all elements.
pub fn kd_legacy(student: &Tensor, teacher: &Tensor) -> Result<Tensor> {
    let t = teacher.detach();
    let positive = t.gt(0.0)?.to_dtype(student.dtype())?;
    // log of a clamped teacher (the masked positions contribute 0 anyway).
    let log_t = t.maximum(1e-30)?.log()?;
    let el = t.mul(&(log_t - student)?)?.mul(&positive)?;
    el.mean_all()
}

/// The correct KD term behind `--kd-loss kl` (SPEC §9.14): KL(softmax(t) ‖ softmax(s)) over
/// the last axis, T = 1, mean over the other axes.
pub fn kd_kl(student: &Tensor, teacher: &Tensor) -> Result<Tensor> {
    let lt = candle_nn::ops::log_softmax(&teacher.detach(), D::Minus1)?;
    let ls = candle_nn::ops::log_softmax(student, D::Minus1)?;
    lt.exp()?.mul(&(lt - ls)?)?.sum(D::Minus1)?.mean_all()
}

/// The graph's D2 distillation (SPEC §5.5): BCE(softmax(student), softmax(teacher)), mean.
pub fn bce_softmax(student: &Tensor, teacher: &Tensor) -> Result<Tensor> {
    let p = candle_nn::ops::softmax(student, D::Minus1)?.clamp(1e-12, 1.0 - 1e-7)?;
    let q = candle_nn::ops::softmax(&teacher.detach(), D::Minus1)?;
    let l = (q.mul(&p.log()?)? + (1.0 - &q)?.mul(&(1.0 - &p)?.log()?)?)?;
    l.neg()?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t2(v: &[f32], r: usize, c: usize) -> Tensor {
        Tensor::from_vec(v.to_vec(), (r, c), &Device::Cpu).unwrap()
    }

    fn scalar(t: Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn supcon_matches_hand_computation() {
        // Three unit vectors, labels [0, 0, 1], τ = 0.5.
        let s = 0.5f64.sqrt();
        let z = t2(&[1.0, 0.0, s as f32, s as f32, 0.0, 1.0], 3, 2);
        let tau = 0.5;
        let dot = |a: [f64; 2], b: [f64; 2]| (a[0] * b[0] + a[1] * b[1]) / tau;
        let v = [[1.0, 0.0], [s, s], [0.0, 1.0]];
        let lab = [0usize, 0, 1];
        let mut total = 0.0;
        for i in 0..3 {
            let denom: f64 = (0..3).filter(|&a| a != i).map(|a| dot(v[i], v[a]).exp()).sum();
            let pos: Vec<usize> = (0..3).filter(|&p| p != i && lab[p] == lab[i]).collect();
            if pos.is_empty() {
                continue;
            }
            let l: f64 = pos.iter().map(|&p| -(dot(v[i], v[p]).exp() / denom).ln()).sum::<f64>() / pos.len() as f64;
            total += l;
        }
        let expected = total / 3.0;
        let got = scalar(supcon(&z, &lab, tau).unwrap());
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    }

    #[test]
    fn multilabel_soft_margin_matches_formula() {
        let x = t2(&[0.5, -1.0, 2.0], 1, 3);
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        // label 1: y = [0, 1, 0]
        let got = scalar(multilabel_soft_margin(&x, &[1]).unwrap());
        let expected = -((1.0 - sig(0.5)).ln() + sig(-1.0).ln() + (1.0 - sig(2.0)).ln()) / 3.0;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
    }

    #[test]
    fn caption_ce_drops_pad_targets_and_smooths() {
        // B=1, L=3, V=4, tokens [bos=2, w=3, pad=1]: only position 0 → target 3 counts.
        let logits = Tensor::from_vec(vec![0.0f32, 1.0, 2.0, 3.0, 5.0, 5.0, 5.0, 5.0, 9.0, 0.0, 0.0, 0.0], (1, 3, 4), &Device::Cpu).unwrap();
        let tokens = Tensor::new(&[[2u32, 3, 1]], &Device::Cpu).unwrap();
        let lse = (0f64.exp() + 1f64.exp() + 2f64.exp() + 3f64.exp()).ln();
        let nll = lse - 3.0;
        let got = scalar(caption_ce(&logits, &tokens, 1, 0.0).unwrap());
        assert!((got - nll).abs() < 1e-5);
        let eps = 0.1;
        let smooth = (0..4).map(|v| lse - v as f64).sum::<f64>() / 4.0;
        let got = scalar(caption_ce(&logits, &tokens, 1, eps).unwrap());
        assert!((got - ((1.0 - eps) * nll + eps * smooth)).abs() < 1e-5);
    }

    #[test]
    fn kd_terms() {
        let s = t2(&[0.5, -0.2], 1, 2);
        let t = t2(&[0.3, -0.1], 1, 2);
        // legacy: only the positive teacher element counts: 0.3·(ln 0.3 − 0.5), mean over 2.
        let got = scalar(kd_legacy(&s, &t).unwrap());
        let expected = 0.3 * (0.3f64.ln() - 0.5) / 2.0;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
        let kl_same = scalar(kd_kl(&t, &t).unwrap());
        assert!(kl_same.abs() < 1e-7);
        assert!(scalar(kd_kl(&s, &t).unwrap()) > 0.0);
        let b = scalar(bce_softmax(&t, &t).unwrap());
        assert!(b > 0.0);
    }
}
