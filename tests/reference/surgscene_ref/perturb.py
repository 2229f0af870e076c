"""Make seeded weights exercise every parameter, and keep the committed files compressible.

* `batchnorm_stats`: calibrate BN running stats on sample inputs (cumulative average over one
  train-mode pass), then perturb them and the affine parameters, so BN folding is actually
  tested. Without the calibration, made-up statistics make the activations explode or vanish
  through the 20 BN layers.
* `zero_init_params`: LayerNorm weights start at 1 and attention/gate biases at 0 in the
  reference init; a loader that ignored them would still pass. Perturb them slightly.
* `round_to_bf16_grid`: round every float weight except the CBS kernels to the nearest
  bfloat16-representable float32 value. The tensors stay float32 and all arithmetic is still
  float32; only the two low mantissa bytes become zero, which roughly halves the size git
  stores (zlib) for the committed fixtures.
"""
import torch
from torch import nn


@torch.no_grad()
def calibrate_batchnorm(model: nn.Module, batches):
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    for x in batches:
        model(x)
    for m in bns:
        m.momentum = 0.1
    model.eval()


@torch.no_grad()
def batchnorm_stats(model: nn.Module, gen: torch.Generator, batches_tracked: int = 4321):
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            c = m.num_features
            std = m.running_var.sqrt()
            m.running_mean.add_(0.2 * std * torch.randn(c, generator=gen))
            m.running_var.mul_(0.6 + 0.8 * torch.rand(c, generator=gen))
            m.weight.copy_(0.6 + 0.8 * torch.rand(c, generator=gen))
            m.bias.copy_(0.1 * torch.randn(c, generator=gen))
            m.num_batches_tracked.fill_(batches_tracked)


@torch.no_grad()
def zero_init_params(model: nn.Module, gen: torch.Generator):
    for m in model.modules():
        if isinstance(m, nn.LayerNorm):
            m.weight.copy_(0.8 + 0.4 * torch.rand(m.weight.shape, generator=gen))
            m.bias.copy_(0.05 * torch.randn(m.bias.shape, generator=gen))
        elif isinstance(m, nn.Linear) and m.bias is not None and bool((m.bias == 0).all()):
            m.bias.copy_(0.02 * torch.randn(m.bias.shape, generator=gen))


def _bf16_grid(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.bfloat16).to(torch.float32)


@torch.no_grad()
def round_to_bf16_grid(model: nn.Module):
    for name, p in list(model.named_parameters()) + list(model.named_buffers()):
        if p.dtype == torch.float32 and not name.split(".")[-2].startswith("kernel"):
            p.copy_(_bf16_grid(p))
