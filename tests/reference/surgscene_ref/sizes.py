"""Every width of the model in one place, and the native `config.json` built from it.

`TINY` is what the committed fixtures use; `REAL` is the paper's (SPEC §1, §4.2, §5.3).
The config dict mirrors the Rust `ModelConfig` (src/model/config.rs), serde names exactly.
"""
from dataclasses import asdict, dataclass, field
from typing import Optional

from .vocab import INTERACTIONS, NODE_CLASSES, VOCAB


@dataclass(frozen=True)
class Sizes:
    base_width: int
    d_model: int
    heads: int
    d_ff: int
    word_dim: int
    readout_hidden: int
    encoder_layers: int = 3
    decoder_layers: int = 3
    max_len: int = 54
    regions: int = 6
    num_interactions: int = 13
    supcon_dim: int = 128
    crop_size: int = 224
    roi_size: int = 4
    roi_sampling_ratio: int = 2
    crop_frame_size: tuple = (640, 512)  # unused by the crop variant, the Rust default
    frame_frame_size: tuple = (128, 96)  # (width, height) the frame variant resizes to
    # σ of the CBS kernels written into the checkpoints (non-trivial kernels, SPEC §2.2)
    sigma_extractor: float = 0.59049
    sigma_caption: float = 0.695776
    sigma_graph: float = 0.739136

    @property
    def feature_dim(self) -> int:
        return 8 * self.base_width


TINY = Sizes(base_width=8, d_model=64, heads=8, d_ff=64, word_dim=16, readout_hidden=32)
REAL = Sizes(base_width=64, d_model=512, heads=8, d_ff=512, word_dim=300, readout_hidden=512,
             frame_frame_size=(640, 512))


def native_config(s: Sizes, variant: str, name: str, word_vectors_source: str, provenance: dict) -> dict:
    frame = s.frame_frame_size if variant == "frame" else s.crop_frame_size
    return {
        "name": name,
        "variant": variant,
        "extractor": {
            "base_width": s.base_width,
            "cbs": variant == "crop",
            "crop_size": s.crop_size,
            "frame_size": list(frame),
            "roi_size": s.roi_size,
            "roi_sampling_ratio": s.roi_sampling_ratio,
        },
        "caption": {
            "d_model": s.d_model,
            "heads": s.heads,
            "d_ff": s.d_ff,
            "encoder_layers": s.encoder_layers,
            "decoder_layers": s.decoder_layers,
            "max_len": s.max_len,
            "regions": s.regions,
            "cbs": True,
            "encoder_mask": "reference",
            "beam_size": 5,
            "max_steps": 20,
        },
        "graph": {
            "word_dim": s.word_dim,
            "readout_hidden": s.readout_hidden,
            "num_interactions": s.num_interactions,
            "cbs": True,
            "spatial": "reference",
        },
        "node_classes": list(NODE_CLASSES),
        "interactions": list(INTERACTIONS),
        "vocab": list(VOCAB),
        "word_vectors_source": word_vectors_source,
        "provenance": provenance,
    }
