//! Training in candle (SPEC §2, §3, §4.7–§4.8, §5.4–§5.5, §7): losses, schedules,
//! optimisers, the CICL extractor stage, the single-task heads and the MTL regimes.

pub mod losses;
pub mod optim;
pub mod schedule;
