"""Writers for the authors' checkpoint formats (SPEC §1.5, §4.9, §5.5, §7.1, §11.2) and our
native safetensors layout.

Legacy = the pre-1.6 non-zip `torch.save` format the authors' PyTorch 1.1 wrote; zip = the
format any newer torch writes. A loader must read both.
"""
import io
import pickle
import pickletools
from collections import Counter, OrderedDict

import torch
from safetensors.torch import save_file



_ELEMENT_SIZE = {"FloatStorage": 4, "LongStorage": 8, "BoolStorage": 1, "DoubleStorage": 8, "IntStorage": 4,
                 "ByteStorage": 1, "HalfStorage": 2}


def save_legacy(obj, path):
    """torch.save in the legacy non-zip format, made byte-for-byte reproducible.

    The legacy writer names each storage by its memory address (as PyTorch 1.1 did) and writes
    the storages sorted by that name, so two runs differ. We rename the keys to same-length
    counters in order of first use in the object pickle, then rewrite the key list and the
    storage records in that order. torch.load reads the records in key-list order.
    """
    buf = io.BytesIO()
    torch.save(obj, buf, _use_new_zipfile_serialization=False)
    raw = buf.getvalue()
    f = io.BytesIO(raw)
    for _ in range(3):  # magic number, protocol version, sys_info
        pickle.load(f)
    obj_start = f.tell()
    # read the object pickle with inert classes, recording ('storage', type, key, loc, numel)
    keys, kinds = [], {}

    class Inert:
        def __init__(self, *a, **k):
            pass

        def __setitem__(self, k, v):
            pass

        def __setstate__(self, state):
            pass

    class KeyCollector(pickle.Unpickler):
        def find_class(self, module, name):
            if name.endswith("Storage"):
                return name
            return Inert

        def persistent_load(self, pid):
            if pid[2] not in kinds:
                keys.append(pid[2])
                kinds[pid[2]] = pid[1]
            return None

    KeyCollector(f).load()
    obj_end = f.tell()
    listed = pickle.load(f)
    assert set(listed) == set(keys)
    records = {}
    for k in listed:
        numel = int.from_bytes(f.read(8), "little")
        records[k] = numel.to_bytes(8, "little") + f.read(numel * _ELEMENT_SIZE[kinds[k]])
    assert f.read() == b""
    rename = {k: str(10 ** (len(k) - 1) + i) for i, k in enumerate(keys)}
    assert len(set(len(v) for v in rename.values())) == 1 and not set(rename.values()) & set(keys)
    obj_bytes = raw[obj_start:obj_end]
    for k, v in rename.items():
        obj_bytes = obj_bytes.replace(k.encode(), v.encode())
    out = raw[:obj_start] + obj_bytes + pickle.dumps([rename[k] for k in keys], protocol=2)
    out += b"".join(records[k] for k in keys)
    obj_check = torch.load(io.BytesIO(out), map_location="cpu", weights_only=False)
    with open(path, "wb") as fh:
        fh.write(out)
    return obj_check


def extractor_state(resnet, head) -> OrderedDict:
    """`encoder.module.<resnet key>` (DataParallel inside SupConResNet) + `head.{0,2}.*`."""
    sd = OrderedDict()
    for k, v in resnet.state_dict().items():
        sd["encoder.module." + k] = v.clone()
    for k, v in head.state_dict().items():
        sd[k] = v.clone()
    return sd


def save_extractor(path, resnet, head, legacy: bool):
    if legacy:
        save_legacy(extractor_state(resnet, head), path)
    else:
        torch.save(extractor_state(resnet, head), path)


def save_caption(path, caption, epoch=23, val_cider=2.0261, best_cider=2.0261):
    """The STL caption checkpoint's keys that matter: bare caption keys incl. running_* buffers."""
    torch.save({"epoch": epoch, "val_cider": val_cider, "best_cider": best_cider,
                "state_dict": caption.state_dict()}, path)


def save_graph(path, graph):
    save_legacy({"lr": 1e-5, "b_s": 32, "bias": True, "bn": False, "dropout": 0.3, "layers": 1,
                "multi_head": False, "diff_edge": False, "state_dict": graph.state_dict()}, path)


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
