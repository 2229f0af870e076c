#!/usr/bin/env python
"""Reference values for the SPEC §8 metrics (`tests/metrics.rs`).

Writes tests/fixtures/metrics/*.json: realistic inputs plus the outputs of the original
implementations — pycocoevalcap's PTBTokenizer (Stanford CoreNLP 3.4.1, needs java) and its
Bleu / Cider / Rouge scorers for captions, scikit-learn for the interaction metrics.

Run from the repository root:  /work/pyref/bin/python tests/reference/metrics_ref.py
Inputs are generated from a fixed seed, so rerunning reproduces the committed files.
Not needed by the Rust tests or CI.
"""
import json
import random
from pathlib import Path

import numpy as np
import sklearn
from sklearn.metrics import average_precision_score, recall_score
from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider
from pycocoevalcap.rouge.rouge import Rouge
from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

OUT = Path(__file__).resolve().parents[1] / "fixtures" / "metrics"

INSTRUMENTS = ["bipolar forceps", "prograsp forceps", "large needle driver", "monopolar curved scissors",
               "ultrasound probe", "suction", "clip applier", "stapler", "maryland dissector",
               "spatulated monopolar cautery"]
VERBS = ["idle", "grasping", "retracting", "manipulating", "cutting", "cauterizing", "suctioning blood",
         "looping", "suturing", "clipping", "stapling", "sensing vessels"]


def clause(rng, insts=None, verb=None):
    insts = insts or rng.sample(INSTRUMENTS, rng.choice([1, 1, 2]))
    verb = verb or rng.choice(VERBS)
    if len(insts) == 1:
        return f"{insts[0]} is {verb} tissue"
    return f"{insts[0]} and {insts[1]} are {verb} tissue"


def scene(rng):
    return [clause(rng) for _ in range(rng.choice([1, 1, 2, 2, 3]))]


def perturb(rng, clauses, kind):
    """A plausible generated caption for a reference made of `clauses`."""
    cs = list(clauses)
    if kind == "same":
        pass
    elif kind == "verb":
        i = rng.randrange(len(cs))
        words = cs[i].split(" is ") if " is " in cs[i] else cs[i].split(" are ")
        sep = " is " if " is " in cs[i] else " are "
        cs[i] = words[0] + sep + rng.choice(VERBS) + " tissue"
    elif kind == "instrument":
        i = rng.randrange(len(cs))
        old = next(x for x in INSTRUMENTS if cs[i].startswith(x))
        cs[i] = cs[i].replace(old, rng.choice(INSTRUMENTS), 1)
    elif kind == "drop" and len(cs) > 1:
        cs.pop(rng.randrange(len(cs)))
    elif kind == "add":
        cs.insert(rng.randrange(len(cs) + 1), clause(rng))
    elif kind == "swap" and len(cs) > 1:
        rng.shuffle(cs)
    elif kind == "truncate":
        words = ", ".join(cs).split()
        return " ".join(words[: max(1, len(words) // 2)])
    elif kind == "repeat":
        return ", ".join(cs + [cs[0]])  # the same clause twice: repeated n-grams get clipped
    elif kind == "other":
        return ", ".join(scene(rng))
    return ", ".join(cs)


def coco_scores(gts_raw, res_raw):
    """{id: [caption, ...]}, {id: [caption]} -> the scores and the PTB-tokenised inputs."""
    tok = PTBTokenizer()
    gts = tok.tokenize({k: [{"caption": c} for c in v] for k, v in gts_raw.items()})
    res = tok.tokenize({k: [{"caption": c} for c in v] for k, v in res_raw.items()})
    assert gts.keys() == res.keys() == gts_raw.keys(), "PTBTokenizer lost a line"
    gts = {k: gts[k] for k in gts_raw}  # iterate in file order, as the Rust CLI does
    res = {k: res[k] for k in gts_raw}
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    cider, cider_per = Cider().compute_score(gts, res)
    rouge, _ = Rouge().compute_score(gts, res)
    scores = {"bleu1": bleu[0], "bleu2": bleu[1], "bleu3": bleu[2], "bleu4": bleu[3],
              "cider": float(cider), "rouge_l": float(rouge)}
    return scores, [float(x) for x in cider_per], gts, res


def write(name, obj):
    (OUT / name).write_text(json.dumps(obj, indent=1) + "\n")


def caption_set(rng, n, refs_per_sample):
    kinds = ["same", "verb", "instrument", "drop", "add", "swap", "truncate", "repeat", "other"]
    refs, hyps = {}, {}
    for i in range(n):
        base = scene(rng)
        sample_refs = [", ".join(base)]
        for _ in range(refs_per_sample - 1):
            sample_refs.append(perturb(rng, base, rng.choice(["same", "verb", "swap", "add", "drop"])))
        refs[str(i)] = sample_refs if refs_per_sample > 1 else sample_refs[0]
        hyps[str(i)] = perturb(rng, base, rng.choice(kinds))
    return refs, hyps


def as_lists(refs):
    return {k: (v if isinstance(v, list) else [v]) for k, v in refs.items()}


def captions():
    rng = random.Random(20261213)
    # 50 single-reference samples, the setting of the paper; sample 17 has an empty caption
    # and sample 30 a one-word one ("idle").
    refs, hyps = caption_set(rng, 50, 1)
    hyps["17"] = ""
    hyps["30"] = "idle"
    scores, per, _, _ = coco_scores(as_lists(refs), {k: [v] for k, v in hyps.items()})
    write("captions_refs.json", refs)
    write("captions_hyps.json", hyps)
    write("captions_expected.json", {"scores": scores, "cider_per_sample": per})

    # 20 samples with 2-3 references each, some written with capitals and punctuation.
    refs, hyps = {}, {}
    for i in range(20):
        r, h = caption_set(rng, 1, rng.choice([2, 3]))
        rs = r["0"]
        if i % 4 == 0:
            rs[0] = rs[0][0].upper() + rs[0][1:] + "."
        if i % 5 == 1:
            h["0"] = h["0"].replace(",", " ,").capitalize() + " ."
        refs[f"m{i:02d}"] = rs
        hyps[f"m{i:02d}"] = h["0"]
    scores, per, _, _ = coco_scores(refs, {k: [v] for k, v in hyps.items()})
    write("captions_multi_refs.json", refs)
    write("captions_multi_hyps.json", hyps)
    write("captions_multi_expected.json", {"scores": scores, "cider_per_sample": per})

    # Small cases whose values are also derived by hand in tests/metrics.rs.
    cases = [
        ("one_sample", {"a": ["bipolar forceps is grasping tissue"]}, {"a": "bipolar forceps is grasping tissue"}),
        ("identical_pair", {"a": ["bipolar forceps is grasping tissue"], "b": ["suction is suctioning blood tissue"]},
         {"a": "bipolar forceps is grasping tissue", "b": "suction is suctioning blood tissue"}),
        ("empty_hypothesis", {"a": ["bipolar forceps is grasping tissue"], "b": ["stapler is stapling tissue"]},
         {"a": "", "b": "stapler is stapling tissue"}),
        ("repeated_words", {"a": ["bipolar forceps is grasping tissue"], "b": ["clip applier is clipping tissue"]},
         {"a": "forceps forceps forceps forceps", "b": "clip applier is clipping tissue"}),
        ("short_hypothesis", {"a": ["bipolar forceps is grasping tissue"], "b": ["clip applier is clipping tissue"]},
         {"a": "bipolar forceps", "b": "clip applier is clipping"}),
        # coco-caption's ROUGE splits "" into [""], so an empty pair has LCS 1 and scores 1.
        ("empty_reference_and_hypothesis", {"a": [""], "b": ["suction is idle tissue"]},
         {"a": "", "b": "suction is idle"}),
        ("punctuation_only_hypothesis", {"a": ["bipolar forceps is grasping tissue"], "b": ["stapler is stapling tissue"]},
         {"a": ", . ;", "b": "Stapler is stapling tissue."}),
    ]
    out = []
    for name, r, h in cases:
        scores, per, _, _ = coco_scores(r, {k: [v] for k, v in h.items()})
        out.append({"name": name, "refs": r, "hyps": h, "expected": scores, "cider_per_sample": per})
    write("caption_cases.json", out)


def tokenizer_cases():
    raw = [
        "bipolar forceps and large needle driver are looping tissue, prograsp forceps is manipulating tissue",
        "Bipolar Forceps is Grasping tissue.",
        "monopolar curved scissors are cutting tissue , suction is idle",
        "suction is suctioning blood;clip applier is clipping tissue!",
        "it's the stapler's turn: don't cut...",
        "the probe (left) is sensing vessels -- really?",
        "large-needle driver, e.g. 3.5 mm, 1,000 frames at 10:30",
        "\"quoted\" and 'single' quotes",
        "what?! now!!",
        "tissue,tissue , tissue",
        "needle/ 12% $3 & clip-- -bipolar driver- don't$ it's%",
        "stapler,3,it's e.g.? 12,000,3:30 :3",
    ]
    res = PTBTokenizer().tokenize({str(i): [{"caption": c}] for i, c in enumerate(raw)})
    write("tokenize.json", [{"raw": c, "tokens": res[str(i)][0]} for i, c in enumerate(raw)])

    # Noisy strings (random capitals, punctuation, symbols, comma-glued words) to measure how
    # far the Rust approximation of the PTB tokenizer holds.
    rng = random.Random(1)
    words = ("bipolar forceps large needle driver is are grasping tissue looping cutting suction "
             "stapler clip applier idle 3 12 e.g. it's don't probe's").split()
    punct = [",", ".", ";", ":", "!", "?", "(", ")", "-", "--", "...", "'", '"', "`", "[", "]", "!?",
             "/", "&", "%", "$"]
    lines = []
    for _ in range(400):
        toks = []
        for _ in range(rng.randint(1, 10)):
            w = rng.choice(words)
            if rng.random() < 0.3:
                w = w.capitalize()
            if rng.random() < 0.25:
                w = w + rng.choice(punct)
            if rng.random() < 0.1:
                w = rng.choice(punct) + w
            toks.append(w)
        lines.append(" ".join(toks) if rng.random() < 0.8 else ",".join(toks))
    res = PTBTokenizer().tokenize({str(i): [{"caption": c}] for i, c in enumerate(lines)})
    write("tokenize_noisy.json", [{"raw": c, "tokens": res[str(i)][0]} for i, c in enumerate(lines)])


def softmax(logits):
    x = logits.astype(np.float64)
    e = np.exp(x - x.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def interaction_scores(labels, logits, num_classes=13):
    """SPEC §8.1 with sklearn: AP per class on softmax scores, 0 for classes without
    positives, summed in class order and divided by num_classes; macro recall."""
    labels = np.asarray(labels)
    probs = softmax(logits)
    pred = probs.argmax(axis=1)
    acc = float((logits.argmax(axis=1) == labels).sum() / len(labels))
    onehot = np.eye(num_classes)[labels]
    total = 0.0
    aps = []
    for c in range(num_classes):
        if onehot[:, c].sum() == 0:
            ap = 0.0  # sklearn >= 1.x warns and gives 0; old versions gave NaN, counted as 0
        else:
            ap = float(average_precision_score(onehot[:, c], probs[:, c]))
        aps.append(ap)
        total += ap
    rec = float(recall_score(labels, pred, average="macro", zero_division=0))
    return {"acc": acc, "map": total / num_classes, "recall": rec}, aps


def f32_list(a):
    return [[float(v) for v in row] for row in a.astype(np.float32)]


def interactions():
    rng = np.random.default_rng(20261213)
    # 240 edges, 13 classes; classes 10 and 12 never occur as labels (no positives); logits
    # carry signal for the true class; 20 rows duplicated exactly (tied scores); some logits
    # quantised to 0.5 steps so that scores tie across different rows too.
    present = [c for c in range(13) if c not in (10, 12)]
    labels = rng.choice(present, size=240, p=None).tolist()
    logits = rng.normal(0, 1.5, size=(240, 13)).astype(np.float32)
    for i, l in enumerate(labels):
        logits[i, l] += rng.uniform(0, 3)
    logits[200:220] = logits[0:20]
    labels[200:220] = [labels[j] if j % 3 else (labels[j] + 1) % 10 for j in range(20)]
    logits[220:240] = np.round(logits[220:240] * 2) / 2
    scores, aps = interaction_scores(labels, logits)
    write("interactions.json", {"labels": labels, "logits": f32_list(logits)})
    write("interactions_expected.json", {"scores": scores, "ap_per_class": aps})

    cases = []
    # All predictions correct; only 5 classes present (target-domain-like): mAP = 5/13.
    lab = [1, 3, 6, 7, 9] * 4
    lg = np.full((20, 13), -2.0, dtype=np.float32)
    for i, l in enumerate(lab):
        lg[i, l] = 3.0 + 0.1 * i
    cases.append(("all_correct_five_classes", lab, lg))
    # Every row identical: all scores of a class tie, AP = class frequency.
    lab = [0, 1, 1, 2, 2, 2]
    lg = np.tile(np.arange(13, dtype=np.float32) / 10, (6, 1))
    cases.append(("all_rows_tied", lab, lg))
    # A label that is predicted but never true lowers macro recall.
    lab = [0, 0, 1, 1]
    lg = np.zeros((4, 13), dtype=np.float32)
    lg[0, 0] = lg[1, 5] = lg[2, 1] = lg[3, 1] = 2.0
    cases.append(("predicted_only_label", lab, lg))
    out = []
    for name, lab, lg in cases:
        s, aps = interaction_scores(lab, lg)
        out.append({"name": name, "labels": lab, "logits": f32_list(lg), "expected": s, "ap_per_class": aps})
    write("interactions_cases.json", out)


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    print("sklearn", sklearn.__version__)
    tokenizer_cases()
    captions()
    interactions()
