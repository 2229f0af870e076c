"""The 41-token caption vocabulary of SPEC §4.1 and the class/interaction names of §6.1."""

VOCAB = ("<unk> <pad> <bos> <eos> is tissue forceps monopolar curved scissors bipolar manipulating and are "
         "prograsp cutting idle retracting suction blood suctioning cautery spatulated grasping dissector maryland "
         "cauterizing probe ultrasound sensing vessels looping clipping stapler driver large needle applier clip "
         "stapling suturing").split()
assert len(VOCAB) == 41

NODE_CLASSES = ["kidney", "bipolar_forceps", "prograsp_forceps", "large_needle_driver", "monopolar_curved_scissors",
                "ultrasound_probe", "suction", "clip_applier", "stapler", "maryland_dissector",
                "spatulated_monopolar_cautery"]

INTERACTIONS = ["Idle", "Grasping", "Retraction", "Tissue_Manipulation", "Tool_Manipulation", "Cutting",
                "Cauterization", "Suction", "Looping", "Suturing", "Clipping", "Staple", "Ultrasound_Sensing"]

EOS_IDX = VOCAB.index("<eos>")


def encode(words: str):
    """'<bos> w1 ... <eos>' -> token ids (unknown words -> 0)."""
    return [VOCAB.index(w) if w in VOCAB else 0 for w in words.split()]
