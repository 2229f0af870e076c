"""A `Vocab` with the attributes the M2 code pickles (freqs, itos, stoi, vectors).

The class lives in a module named `data.vocab` on purpose: a pickle records the defining
module, and the authors' `vocab_m2_transformer.pkl` refers to `data.vocab.Vocab` and to the
module-level default factory of `stoi`.
"""
from collections import Counter, defaultdict


def _default_unk_index():
    return 0


class Vocab:
    def __init__(self, itos, freqs: Counter):
        self.freqs = freqs
        self.itos = list(itos)
        self.stoi = defaultdict(_default_unk_index)
        self.stoi.update({tok: i for i, tok in enumerate(self.itos)})
        self.vectors = None
