//! surgscene: per-frame surgical scene understanding (caption + tool–tissue interaction graph)
//! with the multi-task model of Seenivasan et al., in candle.
//!
//! Layout follows the data flow: `data` (datasets, synthetic scenes) → `model` (extractor,
//! caption head, graph head, MTL wrapper) → `eval` (metrics); `weights` (native format and
//! import of the authors' PyTorch files); `train`; `engine` (inference worker) → `server`;
//! `protocol` holds the wire types; `cli` one file per subcommand.

pub mod bench;
pub mod cli;
pub mod client;
pub mod data;
pub mod engine;
pub mod eval;
pub mod labels;
pub mod model;
pub mod protocol;
pub mod server;
pub mod session;
pub mod train;
pub mod weights;
