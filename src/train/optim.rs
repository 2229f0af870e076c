//! Optimisers with PyTorch semantics: SGD with momentum and L2 weight decay (CICL, SPEC
//! §3.4) and Adam (heads and MTL; candle's AdamW with zero decoupled decay is Adam).

use candle_core::{backprop::GradStore, Result, Tensor, Var};

/// `torch.optim.SGD(lr, momentum, weight_decay)`: g ← g + wd·w; b ← μ·b + g; w ← w − lr·b.
pub struct Sgd {
    vars: Vec<Var>,
    momentum: f64,
    weight_decay: f64,
    buffers: Vec<Option<Tensor>>,
    pub lr: f64,
}

impl Sgd {
    pub fn new(vars: Vec<Var>, lr: f64, momentum: f64, weight_decay: f64) -> Self {
        let n = vars.len();
        Self { vars, momentum, weight_decay, buffers: vec![None; n], lr }
    }

    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        for (var, buf) in self.vars.iter().zip(self.buffers.iter_mut()) {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let mut g = g.clone();
            if self.weight_decay != 0.0 {
                g = (g + (var.as_tensor() * self.weight_decay)?)?;
            }
            let b = match buf.take() {
                Some(b) if self.momentum != 0.0 => ((b * self.momentum)? + &g)?,
                _ => g,
            };
            var.set(&(var.as_tensor() - (&b * self.lr)?)?)?;
            *buf = Some(b);
        }
        Ok(())
    }
}

/// Adam with PyTorch defaults for the given betas/eps and no weight decay.
pub fn adam(vars: Vec<Var>, lr: f64, beta1: f64, beta2: f64, eps: f64) -> Result<candle_nn::AdamW> {
    use candle_nn::Optimizer;
    candle_nn::AdamW::new(vars, candle_nn::ParamsAdamW { lr, beta1, beta2, eps, weight_decay: 0.0 })
}

/// Either optimiser behind one interface for the training loop.
pub enum Opt {
    Adam(candle_nn::AdamW),
    Sgd(Sgd),
}

impl Opt {
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        use candle_nn::Optimizer;
        match self {
            Opt::Adam(a) => a.backward_step(loss),
            Opt::Sgd(s) => {
                let g = loss.backward()?;
                s.step(&g)
            }
        }
    }

    pub fn set_lr(&mut self, lr: f64) {
        use candle_nn::Optimizer;
        match self {
            Opt::Adam(a) => a.set_learning_rate(lr),
            Opt::Sgd(s) => s.lr = lr,
        }
    }
}
