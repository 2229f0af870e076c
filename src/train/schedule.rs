//! Schedules of the reference training code: the CBS σ decay (SPEC §2.2), the caption
//! LambdaLR (§4.8) and the CICL step decay (§3.4).

/// CBS σ at the start of epoch `e`: σ₀·factor^⌊e/interval⌋ (decay when e > 0 and
/// e % interval == 0, cumulative). `offset_epochs` carries σ across stages that do not reset
/// (the extractor's incremental periods).
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct CbsSchedule {
    pub sigma0: f64,
    pub factor: f64,
    pub interval: usize,
}

impl CbsSchedule {
    /// Extractor: ×0.9 every 5 epochs.
    pub const EXTRACTOR: CbsSchedule = CbsSchedule { sigma0: 1.0, factor: 0.9, interval: 5 };
    /// Graph: ×0.985 every 4 epochs, reset at every stage.
    pub const GRAPH: CbsSchedule = CbsSchedule { sigma0: 1.0, factor: 0.985, interval: 4 };
    /// Caption STL: ×0.985 every 2 epochs.
    pub const CAPTION: CbsSchedule = CbsSchedule { sigma0: 1.0, factor: 0.985, interval: 2 };
    /// Caption and graph in MTL-KD: ×0.985 every 4 epochs.
    pub const KD: CbsSchedule = CbsSchedule { sigma0: 1.0, factor: 0.985, interval: 4 };

    pub fn sigma(&self, epoch: usize) -> f64 {
        self.sigma0 * self.factor.powi((epoch / self.interval.max(1)) as i32)
    }
}

/// The caption LambdaLR: λ(s) = 512^−0.5 · min((s+1)^−0.5, (s+1)·10000^−1.5), times the base
/// lr of 1 (SPEC §4.8). The scheduler count `s` is advanced once at every epoch start and
/// after every iteration, as the reference does.
pub fn caption_lr(step: usize) -> f64 {
    let s = (step + 1) as f64;
    512f64.powf(-0.5) * s.powf(-0.5).min(s * 10000f64.powf(-1.5))
}

/// CICL learning rate at epoch e: base·0.8^⌊e/3⌋.
pub fn cicl_lr(base: f64, epoch: usize) -> f64 {
    base * 0.8f64.powi((epoch / 3) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigma_schedules_match_spec() {
        // SPEC §2.2: extractor after 30 epochs 0.9^5 … graph D1 index 229 → 0.985^57.
        assert!((CbsSchedule::EXTRACTOR.sigma(29) - 0.9f64.powi(5)).abs() < 1e-12);
        assert!((CbsSchedule::GRAPH.sigma(229) - 0.985f64.powi(57)).abs() < 1e-12);
        assert!((CbsSchedule::GRAPH.sigma(249) - 0.985f64.powi(62)).abs() < 1e-12);
        assert_eq!(CbsSchedule::CAPTION.sigma(0), 1.0);
        assert!((CbsSchedule::CAPTION.sigma(49) - 0.985f64.powi(24)).abs() < 1e-12);
    }

    #[test]
    fn caption_lr_is_in_warmup() {
        // lr at scheduler count k = 4.419e-8·(k+1) during the (never finished) warm-up.
        assert!((caption_lr(0) - 4.419417e-8).abs() < 1e-12);
        assert!((caption_lr(99) / caption_lr(0) - 100.0).abs() < 1e-9);
    }

    #[test]
    fn cicl_lr_steps() {
        assert_eq!(cicl_lr(1e-3, 2), 1e-3);
        assert!((cicl_lr(1e-3, 3) - 8e-4).abs() < 1e-15);
        assert!((cicl_lr(1e-3, 29) - 1e-3 * 0.8f64.powi(9)).abs() < 1e-15);
    }
}
