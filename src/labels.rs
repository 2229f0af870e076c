//! The domain vocabulary of SPEC §6.1: node (instrument/tissue) classes and the 13
//! tool–tissue interaction classes, in the index order the reference model uses.
//!
//! Everything that names a class (XML loader, synthetic generator, model, server,
//! metrics) goes through this one table so that an index means the same thing everywhere.

/// Node classes, index = class id of the reference (0 is the tissue node).
/// EndoVis18 calls class 0 `kidney`; the TORS data calls it `tissue`. Both names parse to 0.
pub const NODE_CLASSES: [&str; 11] = [
    "kidney",
    "bipolar_forceps",
    "prograsp_forceps",
    "large_needle_driver",
    "monopolar_curved_scissors",
    "ultrasound_probe",
    "suction",
    "clip_applier",
    "stapler",
    "maryland_dissector",
    "spatulated_monopolar_cautery",
];

/// Class id of the tissue node.
pub const TISSUE: usize = 0;

/// The 13 interaction classes, in the graph head's output order.
pub const INTERACTIONS: [&str; 13] = [
    "Idle",
    "Grasping",
    "Retraction",
    "Tissue_Manipulation",
    "Tool_Manipulation",
    "Cutting",
    "Cauterization",
    "Suction",
    "Looping",
    "Suturing",
    "Clipping",
    "Staple",
    "Ultrasound_Sensing",
];

/// Instruments of the source domain (EndoVis18): classes 1–8.
pub const SOURCE_INSTRUMENTS: [usize; 8] = [1, 2, 3, 4, 5, 6, 7, 8];
/// Instruments of the target domain (TORS, SPEC §6.1 [INFERRED]): 6, 7 and the novel 9, 10.
pub const TARGET_INSTRUMENTS: [usize; 4] = [6, 7, 9, 10];

/// Look a node class up by name. Accepts the XML spelling (`bipolar_forceps`),
/// spaces instead of underscores, any case, and `tissue` for class 0.
pub fn node_class(name: &str) -> Option<usize> {
    let n = normalise(name);
    if n == "tissue" {
        return Some(TISSUE);
    }
    NODE_CLASSES.iter().position(|c| *c == n)
}

/// Look an interaction class up by name (case-insensitive, spaces or underscores).
pub fn interaction_class(name: &str) -> Option<usize> {
    let n = normalise(name);
    INTERACTIONS.iter().position(|c| c.to_ascii_lowercase() == n)
}

fn normalise(name: &str) -> String {
    name.trim().to_ascii_lowercase().replace([' ', '-'], "_")
}

/// The words a caption uses for an instrument (SPEC §6.2: underscores become spaces).
pub fn instrument_words(class: usize) -> String {
    NODE_CLASSES[class].replace('_', " ")
}

/// The caption verb phrase of an interaction (SPEC §6.2, inferred from the 41-token vocab).
pub fn interaction_verb(interaction: usize) -> &'static str {
    match interaction {
        0 => "idle",
        1 => "grasping",
        2 => "retracting",
        3 => "manipulating",
        4 => "manipulating",
        5 => "cutting",
        6 => "cauterizing",
        7 => "suctioning blood",
        8 => "looping",
        9 => "suturing",
        10 => "clipping",
        11 => "stapling",
        12 => "sensing vessels",
        _ => "idle",
    }
}

/// The 41-token caption vocabulary of SPEC §4.1 (CIDA's `vocab_m2_transformer.pkl`, index
/// order): the default for models made from scratch. Trained models carry their own.
pub const PAPER_VOCAB: [&str; 41] = [
    "<unk>", "<pad>", "<bos>", "<eos>", "is", "tissue", "forceps", "monopolar", "curved", "scissors", "bipolar",
    "manipulating", "and", "are", "prograsp", "cutting", "idle", "retracting", "suction", "blood", "suctioning",
    "cautery", "spatulated", "grasping", "dissector", "maryland", "cauterizing", "probe", "ultrasound", "sensing",
    "vessels", "looping", "clipping", "stapler", "driver", "large", "needle", "applier", "clip", "stapling", "suturing",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for (i, c) in NODE_CLASSES.iter().enumerate() {
            assert_eq!(node_class(c), Some(i));
        }
        assert_eq!(node_class("Tissue"), Some(0));
        assert_eq!(node_class("Bipolar Forceps"), Some(1));
        assert_eq!(node_class("scalpel"), None);
        assert_eq!(interaction_class("tissue_manipulation"), Some(3));
        assert_eq!(interaction_class("Ultrasound Sensing"), Some(12));
    }
}
