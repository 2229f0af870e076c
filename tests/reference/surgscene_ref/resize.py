"""Box crop + resize exactly as the extractor pipeline does it (SPEC §1.3, §11.1).

`resize_linear` is OpenCV's uint8 INTER_LINEAR (the authors called cv2.resize); all
fixtures go through it. `resize_linear_formula` is the fixed-point arithmetic of SPEC §11.1
written out in numpy, kept to check that the spec text (which the Rust code follows)
gives OpenCV's bytes.
"""
import cv2
import numpy as np


def resize_linear(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """cv2.resize(img, (width, height), INTER_LINEAR) on a uint8 HxWx3 array."""
    assert img.dtype == np.uint8 and img.ndim == 3
    out = cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
    if out.ndim == 2:  # cv2 drops a trailing channel axis of size 1
        out = out[:, :, None]
    return out


def crop_inclusive(frame: np.ndarray, box) -> np.ndarray:
    """Rows ymin..ymax and columns xmin..xmax, both inclusive (SPEC §1.3)."""
    xmin, ymin, xmax, ymax = (int(v) for v in box)
    return frame[ymin : ymax + 1, xmin : xmax + 1]


def crop_and_resize(frame: np.ndarray, box, size: int) -> np.ndarray:
    """The extractor's input for one box: inclusive crop, then size x size INTER_LINEAR."""
    return resize_linear(np.ascontiguousarray(crop_inclusive(frame, box)), size, size)


def to_tensor_input(crops: np.ndarray):
    """uint8 [N,H,W,3] -> float32 [N,3,H,W] in [0,1], RGB, no mean/std (SPEC §1.3, §9.11)."""
    import torch

    return torch.from_numpy(crops).permute(0, 3, 1, 2).contiguous().to(torch.float32) / 255.0


def _axis_coeffs(src_len: int, dst_len: int, zero_fraction_at_border: bool):
    scale = src_len / dst_len
    d = np.arange(dst_len)
    f = ((d + 0.5) * scale - 0.5).astype(np.float32)
    s = np.floor(f).astype(np.int64)
    f = f - s.astype(np.float32)
    if zero_fraction_at_border:
        lo = s < 0
        s[lo] = 0
        f[lo] = 0
        hi = s >= src_len - 1
        s[hi] = src_len - 1
        f[hi] = 0
        s1 = np.minimum(s + 1, src_len - 1)
    else:
        s1 = np.clip(s + 1, 0, src_len - 1)
        s = np.clip(s, 0, src_len - 1)
    a1 = np.rint(f.astype(np.float64) * 2048).astype(np.int64)
    a0 = 2048 - a1
    return s, s1, a0, a1


def resize_linear_formula(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """SPEC §11.1 in numpy (integer arithmetic); must equal `resize_linear` byte for byte."""
    h, w = img.shape[:2]
    xs0, xs1, a0, a1 = _axis_coeffs(w, width, True)
    ys0, ys1, b0, b1 = _axis_coeffs(h, height, False)
    p = img.astype(np.int64)
    horiz = p[:, xs0] * a0[None, :, None] + p[:, xs1] * a1[None, :, None]  # [h, width, 3]
    s0 = horiz[ys0] >> 4
    s1 = horiz[ys1] >> 4
    out = (((b0[:, None, None] * s0) >> 16) + ((b1[:, None, None] * s1) >> 16) + 2) >> 2
    return np.clip(out, 0, 255).astype(np.uint8)
