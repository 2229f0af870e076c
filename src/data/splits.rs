//! Sequence splits of SPEC §6.4 as named presets, plus custom lists (`seq:1,5,16`).

use super::error::DataError;
use std::fmt;
use std::str::FromStr;

/// EndoVis18 (source domain) training sequences.
pub const SD_TRAIN: [u32; 11] = [2, 3, 4, 6, 7, 9, 10, 11, 12, 14, 15];
/// EndoVis18 validation sequences.
pub const SD_VAL: [u32; 3] = [1, 5, 16];
/// TORS (target domain) training sequences. The paper's text swaps train and val; SPEC §9.17
/// recommends the authors' code lists, which these are.
pub const TD_TRAIN: [u32; 8] = [14, 15, 16, 17, 18, 19, 21, 22];
/// TORS validation sequences (code lists, SPEC §9.17).
pub const TD_VAL: [u32; 15] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 20, 23];

/// Which sequences of a dataset to use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    name: String,
    /// `None` = every sequence found under the root.
    seqs: Option<Vec<u32>>,
}

impl Split {
    /// Every sequence the dataset has.
    pub fn all() -> Split {
        Split {
            name: "all".into(),
            seqs: None,
        }
    }

    /// A named list of sequences.
    pub fn custom(seqs: Vec<u32>) -> Split {
        let name = format!(
            "seq:{}",
            seqs.iter()
                .map(u32::to_string)
                .collect::<Vec<_>>()
                .join(",")
        );
        Split {
            name,
            seqs: Some(seqs),
        }
    }

    pub fn preset(name: &str) -> Option<Split> {
        let seqs: &[u32] = match name {
            "all" => return Some(Split::all()),
            "sd-train" => &SD_TRAIN,
            "sd-val" => &SD_VAL,
            "td-train" => &TD_TRAIN,
            "td-val" => &TD_VAL,
            _ => return None,
        };
        Some(Split {
            name: name.into(),
            seqs: Some(seqs.to_vec()),
        })
    }

    /// Parse a preset name or `seq:<n>,<n>,…`.
    pub fn parse(spec: &str) -> Result<Split, DataError> {
        let spec_t = spec.trim();
        if let Some(s) = Split::preset(spec_t) {
            return Ok(s);
        }
        let bad = |why: String| DataError::BadSplit {
            spec: spec.into(),
            why,
        };
        let list = spec_t
            .strip_prefix("seq:")
            .ok_or_else(|| bad("not a preset name and no `seq:` prefix".into()))?;
        let mut seqs = Vec::new();
        for part in list.split(',') {
            let p = part.trim();
            let n = p
                .parse::<u32>()
                .map_err(|_| bad(format!("{p:?} is not a sequence number")))?;
            if !seqs.contains(&n) {
                seqs.push(n);
            }
        }
        Ok(Split::custom(seqs))
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The sequences the split names, or `None` for "all".
    pub fn sequences(&self) -> Option<&[u32]> {
        self.seqs.as_deref()
    }

    pub fn contains(&self, seq: u32) -> bool {
        self.seqs.as_ref().is_none_or(|s| s.contains(&seq))
    }
}

impl FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Split::parse(s)
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_spec() {
        let sd: Vec<u32> = [SD_TRAIN.as_slice(), SD_VAL.as_slice()].concat();
        let mut sorted = sd.clone();
        sorted.sort();
        assert_eq!(sorted, vec![1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 14, 15, 16]);
        let mut td: Vec<u32> = [TD_TRAIN.as_slice(), TD_VAL.as_slice()].concat();
        td.sort();
        assert_eq!(td, (1..=23).collect::<Vec<_>>());
        let s = Split::parse("td-train").unwrap();
        assert!(s.contains(14) && s.contains(22) && !s.contains(20) && !s.contains(1));
        assert!(Split::parse("all").unwrap().contains(99));
    }

    #[test]
    fn custom_and_bad() {
        let s: Split = "seq:1, 5,16,5".parse().unwrap();
        assert_eq!(s.sequences(), Some(&[1, 5, 16][..]));
        assert_eq!(s.name(), "seq:1,5,16");
        assert!(matches!(
            Split::parse("seq:1,x"),
            Err(DataError::BadSplit { .. })
        ));
        assert!(matches!(
            Split::parse("sd-test"),
            Err(DataError::BadSplit { .. })
        ));
    }
}
