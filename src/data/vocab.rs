//! The caption vocabulary exactly as SPEC §4.1 builds it: lower-case, punctuation tokens
//! dropped, specials `<unk> <pad> <bos> <eos>` at 0..3, words with count >= min_freq
//! by descending frequency, ties alphabetical.
//!
//! Tokenizer: SPEC §4.1 uses spaCy, §8.2 the PTB tokenizer; for this corpus (lower-case words
//! and commas) "lower-case, split punctuation off, drop punctuation tokens, split on
//! whitespace" gives the same tokens (SPEC §8.2 [INFERRED]), so that is what we do.

use super::error::DataError;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const UNK: u32 = 0;
pub const PAD: u32 = 1;
pub const BOS: u32 = 2;
pub const EOS: u32 = 3;
pub const SPECIALS: [&str; 4] = ["<unk>", "<pad>", "<bos>", "<eos>"];
/// SPEC §4.1 min_freq.
pub const MIN_FREQ: usize = 2;

/// Characters that make up the 17 punctuation strings of SPEC §4.1 (`''`, `'`, ``` `` ```, `` ` ``,
/// brackets (PTB -LRB- … -RCB-), `.`, `?`, `!`, `,`, `:`, `-`, `--`, `...`, `;`). Every one of
/// the 17 is a run of these, so splitting them off and dropping them removes exactly those tokens.
const PUNCTUATION: &[char] = &[
    '\'', '`', '(', ')', '{', '}', '.', '?', '!', ',', ':', '-', ';',
];

/// Caption → tokens (see module doc).
pub fn tokenize(caption: &str) -> Vec<String> {
    caption
        .to_lowercase()
        .split(|c: char| c.is_whitespace() || PUNCTUATION.contains(&c))
        .filter(|t| !t.is_empty())
        .map(str::to_string)
        .collect()
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Vocab {
    pub itos: Vec<String>,
    stoi: HashMap<String, u32>,
}

#[derive(Serialize, Deserialize)]
struct VocabFile {
    itos: Vec<String>,
}

impl Vocab {
    /// Build from captions (SPEC: train + val captions of the chosen annotation set).
    pub fn build<'a>(captions: impl IntoIterator<Item = &'a str>, min_freq: usize) -> Vocab {
        let mut counts: HashMap<String, usize> = HashMap::new();
        for c in captions {
            for t in tokenize(c) {
                *counts.entry(t).or_default() += 1;
            }
        }
        let mut words: Vec<(String, usize)> = counts
            .into_iter()
            .filter(|(w, n)| *n >= min_freq && !SPECIALS.contains(&w.as_str()))
            .collect();
        words.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        let itos = SPECIALS
            .iter()
            .map(|s| s.to_string())
            .chain(words.into_iter().map(|(w, _)| w))
            .collect();
        Vocab::from_itos(itos)
    }

    pub fn from_itos(itos: Vec<String>) -> Vocab {
        let stoi = itos
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as u32))
            .collect();
        Vocab { itos, stoi }
    }

    pub fn len(&self) -> usize {
        self.itos.len()
    }

    pub fn is_empty(&self) -> bool {
        self.itos.is_empty()
    }

    /// Index of a token; unknown words map to `<unk>` (0).
    pub fn index(&self, token: &str) -> u32 {
        self.stoi.get(token).copied().unwrap_or(UNK)
    }

    /// `<bos>` + token ids + `<eos>`.
    pub fn encode(&self, caption: &str) -> Vec<u32> {
        let mut out = vec![BOS];
        out.extend(tokenize(caption).iter().map(|t| self.index(t)));
        out.push(EOS);
        out
    }

    /// Ids → text: stops at `<eos>`, skips `<bos>`/`<pad>`.
    pub fn decode(&self, ids: &[u32]) -> String {
        ids.iter()
            .take_while(|&&i| i != EOS)
            .filter(|&&i| i != BOS && i != PAD)
            .map(|&i| {
                self.itos
                    .get(i as usize)
                    .map(String::as_str)
                    .unwrap_or(SPECIALS[0])
            })
            .collect::<Vec<_>>()
            .join(" ")
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(&VocabFile {
            itos: self.itos.clone(),
        })
        .expect("strings serialise")
    }

    pub fn save(&self, path: &Path) -> Result<(), DataError> {
        std::fs::write(path, self.to_json() + "\n").map_err(|e| DataError::io(path, e))
    }

    /// Load a `{"itos": [...]}` file; the four specials must be at 0..3.
    pub fn load(path: &Path) -> Result<Vocab, DataError> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let bad = |why: String| DataError::BadVocab {
            path: path.into(),
            why,
        };
        let file: VocabFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if file.itos.len() < 4 || file.itos[..4] != SPECIALS {
            return Err(bad(format!("itos must start with {SPECIALS:?}")));
        }
        let v = Vocab::from_itos(file.itos);
        if v.stoi.len() != v.itos.len() {
            return Err(bad("duplicate tokens in itos".into()));
        }
        Ok(v)
    }
}

/// The 41 tokens of SPEC §4.1 (the CIDA vocabulary the paper used), in its order.
pub const PAPER_VOCAB: [&str; 41] = [
    "<unk>",
    "<pad>",
    "<bos>",
    "<eos>",
    "is",
    "tissue",
    "forceps",
    "monopolar",
    "curved",
    "scissors",
    "bipolar",
    "manipulating",
    "and",
    "are",
    "prograsp",
    "cutting",
    "idle",
    "retracting",
    "suction",
    "blood",
    "suctioning",
    "cautery",
    "spatulated",
    "grasping",
    "dissector",
    "maryland",
    "cauterizing",
    "probe",
    "ultrasound",
    "sensing",
    "vessels",
    "looping",
    "clipping",
    "stapler",
    "driver",
    "large",
    "needle",
    "applier",
    "clip",
    "stapling",
    "suturing",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokenizer_drops_punctuation() {
        assert_eq!(
            tokenize("Bipolar Forceps is idle, suction is ... suctioning blood."),
            [
                "bipolar",
                "forceps",
                "is",
                "idle",
                "suction",
                "is",
                "suctioning",
                "blood"
            ]
        );
        assert_eq!(
            tokenize("a -- b ; c (d) ``e'' `f'"),
            ["a", "b", "c", "d", "e", "f"]
        );
    }

    #[test]
    fn ordering_frequency_then_alphabetical_with_min_freq() {
        // counts: is 4, tissue 3, zeta 2, alpha 2, beta 2, once 1
        let corpus = [
            "zeta is tissue, alpha",
            "beta is tissue",
            "is alpha, once",
            "Zeta IS beta tissue.",
        ];
        let v = Vocab::build(corpus.iter().copied(), 2);
        assert_eq!(
            v.itos,
            ["<unk>", "<pad>", "<bos>", "<eos>", "is", "tissue", "alpha", "beta", "zeta"]
        );
        assert_eq!(v.encode("alpha is once"), vec![BOS, 6, 4, UNK, EOS]);
        assert_eq!(v.decode(&[BOS, 6, 4, EOS, 5]), "alpha is");
        let v1 = Vocab::build(corpus.iter().copied(), 1);
        assert_eq!(v1.itos.last().unwrap(), "once");
    }

    #[test]
    fn save_load_round_trip_and_rejects_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.json");
        let v = Vocab::from_itos(PAPER_VOCAB.iter().map(|s| s.to_string()).collect());
        v.save(&p).unwrap();
        assert_eq!(Vocab::load(&p).unwrap(), v);
        std::fs::write(&p, r#"{"itos": ["a", "b"]}"#).unwrap();
        assert!(matches!(Vocab::load(&p), Err(DataError::BadVocab { .. })));
    }
}
