//! Evaluation layer: registration metrics against ground truth (IR, FMR, RR, errors, overlap),
//! benchmark tables, and the scores of a merged fleet.

pub mod bench;
pub mod fleet;
pub mod metrics;
