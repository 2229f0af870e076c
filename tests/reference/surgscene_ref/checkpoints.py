"""Writers for the authors' checkpoint formats (SPEC §1.5, §4.9, §5.5, §7.1, §11.2) and our
native safetensors layout.

Legacy = the pre-1.6 non-zip `torch.save` format the authors' PyTorch 1.1 wrote; zip = the
format any newer torch writes. A loader must read both.
"""
import pickle
from collections import Counter, OrderedDict

import torch
from safetensors.torch import save_file

LEGACY = dict(_use_new_zipfile_serialization=False)


def extractor_state(resnet, head) -> OrderedDict:
    """`encoder.module.<resnet key>` (DataParallel inside SupConResNet) + `head.{0,2}.*`."""
    sd = OrderedDict()
    for k, v in resnet.state_dict().items():
        sd["encoder.module." + k] = v.clone()
    for k, v in head.state_dict().items():
        sd[k] = v.clone()
    return sd


def save_extractor(path, resnet, head, legacy: bool):
    torch.save(extractor_state(resnet, head), path, **(LEGACY if legacy else {}))


def save_caption(path, caption, epoch=23, val_cider=2.0261, best_cider=2.0261):
    """The STL caption checkpoint's keys that matter: bare caption keys incl. running_* buffers."""
    torch.save({"epoch": epoch, "val_cider": val_cider, "best_cider": best_cider,
                "state_dict": caption.state_dict()}, path)


def save_graph(path, graph):
    torch.save({"lr": 1e-5, "b_s": 32, "bias": True, "bn": False, "dropout": 0.3, "layers": 1,
                "multi_head": False, "diff_edge": False, "state_dict": graph.state_dict()}, path, **LEGACY)


def mtl_state(resnet, caption, graph) -> OrderedDict:
    sd = OrderedDict()
    for prefix, m in (("feature_extractor.", resnet), ("caption.", caption), ("scene_graph.", graph)):
        for k, v in m.state_dict().items():
            sd[prefix + k] = v.clone()
    return sd


def save_mtl(path, resnet, caption, graph):
    torch.save({"state_dict": mtl_state(resnet, caption, graph)}, path)


def native_tensors(extractor, caption, graph, word_vectors: torch.Tensor) -> dict:
    """Our layout: no num_batches_tracked, no SupCon head, no running_* state buffers."""
    out = {}
    for k, v in extractor.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            out["feature_extractor." + k] = v
    for k, v in caption.state_dict().items():
        if not k.split(".")[-1].startswith("running_"):  # decoder state buffers
            out["caption." + k] = v
    for k, v in graph.state_dict().items():
        out["scene_graph." + k] = v
    out["word_vectors"] = word_vectors
    return {k: v.detach().to(torch.float32).contiguous().clone() for k, v in out.items()}


def save_native(path, tensors: dict):
    save_file(tensors, str(path))


def save_vocab_pickle(path, itos):
    """Pickle a `data.vocab.Vocab` (protocol 3, Python 3.6's default)."""
    from data.vocab import Vocab  # tests/reference/data/vocab.py

    freqs = Counter({w: 2000 - 40 * i for i, w in enumerate(itos[4:])})
    with open(path, "wb") as f:
        pickle.dump(Vocab(itos, freqs), f, protocol=3)
