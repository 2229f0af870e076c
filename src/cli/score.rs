//! `surgscene score`: compute the SPEC §8 metrics from JSON files, without a model.
//!
//! * `score captions --refs REFS.json --hyps HYPS.json`: each file maps a sample id to a
//!   caption string (REFS values may also be lists of strings); both must hold the same ids.
//!   Prints `{"bleu1", "bleu2", "bleu3", "bleu4", "cider", "rouge_l"}` (METEOR is not
//!   computed; see `eval`).
//! * `score interactions --input EDGES.json` with `{"labels": [int…], "logits": [[f32…]…]}`
//!   (13 logits per edge). Prints `{"acc", "map", "recall"}`.

use std::path::{Path, PathBuf};

use clap::Subcommand;
use serde::de::{Deserializer, MapAccess, Visitor};
use serde::Deserialize;
use serde_json::Value;

use crate::eval;
use crate::labels::INTERACTIONS;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub target: Target,
}

#[derive(Debug, Subcommand)]
pub enum Target {
    /// BLEU-1..4, CIDEr-D and ROUGE-L of generated captions against references.
    ///
    /// METEOR is not computed: METEOR 1.5 (Java, WordNet, paraphrase tables) has no faithful
    /// re-implementation here, and an approximate value would not be comparable.
    Captions {
        /// JSON object: id -> reference caption (string or list of strings).
        #[arg(long)]
        refs: PathBuf,
        /// JSON object: id -> generated caption (string).
        #[arg(long)]
        hyps: PathBuf,
    },
    /// Acc, mAP (over 13 classes) and macro recall of edge logits against labels.
    Interactions {
        /// JSON object {"labels": [int, …], "logits": [[13 floats], …]}.
        #[arg(long)]
        input: PathBuf,
    },
}

/// Problems with a score input file; every message names the file.
#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: {problem}")]
    Content { path: PathBuf, problem: String },
}

fn content(path: &Path, problem: impl Into<String>) -> ScoreError {
    ScoreError::Content {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let json = match args.target {
        Target::Captions { refs, hyps } => {
            let (refs, hyps) = load_captions(&refs, &hyps)?;
            eprintln!("note: METEOR is not computed (no faithful implementation of METEOR 1.5)");
            serde_json::to_string(&eval::caption_scores(&refs, &hyps))?
        }
        Target::Interactions { input } => {
            let (labels, logits) = load_edges(&input)?;
            serde_json::to_string(&eval::interaction_scores(
                &labels,
                &logits,
                INTERACTIONS.len(),
            ))?
        }
    };
    println!("{json}");
    Ok(())
}

/// Read both caption files and pair them by id, in the order of the refs file (the order
/// coco-caption iterates `gts`). Returns (references per sample, hypothesis per sample).
pub fn load_captions(
    refs_path: &Path,
    hyps_path: &Path,
) -> Result<(Vec<Vec<String>>, Vec<String>), ScoreError> {
    let refs = read_ordered_object(refs_path)?;
    let hyps = read_ordered_object(hyps_path)?;
    let mut hyp_by_id = std::collections::HashMap::new();
    for (id, v) in &hyps.0 {
        let Value::String(s) = v else {
            return Err(content(
                hyps_path,
                format!("id {id:?}: caption must be a string, got {}", kind(v)),
            ));
        };
        hyp_by_id.insert(id.as_str(), s.clone());
    }
    let mut out_refs = Vec::with_capacity(refs.0.len());
    let mut out_hyps = Vec::with_capacity(refs.0.len());
    for (id, v) in &refs.0 {
        let captions = match v {
            Value::String(s) => vec![s.clone()],
            Value::Array(items) if !items.is_empty() => items
                .iter()
                .map(|it| match it {
                    Value::String(s) => Ok(s.clone()),
                    other => Err(content(
                        refs_path,
                        format!("id {id:?}: references must be strings, got {}", kind(other)),
                    )),
                })
                .collect::<Result<_, _>>()?,
            Value::Array(_) => {
                return Err(content(
                    refs_path,
                    format!("id {id:?}: empty reference list"),
                ))
            }
            other => {
                return Err(content(
                    refs_path,
                    format!(
                        "id {id:?}: reference must be a string or a list of strings, got {}",
                        kind(other)
                    ),
                ))
            }
        };
        let Some(hyp) = hyp_by_id.remove(id.as_str()) else {
            return Err(content(
                hyps_path,
                format!("id {id:?} of the references has no caption"),
            ));
        };
        out_refs.push(captions);
        out_hyps.push(hyp);
    }
    if let Some((id, _)) = hyps
        .0
        .iter()
        .find(|(id, _)| hyp_by_id.contains_key(id.as_str()))
    {
        return Err(content(
            hyps_path,
            format!(
                "id {id:?} is missing from the references {}",
                refs_path.display()
            ),
        ));
    }
    if out_hyps.is_empty() {
        return Err(content(refs_path, "no samples"));
    }
    Ok((out_refs, out_hyps))
}

/// Read an edge file: labels (< 13) and one row of 13 finite logits per label.
pub fn load_edges(path: &Path) -> Result<(Vec<usize>, Vec<Vec<f32>>), ScoreError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Edges {
        labels: Vec<usize>,
        logits: Vec<Vec<f32>>,
    }
    let text = read(path)?;
    let edges: Edges = serde_json::from_str(&text).map_err(|source| ScoreError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    let classes = INTERACTIONS.len();
    if edges.labels.len() != edges.logits.len() {
        return Err(content(
            path,
            format!(
                "{} labels but {} logit rows",
                edges.labels.len(),
                edges.logits.len()
            ),
        ));
    }
    if edges.labels.is_empty() {
        return Err(content(path, "no edges"));
    }
    for (i, (&l, row)) in edges.labels.iter().zip(&edges.logits).enumerate() {
        if l >= classes {
            return Err(content(
                path,
                format!("labels[{i}] = {l} is not a class index below {classes}"),
            ));
        }
        if row.len() != classes {
            return Err(content(
                path,
                format!("logits[{i}] has {} values, expected {classes}", row.len()),
            ));
        }
        if let Some(j) = row.iter().position(|v| !v.is_finite()) {
            return Err(content(path, format!("logits[{i}][{j}] is not finite")));
        }
    }
    Ok((edges.labels, edges.logits))
}

fn read(path: &Path) -> Result<String, ScoreError> {
    std::fs::read_to_string(path).map_err(|source| ScoreError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// A JSON object's entries in file order (serde_json's map would sort them).
struct OrderedObject(Vec<(String, Value)>);

impl<'de> Deserialize<'de> for OrderedObject {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = OrderedObject;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object mapping sample ids to captions")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<OrderedObject, A::Error> {
                let mut entries: Vec<(String, Value)> = Vec::new();
                let mut seen = std::collections::HashSet::new();
                while let Some((k, v)) = m.next_entry::<String, Value>()? {
                    if !seen.insert(k.clone()) {
                        return Err(serde::de::Error::custom(format!("duplicate id {k:?}")));
                    }
                    entries.push((k, v));
                }
                Ok(OrderedObject(entries))
            }
        }
        d.deserialize_map(V)
    }
}

fn read_ordered_object(path: &Path) -> Result<OrderedObject, ScoreError> {
    let text = read(path)?;
    serde_json::from_str(&text).map_err(|source| ScoreError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}
