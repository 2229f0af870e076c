//! Typed data errors. Every problem names the file, the element inside it and what is wrong,
//! so `surgscene data check` can list them all and a user can fix them without a debugger.

use std::fmt;
use std::path::PathBuf;
use thiserror::Error;

/// What is wrong with one element of one file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Problem {
    /// The file is not well-formed XML.
    MalformedXml(String),
    /// A required child element is absent (the element path names it).
    MissingElement,
    /// An `<objects>` element has no `<bndbox>`.
    MissingBox,
    /// A coordinate is not an integer.
    NotAnInteger(String),
    UnknownClass(String),
    UnknownInteraction(String),
    /// An instrument object comes before a tissue object (SPEC §9.30).
    TissueNotFirst,
    /// The frame has no tissue object at all: the graph has nowhere to read out.
    NoTissue,
    /// The frame has no `<objects>` at all.
    NoObjects,
    /// xmin == xmax or ymin == ymax.
    ZeroAreaBox([i64; 4]),
    /// xmin > xmax or ymin > ymax.
    InvertedBox([i64; 4]),
    /// A coordinate lies outside `[0, width-1] x [0, height-1]` (boxes are inclusive pixel indices).
    BoxOutsideImage {
        bbox: [i64; 4],
        width: u32,
        height: u32,
    },
    /// The image header cannot be read.
    UnreadableImage(String),
    /// An XML file has no image of the same stem next to it.
    MissingImage,
    /// `<frame>` names must not contain `_` (SPEC §6.3: the MTL loader cuts at the first underscore).
    UnderscoreInName,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::MalformedXml(m) => write!(f, "malformed XML: {m}"),
            Problem::MissingElement => write!(f, "element is missing"),
            Problem::MissingBox => write!(f, "object has no <bndbox>"),
            Problem::NotAnInteger(t) => write!(f, "{t:?} is not an integer"),
            Problem::UnknownClass(n) => write!(f, "unknown class {n:?}"),
            Problem::UnknownInteraction(n) => write!(f, "unknown interaction {n:?}"),
            Problem::TissueNotFirst => write!(
                f,
                "tissue object after an instrument (tissue objects must come first)"
            ),
            Problem::NoTissue => write!(f, "frame has no tissue object"),
            Problem::NoObjects => write!(f, "frame has no <objects>"),
            Problem::ZeroAreaBox(b) => write!(f, "zero-area box {b:?}"),
            Problem::InvertedBox(b) => {
                write!(f, "inverted box {b:?} (need xmin < xmax and ymin < ymax)")
            }
            Problem::BoxOutsideImage {
                bbox,
                width,
                height,
            } => {
                write!(
                    f,
                    "box {bbox:?} outside the {width}x{height} image (inclusive pixel coordinates)"
                )
            }
            Problem::UnreadableImage(m) => write!(f, "unreadable image: {m}"),
            Problem::MissingImage => write!(f, "no image (.png/.jpg/.jpeg) for this XML"),
            Problem::UnderscoreInName => {
                write!(f, "frame name contains '_' (not allowed, SPEC §6.3)")
            }
        }
    }
}

#[derive(Debug, Error)]
pub enum DataError {
    /// A problem inside one file; `element` is a path such as `objects[2]/bndbox/xmin`.
    #[error("{}: {element}: {problem}", file.display())]
    Invalid {
        file: PathBuf,
        element: String,
        problem: Problem,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: split {split:?} names sequence {seq}, which this dataset does not have", root.display())]
    MissingSequence {
        root: PathBuf,
        split: String,
        seq: u32,
    },
    #[error("{}: sequence {seq} appears twice ({} and {})", root.display(), first.display(), second.display())]
    DuplicateSequence {
        root: PathBuf,
        seq: u32,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("{}: no sequence folders (seq_<n>/left_frames + xml, or <n>/resized_frames + xml)", root.display())]
    NoSequences { root: PathBuf },
    #[error("bad split {spec:?}: {why} (presets: sd-train, sd-val, td-train, td-val, all; custom: seq:1,5,16)")]
    BadSplit { spec: String, why: String },
    #[error("{}: vocabulary file: {why}", path.display())]
    BadVocab { path: PathBuf, why: String },
    #[error("{}: cannot write image: {why}", path.display())]
    ImageWrite { path: PathBuf, why: String },
}

impl DataError {
    pub(crate) fn invalid(
        file: impl Into<PathBuf>,
        element: impl Into<String>,
        problem: Problem,
    ) -> Self {
        DataError::Invalid {
            file: file.into(),
            element: element.into(),
            problem,
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    /// The problem, when this error is about one element of one file.
    pub fn problem(&self) -> Option<&Problem> {
        match self {
            DataError::Invalid { problem, .. } => Some(problem),
            _ => None,
        }
    }
}
