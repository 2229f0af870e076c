"""The paper's feature extractor: CIFAR-style ResNet18 with CBS kernels (SPEC §1.1, §1.2, §1.5).

Module names reproduce the authors' state_dict keys: `conv1`, `kernel1`, `bn1`, `layer{L}.{b}.
{conv1,kernel1,bn1,conv2,kernel2,bn2}`, `layer{L}.0.shortcut.{0,1}`. `base_width` (64 in the
paper) sets the channels of layer1; layers 2–4 double it, so the feature dim is 8·base_width.
"""
import torch
import torch.nn.functional as F
from torch import nn

from . import cbs


class BasicBlock(nn.Module):
    def __init__(self, in_planes: int, planes: int, stride: int, use_cbs: bool):
        super().__init__()
        self.use_cbs = use_cbs
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.shortcut = nn.Sequential()
        if stride != 1 or in_planes != planes:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_planes, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )
        if use_cbs:
            # registered sub-modules, hence state_dict entries (SPEC §1.1)
            self.kernel1 = cbs.depthwise_conv2d(planes)
            self.kernel2 = cbs.depthwise_conv2d(planes)

    def forward(self, x):
        h = self.conv1(x)
        if self.use_cbs:
            h = self.kernel1(h)  # between the conv and its BN
        h = F.relu(self.bn1(h))
        h = self.conv2(h)
        if self.use_cbs:
            h = self.kernel2(h)
        h = self.bn2(h)
        return F.relu(h + self.shortcut(x))


class ResNetCBS(nn.Module):
    """forward(x [N,3,S,S] in [0,1]) -> pooled features [N, 8·base_width] (post-ReLU)."""

    def __init__(self, base_width: int = 64, use_cbs: bool = True):
        super().__init__()
        self.use_cbs = use_cbs
        w = base_width
        self.conv1 = nn.Conv2d(3, w, 3, stride=1, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        widths = [w, 2 * w, 4 * w, 8 * w]
        in_planes = w
        for i, planes in enumerate(widths):
            stride = 1 if i == 0 else 2
            blocks = nn.Sequential(
                BasicBlock(in_planes, planes, stride, use_cbs), BasicBlock(planes, planes, 1, use_cbs)
            )
            setattr(self, f"layer{i + 1}", blocks)
            in_planes = planes
        if use_cbs:
            self.kernel1 = cbs.depthwise_conv2d(w)
        self.feature_dim = 8 * w
        self.reset_parameters()

    def reset_parameters(self):
        """SPEC §1.1: kaiming-normal (fan_in, relu) convs, BN weight 1 / bias 0."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def set_sigma(self, sigma: float, k: int = 3):
        """Stem LoG, block Gaussians, as `get_new_kernels` builds them (SPEC §2.2)."""
        cbs.set_kernel(self.kernel1, cbs.log_2d(sigma, k))
        for name, m in self.named_modules():
            if isinstance(m, BasicBlock):
                cbs.set_kernel(m.kernel1, cbs.gaussian_2d(sigma, k))
                cbs.set_kernel(m.kernel2, cbs.gaussian_2d(sigma, k))

    def forward(self, x):
        h = self.conv1(x)
        if self.use_cbs:
            h = self.kernel1(h)
        h = F.relu(self.bn1(h))
        h = self.layer4(self.layer3(self.layer2(self.layer1(h))))
        return torch.flatten(F.adaptive_avg_pool2d(h, 1), 1)


class SupConHead(nn.Module):
    """`head` = Linear(F,F) -> ReLU -> Linear(F,feat_dim) (keys head.0, head.2); training only."""

    def __init__(self, feature_dim: int, feat_dim: int = 128):
        super().__init__()
        self.head = nn.Sequential(nn.Linear(feature_dim, feature_dim), nn.ReLU(inplace=True),
                                  nn.Linear(feature_dim, feat_dim))

    def forward(self, f):
        return F.normalize(self.head(f), dim=1)
