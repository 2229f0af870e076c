"""Our frame variant: torchvision-layout ResNet18 trunk over the whole frame, then RoIAlign
per box, averaged over the bins (config variant "frame").

Module names follow torchvision's resnet18 (`conv1` 7x7/2, `bn1`, maxpool, `layer{L}.{b}.
{conv1,bn1,conv2,bn2}`, `layer{L}.0.downsample.{0,1}`); there is no avgpool and no fc, the
trunk returns the stride-32 feature map. Written from the layout, not copied.
`roi_align` is our own implementation of torchvision.ops.roi_align(aligned=True) in plain
torch ops (so autograd gives its gradient); make_fixtures.py checks it against torchvision.
"""
import torch
import torch.nn.functional as F
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, in_planes: int, planes: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        idt = x if self.downsample is None else self.downsample(x)
        return F.relu(h + idt)


class FrameResNet18(nn.Module):
    """forward(x [B,3,H,W] in [0,1]) -> feature map [B, 8·base_width, H/32, W/32]."""

    def __init__(self, base_width: int = 64):
        super().__init__()
        w = base_width
        self.conv1 = nn.Conv2d(3, w, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        in_planes = w
        for i, planes in enumerate([w, 2 * w, 4 * w, 8 * w]):
            stride = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(BasicBlock(in_planes, planes, stride),
                                                          BasicBlock(planes, planes, 1)))
            in_planes = planes
        self.feature_dim = 8 * w
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        h = F.max_pool2d(h, kernel_size=3, stride=2, padding=1)
        return self.layer4(self.layer3(self.layer2(self.layer1(h))))


def _bilinear(fmap: torch.Tensor, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Sample fmap [C,H,W] at float points y, x (same shape S) -> [C, *S], torchvision's rules:
    0 outside [-1, H] x [-1, W]; coordinates clamped to 0 below; the last row/column is
    replicated instead of interpolating past it."""
    C, H, W = fmap.shape
    valid = (y >= -1.0) & (y <= H) & (x >= -1.0) & (x <= W)
    y = y.clamp(min=0.0)
    x = x.clamp(min=0.0)
    y_low = y.floor().long()
    x_low = x.floor().long()
    y_edge = y_low >= H - 1
    x_edge = x_low >= W - 1
    y_low = torch.where(y_edge, torch.full_like(y_low, H - 1), y_low)
    x_low = torch.where(x_edge, torch.full_like(x_low, W - 1), x_low)
    y = torch.where(y_edge, y_low.to(y.dtype), y)
    x = torch.where(x_edge, x_low.to(x.dtype), x)
    y_high = torch.where(y_edge, y_low, y_low + 1)
    x_high = torch.where(x_edge, x_low, x_low + 1)
    ly = y - y_low.to(y.dtype)
    lx = x - x_low.to(x.dtype)
    hy = 1.0 - ly
    hx = 1.0 - lx
    flat = fmap.reshape(C, H * W)

    def at(yy, xx):
        return flat[:, (yy * W + xx).reshape(-1)].reshape(C, *yy.shape)

    v = (hy * hx) * at(y_low, x_low) + (hy * lx) * at(y_low, x_high) \
        + (ly * hx) * at(y_high, x_low) + (ly * lx) * at(y_high, x_high)
    return v * valid.to(v.dtype)


def roi_align(fmap: torch.Tensor, boxes: torch.Tensor, output_size: int, spatial_scale: float,
              sampling_ratio: int) -> torch.Tensor:
    """RoIAlign, aligned=True, over image 0 of fmap [1,C,H,W]; boxes [N,4] (x1,y1,x2,y2) in input
    pixels -> [N, C, output_size, output_size]. Each bin averages sampling_ratio² samples."""
    assert fmap.shape[0] == 1 and sampling_ratio > 0
    f = fmap[0]
    out = []
    g = sampling_ratio
    for b in boxes:
        x1, y1, x2, y2 = (b * spatial_scale - 0.5).unbind()
        bin_w = (x2 - x1) / output_size
        bin_h = (y2 - y1) / output_size
        p = torch.arange(output_size, dtype=fmap.dtype)
        s = (torch.arange(g, dtype=fmap.dtype) + 0.5) / g
        ys = y1 + (p[:, None] + s[None, :]) * bin_h  # [P, g]
        xs = x1 + (p[:, None] + s[None, :]) * bin_w
        yy = ys[:, :, None, None].expand(output_size, g, output_size, g)
        xx = xs[None, None, :, :].expand(output_size, g, output_size, g)
        v = _bilinear(f, yy, xx)  # [C, P, g, P, g]
        out.append(v.mean(dim=(2, 4)))
    return torch.stack(out)


def inclusive_boxes_to_input(boxes, frame_w: int, frame_h: int, in_w: int, in_h: int) -> torch.Tensor:
    """Inclusive integer box -> continuous coordinates of the resized frame:
    (x1·sx, y1·sy, (x2+1)·sx, (y2+1)·sy), sx = in_w/frame_w, sy = in_h/frame_h."""
    b = torch.as_tensor(boxes, dtype=torch.float64)
    sx = in_w / frame_w
    sy = in_h / frame_h
    return torch.stack([b[:, 0] * sx, b[:, 1] * sy, (b[:, 2] + 1) * sx, (b[:, 3] + 1) * sy], 1).to(torch.float32)
