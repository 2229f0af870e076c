//! Datasets (SPEC §6): the EndoVis18 / TORS folder layout with per-frame XML, the paper's
//! sequence splits, the caption vocabulary (SPEC §4.1) and a synthetic scene generator that
//! writes data in exactly that layout.

pub mod annotate;
pub mod endovis;
pub mod error;
pub mod splits;
pub mod synth;
pub mod vocab;
pub mod xml;

pub use endovis::{Annotation, Dataset, FrameRecord};
pub use error::{DataError, Problem};
pub use splits::Split;
pub use vocab::Vocab;
