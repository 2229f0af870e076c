//! Training in candle (SPEC §2, §3, §4.7–§4.8, §5.4–§5.5, §7): losses, schedules,
//! optimisers, the CICL extractor stage, the single-task heads and the MTL regimes, all on
//! one epoch loop (`runner`).

pub mod augment;
pub mod checkpoint;
pub mod cicl;
pub mod dataset;
pub mod evaluate;
pub mod heads;
pub mod losses;
pub mod mtl;
pub mod optim;
pub mod runner;
pub mod schedule;
pub mod step;
