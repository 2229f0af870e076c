"""The MTL forward of one frame (SPEC §7.1) for both extractor variants, in eval mode.

frame (uint8 HxWx3) + boxes + labels -> per-box features -> graph logits (reference spatial
features, MTL word vectors) and beam-search caption over the first `regions` features.
"""
from dataclasses import dataclass

import numpy as np
import torch

from . import frame_resnet
from .beam import beam_search, decode_caption
from .caption import pad_regions
from .resize import crop_and_resize, resize_linear, to_tensor_input
from .spatial import spatial_features
from .vocab import EOS_IDX, VOCAB


def crops_for(frame: np.ndarray, boxes, crop_size: int) -> np.ndarray:
    return np.stack([crop_and_resize(frame, b, crop_size) for b in boxes])


@torch.no_grad()
def crop_features(extractor, frame, boxes, crop_size: int):
    """Crop variant: inclusive crop -> cv2 INTER_LINEAR -> [0,1] -> ResNetCBS (eval BN)."""
    crops = crops_for(frame, boxes, crop_size)
    return crops, extractor(to_tensor_input(crops))


def frame_input(frame: np.ndarray, size_wh) -> torch.Tensor:
    """Frame variant input: cv2 INTER_LINEAR on uint8 to (w, h), then /255 -> [1,3,h,w]."""
    return to_tensor_input(resize_linear(frame, size_wh[0], size_wh[1])[None])


def frame_features(trunk, frame, boxes, size_wh, roi_size, ratio):
    x = frame_input(frame, size_wh)
    fmap = trunk(x)
    rois = frame_resnet.inclusive_boxes_to_input(boxes, frame.shape[1], frame.shape[0], size_wh[0], size_wh[1])
    pooled = frame_resnet.roi_align(fmap, rois, roi_size, 1.0 / 32, ratio)
    return x, fmap, rois, pooled, pooled.mean(dim=(2, 3))


@dataclass
class HeadOutputs:
    spatial: torch.Tensor
    word_vectors: torch.Tensor
    graph_logits: torch.Tensor
    caption_input: torch.Tensor
    beam_tokens: torch.Tensor
    beam_logprob: torch.Tensor
    caption: str


@torch.no_grad()
def heads(caption_model, graph, word_table: torch.Tensor, features, frame, boxes, labels, regions, beam=5, steps=20):
    """word_table [11, W]: row c = vector of class c (MTL: 'kidney' for node 0, SPEC §9.16)."""
    h, w = frame.shape[:2]
    spatial = torch.from_numpy(spatial_features(boxes, w, h, "reference")).to(torch.float32)
    wv = word_table[torch.as_tensor(labels, dtype=torch.long)]
    logits = graph(features, spatial, wv, labels)
    cap_in = pad_regions(features, regions)
    res = beam_search(caption_model, cap_in, EOS_IDX, beam, steps)
    text = decode_caption(res.tokens[0], VOCAB, EOS_IDX)
    return HeadOutputs(spatial, wv, logits, cap_in, res.tokens[0], res.logprob, text)
