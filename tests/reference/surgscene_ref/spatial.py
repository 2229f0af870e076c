"""16-d spatial edge features (SPEC §5.2, §9.8), for ordered pairs i (src) != j (dst), i outer.

mode "reference" reproduces the precomputed HDF5 features: (W, H) = (frame_height, frame_width)
(the code's constant (1024, 1280) for 1280x1024 frames), widths without +1, and the
precedence bug in features 15–16 (cx_i - cx_j/W). mode "fixed": (W, H) = (frame_width,
frame_height) and (c_i - c_j)/W, (c_i - c_j)/H; everything else identical.
Computed in float64 like the authors' numpy code; callers cast to float32.
"""
import numpy as np

EPS = 1e-6


def spatial_features(boxes, frame_w: int, frame_h: int, mode: str = "reference") -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if mode == "reference":
        W, H = float(frame_h), float(frame_w)
    elif mode == "fixed":
        W, H = float(frame_w), float(frame_h)
    else:
        raise ValueError(f"unknown spatial mode {mode!r}")
    x1, y1, x2, y2 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    w = x2 - x1
    h = y2 - y1
    if np.any(w <= 0) or np.any(h <= 0):
        raise ValueError("a box has zero width or height: ln(w_i/w_j) is undefined")
    cx = (x1 + x2) / 2
    cy = (y1 + y2) / 2
    rows = []
    n = len(b)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            own = lambda k: [x1[k] / (W + EPS), y1[k] / (H + EPS), x2[k] / (W + EPS), y2[k] / (H + EPS),
                             w[k] * h[k] / (W * H + EPS)]
            rel = [(x1[i] - x1[j]) / (w[j] + EPS), (y1[i] - y1[j]) / (h[j] + EPS),
                   np.log(w[i] / (w[j] + EPS)), np.log(h[i] / (h[j] + EPS))]
            if mode == "reference":
                centre = [cx[i] - cx[j] / W, cy[i] - cy[j] / H]
            else:
                centre = [(cx[i] - cx[j]) / W, (cy[i] - cy[j]) / H]
            rows.append(own(i) + own(j) + rel + centre)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 16)


def edge_pairs(n: int):
    """(src, dst) of the message-passing edges, in spatial-row order."""
    return [(i, j) for i in range(n) for j in range(n) if i != j]
